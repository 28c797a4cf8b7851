"""PX4 ULog (.ulg) reader, through ``pyulog``.

``t_s`` is the PX4 boot time (each topic's ``timestamp`` in microseconds).

Topics read (PX4 uORB names):
  battery_status (every instance) -> voltage_v, current_a, remaining.  Trigger: the main instance.
    Several batteries: an instance whose current is mostly negative (charging) is a
    PV / MPPT source -> pv_current_a = -current_a (sum of such instances); the others feed
    the bus.  battery_voltage_v is the main bus instance's (largest mean V*I, then lowest
    instance), battery_current_a = sum_i V_i I_i / V_main (the power-equivalent current at the
    main voltage: V * I is the whole battery power even at different pack voltages), each
    other instance's last reading held for at most 2 s.  The report lists every instance and
    which were used.  current_a = NaN or -1 (PX4: no current sensor) is "no current": said
    once in the notes, and battery_current_a is then left out (never a 1 A charge).
  vehicle_local_position -> x, y, z, vx, vy, vz.
  vehicle_attitude -> q[0..3] -> roll, pitch, yaw.
  actuator_motors (control[i] in [0, 1]) or actuator_outputs (output[i], PWM).
  esc_status -> esc[i].esc_rpm, esc[i].esc_current.
  airspeed_validated -> true_airspeed_m_s.
Parameters: the log's initial parameters and in-flight changes.
"""
from __future__ import annotations

import math
import struct
from typing import Iterator

import numpy as np

from flightsw.adapters.logs.base import LogClock, LogFormatError, LogReader, duty_from_outputs
from flightsw.records import Sample

_RPM_TO_RAD_S = 2.0 * math.pi / 60.0
TOPICS = ["battery_status", "vehicle_local_position", "vehicle_attitude", "actuator_motors",
          "actuator_outputs", "esc_status", "airspeed_validated"]
_TOPIC_SET = frozenset(TOPICS)


def _quats_to_rpy(w, x, y, z) -> list[tuple[float, float, float]]:
    """Hamilton quaternions (body to NED), whole columns at once -> [(roll, pitch, yaw)] [rad] (ZYX); a
    quaternion with a NaN gives NaN angles."""
    w, x, y, z = (np.asarray(a, dtype=np.float64) for a in (w, x, y, z))
    with np.errstate(invalid="ignore"):
        roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return list(zip(roll.tolist(), pitch.tolist(), yaw.tolist()))


class UlogReader(LogReader):
    format = "ulog"

    def __init__(self, path, **kw) -> None:
        super().__init__(path, **kw)
        self.report.clock = "PX4 boot time (timestamp, us)"
        self.report.autopilot = "px4"

    def _open(self):
        """pyulog's parse of the file (once: the flight information reads the same parse); on an exception,
        of the intact part before the damage.

        The reader's own walk over the message headers (needed anyway: where the file ends and why) drops the
        data messages of the topics neither the reader nor the flight information read before pyulog parses
        the rest: pyulog then decodes only what is read, with the same result (every other message kept, in
        order).  A file whose walk finds damage, or with appended data, goes to pyulog whole, as it is."""
        if getattr(self, "_ulog", None) is not None:
            return self._ulog
        import contextlib
        import io

        from pyulog import ULog

        from flightsw.adapters.logs.flightinfo import ULOG_TOPICS

        with open(self.path, "rb") as fh:
            data = fh.read()
        if data[:4] != b"ULog":
            raise LogFormatError(f"{self.path}: not a PX4 ULog file (no 'ULog' magic)")
        topics = sorted(set(TOPICS) | set(ULOG_TOPICS))
        end, why, kept = _message_walk(data, topics)
        self._walk = (end, why)
        rep = self.report
        out = io.StringIO()  # pyulog prints its corruption warnings: keep them for the report
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
                try:
                    ulog = ULog(io.BytesIO(kept if kept is not None else data), message_name_filter_list=topics)
                except Exception as exc:
                    if end <= 16:
                        raise
                    try:
                        ulog = ULog(io.BytesIO(data[:end]), message_name_filter_list=topics)
                    except Exception:
                        raise exc from None
                    rep.notes.append(f"pyulog could not parse the whole file ({type(exc).__name__}: {exc}); "
                                     f"read the {end} bytes before the damage ({why})")
                    rep.skip("bytes after the damage pyulog could not parse", len(data) - end)
                    self._cut_at = end
        except Exception as exc:
            raise LogFormatError(f"{self.path}: pyulog cannot parse it: {type(exc).__name__}: {exc}") from exc
        text = out.getvalue()
        missing = text.count("no subscription found")
        if missing:
            rep.skip("ULog data messages of an unknown message id (corrupt header)", missing)
        if "corruption" in text.lower() and not getattr(ulog, "file_corruption", False):
            rep.notes.append("pyulog: " + text.strip().splitlines()[0][:200])
        self._ulog = ulog
        return ulog

    def flight_info(self):
        """What the log says about the flight (:func:`~flightsw.adapters.logs.flightinfo.info_ulog`) from the
        reader's own parse: the file is parsed once for both."""
        from flightsw.adapters.logs.flightinfo import info_ulog

        return info_ulog(self.path, self._open())

    def _iterate(self) -> Iterator[Sample]:
        rep = self.report
        ulog = self._open()
        self._params({k: float(v) for k, v in ulog.initial_parameters.items()
                      if isinstance(v, (int, float)) and math.isfinite(v)})
        changes = sorted((int(ts), name, float(val)) for ts, name, val in getattr(ulog, "changed_parameters", []))

        # one event list across topics: (timestamp_us, topic_index, row)
        streams = []
        for d in ulog.data_list:
            name, inst = d.name, d.multi_id
            if name not in _TOPIC_SET:  # parsed for the flight information only
                continue
            if name in ("actuator_outputs", "esc_status") and inst != 0:
                continue
            ts = np.asarray(d.data.get("timestamp", []), dtype=np.int64)
            if ts.size == 0:
                continue
            streams.append((name, d.data, ts, inst))
            rep.message_counts[name] = rep.message_counts.get(name, 0) + int(ts.size)
        rep.messages_read = sum(rep.message_counts.values())
        if not streams:
            rep.stop_reason = "no topic of interest in the log"
            return
        has_motors = any(n == "actuator_motors" for n, _, _, _ in streams)
        main_bat, pv_insts = _battery_roles(streams, rep)
        ts_last = max(int(s[2].max()) for s in streams)
        if has_motors:  # actuator_outputs is then not read (counted above): its rows are no events
            streams = [x for x in streams if x[0] != "actuator_outputs"]
        all_ts = np.concatenate([s[2] for s in streams])
        which = np.concatenate([np.full(s[2].size, i, dtype=np.int32) for i, s in enumerate(streams)])
        rows = np.concatenate([np.arange(s[2].size, dtype=np.int64) for s in streams])
        order = np.argsort(all_ts, kind="stable")
        merger = self.merger
        upd = merger.update
        motors = self.motor_count
        ci = 0
        no_current: set[int] = set()
        bat_last: dict[int, tuple[float, float, float]] = {}  # instance -> (t_s, V, I) last reading
        # sorted by timestamp, a corrupt one lands at either end of the log: the clock places it
        clock = LogClock(rep, unit_s=1e-6, back_tol_s=0.0, fwd_tol_s=5.0, gap_limit_s=3600.0, origin="raw")
        # pre-pull columns once: attribute lookups per row would dominate
        cols = []
        for name, data, _, inst in streams:
            c = {}
            if name == "battery_status":
                c = {k: data.get(k) for k in ("voltage_v", "current_a", "remaining")}
                c["inst"] = inst
            elif name == "vehicle_local_position":
                c = {k: data.get(k) for k in ("x", "y", "z", "vx", "vy", "vz")}
            elif name == "vehicle_attitude":
                q = [data.get(f"q[{i}]") for i in range(4)]
                c = {"rpy": _quats_to_rpy(*q) if all(x is not None for x in q) else None}
            elif name == "actuator_motors":
                n = 0
                while f"control[{n}]" in data:
                    n += 1
                c = {"out": np.column_stack([data[f"control[{i}]"] for i in range(n)]) if n else None}
            elif name == "actuator_outputs":
                n = 0
                while f"output[{n}]" in data:
                    n += 1
                c = {"out": np.column_stack([data[f"output[{i}]"] for i in range(n)]) if n else None,
                     "n": data.get("noutputs")}
            elif name == "esc_status":
                n = 0
                while f"esc[{n}].esc_rpm" in data:
                    n += 1
                c = {"rpm": np.column_stack([data[f"esc[{i}].esc_rpm"] for i in range(n)]) if n else None,
                     "cur": np.column_stack([data[f"esc[{i}].esc_current"] for i in range(n)]) if n else None,
                     "n": data.get("esc_count")}
            elif name == "airspeed_validated":
                c = {"tas": data.get("true_airspeed_m_s")}
            cols.append((name, c))
        # per-row access on Python lists (numpy scalar indexing costs several times a list's, per row)
        for name, c in cols:
            if name != "esc_status":
                for key, v in c.items():
                    if isinstance(v, np.ndarray):
                        c[key] = v.tolist()
        ts_l = all_ts.tolist()
        which = which.tolist()
        rows = rows.tolist()

        def events():
            push = clock.push
            for k in order.tolist():
                yield from push(ts_l[k], k)
            yield from clock.flush()

        for t, k in events():
            ts = ts_l[k]
            while ci < len(changes) and changes[ci][0] <= ts:
                self._params({changes[ci][1]: changes[ci][2]})
                ci += 1
            s = merger.poll(t)
            if s is not None:
                yield s
            name, c = cols[which[k]]
            r = rows[k]
            if name == "battery_status":
                inst = c["inst"]
                v = c["voltage_v"]
                vv = float(v[r]) if v is not None else math.nan
                i = c["current_a"]
                ii = float(i[r]) if i is not None else math.nan
                if not math.isfinite(ii) or ii == -1.0:  # PX4: no current sensor
                    ii = math.nan
                    if inst not in no_current:
                        no_current.add(inst)
                        rep.notes.append(f"battery_status instance {inst} reports no current (NaN or -1 A: "
                                         "no current sensor); its current is not used")
                if inst in pv_insts:
                    bat_last[inst] = (t, vv, ii)
                    pv = [-bat_last[k][2] for k in pv_insts if k in bat_last and bat_last[k][0] > t - 2.0
                          and math.isfinite(bat_last[k][2])]
                    if pv:
                        upd(t, "pv_current_a", float(sum(pv)), name)
                    continue
                bat_last[inst] = (t, vv, ii)
                if inst != main_bat:
                    continue
                if vv > 0:
                    upd(t, "battery_voltage_v", vv, name)
                    if math.isfinite(ii):
                        power = vv * ii
                        for k, x in bat_last.items():
                            if k != main_bat and k not in pv_insts and x[0] > t - 2.0 and x[1] > 0 \
                                    and math.isfinite(x[2]):
                                power += x[1] * x[2]
                        upd(t, "battery_current_a", power / vv, name)
                rem = c["remaining"]
                if rem is not None and 0.0 <= float(rem[r]) <= 1.0:
                    upd(t, "battery_remaining_frac", float(rem[r]), name)
                merger.trigger(t)
                continue
            if name == "vehicle_local_position":
                if c["x"] is not None:
                    upd(t, "position_ned_m", (float(c["x"][r]), float(c["y"][r]), float(c["z"][r])), name)
                if c["vx"] is not None:
                    upd(t, "velocity_ned_m_s", (float(c["vx"][r]), float(c["vy"][r]), float(c["vz"][r])), name)
            elif name == "vehicle_attitude":
                rpy = c["rpy"]
                if rpy is not None:
                    upd(t, "attitude_rpy_rad", rpy[r], name)
            elif name == "actuator_motors":
                out = c["out"]
                if out is not None:
                    vals = [float(x) for x in out[r]]
                    n = motors or sum(1 for x in vals if math.isfinite(x))
                    upd(t, "motor_duty", duty_from_outputs(vals, n), name)
            elif name == "actuator_outputs":
                out = c["out"]
                if out is not None:
                    n = motors or (int(c["n"][r]) if c["n"] is not None else None)
                    upd(t, "motor_duty", duty_from_outputs([float(x) for x in out[r]], n), name)
            elif name == "esc_status":
                rpm = c["rpm"]
                if rpm is not None:
                    n = motors or (int(c["n"][r]) if c["n"] is not None else rpm.shape[1])
                    n = min(n, rpm.shape[1])
                    if n > 0:
                        upd(t, "rotor_speed_rad_s", tuple(abs(float(x)) * _RPM_TO_RAD_S for x in rpm[r, :n]), name)
                        upd(t, "esc_current_a", tuple(float(x) for x in c["cur"][r, :n]), name)
            elif name == "airspeed_validated":
                tas = c["tas"]
                if tas is not None and math.isfinite(float(tas[r])):
                    upd(t, "airspeed_m_s", float(tas[r]), name)
        s = merger.flush()
        if s is not None:
            yield s
        end, why = self._walk
        self._ulog = None  # the reader iterates once: the parse is not kept past it
        cut = getattr(self, "_cut_at", None)
        rep.bytes_read = cut if cut is not None else end
        corrupt = getattr(ulog, "file_corruption", False)
        if why and corrupt and "corrupt" in why:
            rep.stop_reason = (f"{why}; pyulog skipped the damage and kept the data it could "
                               "resynchronise on after it")
        elif why:
            rep.stop_reason = why
        elif corrupt:
            rep.stop_reason = "pyulog reported corruption; read up to the last intact message"
        else:
            rep.complete = True
        if corrupt:
            rep.notes.append("pyulog detected file corruption: the damaged messages were skipped")
        rep.stopped_at = f"timestamp {ts_last} us"


def _battery_roles(streams: list, rep) -> tuple[int | None, set[int]]:
    """(main bus instance, PV/MPPT instances) of the log's battery_status topics; notes what was chosen.

    An instance whose finite currents are mostly negative (median < -0.05 A: charging)
    is taken as a PV / MPPT source; of the others the main one has the largest mean
    V * I (then the lowest instance number).  Every instance is listed in the notes.
    """
    bats = [(inst, data) for name, data, _, inst in streams if name == "battery_status"]
    if not bats:
        return None, set()
    pv: set[int] = set()
    power: dict[int, float] = {}
    desc = []
    for inst, data in bats:
        v = np.asarray(data.get("voltage_v", []), dtype=float)
        i = np.asarray(data.get("current_a", []), dtype=float)
        n = min(v.size, i.size)
        ok = np.isfinite(i[:n]) & (i[:n] != -1.0) & np.isfinite(v[:n])
        med = float(np.median(i[:n][ok])) if ok.any() else math.nan
        if ok.any() and med < -0.05:
            pv.add(inst)
        power[inst] = float(np.mean(v[:n][ok] * i[:n][ok])) if ok.any() else 0.0
        vr = (float(np.nanmin(v)), float(np.nanmax(v))) if v.size and np.isfinite(v).any() else (math.nan, math.nan)
        desc.append(f"{inst}: {v.size} rows, {vr[0]:.2f}-{vr[1]:.2f} V, "
                    + (f"mean {power[inst]:.1f} W" if ok.any() else "no current"))
    feeds = [k for k, _ in bats if k not in pv]
    main = max(feeds, key=lambda k: (power[k], -k)) if feeds else None
    used = (f"instance {main} is the main bus battery (its voltage is battery_voltage_v), "
            f"battery_current_a = sum of V*I over bus instances {sorted(feeds)} / V_main") if main is not None else \
        "no bus battery"
    if pv:
        used += f"; instance(s) {sorted(pv)} charge (negative current): read as PV / MPPT current"
    rep.notes.append(f"battery_status instances: {'; '.join(desc)}. {used}")
    return main, pv


#: ULog message types (the spec's single letters)
_ULOG_TYPES = frozenset(b"BFIMPQALRDCSO")


def _message_walk(data: bytes, topics) -> tuple[int, str, bytes | None]:
    """Walk the ULog message headers: (end of the last whole message, why it is not the file end or "",
    the file without the data messages of topics not in ``topics``, or None when it cannot be cut: damage
    found, data appended at offsets, or ``topics`` None).  One pass in plain byte indexing (the walk is
    most of a short log's read: a few hundred ns per message)."""
    size = len(data)
    ofs = 16  # file header
    types = _TYPE_TABLE
    drop = bytearray(65536)  # msg_id -> 1 when its topic is not read
    wanted = frozenset(topics) if topics is not None else None
    cut = wanted is not None
    pieces = []
    run = 0  # start of the run of kept messages
    last = size - 3
    last5 = size - 5
    header = _HEADER.unpack_from  # (msg_size, msg_type, a D message's msg_id) in one call
    while ofs <= last:
        if ofs <= last5:
            size_, mtype, msg_id = header(data, ofs)
        else:  # the last 3-4 bytes: no msg_id to read (a D message there is truncated)
            size_, mtype, msg_id = data[ofs] | (data[ofs + 1] << 8), data[ofs + 2], 0
        nxt = ofs + 3 + size_
        if mtype == 68:  # 'D' (most messages): uint16 msg_id first
            if nxt > size:
                return ofs, f"truncated message at byte {ofs} of {size} (file ends mid-message)", None
            if nxt >= ofs + 5 and drop[msg_id]:
                if ofs > run:
                    pieces.append(data[run:ofs])
                run = nxt
            ofs = nxt
            continue
        if not types[mtype]:
            return ofs, f"corrupt message header (type 0x{mtype:02x}) at byte {ofs} of {size}", None
        if nxt > size:
            return ofs, f"truncated message at byte {ofs} of {size} (file ends mid-message)", None
        if mtype == 65 and nxt >= ofs + 6:  # 'A': uint8 multi_id, uint16 msg_id, name
            if cut:
                name = data[ofs + 6:nxt].decode("utf-8", "replace")
                drop[data[ofs + 4] | (data[ofs + 5] << 8)] = name not in wanted
        elif mtype == 66 and nxt - ofs >= 43 and any(data[ofs + 19:ofs + 43]):  # 'B': appended data offsets
            cut = False
        ofs = nxt
    if ofs < size:
        return ofs, f"truncated message header at byte {ofs} of {size}", None
    if not cut:
        return size, "", None
    pieces.append(data[run:size])
    return size, "", b"".join(pieces)


_HEADER = struct.Struct("<HBH")
_TYPE_TABLE = bytearray(256)
for _c in _ULOG_TYPES:
    _TYPE_TABLE[_c] = 1
del _c
