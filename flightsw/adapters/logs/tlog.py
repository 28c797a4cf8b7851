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

from flightsw.adapters.logs.base import LogClock, LogReader, duty_from_outputs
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
    """Read a .tlog record by record; only the messages listed above are decoded.

    The scanner walks (timestamp, packet) records using the MAVLink header's
    length, so messages the replay does not need are skipped without decoding
    (a QGroundControl tlog carries dozens of types).  Wanted packets are
    decoded by pymavlink with their CRC checked.  A record that does not line
    up (bad magic byte, bad CRC, a record not followed by another) is counted
    and the scanner resynchronises on the next record whose CRC is right.
    Timestamps go through :class:`~flightsw.adapters.logs.base.LogClock`: a
    bad timestamp is repaired from its neighbours, a clock step starts a new
    segment (reported) instead of ending the log.
    """

    format = "tlog"
    #: while resynchronising, a record without a known CRC needs a timestamp this close to the last one [us]
    MAX_TIME_JUMP_US = 3 * 24 * 3600 * 1_000_000
    #: the recorder's clock may step back this much without it being a clock step [s]
    BACK_TOLERANCE_S = 0.05
    #: a confirmed forward jump up to this long is a real gap in the recording; longer, a clock step [s]
    GAP_LIMIT_S = 3600.0

    def __init__(self, path, *, pv_battery_id: int = 1, named_values: Mapping[str, tuple[str, float]] | None = None,
                 **kw) -> None:
        super().__init__(path, **kw)
        self.pv_battery_id = pv_battery_id
        self.named_values = dict(DEFAULT_NAMED_VALUES if named_values is None else named_values)
        self.report.clock = "tlog timestamp, seconds since the first message"

    def _iterate(self) -> Iterator[Sample]:
        import mmap

        from pymavlink.dialects.v20 import ardupilotmega as mav2

        rep = self.report
        size = rep.file_size_bytes
        if size == 0:
            rep.stop_reason = "empty file"
            return
        with open(self.path, "rb") as fh:
            data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield from self._scan(data, size, mav2)
        finally:
            data.close()

    def _scan(self, data, size: int, mav2) -> Iterator[Sample]:
        rep = self.report
        parser = mav2.MAVLink(None)
        parser.robust_parsing = True
        decode = parser.decode
        mav_map = mav2.mavlink_map
        wanted = {mav2.MAVLINK_MSG_ID_BATTERY_STATUS, mav2.MAVLINK_MSG_ID_SYS_STATUS,
                  mav2.MAVLINK_MSG_ID_ATTITUDE, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                  mav2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, mav2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
                  _ESC_STATUS_ID, mav2.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, mav2.MAVLINK_MSG_ID_PARAM_VALUE,
                  mav2.MAVLINK_MSG_ID_HEARTBEAT}
        unpack_ts = struct.Struct(">Q").unpack_from
        counts: dict[int, int] = {}
        max_jump = self.MAX_TIME_JUMP_US
        clock = LogClock(rep, unit_s=1e-6, back_tol_s=self.BACK_TOLERANCE_S, fwd_tol_s=5.0,
                         gap_limit_s=self.GAP_LIMIT_S, origin="first")
        push = clock.push
        handle = self._handle
        self._have_batt0 = False
        vehicle_sysid: int | None = None
        prev_us: int | None = None
        ofs = 0
        end_good = 0
        bad_bytes = 0
        resyncs = 0

        def frame(r: int):
            """(frame length, msgid, sysid) of the MAVLink packet of the record at ``r``, or None."""
            magic = data[r + 8]
            if magic == 0xFD:
                if r + 18 > size:
                    return None
                return (12 + data[r + 9] + (13 if data[r + 10] & 0x01 else 0),
                        data[r + 15] | (data[r + 16] << 8) | (data[r + 17] << 16), data[r + 13])
            if magic == 0xFE:
                if r + 14 > size:
                    return None
                return 8 + data[r + 9], data[r + 13], data[r + 11]
            return None

        def chained(rec_end: int) -> bool:
            """The next record lines up (or the file ends)."""
            return rec_end + 9 > size or data[rec_end + 8] in (0xFD, 0xFE)

        def crc_ok(r: int, flen: int, msgid: int) -> bool | None:
            """The packet's CRC is right (None: no CRC_EXTRA known for ``msgid``)."""
            if msgid == _ESC_STATUS_ID:
                extra = _ESC_STATUS_CRC_EXTRA
            else:
                cls = mav_map.get(msgid)
                if cls is None:
                    return None
                extra = cls.crc_extra
            pkt = data[r + 8:r + 8 + flen]
            sig = 13 if pkt[0] == 0xFD and pkt[2] & 0x01 else 0
            body_end = len(pkt) - 2 - sig
            crc = mav2.x25crc(bytearray(pkt[1:body_end]) + bytes([extra]))
            return crc.crc == (pkt[body_end] | (pkt[body_end + 1] << 8))

        def resync(start: int) -> int:
            """Offset of the next record that is provably one: its CRC is right (or, for a message
            without a known CRC_EXTRA, its timestamp is plausible and the next record lines up); or size."""
            nonlocal resyncs
            resyncs += 1
            k = start
            while True:
                a = data.find(b"\xfd", k + 8)
                b = data.find(b"\xfe", k + 8)
                cands = [x for x in (a, b) if x >= 0]
                if not cands:
                    return size
                m = min(cands)
                r = m - 8
                k = r + 1
                if r < start:
                    continue
                f = frame(r)
                if f is None or r + 8 + f[0] > size:
                    continue
                good = crc_ok(r, f[0], f[1])
                if good is None:
                    ts = unpack_ts(data, r)[0]
                    anchors = [x for x in (prev_us, clock_ref()) if x is not None]
                    good = chained(r + 8 + f[0]) and any(abs(ts - x) <= max_jump for x in anchors)
                if good:
                    return r

        def clock_ref():
            return clock._ref

        def skip_to(nxt: int) -> int:
            nonlocal bad_bytes
            bad_bytes += nxt - ofs
            rep.skip("undecodable tlog records (bad magic byte, length or CRC)")
            return nxt

        while ofs + 9 < size:
            f = frame(ofs)
            if f is None:
                if data[ofs + 8] in (0xFD, 0xFE):
                    break  # a header cut by the end of the file
                ofs = skip_to(resync(ofs + 1))
                continue
            flen, msgid, sysid = f
            rec_end = ofs + 8 + flen
            if rec_end > size:
                break  # truncated last record
            ts_us = unpack_ts(data, ofs)[0]
            if msgid not in wanted or (vehicle_sysid is not None and sysid != vehicle_sysid):
                # not decoded: its framing must be confirmed by the next record (or its CRC)
                if not chained(rec_end) and not crc_ok(ofs, flen, msgid):
                    ofs = skip_to(resync(ofs + 1))
                    continue
                counts[msgid] = counts.get(msgid, 0) + 1
                prev_us = ts_us
                end_good = rec_end
                ofs = rec_end
                continue
            pkt = data[ofs + 8:rec_end]
            if msgid == _ESC_STATUS_ID and msgid not in mav_map:
                msg = None
                ok = crc_ok(ofs, flen, msgid)
            else:
                try:
                    msg = decode(bytearray(pkt))
                    ok = True
                except Exception:
                    ok = False
            if not ok:
                # bad CRC / length: this record is not what its header says
                ofs = skip_to(resync(ofs + 1))
                continue
            counts[msgid] = counts.get(msgid, 0) + 1
            prev_us = ts_us
            end_good = rec_end
            ofs = rec_end
            if msgid == 0:  # HEARTBEAT: the vehicle's system id and autopilot, at once
                ap = _MAV_AUTOPILOT.get(int(msg.autopilot))
                if ap:
                    if not rep.autopilot:
                        rep.autopilot = ap
                    if vehicle_sysid is None:
                        vehicle_sysid = sysid  # ignore other systems (GCS, companions) from here on
            for t, rec in push(ts_us, (msgid, msg, pkt)):
                s = handle(t, *rec)
                if s is not None:
                    yield s
        for t, rec in clock.flush():
            s = handle(t, *rec)
            if s is not None:
                yield s
        s = self.merger.flush()
        if s is not None:
            yield s
        # report
        for mid, n in counts.items():
            cls = mav_map.get(mid)
            name = cls.msgname if cls is not None else ("ESC_STATUS" if mid == _ESC_STATUS_ID else f"UNKNOWN_{mid}")
            if n:
                rep.message_counts[name] = rep.message_counts.get(name, 0) + n
        rep.messages_read = sum(rep.message_counts.values())
        rep.bytes_read = end_good
        leftover = size - end_good
        rep.stopped_at = f"byte {end_good} of {size}"
        if leftover > 0 and bad_bytes < leftover:
            rep.stop_reason = (f"truncated or corrupt tail: {leftover - bad_bytes} bytes after the last "
                               f"decodable message at byte {end_good}")
        elif leftover > 0:
            rep.stop_reason = f"unreadable data from byte {end_good} of {size} to the end"
        else:
            rep.complete = True
        if resyncs:
            rep.notes.append(f"{rep.bad_messages} undecodable records skipped ({bad_bytes} bytes, "
                             f"{resyncs} resynchronisations)")

    def _handle(self, t: float, msgid: int, msg, pkt) -> Sample | None:
        """Apply one decoded message at log time ``t``; the Sample that became due before it, if any."""
        rep = self.report
        merger = self.merger
        upd = merger.update
        s = merger.poll(t)
        if msgid == 147:  # BATTERY_STATUS
            mtype = "BATTERY_STATUS"
            bid = msg.id
            if bid == 0:
                self._have_batt0 = True
                upd(t, "battery_voltage_v", _battery_voltage_v(msg), mtype)
                if msg.current_battery == -1:
                    merger.forget("battery_current_a")
                else:
                    upd(t, "battery_current_a", msg.current_battery * 0.01, mtype)
                if 0 <= msg.battery_remaining <= 100:
                    upd(t, "battery_remaining_frac", msg.battery_remaining / 100.0, mtype)
                merger.trigger(t)
            elif bid == self.pv_battery_id:
                src = f"BATTERY_STATUS[id={bid}]"
                upd(t, "pv_voltage_v", _battery_voltage_v(msg), src)
                if msg.current_battery != -1:
                    # sim_hil convention: negative current = charging = PV into the bus
                    upd(t, "pv_current_a", -msg.current_battery * 0.01, src)
        elif msgid == 1:  # SYS_STATUS: the first battery again, often faster than BATTERY_STATUS
            mtype = "SYS_STATUS"
            if msg.voltage_battery not in (_UINT16_MAX, 0):
                upd(t, "battery_voltage_v", msg.voltage_battery / 1000.0, mtype)
            if msg.current_battery != -1:
                upd(t, "battery_current_a", msg.current_battery * 0.01, mtype)
            if not self._have_batt0 and 0 <= msg.battery_remaining <= 100:
                upd(t, "battery_remaining_frac", msg.battery_remaining / 100.0, mtype)
            merger.trigger(t)
        elif msgid == 30:
            upd(t, "attitude_rpy_rad", (msg.roll, msg.pitch, msg.yaw), "ATTITUDE")
        elif msgid == 32:
            upd(t, "position_ned_m", (msg.x, msg.y, msg.z), "LOCAL_POSITION_NED")
            upd(t, "velocity_ned_m_s", (msg.vx, msg.vy, msg.vz), "LOCAL_POSITION_NED")
        elif msgid == 36:
            if getattr(msg, "port", 0) == 0:
                vals = [getattr(msg, f"servo{i}_raw", 0) for i in range(1, 17)]
                upd(t, "motor_duty", duty_from_outputs(vals, self.motor_count), "SERVO_OUTPUT_RAW")
        elif msgid == 375:
            n = min(int(msg.active), len(msg.actuator)) if msg.active else None
            vals = list(msg.actuator[: n or len(msg.actuator)])
            upd(t, "motor_duty", duty_from_outputs(vals, self.motor_count or n), "ACTUATOR_OUTPUT_STATUS")
        elif msgid == _ESC_STATUS_ID:
            if msg is not None:
                base, rpm, cur = int(msg.index), list(msg.rpm), list(msg.current)
            else:
                dec = _decode_esc_status_payload(bytes(pkt))
                if dec is None:
                    rep.skip("ESC_STATUS payloads that do not decode")
                    return s
                base, rpm, cur = dec
            self._esc(t, base, rpm, cur)
        elif msgid == 251:  # NAMED_VALUE_FLOAT
            name = msg.name
            if isinstance(name, bytes):
                name = name.decode("ascii", "replace")
            name = name.rstrip("\x00").strip().upper()
            hit = self.named_values.get(name)
            if hit is not None and math.isfinite(msg.value):
                upd(t, hit[0], msg.value * hit[1], f"NAMED_VALUE_FLOAT[{name}]")
        elif msgid == 22:  # PARAM_VALUE
            pid = msg.param_id
            if isinstance(pid, bytes):
                pid = pid.decode("ascii", "replace")
            pid = pid.rstrip("\x00")
            if pid and math.isfinite(msg.param_value):
                self._params({pid: float(msg.param_value)})
        return s

    def _esc(self, t: float, base: int, rpm: list, cur: list) -> None:
        merger = self.merger
        motors = self.motor_count
        if base == 0:
            n = motors or sum(1 for r in rpm if r != 0) or len(rpm)
            n = min(n, len(rpm))
            merger.update(t, "rotor_speed_rad_s", tuple(abs(r) * _RPM_TO_RAD_S for r in rpm[:n]), "ESC_STATUS")
            merger.update(t, "esc_current_a", tuple(float(c) for c in cur[:n]), "ESC_STATUS")
            return
        # ESCs 4..7 arrive in a second message: extend the first block
        prev_w = merger.value("rotor_speed_rad_s")
        prev_i = merger.value("esc_current_a")
        n = (motors - base) if motors else sum(1 for r in rpm if r != 0)
        n = min(n, len(rpm))
        if prev_w is not None and prev_i is not None and len(prev_w) == base and n > 0:
            merger.update(t, "rotor_speed_rad_s", prev_w + tuple(abs(r) * _RPM_TO_RAD_S for r in rpm[:n]),
                          "ESC_STATUS")
            merger.update(t, "esc_current_a", prev_i + tuple(float(c) for c in cur[:n]), "ESC_STATUS")


# ---------------------------------------------------------------------------
# ESC_STATUS (291): pymavlink 2.4.50's generated dialects lack it.  Decode the
# raw payload of the UNKNOWN_291 message pymavlink returns; encode it for the
# writer with upstream common.xml's wire layout and CRC_EXTRA (10).
_ESC_STATUS_ID = 291
_ESC_STATUS_CRC_EXTRA = 10
_ESC_STATUS_STRUCT = struct.Struct("<Q4i4f4fB")  # wire order: time_usec, rpm, voltage, current, index


def _decode_esc_status_payload(frame: bytes) -> tuple[int, list[int], list[float]] | None:
    """(index, rpm[4], current[4]) from a raw MAVLink 2 ESC_STATUS frame, or None."""
    if len(frame) < 12 or frame[0] != 0xFD:
        return None
    mlen = frame[1]
    payload = frame[10:10 + mlen]
    if len(payload) < mlen:
        return None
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
