"""DroneCAN power sensors: the MPPT's ``mppt.Stream`` and ``uavcan.equipment.power.BatteryInfo``.

The ``dronecan`` package is used as a codec only (DSDL types and the transfer
framing: tail byte, toggle bit, transfer CRC); frames travel through
python-can, whose asyncio-aware :class:`can.Notifier` hands them to the event
loop.  dronecan's own driver layer is not used (its python-can driver blocks
on the virtual bus).

Sign and meaning conventions, stated once here:

* ``PvReading.pv_current_a`` is the current the PV system delivers INTO THE BUS
  [A], always positive when the array produces (ArduPilot's MPPT convention,
  and ``flightsw.records.Sample.pv_current_a``).  It is the MPPT's
  ``output_current``; the array-side ``input_current`` at ``input_voltage`` is
  kept as ``array_current_a`` / ``array_voltage_v``.  A device that reports the
  opposite sign is corrected with ``current_sign=-1``.
* ``BatteryReading.current_a`` is positive when the battery DISCHARGES
  (MAVLink BATTERY_STATUS convention).

Bad input never raises out of the reader: frames that are not extended-id
DroneCAN, that break the tail-byte sequence, fail the transfer CRC or do not
unpack are counted (``stats``) and ignored; a transfer whose frames stop
arriving is dropped after ``partial_timeout_s``.
"""
from __future__ import annotations

import asyncio
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import can
import dronecan
from dronecan.transport import Frame, Transfer

from flightsw.adapters.aiotools import run_in_daemon_thread

MPPT_STREAM = "mppt.Stream"
BATTERY_INFO = "uavcan.equipment.power.BatteryInfo"
#: CAN channel spec: INTERFACE:CHANNEL[@BITRATE], e.g. virtual:0, socketcan:can0, slcan:/dev/ttyACM0@1000000
CHANNEL_HELP = "INTERFACE:CHANNEL[@BITRATE] (virtual:0, socketcan:can0, slcan:/dev/ttyACM0@1000000)"

_dsdl_lock = threading.Lock()
_types: dict[str, Any] = {}


def dsdl_types() -> dict[str, Any]:
    """The two DSDL types, after loading the ``mppt`` namespace shipped with dronecan.

    ``dronecan.load_dsdl`` rebuilds every type, so references are taken after it
    (once per process).
    """
    with _dsdl_lock:
        if not _types:
            if MPPT_STREAM not in dronecan.TYPENAMES:
                dronecan.load_dsdl(os.path.join(os.path.dirname(dronecan.__file__), "dsdl_specs", "mppt"))
            _types[MPPT_STREAM] = dronecan.TYPENAMES[MPPT_STREAM]
            _types[BATTERY_INFO] = dronecan.TYPENAMES[BATTERY_INFO]
        return _types


# ---------------------------------------------------------------------------
# bus opening


def parse_channel(spec: str) -> tuple[str, str, dict[str, Any]]:
    """``"virtual:0"`` -> ("virtual", "0", {}); ``"slcan:/dev/ttyACM0@1000000"`` -> (..., {"bitrate": 1000000})."""
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(f"{spec!r} is not a CAN channel spec {CHANNEL_HELP}")
    interface, _, rest = spec.partition(":")
    interface = interface.strip().lower()
    if interface not in can.interfaces.VALID_INTERFACES:
        raise ValueError(f"unknown python-can interface {interface!r} in {spec!r} "
                         f"(known: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
    kwargs: dict[str, Any] = {}
    if "@" in rest:
        rest, _, br = rest.rpartition("@")
        try:
            kwargs["bitrate"] = int(br)
        except ValueError:
            raise ValueError(f"bitrate {br!r} in {spec!r} is not an integer") from None
    if not rest:
        raise ValueError(f"no channel in {spec!r} {CHANNEL_HELP}")
    return interface, rest, kwargs


def open_bus(spec: str) -> can.BusABC:
    """Open a python-can bus from a channel spec; raises ValueError / OSError with the spec in the message."""
    interface, channel, kwargs = parse_channel(spec)
    if interface == "virtual":
        kwargs.setdefault("receive_own_messages", False)
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ImportError) as exc:
        raise OSError(f"cannot open CAN bus {spec!r}: {exc}") from exc


def socketcan_available() -> bool:
    """True where AF_CAN sockets exist (not on these build machines)."""
    import socket
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except OSError:
        return False


# ---------------------------------------------------------------------------
# records


@dataclass(frozen=True, slots=True)
class PvReading:
    """One ``mppt.Stream`` message.  t_s: receiver monotonic time [s]."""
    t_s: float
    node_id: int
    pv_current_a: float        # MPPT output current into the bus [A], positive = producing
    bus_voltage_v: float       # MPPT output voltage [V]
    output_power_w: float
    array_voltage_v: float     # PV input voltage [V]
    array_current_a: float     # PV input current [A]
    array_power_w: float
    temperature_c: float
    fault_flags: int


@dataclass(frozen=True, slots=True)
class BatteryReading:
    """One ``BatteryInfo`` message.  current_a positive = discharging."""
    t_s: float
    node_id: int
    battery_id: int
    voltage_v: float
    current_a: float
    remaining_frac: float | None
    temperature_k: float


@dataclass
class CanStats:
    frames: int = 0
    transfers: int = 0
    mppt: int = 0
    battery: int = 0
    malformed: int = 0         # bad tail/toggle/CRC/payload, standard-id, empty frames
    partial_dropped: int = 0   # transfers that started and never finished
    ignored: int = 0           # other data types, services, other nodes


# ---------------------------------------------------------------------------
# codec


class DroneCanEncoder:
    """Encode the two messages as python-can frames from ``node_id`` (1..127)."""

    def __init__(self, node_id: int = 42, *, priority: int = 24):
        if not 1 <= node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {node_id}")
        self.node_id = node_id
        self.priority = priority
        self._tid: dict[str, int] = {}

    def _frames(self, name: str, payload: Any) -> list[can.Message]:
        tid = self._tid.get(name, 0)
        self._tid[name] = (tid + 1) & 0x1F
        tr = Transfer(transfer_id=tid, source_node_id=self.node_id, payload=payload,
                      transfer_priority=self.priority)
        return [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True)
                for f in tr.to_frames()]

    def mppt_stream(self, *, array_voltage_v: float, array_current_a: float, array_power_w: float,
                    bus_voltage_v: float, pv_current_a: float, output_power_w: float,
                    temperature_c: float = 25.0, fault_flags: int = 0) -> list[can.Message]:
        t = dsdl_types()[MPPT_STREAM]
        msg = t._instantiate(
            fault_flags=int(fault_flags) & 0xFF,
            temperature=int(max(-128, min(127, round(temperature_c)))),
            input_voltage=float(array_voltage_v), input_current=float(array_current_a),
            input_power=float(array_power_w), output_voltage=float(bus_voltage_v),
            output_current=float(pv_current_a), output_power=float(output_power_w))
        return self._frames(MPPT_STREAM, msg)

    def battery_info(self, *, voltage_v: float, current_a: float, remaining_frac: float | None,
                     battery_id: int = 0, temperature_k: float = 298.15, model: str = "flightsw") -> list[can.Message]:
        t = dsdl_types()[BATTERY_INFO]
        soc = 127 if remaining_frac is None or not math.isfinite(remaining_frac) else \
            int(max(0, min(100, round(remaining_frac * 100))))
        msg = t._instantiate(temperature=float(temperature_k), voltage=float(voltage_v),
                             current=float(current_a), state_of_health_pct=127, state_of_charge_pct=soc,
                             state_of_charge_pct_stdev=5, battery_id=int(battery_id) & 0xFF)
        msg.model_name.from_bytes(model.encode()[:31])
        return self._frames(BATTERY_INFO, msg)


def _f(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


class DroneCanDecoder:
    """Reassemble frames into transfers and decode the two messages; never raises on bad frames."""

    def __init__(self, *, node_id: int = 0, current_sign: float = 1.0, partial_timeout_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.node_id = node_id
        self.current_sign = current_sign
        self.partial_timeout_s = partial_timeout_s
        self.clock = clock
        self.stats = CanStats()
        self._partial: dict[tuple[int, int], tuple[float, list[Frame]]] = {}
        types_ = dsdl_types()
        self._mppt_id = types_[MPPT_STREAM].default_dtid
        self._batt_id = types_[BATTERY_INFO].default_dtid

    def _expire(self, now: float) -> None:
        for key in [k for k, (t0, _) in self._partial.items() if now - t0 > self.partial_timeout_s]:
            del self._partial[key]
            self.stats.partial_dropped += 1

    def feed(self, msg: can.Message) -> PvReading | BatteryReading | None:
        """One CAN frame in; a reading out when it completes a transfer of interest."""
        self.stats.frames += 1
        now = self.clock()
        if self._partial:
            self._expire(now)
        data = bytes(msg.data or b"")
        if not msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or not data:
            self.stats.malformed += 1
            return None
        mid = msg.arbitration_id
        if mid & 0x80:                      # service frame: not ours
            self.stats.ignored += 1
            return None
        src = mid & 0x7F
        dtid = (mid >> 8) & 0xFFFF if src else (mid >> 8) & 0x3
        if dtid not in (self._mppt_id, self._batt_id) or (self.node_id and src != self.node_id):
            self.stats.ignored += 1
            return None
        frame = Frame(mid, data, ts_monotonic=now)
        key = frame.transfer_key
        if frame.start_of_transfer:
            if key in self._partial:
                self.stats.partial_dropped += 1
            self._partial[key] = (now, [frame])
        elif key in self._partial:
            self._partial[key][1].append(frame)
        else:
            self.stats.malformed += 1      # continuation without a start
            return None
        if not frame.end_of_transfer:
            if len(self._partial[key][1]) > 64:   # runaway transfer: far larger than either type
                del self._partial[key]
                self.stats.malformed += 1
            return None
        _, frames = self._partial.pop(key)
        try:
            tr = Transfer()
            tr.from_frames(frames)
            p = tr.payload
            name = dronecan.get_dronecan_data_type(p).full_name
        except Exception:  # TransferError, bad CRC, short payload: count and ignore
            self.stats.malformed += 1
            return None
        self.stats.transfers += 1
        if name == MPPT_STREAM:
            self.stats.mppt += 1
            s = self.current_sign
            return PvReading(t_s=now, node_id=src, pv_current_a=s * _f(p.output_current),
                             bus_voltage_v=_f(p.output_voltage), output_power_w=_f(p.output_power),
                             array_voltage_v=_f(p.input_voltage), array_current_a=s * _f(p.input_current),
                             array_power_w=_f(p.input_power), temperature_c=_f(p.temperature),
                             fault_flags=int(p.fault_flags))
        if name == BATTERY_INFO:
            self.stats.battery += 1
            soc = int(p.state_of_charge_pct)
            return BatteryReading(t_s=now, node_id=src, battery_id=int(p.battery_id), voltage_v=_f(p.voltage),
                                  current_a=_f(p.current), remaining_frac=None if soc > 100 else soc / 100.0,
                                  temperature_k=_f(p.temperature))
        self.stats.ignored += 1
        return None


# ---------------------------------------------------------------------------
# asyncio reader


def power_fields(r: "PvReading | BatteryReading") -> tuple[str, dict[str, Any]]:
    """A decoded reading as the assembler's CAN input: ("CAN_MPPT" | "CAN_BATTERY", fields)."""
    if isinstance(r, PvReading):
        return "CAN_MPPT", {"pv_current_a": r.pv_current_a, "array_voltage_v": r.array_voltage_v}
    return "CAN_BATTERY", {"voltage_v": r.voltage_v, "current_a": r.current_a, "remaining_frac": r.remaining_frac}


class CanPowerReader:
    """Reads the power sensors from a CAN bus into the event loop.

    ``start()`` opens the bus (unless one was given) and starts a
    :class:`can.Notifier` bound to the running loop, so decoding runs on the
    loop thread; ``latest_pv`` / ``latest_battery`` hold the freshest readings
    and ``on_reading`` (optional) is called with each one.  ``stop()`` stops the
    notifier (its thread ends within ``poll_s``) and shuts the bus it opened.
    """

    def __init__(self, channel: str | can.BusABC, *, node_id: int = 0, current_sign: float = 1.0,
                 stale_s: float = 3.0, poll_s: float = 0.1,
                 on_reading: Callable[[PvReading | BatteryReading], None] | None = None,
                 on_frame: Callable[[can.Message], None] | None = None):
        self.channel = channel
        self.decoder = DroneCanDecoder(node_id=node_id, current_sign=current_sign)
        self.stale_s = stale_s
        self.poll_s = poll_s
        self.on_reading = on_reading
        self.on_frame = on_frame    # every frame, before decoding (the service records them)
        self.latest_pv: PvReading | None = None
        self.latest_battery: BatteryReading | None = None
        self.errors: list[str] = []
        self._bus: can.BusABC | None = None
        self._own_bus = False
        self._notifier: can.Notifier | None = None
        self._event = asyncio.Event()

    @property
    def stats(self) -> CanStats:
        return self.decoder.stats

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        if isinstance(self.channel, str):
            self._bus = open_bus(self.channel)
            self._own_bus = True
        else:
            self._bus = self.channel
        self._notifier = can.Notifier(self._bus, [self._on_message], timeout=self.poll_s, loop=loop)

    def _on_message(self, msg: can.Message) -> None:
        if self.on_frame is not None:
            try:
                self.on_frame(msg)
            except Exception as exc:  # a consumer bug must not stop the reader
                self.errors.append(repr(exc))
        r = self.decoder.feed(msg)
        if r is None:
            return
        if isinstance(r, PvReading):
            self.latest_pv = r
        else:
            self.latest_battery = r
        self._event.set()
        if self.on_reading is not None:
            try:
                self.on_reading(r)
            except Exception as exc:  # a consumer bug must not stop the reader
                self.errors.append(repr(exc))

    async def wait_reading(self, timeout_s: float) -> bool:
        """Wait until a new reading arrives (True) or ``timeout_s`` passes (False)."""
        self._event.clear()
        # asyncio.timeout, not wait_for: 3.11's wait_for can swallow the caller's cancellation
        try:
            async with asyncio.timeout(timeout_s):
                await self._event.wait()
            return True
        except TimeoutError:
            return False

    def fresh_pv(self, now_s: float | None = None) -> PvReading | None:
        """The latest PV reading if younger than ``stale_s`` (monotonic clock)."""
        r = self.latest_pv
        now = time.monotonic() if now_s is None else now_s
        return r if r is not None and now - r.t_s <= self.stale_s else None

    def fresh_battery(self, now_s: float | None = None) -> BatteryReading | None:
        r = self.latest_battery
        now = time.monotonic() if now_s is None else now_s
        return r if r is not None and now - r.t_s <= self.stale_s else None

    async def stop(self) -> None:
        if self._notifier is not None:
            n, self._notifier = self._notifier, None
            # joins the reader thread (at most poll_s): off the loop thread, on a daemon thread of its
            # own (not the loop's default executor, which asyncio.run joins without a bound), bounded
            try:
                await run_in_daemon_thread(n.stop, 2.0, timeout_s=5.0, name="can-notifier-stop")
            except TimeoutError:
                self.errors.append("can.Notifier.stop did not return within 5 s")
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()
        self._bus = None

    async def __aenter__(self) -> "CanPowerReader":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()
