"""Flight-log readers: a log file -> Samples in log time + a :class:`LogReport`.

Formats: MAVLink telemetry logs (.tlog), ArduPilot DataFlash (.bin and text .log), PX4 ULog
(.ulg), sim_hil's truth log (CSV) and a plain CSV with documented columns
(:mod:`flightsw.adapters.logs.csvlog`).

    reader = open_log("flight.tlog", motor_count=4)
    for sample in reader.samples():   # never raises on garbage mid-file
        ...
    reader.report                     # fields present / missing, where and why reading stopped

Samples are built on each battery message, carrying the last known value of
the other streams for at most ``stale_after_s`` seconds of log time.
"""
from __future__ import annotations

import os
from pathlib import Path

from flightsw.adapters.logs.base import (FIELD_CONSEQUENCE, SAMPLE_FIELDS, LogFormatError, LogReader,
                                         LogReport, SampleMerger)

FORMATS = ("tlog", "dataflash", "dataflash-text", "ulog", "truth", "csv")
LOG_SUFFIXES = (".tlog", ".bin", ".log", ".ulg", ".csv")

__all__ = ["open_log", "detect_format", "find_logs", "LogReader", "LogReport", "LogFormatError",
           "SampleMerger", "SAMPLE_FIELDS", "FIELD_CONSEQUENCE", "FORMATS", "LOG_SUFFIXES"]


def detect_format(path: str | os.PathLike) -> str:
    """The log format of ``path`` from its first bytes (then its suffix).

    Raises LogFormatError naming the file when nothing matches.
    """
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise LogFormatError(f"{p}: cannot read: {exc.strerror}") from exc
    if not head:
        raise LogFormatError(f"{p}: empty file")
    if head[:4] == b"ULog":
        return "ulog"
    if head[:2] == b"\xa3\x95":
        return "dataflash"
    suffix = p.suffix.lower()
    if suffix == ".tlog":
        return "tlog"
    if len(head) >= 9 and head[8] in (0xFD, 0xFE):
        return "tlog"  # 8-byte timestamp then a MAVLink magic byte
    if head.startswith(b"\xef\xbb\xbf"):
        head = head[3:]  # UTF-8 byte-order mark (spreadsheets write one)
    # one bad byte (or a character cut at 4 KiB) must not hide the header
    text = head.decode("utf-8", errors="replace")
    if text:
        if any(ln.lstrip().startswith("FMT,") for ln in text.splitlines()[:64]):
            return "dataflash-text"  # ArduPilot DataFlash text log (.log): FMT lines near the top
        if text.lstrip().startswith("# truth-log"):
            return "truth"  # sim_hil/truth_log.py's first line
        first = next((ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
        cols = [c.strip().lower() for c in first.split(",")]
        if "t_s" in cols or "time_s" in cols:
            # the truth log carries true plant state next to the measured columns
            if any(c.startswith("true_") or c.startswith("meas_") for c in cols) or "truth" in p.name.lower():
                return "truth"
            return "csv"
    if suffix == ".bin":
        return "dataflash"
    if suffix == ".ulg":
        return "ulog"
    raise LogFormatError(f"{p}: unknown log format (not .tlog / DataFlash .bin or text .log / ULog / CSV with a "
                         "t_s column)")


def open_log(path: str | os.PathLike, *, fmt: str | None = None, **options) -> LogReader:
    """A reader for ``path``; ``fmt`` one of FORMATS or None to detect.

    ``options`` go to the reader: motor_count, stale_after_s, max_gap_s,
    min_interval_s, on_params; tlog also pv_battery_id, named_values.
    """
    fmt = fmt or detect_format(path)
    if fmt == "tlog":
        from flightsw.adapters.logs.tlog import TlogReader as cls
    elif fmt == "dataflash":
        from flightsw.adapters.logs.dataflash import DataflashReader as cls
    elif fmt == "dataflash-text":
        from flightsw.adapters.logs.dataflash_text import DataflashTextReader as cls
    elif fmt == "ulog":
        from flightsw.adapters.logs.ulog import UlogReader as cls
    elif fmt == "truth":
        from flightsw.adapters.logs.csvlog import TruthLogReader as cls
    elif fmt == "csv":
        from flightsw.adapters.logs.csvlog import CsvReader as cls
    else:
        raise LogFormatError(f"unknown log format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if fmt != "tlog":
        options.pop("pv_battery_id", None)
        options.pop("named_values", None)
    return cls(path, **options)


def find_logs(root: str | os.PathLike) -> list[Path]:
    """Log files under ``root`` (recursively), sorted, by suffix."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in LOG_SUFFIXES)
