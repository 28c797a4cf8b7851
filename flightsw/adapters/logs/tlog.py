"""MAVLink telemetry log (.tlog) reader, through pymavlink's ``mavutil``.

A .tlog is a sequence of (8-byte big-endian microseconds since the epoch,
MAVLink packet).  ``t_s`` is that timestamp minus the first one, so log time
starts at 0.

Streams read (MAVLink names):
  BATTERY_STATUS id 0 -> battery voltage (sum of valid cells, mV), current
      (cA, -1 = unknown), remaining (%, -1 = unknown).  Trigger for a Sample.
  BATTERY_STATUS id ``pv_battery_id`` (default 1, sim_hil's MPPT channel) ->
      PV voltage and PV current = -current_battery (negative = charging).
  SYS_STATUS -> battery voltage/current/remaining when no BATTERY_STATUS id 0.
  LOCAL_POSITION_NED -> position, velocity (NED).
  ATTITUDE -> roll, pitch, yaw.
  SERVO_OUTPUT_RAW (port 0) / ACTUATOR_OUTPUT_STATUS -> motor duty.
  ESC_STATUS -> rotor speed (rpm) and ESC current.
  NAMED_VALUE_FLOAT -> fields by name (``named_values``), e.g. PV_I, PV_V.
  PARAM_VALUE -> autopilot parameters;  HEARTBEAT -> autopilot type.
"""
from __future__ import annotations

import math
import struct
from typing import Iterator, Mapping

from flightsw.adapters.logs.base import LogFormatError, LogReader, duty_from_outputs
from flightsw.records import Sample

_UINT16_MAX = 65535
_RPM_TO_RAD_S = 2.0 * math.pi / 60.0

#: NAMED_VALUE_FLOAT name -> (Sample field, scale).  Names are at most 10 chars.
DEFAULT_NAMED_VALUES: dict[str, tuple[str, float]] = {
    "PV_I": ("pv_current_a", 1.0),
    "PV_CURR": ("pv_current_a", 1.0),
    "IPV": ("pv_current_a", 1.0),
    "PV_V": ("pv_voltage_v", 1.0),
    "PV_VOLT": ("pv_voltage_v", 1.0),
    "VPV": ("pv_voltage_v", 1.0),
    "IRRAD": ("irradiance_w_m2", 1.0),
    "IRR": ("irradiance_w_m2", 1.0),
    "PV_IRR": ("irradiance_w_m2", 1.0),
    "AIRSPEED": ("airspeed_m_s", 1.0),
}

_MAV_AUTOPILOT = {3: "ardupilot", 12: "px4"}


def _battery_voltage_v(msg) -> float | None:
    """Pack voltage from BATTERY_STATUS: sum of the valid cell entries [V]."""
    cells = list(getattr(msg, "voltages", ()) or ())
    cells += list(getattr(msg, "voltages_ext", ()) or ())
    total_mv = 0
    n = 0
    for c in cells:
        if c != _UINT16_MAX and c != 0:
            total_mv += c
            n += 1
    return total_mv / 1000.0 if n else None


class TlogReader(LogReader):
    format = "tlog"

    def __init__(self, path, *, pv_battery_id: int = 1, named_values: Mapping[str, tuple[str, float]] | None = None,
                 **kw) -> None:
        super().__init__(path, **kw)
        self.pv_battery_id = pv_battery_id
        self.named_values = dict(DEFAULT_NAMED_VALUES if named_values is None else named_values)
        self.report.clock = "tlog timestamp, seconds since the first message"

    def _open(self):
        from pymavlink import mavutil

        try:
            return mavutil.mavlink_connection(self.path, dialect="ardupilotmega", robust_parsing=True)
        except Exception as exc:
            raise LogFormatError(f"{self.path}: pymavlink cannot open it as a tlog: {exc}") from exc

    def _iterate(self) -> Iterator[Sample]:
        rep = self.report
        merger = self.merger
        upd = merger.update
        conn = self._open()
        f = conn.f
        t0: float | None = None
        t_prev = -math.inf
        have_batt0 = False
        motors = self.motor_count
        pv_id = self.pv_battery_id
        named = self.named_values
        jumps = 0
        end_good = 0
        try:
            while True:
                try:
                    msg = conn.recv_match()
                except Exception as exc:  # a packet pymavlink chokes on: skip it, stop if it persists
                    rep.bad_messages += 1
                    if rep.bad_messages > 10_000:
                        rep.stop_reason = f"too many undecodable records (last: {exc})"
                        break
                    continue
                if msg is None:
                    rep.bytes_read = end_good
                    leftover = rep.file_size_bytes - end_good
                    if leftover > 0:
                        rep.stop_reason = (f"truncated or corrupt tail: {leftover} bytes after the last "
                                           f"decodable message at byte {end_good}")
                    else:
                        rep.complete = True
                    break
                mtype = msg.get_type()
                if mtype == "BAD_DATA":
                    rep.bad_messages += 1
                    continue
                end_good = f.tell()
                ts = getattr(msg, "_timestamp", None)
                if ts is None or not math.isfinite(ts):
                    rep.bad_messages += 1
                    continue
                if t0 is None:
                    t0 = ts
                t = ts - t0
                # a timestamp far outside the run is corruption, not time travel
                if t < t_prev - 1.0 or t > t_prev + 86400.0 and t_prev > -math.inf:
                    jumps += 1
                    rep.bad_messages += 1
                    continue
                if t > t_prev:
                    t_prev = t
                s = merger.poll(t)
                if s is not None:
                    yield s
                raw_esc = mtype == "UNKNOWN_291"
                if raw_esc:
                    mtype = "ESC_STATUS"
                rep.count(mtype)

                if mtype == "BATTERY_STATUS":
                    bid = msg.id
                    if bid == 0:
                        have_batt0 = True
                        upd(t, "battery_voltage_v", _battery_voltage_v(msg), mtype)
                        if msg.current_battery == -1:
                            merger.forget("battery_current_a")
                        else:
                            upd(t, "battery_current_a", msg.current_battery * 0.01, mtype)
                        if 0 <= msg.battery_remaining <= 100:
                            upd(t, "battery_remaining_frac", msg.battery_remaining / 100.0, mtype)
                        merger.trigger(t)
                    elif bid == pv_id:
                        upd(t, "pv_voltage_v", _battery_voltage_v(msg), mtype + f"[id={bid}]")
                        if msg.current_battery != -1:
                            # sim_hil convention: negative current = charging = PV into the bus
                            upd(t, "pv_current_a", -msg.current_battery * 0.01, mtype + f"[id={bid}]")
                elif mtype == "SYS_STATUS":
                    # the autopilot's first battery again, often at a higher rate than BATTERY_STATUS
                    if msg.voltage_battery not in (_UINT16_MAX, 0):
                        upd(t, "battery_voltage_v", msg.voltage_battery / 1000.0, mtype)
                    if msg.current_battery != -1:
                        upd(t, "battery_current_a", msg.current_battery * 0.01, mtype)
                    if not have_batt0 and 0 <= msg.battery_remaining <= 100:
                        upd(t, "battery_remaining_frac", msg.battery_remaining / 100.0, mtype)
                    merger.trigger(t)
                elif mtype == "ATTITUDE":
                    upd(t, "attitude_rpy_rad", (msg.roll, msg.pitch, msg.yaw), mtype)
                elif mtype == "LOCAL_POSITION_NED":
                    upd(t, "position_ned_m", (msg.x, msg.y, msg.z), mtype)
                    upd(t, "velocity_ned_m_s", (msg.vx, msg.vy, msg.vz), mtype)
                elif mtype == "SERVO_OUTPUT_RAW":
                    if getattr(msg, "port", 0) == 0:
                        vals = [getattr(msg, f"servo{i}_raw", 0) for i in range(1, 17) if hasattr(msg, f"servo{i}_raw")]
                        upd(t, "motor_duty", duty_from_outputs(vals, motors), mtype)
                elif mtype == "ACTUATOR_OUTPUT_STATUS":
                    n = min(int(msg.active), len(msg.actuator)) if msg.active else None
                    vals = list(msg.actuator[: n or len(msg.actuator)])
                    upd(t, "motor_duty", duty_from_outputs(vals, motors or n), mtype)
                elif mtype == "ESC_STATUS":
                    if not raw_esc:
                        base, rpm, cur = int(msg.index), list(msg.rpm), list(msg.current)
                    else:
                        dec = _decode_esc_status_raw(msg)
                        if dec is None:
                            rep.bad_messages += 1
                            continue
                        base, rpm, cur = dec
                    if base == 0:
                        n = motors or sum(1 for r in rpm if r != 0) or len(rpm)
                        upd(t, "rotor_speed_rad_s", tuple(abs(r) * _RPM_TO_RAD_S for r in rpm[:n]), mtype)
                        upd(t, "esc_current_a", tuple(float(c) for c in cur[:n]), mtype)
                    else:
                        # ESCs 4..7 arrive in a second message: extend the first block
                        prev_w = merger._values.get("rotor_speed_rad_s")
                        prev_i = merger._values.get("esc_current_a")
                        n = (motors - base) if motors else sum(1 for r in rpm if r != 0)
                        if prev_w is not None and len(prev_w) == base and n > 0:
                            upd(t, "rotor_speed_rad_s", prev_w + tuple(abs(r) * _RPM_TO_RAD_S for r in rpm[:n]), mtype)
                            upd(t, "esc_current_a", prev_i + tuple(float(c) for c in cur[:n]), mtype)
                elif mtype == "NAMED_VALUE_FLOAT":
                    name = msg.name
                    if isinstance(name, bytes):
                        name = name.decode("ascii", "replace")
                    name = name.rstrip("\x00").strip().upper()
                    hit = named.get(name)
                    if hit is not None and math.isfinite(msg.value):
                        upd(t, hit[0], msg.value * hit[1], f"{mtype}[{name}]")
                elif mtype == "PARAM_VALUE":
                    pid = msg.param_id
                    if isinstance(pid, bytes):
                        pid = pid.decode("ascii", "replace")
                    pid = pid.rstrip("\x00")
                    if pid and math.isfinite(msg.param_value):
                        self._params({pid: float(msg.param_value)})
                elif mtype == "HEARTBEAT":
                    if not rep.autopilot:
                        ap = _MAV_AUTOPILOT.get(int(msg.autopilot))
                        if ap:
                            rep.autopilot = ap
            s = merger.flush()
            if s is not None:
                yield s
        finally:
            rep.bytes_read = rep.bytes_read or end_good
            rep.stopped_at = f"byte {rep.bytes_read} of {rep.file_size_bytes}"
            if jumps:
                rep.notes.append(f"{jumps} messages with out-of-range timestamps skipped")
            if rep.bad_messages:
                rep.notes.append(f"{rep.bad_messages} undecodable records skipped")
            try:
                conn.close()
            except Exception:
                pass


# ---------------------------------------------------------------------------
# ESC_STATUS (291): pymavlink 2.4.50's generated dialects lack it.  Decode the
# raw payload of the UNKNOWN_291 message pymavlink returns; encode it for the
# writer with upstream common.xml's wire layout and CRC_EXTRA (10).
_ESC_STATUS_ID = 291
_ESC_STATUS_CRC_EXTRA = 10
_ESC_STATUS_STRUCT = struct.Struct("<Q4i4f4fB")  # wire order: time_usec, rpm, voltage, current, index


def _decode_esc_status_raw(msg) -> tuple[int, list[int], list[float]] | None:
    """(index, rpm[4], current[4]) from an UNKNOWN_291 message's frame, or None."""
    buf = bytes(getattr(msg, "_msgbuf", b"") or b"")
    if len(buf) < 12 or buf[0] != 0xFD:
        return None
    mlen = buf[1]
    payload = buf[10:10 + mlen]
    payload = payload + b"\x00" * (_ESC_STATUS_STRUCT.size - len(payload))  # MAVLink 2 trims trailing zeros
    try:
        vals = _ESC_STATUS_STRUCT.unpack(payload[:_ESC_STATUS_STRUCT.size])
    except struct.error:
        return None
    return int(vals[13]), list(vals[1:5]), list(vals[9:13])


class TlogWriter:
    """Write :class:`Sample` s to a .tlog as MAVLink 2 messages (the same messages
    ``TlogReader`` reads and a PX4 / ArduPilot vehicle would send).

    Each record is the 8-byte big-endian microseconds timestamp then the packet,
    as QGroundControl and MAVProxy write them.  ``t0_unix_s`` is the wall-clock
    time that log time 0 maps to.
    """

    def __init__(self, path, *, autopilot: str = "px4", system_id: int = 1, component_id: int = 1,
                 t0_unix_s: float = 1_700_000_000.0, pv_battery_id: int = 1) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self._m = mav2
        self._fh = open(path, "wb")
        self._mav = mav2.MAVLink(self._fh, srcSystem=system_id, srcComponent=component_id)
        self._autopilot = {"px4": mav2.MAV_AUTOPILOT_PX4, "ardupilot": mav2.MAV_AUTOPILOT_ARDUPILOTMEGA}[autopilot]
        self.t0_unix_s = float(t0_unix_s)
        self.pv_battery_id = pv_battery_id
        self._last_hb_t_s: float | None = None
        self.messages_written = 0

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def write_message(self, msg, t_s: float) -> None:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self._fh.write(struct.pack(">Q", int(round((self.t0_unix_s + t_s) * 1e6))) + buf)
        self.messages_written += 1

    def write_raw(self, data: bytes, t_s: float) -> None:
        """Write arbitrary bytes as one record (tests use it for corrupt data)."""
        self._fh.write(struct.pack(">Q", int(round((self.t0_unix_s + t_s) * 1e6))) + data)

    def write_params(self, params: Mapping[str, float], t_s: float = 0.0) -> None:
        m = self._m
        names = list(params)
        for i, name in enumerate(names):
            self.write_message(m.MAVLink_param_value_message(name.encode()[:16], float(params[name]),
                                                             m.MAV_PARAM_TYPE_REAL32, len(names), i), t_s)

    def write_sample(self, s: Sample) -> None:
        m = self._m
        t = s.t_s
        ms = int(max(0.0, t) * 1000) & 0xFFFFFFFF
        if self._last_hb_t_s is None or t - self._last_hb_t_s >= 1.0:
            self._last_hb_t_s = t
            self.write_message(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, self._autopilot, 0, 0,
                                                           m.MAV_STATE_ACTIVE, 3), t)
        if s.attitude_rpy_rad is not None:
            r, p, y = s.attitude_rpy_rad
            self.write_message(m.MAVLink_attitude_message(ms, r, p, y, 0.0, 0.0, 0.0), t)
        if s.position_ned_m is not None or s.velocity_ned_m_s is not None:
            pos = s.position_ned_m or (0.0, 0.0, 0.0)
            vel = s.velocity_ned_m_s or (0.0, 0.0, 0.0)
            self.write_message(m.MAVLink_local_position_ned_message(ms, *pos, *vel), t)
        if s.motor_duty is not None:
            pwm = [int(round(1000 + 1000 * min(1.0, max(0.0, d)))) for d in s.motor_duty[:16]]
            pwm += [0] * (16 - len(pwm))
            self.write_message(m.MAVLink_servo_output_raw_message(int(t * 1e6) & 0xFFFFFFFF, 0, *pwm), t)
        if s.rotor_speed_rad_s is not None:
            w = list(s.rotor_speed_rad_s)
            cur = list(s.esc_current_a or [0.0] * len(w))
            for base in range(0, len(w), 4):
                rpm = [int(round(x / _RPM_TO_RAD_S)) for x in w[base:base + 4]]
                ia = [float(x) for x in cur[base:base + 4]]
                rpm += [0] * (4 - len(rpm))
                ia += [0.0] * (4 - len(ia))
                self.write_message(_EscStatus(base, int(t * 1e6), rpm, [0.0] * 4, ia), t)
        if s.pv_current_a is not None or s.pv_voltage_v is not None:
            self.write_message(self._battery(self.pv_battery_id, s.pv_voltage_v,
                                             None if s.pv_current_a is None else -s.pv_current_a, None), t)
        if s.battery_voltage_v is not None or s.battery_current_a is not None:
            self.write_message(self._battery(0, s.battery_voltage_v, s.battery_current_a,
                                             s.battery_remaining_frac), t)

    def _battery(self, bid: int, voltage_v, current_a, remaining_frac):
        m = self._m
        cells = [_UINT16_MAX] * 10
        if voltage_v is not None and math.isfinite(voltage_v):
            mv = int(round(voltage_v * 1000))
            cells[0] = min(mv, _UINT16_MAX - 1)
            if mv > _UINT16_MAX - 1:
                cells[1] = mv - (_UINT16_MAX - 1)
        ca = -1 if current_a is None or not math.isfinite(current_a) else int(round(current_a * 100))
        rem = -1 if remaining_frac is None else int(round(100 * remaining_frac))
        return m.MAVLink_battery_status_message(bid, m.MAV_BATTERY_FUNCTION_ALL, m.MAV_BATTERY_TYPE_LIPO,
                                                32767, cells, ca, -1, -1, rem)


def _esc_status_class():
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    class EscStatus(mav2.MAVLink_message):
        """ESC_STATUS (291) for the writer; the generated dialect lacks it."""

        def __init__(self, index, time_usec, rpm, voltage, current):
            mav2.MAVLink_message.__init__(self, _ESC_STATUS_ID, "ESC_STATUS")
            self._fieldnames = ["index", "time_usec", "rpm", "voltage", "current"]
            self.index, self.time_usec, self.rpm, self.voltage, self.current = index, time_usec, rpm, voltage, current

        def pack(self, mav, force_mavlink1=False):
            payload = _ESC_STATUS_STRUCT.pack(self.time_usec, *self.rpm, *self.voltage, *self.current, self.index)
            return self._pack(mav, _ESC_STATUS_CRC_EXTRA, payload, force_mavlink1=force_mavlink1)

    return EscStatus


def _EscStatus(*a):
    global _ESC_CLS
    try:
        cls = _ESC_CLS
    except NameError:
        cls = _ESC_CLS = _esc_status_class()
    return cls(*a)
