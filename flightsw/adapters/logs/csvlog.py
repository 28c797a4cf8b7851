"""CSV logs: a plain CSV with documented column names, and sim_hil's truth log.

Plain CSV columns (header row required; any order; unknown columns ignored):

=========================  ==========================================
column                     Sample field
=========================  ==========================================
t_s (or time_s)            t_s, seconds, increasing
battery_voltage_v          battery_voltage_v [V]
battery_current_a          battery_current_a [A], + = discharging
battery_remaining_frac     battery_remaining_frac in [0, 1]
pv_current_a, pv_voltage_v PV current into the bus [A], PV voltage [V]
airspeed_m_s               airspeed [m/s]
irradiance_w_m2            irradiance [W/m^2]
motor_duty_0 .. _N         per-motor duty in [0, 1]
rotor_speed_rad_s_0 .. _N  per-rotor speed [rad/s]
esc_current_a_0 .. _N      per-ESC current [A]
north_m, east_m, down_m    position NED [m]   (or position_ned_m_0.._2)
vn_m_s, ve_m_s, vd_m_s     velocity NED [m/s] (or velocity_ned_m_s_0.._2)
roll_rad, pitch_rad,       attitude [rad]     (or attitude_rpy_rad_0.._2)
yaw_rad
=========================  ==========================================

An empty cell means "not reported" (None); ``nan`` is kept as NaN so the
estimator counts it as bad data, and so is a physically impossible value
(``PLAUSIBLE_RANGE``, counted in the report).  Each row is one Sample.  A
UTF-8 byte-order mark is skipped; a line that is not UTF-8, not CSV or has
the wrong number of cells is skipped alone and counted (``report.skipped``);
the time column goes through ``LogClock`` (a bad time is repaired, a clock
step splits the log into reported segments).  The truth log
(``sim_hil/truth_log.py``) is read the same way, by column name.
"""
from __future__ import annotations

import csv
import math
import re
from typing import Iterator

from flightsw.adapters.logs.base import LogClock, LogFormatError, LogReader
from flightsw.records import Sample

SCALARS = ("battery_voltage_v", "battery_current_a", "battery_remaining_frac", "pv_current_a",
           "pv_voltage_v", "airspeed_m_s", "irradiance_w_m2")
VECTORS = ("motor_duty", "rotor_speed_rad_s", "esc_current_a")
TRIPLES = {
    "position_ned_m": (("north_m", "east_m", "down_m"), ("x_m", "y_m", "z_m"), ("pos_n_m", "pos_e_m", "pos_d_m")),
    "velocity_ned_m_s": (("vn_m_s", "ve_m_s", "vd_m_s"), ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s"),
                         ("vx_m_s", "vy_m_s", "vz_m_s")),
    "attitude_rpy_rad": (("roll_rad", "pitch_rad", "yaw_rad"),),
}
TIME_COLUMNS = ("t_s", "time_s", "t")
#: a few extra scalar spellings (sim_hil truth log, common tools)
SCALAR_ALIASES = {
    "bus_voltage_v": "battery_voltage_v",
    "voltage_v": "battery_voltage_v",
    "ipv_a": "pv_current_a",
    "i_pv_a": "pv_current_a",
    "vpv_v": "pv_voltage_v",
    "soc": "battery_remaining_frac",
    "soc_frac": "battery_remaining_frac",
    "battery_soc": "battery_remaining_frac",
    "irradiance": "irradiance_w_m2",
}


def _cell(x: str) -> float | None:
    x = x.strip()
    if not x:
        return None
    return float(x)  # "nan" -> NaN on purpose: bad data stays visible


class ColumnMap:
    """Which CSV column feeds which Sample field."""

    def __init__(self, header: list[str], prefix: str = "") -> None:
        cols = {h.strip().lower(): i for i, h in enumerate(header)}
        self.header = header
        self.prefix = prefix
        self.time_idx = next((cols[c] for c in TIME_COLUMNS if c in cols), None)
        self.scalars: list[tuple[str, int]] = []
        seen = set()
        for name in SCALARS:
            for cand in (prefix + name, name):
                if cand in cols:
                    self.scalars.append((name, cols[cand]))
                    seen.add(name)
                    break
        for alias, name in SCALAR_ALIASES.items():
            if name not in seen:
                for cand in (prefix + alias, alias):
                    if cand in cols:
                        self.scalars.append((name, cols[cand]))
                        seen.add(name)
                        break
        self.vectors: list[tuple[str, list[int]]] = []
        for name in VECTORS:
            idx = []
            pat = re.compile(rf"^(?:{re.escape(prefix)})?{re.escape(name)}_(\d+)$")
            found = sorted((int(m.group(1)), i) for h, i in cols.items() if (m := pat.match(h)))
            for k, (n, i) in enumerate(found):
                if n != k:
                    break
                idx.append(i)
            if idx:
                self.vectors.append((name, idx))
        self.triples: list[tuple[str, tuple[int, int, int]]] = []
        for name, spellings in TRIPLES.items():
            cands = [tuple(f"{name}_{k}" for k in range(3))] + list(spellings)
            for sp in cands:
                for pre in (prefix, ""):
                    full = [pre + c for c in sp]
                    if all(c in cols for c in full):
                        self.triples.append((name, tuple(cols[c] for c in full)))
                        break
                else:
                    continue
                break

    @property
    def fields(self) -> list[str]:
        return [n for n, _ in self.scalars] + [n for n, _ in self.vectors] + [n for n, _ in self.triples]


class CsvReader(LogReader):
    format = "csv"
    #: truth-log column prefix tried before the plain name (e.g. "meas_")
    prefix = ""

    def __init__(self, path, **kw) -> None:
        super().__init__(path, **kw)
        self.report.clock = "t_s column"

    def _iterate(self) -> Iterator[Sample]:
        rep = self.report
        try:
            with open(self.path, "rb") as fh:
                raw = fh.read()
        except OSError as exc:
            raise LogFormatError(f"{self.path}: cannot read: {exc.strerror}") from exc
        if raw.startswith(b"\xef\xbb\xbf"):
            raw = raw[3:]  # the UTF-8 byte-order mark spreadsheets write
            rep.notes.append("UTF-8 byte-order mark skipped")
        rows = _rows(raw, rep)
        header = None
        line_no = 0
        for line_no, row in rows:
            if row and not row[0].lstrip().startswith("#"):
                header = row
                break
        if header is None:
            raise LogFormatError(f"{self.path}: empty CSV (no header row)")
        cmap = ColumnMap(header, self.prefix)
        if cmap.time_idx is None:
            raise LogFormatError(f"{self.path}: CSV header has no time column (one of {', '.join(TIME_COLUMNS)})")
        if not cmap.fields:
            raise LogFormatError(f"{self.path}: CSV header names no known column (see flightsw.adapters.logs.csvlog)")
        for name in cmap.fields:
            rep.sources.setdefault(name, [])
        width = len(header)
        ti = cmap.time_idx
        last_bad = ""
        ended_bad = False
        clock = LogClock(rep, back_tol_s=0.0, fwd_tol_s=5.0, gap_limit_s=3600.0, origin="raw")
        for line_no, row in rows:
            if row is None:  # undecodable bytes: counted by _rows
                last_bad = f"line {line_no}: not UTF-8 text"
                ended_bad = True
                continue
            if not row or row[0].lstrip().startswith("#"):
                continue
            rep.messages_read += 1
            if len(row) != width:
                rep.skip("rows with the wrong number of cells")
                last_bad = f"line {line_no}: {len(row)} cells, header has {width}"
                ended_bad = True
                continue
            try:
                t = float(row[ti])
                if not math.isfinite(t):
                    raise ValueError(f"time {row[ti]!r} not finite")
                kw = {}
                for name, i in cmap.scalars:
                    v = _cell(row[i])
                    if v is not None:
                        kw[name] = v
                for name, idx in cmap.vectors:
                    vals = [_cell(row[i]) for i in idx]
                    if any(v is not None for v in vals):
                        kw[name] = tuple(math.nan if v is None else v for v in vals)
                for name, idx in cmap.triples:
                    vals = [_cell(row[i]) for i in idx]
                    if any(v is not None for v in vals):
                        kw[name] = tuple(math.nan if v is None else v for v in vals)
            except ValueError as exc:
                rep.skip("rows with a cell that is not a number")
                last_bad = f"line {line_no}: {exc}"
                ended_bad = True
                continue
            ended_bad = False
            rep.message_counts["row"] = rep.message_counts.get("row", 0) + 1
            for tt, kw_ in clock.push(t, kw):
                s = self._row(tt, kw_, cmap.fields)
                if s is not None:
                    yield s
        for tt, kw_ in clock.flush():
            s = self._row(tt, kw_, cmap.fields)
            if s is not None:
                yield s
        rep.bytes_read = rep.file_size_bytes
        rep.stopped_at = f"line {line_no}"
        if ended_bad:
            rep.stop_reason = f"last row unreadable (truncated?): {last_bad}"
        else:
            rep.complete = True
        if rep.bad_messages:
            rep.notes.append(f"{rep.bad_messages} unreadable rows skipped (last: {last_bad})")
        for name in list(rep.sources):
            rep.sources[name] = [f"column(s) for {name}"]

    def _row(self, t: float, kw: dict, fields: list[str]) -> Sample | None:
        merger = self.merger
        for name in fields:
            v = kw.get(name)
            if v is None:
                merger.forget(name)  # an empty cell is "not reported", not "unchanged"
            else:
                merger.update(t, name, v, "csv column")
        return merger.emit(t)


def _rows(raw: bytes, rep) -> Iterator[tuple[int, list[str] | None]]:
    """(line number, cells) per line of ``raw``; cells None for a line that is not UTF-8 (counted).

    Line by line, so one bad byte or one unbalanced quote costs its own line only.
    """
    for k, line in enumerate(raw.splitlines(), start=1):
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError:
            rep.skip("lines that are not UTF-8 text")
            yield k, None
            continue
        if "\x00" in text:
            rep.skip("lines with NUL bytes")
            yield k, None
            continue
        if '"' in text:
            try:
                yield k, next(csv.reader([text]), [])
            except csv.Error:
                rep.skip("lines that are not CSV")
                yield k, None
            continue
        yield k, text.split(",") if text else []


class TruthLogReader(CsvReader):
    """sim_hil's truth log (``sim_hil/truth_log.py``), read by column name.

    The truth log holds the plant's true state; when it also holds measured
    columns with a ``meas_`` prefix those are preferred, so the replay sees what
    the sensors saw.
    """

    format = "truth"
    prefix = "meas_"
    #: the truth log has a row per simulation step; the service samples at 10 Hz
    default_min_interval_s = 0.1

    def __init__(self, path, **kw) -> None:
        if not kw.get("min_interval_s"):
            kw["min_interval_s"] = self.default_min_interval_s
        super().__init__(path, **kw)
        self.report.clock = "simulation time (t_s column)"
        self.report.notes.append("truth log: values are the simulator's, not a flight's")
