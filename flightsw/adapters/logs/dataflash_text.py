"""ArduPilot DataFlash *text* log (.log) reader: the format Mission Planner and MAVExplorer read.

A text log is the binary DataFlash log written out one record per line: ``FMT``
lines (type, length, name, format characters, column names), then
``NAME, value, value, ...`` rows.  Old ArduCopter (3.0 and before) text logs carry
no timestamp on most rows; only GPS rows do (``Time``, GPS milliseconds of the
week).  Each row's log time is then interpolated by row number between the GPS rows
around it, and the rows before the first GPS fix (or after the last) are placed at
the row rate of the nearest GPS rows; the report's clock and notes say so.  A log
whose rows carry ``TimeUS`` / ``TimeMS`` (newer text exports) uses those directly.

Values are read as written: the text writer already applied the format's scaling
to angles, coordinates and floats ('c', 'e', 'L', 'f'), and printed raw integers for
'h' / 'H' / 'i' columns, which is exactly what :class:`DataflashReader`'s message
handling expects from a binary log (old CURR Volt / Curr in centi-units).  Samples
are assembled by that same handling (``DataflashReader._apply``); this module only
parses and times the rows.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Iterator

from flightsw.adapters.logs.base import LogFormatError
from flightsw.adapters.logs.dataflash import WANTED, DataflashReader, _Rec, _State
from flightsw.records import Sample

#: rows written in a burst (start-up parameter dump), not at the logging rate
_BURST_TYPES = frozenset({"PARM", "FMT", "FMTU", "UNIT", "MULT"})
#: a text log this long per line is not a DataFlash text log [characters]
MAX_LINE_CHARS = 4096


@dataclass
class TextFormat:
    """One FMT line: what :class:`DataflashReader` reads from a format (name, columns, format chars)."""

    type: int
    name: str
    format: str
    columns: list[str]
    msg_mults: list = field(default_factory=list)


@dataclass
class TextLog:
    """A parsed text log: header lines, formats, rows in file order and what was skipped."""

    header: list[str]
    formats: dict[str, TextFormat]
    rows: list[_Rec]
    line_numbers: list[int]
    bad_rows: int = 0
    unknown_rows: int = 0
    lines: int = 0


def _value(text: str, ch: str):
    """One column as the text writer printed it: a string for 'n', 'N', 'Z', 'M' names, else a number."""
    s = text.strip()
    if ch in "nNZ":
        return s
    try:
        if ch in "bBhHiIqQ" and s.lstrip("+-").isdigit():
            return int(s)
        return float(s)
    except ValueError:
        if ch == "M":  # flight mode printed by name (ArduCopter 3.0: "MODE, ALT_HOLD, 269")
            return s
        raise


def parse_text_log(path: str) -> TextLog:
    """Parse every line of a DataFlash text log; rows that do not match their FMT are counted, not kept."""
    formats: dict[str, TextFormat] = {}
    rows: list[_Rec] = []
    lines_at: list[int] = []
    header: list[str] = []
    bad = unknown = 0
    n_lines = 0
    seen_fmt = False
    with open(path, "rb") as fh:
        for n_lines, raw in enumerate(fh, start=1):
            if len(raw) > MAX_LINE_CHARS:
                bad += 1
                continue
            line = raw.decode("utf-8", errors="replace").strip()
            if not line:
                continue
            parts = [p.strip() for p in line.split(",")]
            name = parts[0]
            if name == "FMT" and len(parts) >= 5:
                try:
                    ftype, fname, fchars = int(parts[1]), parts[3], parts[4]
                except ValueError:
                    bad += 1
                    continue
                cols = [c for c in parts[5:] if c]
                formats[fname] = TextFormat(ftype, fname, fchars, cols)
                seen_fmt = True
                continue
            fmt = formats.get(name)
            if fmt is None:
                if not seen_fmt or (len(parts) == 1 and not rows):
                    header.append(line)  # "ArduCopter V3.0.1 (5c6503e2)", "APM 2", "Free RAM: 1331"
                else:
                    unknown += 1
                continue
            vals = parts[1:]
            if len(vals) != len(fmt.columns) or len(vals) > len(fmt.format):
                bad += 1
                continue
            try:
                d = {c: _value(v, ch) for c, v, ch in zip(fmt.columns, vals, fmt.format)}
            except ValueError:
                bad += 1
                continue
            rows.append(_Rec(name, fmt, d))
            lines_at.append(n_lines)
    return TextLog(header, formats, rows, lines_at, bad, unknown, n_lines)


def row_times(log: TextLog) -> tuple[list[float], str, list[str]]:
    """(log time of every row [s], what the clock is, notes).

    Rows with their own ``TimeUS`` / ``TimeMS`` use it.  Otherwise the GPS rows are the
    anchors (GPS ``Time``, ms of the GPS week; a GPS row whose time does not increase is
    not an anchor) and every other row is interpolated by line number between them;
    rows outside the anchors are placed at the row rate of the nearest 50 GPS intervals.
    t = 0 is the first row.  Raises LogFormatError when nothing in the log gives a time.
    """
    rows, lines = log.rows, log.line_numbers
    own = [("TimeUS", 1e-6), ("TimeMS", 1e-3)]
    anchors: list[tuple[int, float]] = []
    clock = ""
    for key, unit in own:
        pts = [(k, float(r.__dict__[key]) * unit) for k, r in enumerate(rows)
               if r.mtype != "GPS" and isinstance(r.__dict__.get(key), (int, float))]
        if len(pts) >= 2:
            anchors, clock = pts, f"the rows' own {key}"
            break
    if not anchors:
        for k, r in enumerate(rows):
            if r.mtype == "GPS":
                tms = r.__dict__.get("Time", r.__dict__.get("TimeMS", r.__dict__.get("GMS")))
                if isinstance(tms, (int, float)) and math.isfinite(tms) and tms > 0:
                    anchors.append((k, float(tms) * 1e-3))
        clock = ("GPS time of the neighbouring GPS rows, interpolated by row (rows before the first GPS "
                 "fix placed at the row rate); t = 0 at the first row")
    kept: list[tuple[int, float]] = []
    for k, t in anchors:
        if not kept or t > kept[-1][1]:
            kept.append((k, t))
    notes: list[str] = []
    if len(kept) < 2:
        raise LogFormatError(f"{len(kept)} timed rows (GPS Time / TimeUS / TimeMS): no time base for the log")
    if len(kept) < len(anchors):
        notes.append(f"{len(anchors) - len(kept)} GPS rows whose time did not increase were not used as time anchors")
    # PARM (and FMT) rows are written in a burst at start-up, not at the logging rate: they do not
    # advance the row count the times are interpolated on
    line_of = []
    pos = 0.0
    for r in rows:
        if r.mtype not in _BURST_TYPES:
            pos += 1.0
        line_of.append(pos)

    def rate(pairs) -> float:
        """Seconds per line over consecutive anchor pairs (median)."""
        r = [(b[1] - a[1]) / (line_of[b[0]] - line_of[a[0]]) for a, b in zip(pairs, pairs[1:])
             if line_of[b[0]] > line_of[a[0]]]
        return statistics.median(r) if r else 0.0

    head_rate = rate(kept[:51])
    tail_rate = rate(kept[-51:])
    times = [0.0] * len(rows)
    j = 0
    first_k, first_t = kept[0]
    last_k, last_t = kept[-1]
    for k in range(len(rows)):
        x = line_of[k]
        if k <= first_k:
            times[k] = first_t - (line_of[first_k] - x) * head_rate
            continue
        if k >= last_k:
            times[k] = last_t + (x - line_of[last_k]) * tail_rate
            continue
        while kept[j + 1][0] < k:
            j += 1
        (ka, ta), (kb, tb) = kept[j], kept[j + 1]
        xa, xb = line_of[ka], line_of[kb]
        times[k] = ta + (tb - ta) * ((x - xa) / (xb - xa) if xb > xa else 0.0)
    t0 = times[0] if times else 0.0
    times = [t - t0 for t in times]
    before = sum(1 for k in range(len(rows)) if k < first_k)
    if before:
        notes.append(f"{before} rows before the first timed row placed at the row rate of the first GPS rows "
                     f"({head_rate * 1e3:.1f} ms per row, PARM rows not counted): their times are estimates")
    return times, clock, notes


class DataflashTextReader(DataflashReader):
    """ArduPilot DataFlash text log -> Samples (the binary reader's message handling, rows timed here)."""

    format = "dataflash-text"

    def __init__(self, path, **kw) -> None:
        super().__init__(path, **kw)
        self.report.clock = "see notes"
        self.text_log: TextLog | None = None
        self.row_times: list[float] = []
        self._parsed: tuple | None = None

    def _parse(self) -> tuple[TextLog, list[float], str, list[str]]:
        """The parsed and timed rows (once: the flight information reads the same parse)."""
        if self._parsed is None:
            try:
                log = parse_text_log(self.path)
            except OSError as exc:
                raise LogFormatError(f"{self.path}: cannot read: {exc.strerror}") from exc
            if not log.formats:
                raise LogFormatError(f"{self.path}: not a DataFlash text log (no FMT lines)")
            self._parsed = (log, *row_times(log))
        return self._parsed

    def flight_info(self):
        """The flight information from the reader's own parse of the file."""
        from flightsw.adapters.logs.flightinfo import info_from_text_log

        log, times, _, _ = self._parse()
        return info_from_text_log(log, times)

    def _iterate(self) -> Iterator[Sample]:
        rep = self.report
        log, times, clock, notes = self._parse()
        self.text_log = log
        self.row_times = times
        rep.clock = clock
        rep.notes.extend(notes)
        if log.header:
            rep.notes.append("log header: " + "; ".join(log.header[:6]))
        if log.bad_rows:
            rep.skip("text rows that do not match their FMT line", log.bad_rows)
        if log.unknown_rows:
            rep.skip("text rows of a type with no FMT line", log.unknown_rows)
        for r in log.rows:
            rep.message_counts[r.mtype] = rep.message_counts.get(r.mtype, 0) + 1
        self._st = _State()
        merger = self.merger
        apply = self._apply
        last = None
        for t, r in zip(times, log.rows):
            if r.mtype not in WANTED:
                continue
            if r.mtype == "NTUN" and "PosX" not in r.__dict__:
                continue  # ArduCopter 3.0's NTUN has velocities but no position: GPS gives the velocity
            if t != last:
                last = t
                s = merger.poll(t)
                if s is not None:
                    yield s
            apply(t, r)
        s = merger.flush()
        if s is not None:
            yield s
        rep.messages_read = len(log.rows)
        rep.bytes_read = rep.file_size_bytes
        rep.stopped_at = f"line {log.lines}"
        rep.complete = True
