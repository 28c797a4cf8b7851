"""Simulated DroneCAN power sensors: the sim's PV/MPPT and smart battery on a python-can bus.

The MAVLink endpoint calls :meth:`CanFeed.send` once per PV sample period
(1-10 Hz) with the vehicle state; the frames go out as ``mppt.Stream`` (and
optionally ``uavcan.equipment.power.BatteryInfo``) from one DroneCAN node,
exactly as the service's :class:`flightsw.adapters.can_bus.CanPowerReader`
decodes them.

Mapping from the state (see the conventions in ``flightsw.adapters.can_bus``):
``pv_current_a`` is the PV current into the bus and becomes the MPPT's
``output_current`` at ``battery_voltage_v`` (the bus); ``pv_voltage_v`` and
``pv_power_w`` are the array side (``input_voltage``, ``input_power``, and
``input_current`` = ``pv_array_current_a`` when the state has it, else
``pv_power_w / pv_voltage_v``).
"""
from __future__ import annotations

import math
from typing import Any

import can

from flightsw.adapters.can_bus import DroneCanEncoder, open_bus


def _get(state: Any, name: str, default: float = math.nan) -> float:
    v = getattr(state, name, None)
    try:
        return float(v) if v is not None else default
    except (TypeError, ValueError):
        return default


class CanFeed:
    """``CanFeed("virtual:0").send(state)``; ``close()`` shuts the bus it opened.

    ``update(t_s, state)`` is the hook :class:`sim_hil.mavlink.MavlinkVehicle`
    calls after every sim step: it sends at ``rate_hz`` of sim time (1-10 Hz,
    like a real MPPT's 1 Hz stream or faster).
    """

    def __init__(self, channel_spec: str | can.BusABC, *, node_id: int = 42, battery_info: bool = True,
                 temperature_c: float = 35.0, rate_hz: float = 5.0):
        if not 0.1 <= rate_hz <= 50.0:
            raise ValueError(f"rate_hz: must be in [0.1, 50], got {rate_hz!r}")
        self.period_s = 1.0 / rate_hz
        self._next_t_s: float | None = None
        if isinstance(channel_spec, str):
            self.bus = open_bus(channel_spec)
            self._own = True
        else:
            self.bus, self._own = channel_spec, False
        self.encoder = DroneCanEncoder(node_id)
        self.battery_info = battery_info
        self.temperature_c = temperature_c
        self.sent_frames = 0
        self.send_errors = 0

    def frames_for(self, state: Any) -> list[can.Message]:
        vbus = _get(state, "battery_voltage_v")
        ipv = _get(state, "pv_current_a")
        vpv = _get(state, "pv_voltage_v")
        ppv = _get(state, "pv_power_w")
        if not math.isfinite(ppv) and math.isfinite(ipv) and math.isfinite(vbus):
            ppv = ipv * vbus
        iarr = _get(state, "pv_array_current_a")
        if not math.isfinite(iarr):
            iarr = ppv / vpv if math.isfinite(ppv) and math.isfinite(vpv) and vpv > 0.1 else 0.0
        out = self.encoder.mppt_stream(
            array_voltage_v=vpv, array_current_a=iarr, array_power_w=ppv, bus_voltage_v=vbus,
            pv_current_a=ipv, output_power_w=ipv * vbus if math.isfinite(ipv * vbus) else math.nan,
            temperature_c=self.temperature_c)
        if self.battery_info:
            out += self.encoder.battery_info(voltage_v=vbus, current_a=_get(state, "battery_current_a"),
                                             remaining_frac=_get(state, "battery_remaining_frac"))
        return out

    def send(self, state: Any) -> int:
        """Send one set of frames for ``state``; returns frames sent (a full bus drops, never raises)."""
        n = 0
        for m in self.frames_for(state):
            try:
                self.bus.send(m, timeout=0.01)
                n += 1
            except (can.CanError, OSError):
                self.send_errors += 1
        self.sent_frames += n
        return n

    def update(self, t_s: float, state: Any) -> int:
        """Send when a PV sample period of sim time has passed since the last send."""
        if self._next_t_s is not None and t_s < self._next_t_s:
            return 0
        self._next_t_s = (t_s if self._next_t_s is None else max(self._next_t_s, t_s - self.period_s)) + self.period_s
        return self.send(state)

    def close(self) -> None:
        if self._own:
            self.bus.shutdown()

    def __enter__(self) -> "CanFeed":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
