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
import struct
import sys
from typing import Iterator

from flightsw.adapters.logs.base import LogClock, LogFormatError, LogReader, SampleMerger, duty_from_outputs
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
        # _apply's field setter: straight into the merger's assembler (SampleMerger.update only hands it on)
        m = self.merger
        self._upd = m.asm.set if type(m).update is SampleMerger.update else m.update

    def flight_info(self):
        """The flight information from the reader's own index of the file (indexed once for both)."""
        from flightsw.adapters.logs.flightinfo import info_from_dataflash_index

        return info_from_dataflash_index(self._open())

    def _open(self):
        df = getattr(self, "_df", None)
        if df is not None:
            return df
        self._df = df = self._index()
        return df

    def _index(self):
        with open(self.path, "rb") as fh:
            head = fh.read(3)
        if len(head) < 3 or head[0] != 0xA3 or head[1] != 0x95:
            raise LogFormatError(f"{self.path}: not an ArduPilot DataFlash log (no 0xA3 0x95 header)")
        # DFReader prints skipped bytes and clock notes: capture them (the resync is counted by our indexer)
        buf = io.StringIO()
        try:
            with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
                df = _resync_reader_class()(self.path, zero_time_base=False)
        except Exception as exc:
            raise LogFormatError(f"{self.path}: DFReader cannot index it: {type(exc).__name__}: {exc}") from exc
        rep = self.report
        skipped = getattr(df, "resync_skipped", {})
        for why, n in skipped.items():
            rep.skip(why, n)
        garbage = skipped.get(_GARBAGE, 0)
        if garbage:
            first = getattr(df, "resync_first", "")
            rep.notes.append(f"{garbage} bytes of garbage skipped while indexing, resynchronised on the next "
                             f"0xA3 0x95 header ({df.resync_count} times; first at byte {first})")
        return df
    #: DataFlash messages are written in time order; a step back larger than this is not jitter [s]
    BACK_TOLERANCE_S = 0.1
    #: a confirmed forward jump of the boot clock up to this long is a gap; longer, a clock step [s]
    GAP_LIMIT_S = 3600.0

    def _iterate(self) -> Iterator[Sample]:
        rep = self.report
        merger = self.merger
        df = self._open()
        # file-wide counts come from the index (it scanned every message)
        try:
            for tnum, n in enumerate(df.counts):
                if n and tnum in df.formats:
                    rep.message_counts[df.formats[tnum].name] = int(n)
            self.total_messages = int(sum(df.counts))
        except Exception:
            self.total_messages = 0
        self._st = _State()
        clock = LogClock(rep, unit_s=1e-6, back_tol_s=self.BACK_TOLERANCE_S, fwd_tol_s=5.0,
                         gap_limit_s=self.GAP_LIMIT_S, origin="raw")
        # a field straight into the merger's assembler (SampleMerger.update only hands it on)
        self._upd = merger.asm.set if type(merger).update is SampleMerger.update else merger.update
        apply = self._apply
        poll = merger.poll
        push = clock.push
        isfinite = math.isfinite
        decoded = 0

        def placed():
            """(log time, record) as the clock places them (a few records late), then what it still holds."""
            nonlocal decoded
            for msg in _indexed_messages(df, WANTED):
                if msg is None:
                    rep.skip("DataFlash records cut by the end of the file")
                    continue
                decoded += 1
                d = msg.__dict__
                tus = d.get("TimeUS")
                if tus is None:
                    # old GPS.TimeMS is GPS time of week; T is the boot time
                    tms = d.get("T") if d["mtype"] == "GPS" else d.get("TimeMS")
                    tus = int(tms) * 1000 if isinstance(tms, (int, float)) and isfinite(tms) else None
                elif not isinstance(tus, int) and not (isinstance(tus, float) and isfinite(tus)):
                    tus = None
                yield from push(tus, msg)
            yield from clock.flush()

        t = 0.0
        try:
            for t_new, m in placed():
                if t_new != t:
                    t = t_new
                    s = poll(t)
                    if s is not None:
                        yield s
                apply(t, m)
            s = merger.flush()
            if s is not None:
                yield s
            # the type-filtered scan ends where the index ended; judge the file from it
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
            self._df = None
            try:
                df.close()
            except Exception:
                pass

    def _apply(self, t: float, msg) -> None:
        """One decoded message at log time ``t`` into the merger."""
        st = self._st
        upd = self._upd
        motors = self.motor_count
        mtype = msg.mtype
        if mtype == "CURR" or (mtype in ("BAT", "BATT") and getattr(msg, "Instance", 0) == 0):
            if mtype == "CURR" and st.have_bat:
                return
            if mtype != "CURR":
                st.have_bat = True
            scales = st.scales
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
            elif st.capacity_mah:
                used = getattr(msg, "CurrTot", None)
                if used is not None and math.isfinite(used):
                    upd(t, "battery_remaining_frac", min(1.0, max(0.0, 1.0 - used / st.capacity_mah)),
                        f"{mtype}.CurrTot+BATT_CAPACITY")
            self.merger.trigger(t)
        elif mtype == "ATT":
            upd(t, "attitude_rpy_rad", (msg.Roll * _DEG, msg.Pitch * _DEG, msg.Yaw * _DEG), mtype)
        elif mtype in ("XKF1", "NKF1"):
            if getattr(msg, "C", 0) == 0:
                st.have_ekf = True
                upd(t, "position_ned_m", (msg.PN, msg.PE, msg.PD), mtype)
                upd(t, "velocity_ned_m_s", (msg.VN, msg.VE, msg.VD), mtype)
        elif mtype == "CTUN":
            alt = getattr(msg, "Alt", None)
            crt = getattr(msg, "CRt", None)
            st.ctun_alt_m = float(alt) if alt is not None else None
            st.ctun_climb_m_s = float(crt) * 0.01 if crt is not None else None
        elif mtype == "NTUN" and not st.have_ekf:
            if hasattr(msg, "VelX"):
                st.have_ntun = True
                vd = -st.ctun_climb_m_s if st.ctun_climb_m_s is not None else math.nan
                upd(t, "velocity_ned_m_s", (msg.VelX * 0.01, msg.VelY * 0.01, vd), "NTUN+CTUN")
                pd = -st.ctun_alt_m if st.ctun_alt_m is not None else math.nan
                upd(t, "position_ned_m", (msg.PosX * 0.01, msg.PosY * 0.01, pd), "NTUN+CTUN")
        elif mtype == "GPS" and not st.have_ekf and not st.have_ntun:
            spd = getattr(msg, "Spd", None)
            crs = getattr(msg, "GCrs", None)
            if spd is not None and crs is not None and getattr(msg, "Status", 3) >= 3:
                vz = getattr(msg, "VZ", math.nan)
                upd(t, "velocity_ned_m_s", (spd * math.cos(crs * _DEG), spd * math.sin(crs * _DEG), vz), mtype)
        elif mtype == "RCOU":
            fmt = msg.fmt
            names = st.rcou_names.get(id(fmt))
            if names is None or names[0] is not fmt:
                names = st.rcou_names[id(fmt)] = (fmt, [c for c in fmt.columns if c != "TimeUS" and c != "TimeMS"])
            vals = [float(getattr(msg, c)) for c in names[1]]
            upd(t, "motor_duty", duty_from_outputs(vals, motors), mtype)
        elif mtype == "ESC":
            esc_w, esc_i = st.esc_w, st.esc_i
            inst = int(getattr(msg, "Instance", 0))
            if not 0 <= inst < 32:
                self.report.skip("ESC records with an impossible Instance")
                return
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
                    st.capacity_mah = val
        elif mtype == "MSG":
            text = str(getattr(msg, "Message", ""))
            notes = self.report.notes
            if text and len(notes) < 20 and ("Ardu" in text or "PX4" in text):
                notes.append(f"firmware: {text}")


class _State:
    """What the DataFlash reader carries between messages."""

    __slots__ = ("have_bat", "have_ekf", "have_ntun", "capacity_mah", "scales", "ctun_alt_m", "ctun_climb_m_s",
                 "esc_w", "esc_i", "rcou_names")

    def __init__(self) -> None:
        self.have_bat = self.have_ekf = self.have_ntun = False
        self.capacity_mah: float | None = None
        self.scales: dict[tuple[str, str], float] = {}
        self.ctun_alt_m: float | None = None
        self.ctun_climb_m_s: float | None = None
        self.esc_w: dict[int, float] = {}
        self.esc_i: dict[int, float] = {}
        self.rcou_names: dict[int, tuple] = {}  # id(RCOU format) -> (format, its output columns)


_GARBAGE = "bytes of garbage (no 0xA3 0x95 header where one should be)"
_UNKNOWN = "records of an unknown type (no FMT for it): skipped to the next header"
_MISFRAMED = "records whose length runs over the next header (misframed): skipped"
_RESYNC_CLS = None


def _resync_reader_class():
    """pymavlink's DFReader_binary with an indexer that resynchronises instead of stopping.

    pymavlink's indexer stops at the first record of an unknown type (one flipped
    type byte ends the log) and prints a line per garbage byte.  This one skips to
    the next 0xA3 0x95 header that starts a record of a known type, checks that
    each record is followed by another header (a record whose length runs over a
    header is misframed and skipped) and counts what it skipped, by reason.
    """
    global _RESYNC_CLS
    if _RESYNC_CLS is not None:
        return _RESYNC_CLS
    from pymavlink import DFReader

    class ResyncDFReader(DFReader.DFReader_binary):
        def init_arrays_fast(self, progress_callback=None):
            self.init_arrays(progress_callback)

        def init_clock(self):
            """No DFReader clock: the readers time every record from its own TimeUS / TimeMS (LogClock) and
            never ask DFReader for a timestamp; its clock search parses hundreds of messages for nothing."""
            self.clock = None

        def init_arrays(self, progress_callback=None):
            if _clean_index(self, DFReader):
                return
            self.resync_skipped = {}
            self.resync_count = 0
            self.resync_first = None
            offsets: list[list[int]] = [[] for _ in range(256)]
            counts = [0] * 256
            formats = self.formats
            self._count = 0
            self.name_to_id = {}
            self.id_to_name = {}
            lengths = [-1] * 256
            special: dict[int, str] = {}
            data = self.data_map
            size = self.data_len
            skipped = self.resync_skipped
            first_of_type: set[int] = set()

            def known(mt: int) -> int:
                """Record length of type ``mt`` (0: unknown)."""
                n = lengths[mt]
                if n == -1:
                    f = formats.get(mt)
                    if f is None or f.len < 3:
                        return 0
                    n = lengths[mt] = int(f.len)
                return n

            def header_at(r: int) -> bool:
                return r + 3 <= size and data[r] == 0xA3 and data[r + 1] == 0x95 and known(data[r + 2]) > 0

            def next_header(k: int, limit: int) -> int:
                """Next offset in [k, limit) where a record of a known type starts and is followed by a
                header (or the end of the file); -1 if none."""
                while True:
                    r = data.find(b"\xa3\x95", k, limit + 1)
                    if r < 0:
                        return -1
                    if header_at(r):
                        e = r + lengths[data[r + 2]]
                        if e >= size or header_at(e) or (size - e < 256 and _padding(data[e:size])):
                            return r
                    k = r + 1

            def note(why: str, n: int, at: int) -> None:
                skipped[why] = skipped.get(why, 0) + n
                self.resync_count += 1
                if self.resync_first is None:
                    self.resync_first = at

            ofs = 0
            while ofs + 3 <= size:
                if data[ofs] != 0xA3 or data[ofs + 1] != 0x95:
                    if size - ofs < 256 and _padding(data[ofs:size]):
                        break  # block logs pad their last page
                    nxt = next_header(ofs + 1, size)
                    nxt = size if nxt < 0 else nxt
                    note(_GARBAGE, nxt - ofs, ofs)
                    ofs = nxt
                    continue
                mtype = data[ofs + 2]
                mlen = known(mtype)
                if mlen == 0:
                    nxt = next_header(ofs + 1, size)
                    nxt = size if nxt < 0 else nxt
                    note(_UNKNOWN, 1, ofs)
                    ofs = nxt
                    continue
                end = ofs + mlen
                if end > size:
                    offsets[mtype].append(ofs)  # cut by the end of the file: indexed, not counted
                    break
                if end + 2 <= size and not (data[end] == 0xA3 and data[end + 1] == 0x95):
                    # not followed by a header: misframed if a header starts inside it
                    inner = next_header(ofs + 3, end - 1)
                    if inner >= 0:
                        note(_MISFRAMED, 1, ofs)
                        ofs = inner
                        continue
                offsets[mtype].append(ofs)
                counts[mtype] += 1
                _index_record(self, mtype, ofs, end, first_of_type, special, note)
                ofs = end
            self.offsets = offsets
            self.counts = counts
            self._count = sum(counts)
            self.offset = 0

        def _meta(self, mtype: int, kind: str | None, body: bytes, special: dict[int, str]) -> None:
            """FMT (a new format), FMTU (units, multipliers), UNIT, MULT: as pymavlink's indexer."""
            fmt = self.formats[mtype]
            el = list(struct.unpack(fmt.msg_struct, body))
            if mtype == 0x80:
                ftype = el[0]
                if ftype == 0x80:
                    return  # FMT describes itself; a corrupt copy must not replace it
                mfmt = DFReader.DFFormat(ftype, DFReader.null_term(el[2]), el[1], DFReader.null_term(el[3]),
                                         DFReader.null_term(el[4]), oldfmt=self.formats.get(ftype, None))
                self.formats[ftype] = mfmt
                self.name_to_id[mfmt.name] = mfmt.type
                self.id_to_name[mfmt.type] = mfmt.name
                if mfmt.name in ("FMTU", "UNIT", "MULT"):
                    special[mfmt.type] = mfmt.name
            elif kind == "FMTU":
                ftype = int(el[1])
                if ftype in self.formats:
                    fmt2 = self.formats[ftype]
                    if "UnitIds" in fmt.colhash:
                        fmt2.set_unit_ids(DFReader.null_term(el[fmt.colhash["UnitIds"]]), self.unit_lookup)
                    if "MultIds" in fmt.colhash:
                        fmt2.set_mult_ids(DFReader.null_term(el[fmt.colhash["MultIds"]]), self.mult_lookup)
            elif kind == "UNIT":
                self.unit_lookup[chr(el[1])] = DFReader.null_term(el[2])
            elif kind == "MULT":
                self.mult_lookup[chr(el[1])] = float("%.7g" % (el[2]))

    _RESYNC_CLS = ResyncDFReader
    return ResyncDFReader


def _index_record(df, mtype: int, ofs: int, end: int, first_of_type: set, special: dict, note) -> None:
    """What an indexer does at each record it keeps (file order): DFReader's own parse of the first record
    of each type, as pymavlink's indexer does, and FMT / FMTU / UNIT / MULT into the formats."""
    if mtype not in first_of_type:
        first_of_type.add(mtype)
        df.offset = ofs
        try:
            df._parse_next()
        except Exception:
            pass
    kind = special.get(mtype)
    if mtype == 0x80 or kind is not None:
        try:
            df._meta(mtype, kind, bytes(df.data_map[ofs + 3:end]), special)
        except Exception:
            note("FMT / FMTU / UNIT / MULT records that do not unpack", 1, ofs)


def _clean_index(df, DFReader) -> bool:
    """Index ``df`` from pymavlink's compiled indexer (dfindexer) when the file is clean, as the resync indexer
    would; False, with ``df`` untouched, when it is not (or dfindexer is missing): the resync indexer then runs.

    Clean: the records dfindexer found chain from byte 0, each starting with 0xA3 0x95 and its type, each
    exactly as long as its type's format said at the type's first record (the length the resync indexer
    walks with), up to the end of the file or a short padded tail with no header in the last record.  The
    resync indexer's walk over such a file is that same chain, record by record, with nothing skipped, so
    its offsets and counts are dfindexer's; the FMT / FMTU / UNIT / MULT records and the first record of
    each type are then handled as it handles them (same calls, same file order) for the same formats.
    """
    try:
        from pymavlink import dfindexer
    except ImportError:
        return False
    if not getattr(dfindexer, "available", False):
        return False
    import numpy as np

    data = df.data_map
    size = int(df.data_len)
    fmt0 = df.formats.get(0x80)
    if size < 3 or fmt0 is None or list(df.formats) != [0x80]:
        return False
    # dfindexer prints each bad header of a damaged file with C's fprintf on file descriptor 2: silenced (the
    # resync indexer counts and reports what it skips)
    import os

    try:
        saved = os.dup(2)
    except OSError:
        return False
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            sys.stderr.flush()
            os.dup2(null, 2)
            try:
                with memoryview(data) as mv:
                    offs = dfindexer.build_offsets(mv, 0x80, int(fmt0.len), 3, 4, 0xA3, 0x95)
            finally:
                os.dup2(saved, 2)
        finally:
            os.close(null)
    except Exception:
        return False
    finally:
        os.close(saved)
    if len(offs) != 256:
        return False
    counts = [len(o) for o in offs]
    n = sum(counts)
    if n == 0:
        return False
    o = np.concatenate([np.asarray(x, dtype=np.int64) for x in offs if x])
    ty = np.repeat(np.arange(256, dtype=np.int64), counts)
    order = np.argsort(o, kind="stable")
    o, ty = o[order], ty[order]
    if o[0] != 0 or o[-1] + 3 > size or (n > 1 and not bool(np.all(np.diff(o) > 0))):
        return False
    raw = np.frombuffer(data, dtype=np.uint8)
    try:
        if not (bool(np.all(raw[o] == 0xA3)) and bool(np.all(raw[o + 1] == 0x95)) and bool(np.all(raw[o + 2] == ty))):
            return False
    finally:
        del raw
    # the records that change or use the formats, in file order: every FMT, the first of each type, and every
    # record of a type some FMT names FMTU / UNIT / MULT
    fmt_struct = struct.Struct(fmt0.msg_struct)
    special_types = set()
    for ofs in offs[0x80]:
        if ofs + int(fmt0.len) > size:
            return False
        try:
            el = fmt_struct.unpack_from(data, ofs + 3)
        except struct.error:
            return False
        name = DFReader.null_term(el[2])
        if el[0] == 0x80 and (int(el[1]) != int(fmt0.len) or DFReader.null_term(el[3]) != fmt0.format):
            return False  # FMT redefined: left to the resync indexer
        if name in ("FMTU", "UNIT", "MULT"):
            special_types.add(int(el[0]))
    firsts = np.unique(ty, return_index=True)[1]
    mask = ty == 0x80
    for st in special_types:
        mask |= ty == st
    mask[firsts] = True
    events = np.flatnonzero(mask).tolist()
    # the lengths the resync indexer walks with: each type's format at its first record
    cur = {0x80: int(fmt0.len)}
    lengths = {}
    first_seen = set()
    for k in events:
        mt = int(ty[k])
        ofs = int(o[k])
        if mt not in first_seen:
            first_seen.add(mt)
            ln = cur.get(mt)
            if ln is None or ln < 3:
                return False  # a record before its FMT: the resync indexer skips it
            lengths[mt] = ln
        if mt == 0x80:
            el = fmt_struct.unpack_from(data, ofs + 3)
            if el[0] != 0x80:
                try:
                    DFReader.DFFormat(el[0], DFReader.null_term(el[2]), el[1], DFReader.null_term(el[3]),
                                      DFReader.null_term(el[4]))
                except Exception:
                    return False
                cur[int(el[0])] = int(el[1])
    rec_len = np.zeros(256, dtype=np.int64)
    for mt, ln in lengths.items():
        rec_len[mt] = ln
    ends = o + rec_len[ty]
    if n > 1 and not bool(np.all(ends[:-1] == o[1:])):
        return False
    end = int(ends[-1])
    if end > size:
        return False  # the last record cut by the end of the file: left to the resync indexer
    if end < size:
        if size - end >= 256 or not _padding(data[end:size]) or data.find(b"\xa3\x95", int(o[-1]) + 3, end) >= 0:
            return False
    # clean: the resync indexer's state over this chain
    df.resync_skipped = {}
    df.resync_count = 0
    df.resync_first = None
    df._count = 0
    df.name_to_id = {}
    df.id_to_name = {}
    special: dict[int, str] = {}
    seen: set[int] = set()

    def note(why: str, n: int, at: int) -> None:
        df.resync_skipped[why] = df.resync_skipped.get(why, 0) + n
        df.resync_count += 1
        if df.resync_first is None:
            df.resync_first = at

    for k in events:
        mt = int(ty[k])
        ofs = int(o[k])
        _index_record(df, mt, ofs, ofs + lengths[mt], seen, special, note)
    df.offsets = [list(x) for x in offs]
    df.counts = counts
    df._count = n
    df.offset = 0
    return True


def _padding(b) -> bool:
    return bytes(b).strip(b"\x00\xff") == b""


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
        st = struct.Struct(fmt.msg_struct)
        unpack = st.unpack_from
        n_vals = len(st.unpack(bytes(st.size)))
        conv = []  # (index, column, how, argument) of the columns not taken as unpacked
        for i, col in enumerate(fmt.columns):
            ch = fmt.format[i]
            mult = fmt.msg_mults[i] if i < len(fmt.msg_mults) else None
            if mult is not None and 0.0 < mult < 1.0:
                div = 1.0 / mult  # DFReader divides for accuracy (1e2, 1e7)
                conv.append((i, col, "div", div))
            elif mult is not None and mult != 1.0:
                conv.append((i, col, "mul", mult))
            elif ch in "nNZ":
                conv.append((i, col, "str", None))
        conv = [c for c in conv if c[0] < n_vals]  # a column past the unpacked values is not set
        plans[tnum] = (fmt.name, fmt, unpack, tuple(fmt.columns), conv, int(fmt.len))
        offs.append(np.asarray(df.offsets[tnum][: df.counts[tnum]], dtype=np.int64))
        kinds.append(np.full(int(df.counts[tnum]), tnum, dtype=np.int32))
    if not offs:
        return
    all_offs = np.concatenate(offs)
    all_kinds = np.concatenate(kinds)
    order = np.argsort(all_offs, kind="stable")
    new_rec = object.__new__
    for ofs, kind in zip(all_offs[order].tolist(), all_kinds[order].tolist()):
        name, fmt, unpack, cols, conv, mlen = plans[kind]
        if ofs + mlen > size:
            yield None  # the file ends inside this message
            continue
        try:
            vals = unpack(data, ofs + 3)
        except struct.error:
            yield None
            continue
        d = dict(zip(cols, vals))
        for i, col, how, arg in conv:  # only the columns that are scaled or are strings
            v = vals[i]
            if how == "div":
                d[col] = v / arg
            elif how == "mul":
                d[col] = v * arg
            else:
                d[col] = _null_term(v)
        d["mtype"] = name
        d["fmt"] = fmt
        rec = new_rec(_Rec)
        rec.__dict__ = d
        yield rec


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
