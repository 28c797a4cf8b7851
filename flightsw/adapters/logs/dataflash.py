"""ArduPilot DataFlash (.bin) reader, through pymavlink's ``DFReader``.

``t_s`` is the autopilot boot time from each message's TimeUS (or TimeMS in
old logs), so it matches the autopilot's own clock.

Messages read (ArduPilot names; old integer fields in centi-units are scaled):
  BAT (Instance 0) / CURR -> battery voltage, current, remaining (RemPct, or
      1 - CurrTot / BATT_CAPACITY when the log has both).  Trigger for a Sample.
  MPPT (Inst 0) -> PV voltage (InV) and PV current into the bus (OutC).
  ATT -> roll, pitch, yaw (deg -> rad).
  XKF1 (C = 0) / NKF1 -> position and velocity NED; else NTUN (cm, cm/s) with
      CTUN (Alt m, CRt cm/s) for the vertical; else GPS speed and course.
  RCOU -> motor duty (first ``motor_count`` channels, PWM us).
  ESC -> rotor speed (RPM) and ESC current per Instance.
  PARM -> autopilot parameters.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
from typing import Iterator

from flightsw.adapters.logs.base import LogFormatError, LogReader, duty_from_outputs
from flightsw.records import Sample

_DEG = math.pi / 180.0
_RPM_TO_RAD_S = 2.0 * math.pi / 60.0
_INT_FORMATS = set("bBhHiIqQ")

WANTED = {"CURR", "BAT", "BATT", "MPPT", "ATT", "XKF1", "NKF1", "NTUN", "CTUN", "GPS", "RCOU", "ESC",
          "PARM", "MSG", "MODE"}


def _centi_scale(fmt, column: str) -> float:
    """0.01 when ``column`` is stored as a raw integer in centi-units (old CURR), else 1."""
    try:
        i = fmt.columns.index(column)
    except (ValueError, AttributeError):
        return 1.0
    ch = fmt.format[i] if i < len(fmt.format) else "f"
    mults = getattr(fmt, "msg_mults", None) or []
    has_mult = i < len(mults) and mults[i] not in (None, 1, 1.0)
    return 0.01 if (ch in _INT_FORMATS and not has_mult) else 1.0


class DataflashReader(LogReader):
    format = "dataflash"

    def __init__(self, path, **kw) -> None:
        super().__init__(path, **kw)
        self.report.clock = "autopilot boot time (TimeUS / TimeMS)"
        self.report.autopilot = "ardupilot"
        self.total_messages = 0

    def _open(self):
        from pymavlink import DFReader

        with open(self.path, "rb") as fh:
            head = fh.read(3)
        if len(head) < 3 or head[0] != 0xA3 or head[1] != 0x95:
            raise LogFormatError(f"{self.path}: not an ArduPilot DataFlash log (no 0xA3 0x95 header)")
        # DFReader prints one line per skipped byte of garbage: capture and count them instead
        # (the Python indexer prints through sys.stderr, the Cython one from C, so use the former: ~+7 ms/MB)
        buf = io.StringIO()
        saved = os.environ.get("PYMAVLINK_FAST_INDEX")
        os.environ["PYMAVLINK_FAST_INDEX"] = "0"
        try:
            with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
                df = DFReader.DFReader_binary(self.path, zero_time_base=False)
        except Exception as exc:
            raise LogFormatError(f"{self.path}: DFReader cannot index it: {type(exc).__name__}: {exc}") from exc
        finally:
            if saved is None:
                os.environ.pop("PYMAVLINK_FAST_INDEX", None)
            else:
                os.environ["PYMAVLINK_FAST_INDEX"] = saved
        text = buf.getvalue()
        bad = text.count("bad header")
        if bad:
            self.report.bad_messages += bad
            first = text.splitlines()[0] if text else ""
            self.report.notes.append(f"{bad} bytes of garbage skipped while indexing (first: {first})")
        unknown = [ln for ln in text.splitlines() if ln.startswith("unknown msg type")]
        if unknown:
            self.report.notes.append(f"indexing stopped: {unknown[0]}")
        return df

    def _iterate(self) -> Iterator[Sample]:
        rep = self.report
        merger = self.merger
        upd = merger.update
        df = self._open()
        # file-wide counts come from DFReader's index (it scanned every message)
        try:
            for tnum, n in enumerate(df.counts):
                if n and tnum in df.formats:
                    rep.message_counts[df.formats[tnum].name] = int(n)
            self.total_messages = int(sum(df.counts))
        except Exception:
            self.total_messages = 0
        motors = self.motor_count
        t = 0.0
        t_prev = -math.inf
        have_bat = False
        have_ekf = False
        have_ntun = False
        capacity_mah: float | None = None
        scales: dict[tuple[str, str], float] = {}
        ctun_alt_m: float | None = None
        ctun_climb_m_s: float | None = None
        esc_w: dict[int, float] = {}
        esc_i: dict[int, float] = {}
        decoded = 0
        try:
            for msg in _indexed_messages(df, WANTED):
                if msg is None:
                    rep.bad_messages += 1
                    continue
                decoded += 1
                mtype = msg.mtype
                tus = getattr(msg, "TimeUS", None)
                if tus is not None:
                    tn = tus * 1e-6
                elif mtype == "GPS":
                    # old GPS.TimeMS is GPS time of week; T is the boot time
                    tms = getattr(msg, "T", None)
                    tn = tms * 1e-3 if tms is not None else None
                else:
                    tms = getattr(msg, "TimeMS", None)
                    tn = tms * 1e-3 if tms is not None else None
                if tn is not None:
                    if not math.isfinite(tn) or (t_prev > -math.inf and (tn < t_prev - 5.0 or tn > t_prev + 86400.0)):
                        rep.bad_messages += 1
                        continue
                    t = tn
                    if t > t_prev:
                        t_prev = t
                    s = merger.poll(t)
                    if s is not None:
                        yield s

                if mtype == "CURR" or (mtype in ("BAT", "BATT") and getattr(msg, "Instance", 0) == 0):
                    if mtype == "CURR" and have_bat:
                        continue
                    if mtype != "CURR":
                        have_bat = True
                    key = (mtype, "Volt")
                    sv = scales.get(key)
                    if sv is None:
                        sv = scales[key] = _centi_scale(msg.fmt, "Volt")
                        scales[(mtype, "Curr")] = _centi_scale(msg.fmt, "Curr")
                    upd(t, "battery_voltage_v", float(msg.Volt) * sv, mtype)
                    upd(t, "battery_current_a", float(msg.Curr) * scales[(mtype, "Curr")], mtype)
                    rem = getattr(msg, "RemPct", None)
                    if rem is not None and 0 <= rem <= 100:
                        upd(t, "battery_remaining_frac", rem / 100.0, mtype)
                    elif capacity_mah:
                        used = getattr(msg, "CurrTot", None)
                        if used is not None and math.isfinite(used):
                            upd(t, "battery_remaining_frac", min(1.0, max(0.0, 1.0 - used / capacity_mah)),
                                f"{mtype}.CurrTot+BATT_CAPACITY")
                    merger.trigger(t)
                    continue
                if mtype == "ATT":
                    upd(t, "attitude_rpy_rad", (msg.Roll * _DEG, msg.Pitch * _DEG, msg.Yaw * _DEG), mtype)
                elif mtype in ("XKF1", "NKF1"):
                    if getattr(msg, "C", 0) == 0:
                        have_ekf = True
                        upd(t, "position_ned_m", (msg.PN, msg.PE, msg.PD), mtype)
                        upd(t, "velocity_ned_m_s", (msg.VN, msg.VE, msg.VD), mtype)
                elif mtype == "CTUN":
                    alt = getattr(msg, "Alt", None)
                    crt = getattr(msg, "CRt", None)
                    ctun_alt_m = float(alt) if alt is not None else None
                    ctun_climb_m_s = float(crt) * 0.01 if crt is not None else None
                elif mtype == "NTUN" and not have_ekf:
                    if hasattr(msg, "VelX"):
                        have_ntun = True
                        vd = -ctun_climb_m_s if ctun_climb_m_s is not None else math.nan
                        upd(t, "velocity_ned_m_s", (msg.VelX * 0.01, msg.VelY * 0.01, vd), "NTUN+CTUN")
                        pd = -ctun_alt_m if ctun_alt_m is not None else math.nan
                        upd(t, "position_ned_m", (msg.PosX * 0.01, msg.PosY * 0.01, pd), "NTUN+CTUN")
                elif mtype == "GPS" and not have_ekf and not have_ntun:
                    spd = getattr(msg, "Spd", None)
                    crs = getattr(msg, "GCrs", None)
                    if spd is not None and crs is not None and getattr(msg, "Status", 3) >= 3:
                        vz = getattr(msg, "VZ", math.nan)
                        upd(t, "velocity_ned_m_s", (spd * math.cos(crs * _DEG), spd * math.sin(crs * _DEG), vz), mtype)
                elif mtype == "RCOU":
                    names = [c for c in msg.fmt.columns if c != "TimeUS" and c != "TimeMS"]
                    vals = [float(getattr(msg, c)) for c in names]
                    upd(t, "motor_duty", duty_from_outputs(vals, motors), mtype)
                elif mtype == "ESC":
                    inst = int(getattr(msg, "Instance", 0))
                    esc_w[inst] = abs(float(msg.RPM)) * _RPM_TO_RAD_S
                    cur = getattr(msg, "Curr", None)
                    if cur is not None:
                        esc_i[inst] = float(cur)
                    n = motors or (max(esc_w) + 1)
                    if all(k in esc_w for k in range(n)):
                        upd(t, "rotor_speed_rad_s", tuple(esc_w[k] for k in range(n)), mtype)
                        if all(k in esc_i for k in range(n)):
                            upd(t, "esc_current_a", tuple(esc_i[k] for k in range(n)), mtype)
                elif mtype == "MPPT":
                    if int(getattr(msg, "Inst", 0)) == 0:
                        upd(t, "pv_voltage_v", float(msg.InV), mtype)
                        outc = getattr(msg, "OutC", None)
                        upd(t, "pv_current_a", float(outc if outc is not None else msg.InC), mtype)
                elif mtype == "PARM":
                    name = msg.Name
                    val = float(msg.Value)
                    if math.isfinite(val):
                        self._params({name: val})
                        if name in ("BATT_CAPACITY",) and val > 0:
                            capacity_mah = val
                elif mtype == "MSG":
                    text = str(getattr(msg, "Message", ""))
                    if text and len(rep.notes) < 20 and ("Ardu" in text or "PX4" in text):
                        rep.notes.append(f"firmware: {text}")
            s = merger.flush()
            if s is not None:
                yield s
            # the type-filtered scan ends where DFReader's index ended; judge the file from it
            end, why = _index_end(df)
            size = int(getattr(df, "data_len", rep.file_size_bytes))
            rep.bytes_read = min(end, size)
            if why:
                rep.stop_reason = why
            else:
                rep.complete = True
        finally:
            rep.stopped_at = rep.stopped_at or f"byte {rep.bytes_read} of {rep.file_size_bytes}"
            if decoded and not rep.message_counts:
                rep.notes.append(f"{decoded} messages decoded")
            rep.messages_read = self.total_messages or decoded
            try:
                df.close()
            except Exception:
                pass


class _Rec:
    """One decoded DataFlash message: its columns as attributes (DFReader's units and multipliers)."""

    __slots__ = ("__dict__",)

    def __init__(self, mtype: str, fmt, values: dict) -> None:
        self.__dict__ = values
        values["mtype"] = mtype
        values["fmt"] = fmt

    def get_type(self) -> str:
        return self.mtype


def _indexed_messages(df, wanted: set[str]):
    """The wanted messages in file order, decoded straight from DFReader's index.

    DFReader's own ``recv_match`` builds a DFMessage with per-field
    ``__getattr__`` for every message; unpacking the indexed bodies with the
    format's struct and applying its multipliers once is several times faster
    and gives the same values.  Yields None for a body that cannot be unpacked.
    """
    import struct

    import numpy as np

    data = df.data_map
    size = int(df.data_len)
    plans = {}
    offs = []
    kinds = []
    for tnum, fmt in df.formats.items():
        if fmt.name not in wanted or tnum >= len(df.counts) or not df.counts[tnum]:
            continue
        unpack = struct.Struct(fmt.msg_struct).unpack_from
        conv = []
        for i, col in enumerate(fmt.columns):
            ch = fmt.format[i]
            mult = fmt.msg_mults[i] if i < len(fmt.msg_mults) else None
            if mult is not None and 0.0 < mult < 1.0:
                div = 1.0 / mult  # DFReader divides for accuracy (1e2, 1e7)
                conv.append((col, "div", div))
            elif mult is not None and mult != 1.0:
                conv.append((col, "mul", mult))
            elif ch in "nNZ":
                conv.append((col, "str", None))
            else:
                conv.append((col, None, None))
        plans[tnum] = (fmt.name, fmt, unpack, conv, int(fmt.len))
        offs.append(np.asarray(df.offsets[tnum][: df.counts[tnum]], dtype=np.int64))
        kinds.append(np.full(int(df.counts[tnum]), tnum, dtype=np.int32))
    if not offs:
        return
    all_offs = np.concatenate(offs)
    all_kinds = np.concatenate(kinds)
    order = np.argsort(all_offs, kind="stable")
    for k in order.tolist():
        ofs = int(all_offs[k])
        name, fmt, unpack, conv, mlen = plans[int(all_kinds[k])]
        if ofs + mlen > size:
            yield None  # the file ends inside this message
            continue
        try:
            vals = unpack(data, ofs + 3)
        except struct.error:
            yield None
            continue
        d = {}
        for (col, how, arg), v in zip(conv, vals):
            if how is None:
                d[col] = v
            elif how == "div":
                d[col] = v / arg
            elif how == "mul":
                d[col] = v * arg
            else:
                d[col] = _null_term(v)
        yield _Rec(name, fmt, d)


def _null_term(b) -> str:
    if isinstance(b, bytes):
        i = b.find(b"\x00")
        if i >= 0:
            b = b[:i]
        try:
            return b.decode("utf-8")
        except UnicodeDecodeError:
            return b.decode("ISO-8859-1")
    return str(b)


def _index_end(df) -> tuple[int, str]:
    """(byte where the last whole indexed message ends, why reading stopped or "")."""
    size = int(df.data_len)
    last_start = -1
    last_len = 0
    for tnum, n in enumerate(df.counts):
        if not n or tnum not in df.formats:
            continue
        ofs = df.offsets[tnum][n - 1]
        if ofs > last_start:
            last_start = ofs
            last_len = int(df.formats[tnum].len)
    if last_start < 0:
        return 0, "no DataFlash message could be indexed"
    end = last_start + last_len
    if end > size:
        return last_start, f"truncated record at byte {last_start} of {size} (file ends mid-message)"
    tail = bytes(df.data_map[end:size]) if end < size else b""
    if not tail:
        return size, ""
    if tail[:2] == b"\xa3\x95":
        return end, f"truncated record at byte {end} of {size} (file ends mid-message)"
    # block logs pad their last page (up to 249 bytes) with 0x00 / 0xFF
    if len(tail) < 256 and tail.strip(b"\x00\xff") == b"":
        return size, ""
    return end, f"unreadable data from byte {end} of {size} (corrupt header or unknown message type)"
