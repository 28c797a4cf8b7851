"""The one .tlog writer: sim_hil's endpoint, the tests and the tools record through it.

A .tlog (QGroundControl / MAVProxy) is, per message, an 8-byte big-endian timestamp in
microseconds since the Unix epoch followed by the raw MAVLink packet.  ``t0_unix_s`` is the
Unix time that ``t_s = 0`` maps to (default 1.7e9, so a file is the same on every run; pass
``time.time()`` for wall-clock stamps).  :meth:`TlogWriter.write` records packed bytes,
:meth:`write_message` packs a pymavlink message, :meth:`write_sample` encodes a
:class:`~flightsw.records.Sample` as the messages a PX4 / ArduPilot vehicle sends, with the
project's conventions (:mod:`flightsw.telemetry.conventions`), so that
:class:`~flightsw.adapters.logs.tlog.TlogReader` reads it back.
"""
from __future__ import annotations

import math
import struct
from typing import Any, Mapping

from flightsw.records import Sample
from flightsw.telemetry import conventions as cv
from flightsw.telemetry import mavlink_codec

_TS = struct.Struct(">Q")


class TlogWriter:
    """Write MAVLink packets (or Samples) to ``path`` as a .tlog."""

    def __init__(self, path, *, t0_unix_s: float = 1_700_000_000.0, autopilot: str = "px4", system_id: int = 1,
                 component_id: int = 1, pv_battery_id: int = cv.PV_BATTERY_ID,
                 pv_current_sign: float = cv.PV_CURRENT_SIGN) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self.path = str(path)
        self._m = mav2
        self._fh = open(self.path, "wb")
        self._mav = mav2.MAVLink(self._fh, srcSystem=system_id, srcComponent=component_id)
        self._autopilot = {"px4": mav2.MAV_AUTOPILOT_PX4, "ardupilot": mav2.MAV_AUTOPILOT_ARDUPILOTMEGA}[autopilot]
        self.t0_unix_s = float(t0_unix_s)
        self.pv_battery_id = pv_battery_id
        self.pv_current_sign = pv_current_sign
        self._last_hb_t_s: float | None = None
        self.messages_written = 0

    @property
    def t0_unix_s(self) -> float:
        """Wall-clock time of ``t_s = 0`` [s since the epoch]; settable mid-file (a recorder's clock step)."""
        return self._t0_us / 1e6

    @t0_unix_s.setter
    def t0_unix_s(self, value: float) -> None:
        self._t0_us = int(round(float(value) * 1e6))

    @property
    def count(self) -> int:
        return self.messages_written

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def write(self, t_s: float, packet: bytes) -> None:
        """One packed MAVLink packet received or sent at ``t_s``."""
        self._fh.write(_TS.pack(self._t0_us + int(round(t_s * 1e6))) + bytes(packet))
        self.messages_written += 1

    def write_raw(self, data: bytes, t_s: float) -> None:
        """Arbitrary bytes as one record (tests use it for corrupt data); not counted as a message."""
        self._fh.write(_TS.pack(self._t0_us + int(round(t_s * 1e6))) + data)

    def write_message(self, msg, t_s: float) -> None:
        """Pack ``msg`` with this writer's system id and sequence number and record it."""
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.write(t_s, buf)

    def write_params(self, params: Mapping[str, float], t_s: float = 0.0) -> None:
        m = self._m
        names = list(params)
        for i, name in enumerate(names):
            self.write_message(m.MAVLink_param_value_message(name.encode()[:16], float(params[name]),
                                                             m.MAV_PARAM_TYPE_REAL32, len(names), i), t_s)

    def write_sample(self, s: Sample) -> None:
        """``s`` as HEARTBEAT (1 Hz), ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW, ESC_STATUS and
        BATTERY_STATUS (the PV instance first, then the flight battery)."""
        m = self._m
        t = s.t_s
        ms = int(round(max(0.0, t) * 1000)) & 0xFFFFFFFF
        if self._last_hb_t_s is None or t - self._last_hb_t_s >= 1.0:
            self._last_hb_t_s = t
            base = m.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0
            self.write_message(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, self._autopilot, base, 0,
                                                           m.MAV_STATE_ACTIVE, 3), t)
        if s.attitude_rpy_rad is not None:
            r, p, y = s.attitude_rpy_rad
            self.write_message(m.MAVLink_attitude_message(ms, r, p, y, 0.0, 0.0, 0.0), t)
        if s.position_ned_m is not None or s.velocity_ned_m_s is not None:
            pos = s.position_ned_m or (0.0, 0.0, 0.0)
            vel = s.velocity_ned_m_s or (0.0, 0.0, 0.0)
            self.write_message(m.MAVLink_local_position_ned_message(ms, *pos, *vel), t)
        if s.motor_duty is not None:
            pwm = [cv.duty_to_servo_raw(d) for d in s.motor_duty[:16]]
            pwm += [0] * (16 - len(pwm))
            self.write_message(m.MAVLink_servo_output_raw_message(int(t * 1e6) & 0xFFFFFFFF, 0, *pwm), t)
        if s.rotor_speed_rad_s is not None:
            w = list(s.rotor_speed_rad_s)
            cur = list(s.esc_current_a or [0.0] * len(w))
            for base in range(0, len(w), 4):
                rpm = [cv.rad_s_to_rpm(x) for x in w[base:base + 4]]
                ia = [float(x) for x in cur[base:base + 4]]
                rpm += [0] * (4 - len(rpm))
                ia += [0.0] * (4 - len(ia))
                self.write_message(mavlink_codec.esc_status(base, int(t * 1e6), rpm, [0.0] * 4, ia), t)
        if s.pv_current_a is not None or s.pv_voltage_v is not None:
            self.write_message(self.battery_status(
                self.pv_battery_id, s.pv_voltage_v, cv.battery_current_from_pv(s.pv_current_a, self.pv_current_sign),
                None), t)
        if s.battery_voltage_v is not None or s.battery_current_a is not None:
            self.write_message(self.battery_status(0, s.battery_voltage_v, s.battery_current_a,
                                                   s.battery_remaining_frac), t)

    def battery_status(self, bid: int, voltage_v, current_a, remaining_frac):
        m = self._m
        return m.MAVLink_battery_status_message(bid, m.MAV_BATTERY_FUNCTION_ALL, m.MAV_BATTERY_TYPE_LIPO,
                                                cv.INT16_MAX, cv.cells_from_voltage(voltage_v),
                                                cv.current_to_ca(current_a), -1, -1, cv.remaining_to_pct(remaining_frac))


def message_from_fields(name: str, fields: Mapping[str, Any]) -> Any:
    """The pymavlink message ``name`` with ``fields`` (MAVSDK mavlink_direct's decoded ``fields_json``).

    MAVSDK's JSON carries float fields exactly as their float32 values, so packing them loses
    nothing; a missing or null float is NaN, a missing integer 0, a string a char array.
    """
    from flightsw.telemetry import mavlink_codec

    cls = mavlink_codec.message_class(name)
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for fname, ftype in zip(cls.fieldnames, cls.fieldtypes):
        v = fields.get(fname)
        n = lengths.get(fname, 0)
        if ftype == "char":
            args.append(("" if v is None else str(v)).encode("ascii", "replace"))
        elif n:
            vals = list(v) if isinstance(v, (list, tuple)) else []
            fill = math.nan if ftype in ("float", "double") else 0
            vals = [fill if x is None else x for x in vals][:n]
            args.append(vals + [fill] * (n - len(vals)))
        elif ftype in ("float", "double"):
            args.append(math.nan if v is None else float(v))
        else:
            args.append(0 if v is None else int(v))
    return cls(*args)


class TelemetryRecorder:
    """What the live link fed its assembler, as a .tlog (``flightsw run/demo --record DIR``).

    Each message is recorded with the link's local time (whole microseconds since the link
    started) on a wall-clock origin ``t0_unix_s``, as the vehicle sent it (its system and
    component ids), so ``flightsw replay TLOG --against JOURNAL`` feeds the same fields at the
    same local times to the same :class:`~flightsw.telemetry.link_stream.LinkTelemetry`.
    A message that cannot be encoded is counted, never fatal to the link.
    """

    def __init__(self, path, *, t0_unix_s: float, autopilot: str = "px4") -> None:
        self.writer = TlogWriter(path, t0_unix_s=t0_unix_s,
                                 autopilot=autopilot if autopilot in ("px4", "ardupilot") else "px4")
        self.path = self.writer.path
        self.errors = 0
        self.recorded = 0

    @property
    def t0_us(self) -> int:
        """The origin of the recording's timestamps [us since the epoch]: local time 0 of the link."""
        return self.writer._t0_us

    def record(self, local_us: int, name: str, fields: Mapping[str, Any], system_id: int, component_id: int) -> None:
        mav = self.writer._mav
        try:
            msg = message_from_fields(name, fields)
            mav.srcSystem, mav.srcComponent = int(system_id), int(component_id)
            buf = msg.pack(mav)
            mav.seq = (mav.seq + 1) % 256
        except Exception:
            self.errors += 1
            return
        self.writer.write(local_us * 1e-6, buf)
        self.recorded += 1

    def close(self) -> None:
        self.writer.close()
