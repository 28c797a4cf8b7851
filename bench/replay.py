"""Replay with its report vs pymavlink's / pyulog's raw parse of the same file, in the same run (issue 18).

For each real log in ../shared/data (ArduPilot DataFlash .bin and text .log, PX4 ULog, a .tlog when one
is there) and a .tlog this bench records itself by flying sim_hil behind its MAVLink endpoint:

* raw parse (the baseline): the reference parser of the format decoding the message types the reader
  and flightinfo decode (and no others), one pass: pymavlink ``DFReader_binary`` / ``DFReader_text``
  ``recv_match(type=...)``, ``pyulog.ULog(path, message_name_filter_list=...)``, pymavlink
  ``mavlink_connection(tlog).recv_match(type=...)``;
* replay: :func:`flightsw.replay.replay_log` (reader, flight info, the live Pipeline on every Sample,
  the analysis) as ``flightsw replay`` runs it (no vehicle file for the real logs: the generic vehicle
  from the log; the sim's own vehicle for its tlog);
* with report: replay plus :func:`flightsw.replay.write_outputs` as ``flightsw replay`` writes them by default
  (timeline CSV/Parquet, summary, the interactive report.html; the static PNGs only with ``--png``, timed
  apart here as ``png_cpu_s``), split into the report alone and the rest.

Two figures per log, both in process CPU time (wall time on a shared 2-core machine is noise):

* **warm** (an analyst's season of logs in one process): best of ``--repeat`` after a warm-up run of the
  same log: imports done, and the report page of this log's structure built by bokeh once in the warm-up
  and filled in each timed run.  ``report_new_structure_cpu_s`` is the report of a structure the process
  has not built yet (imports done): the first log of each structure pays it once;
* **cold** (one log, one process, as ``flightsw replay one.ulg``): a fresh interpreter per run doing only
  that (the replay with its report, or the raw parse), its whole CPU time from interpreter start, imports
  (pymavlink, pyulog, numpy, the pipeline's...) included; best of ``--cold-repeat``.  Twice: with the report
  page of the log's structure in the on-disk page cache (any earlier run of that structure wrote it:
  ``report.page_cache_dir``) and with an empty cache (the very first run: bokeh imported and the page built).

The bench keeps its pages in a temporary cache directory (FLIGHTSW_CACHE_DIR), not the user's.

Target: replay with report <= 2x the raw parse.

    .venv/bin/python bench/replay.py [--json] [--duration 60] [--repeat 3] [--cold-repeat 2]
"""
from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = REPO.parent / "shared" / "data"
TARGET = 2.0
SUFFIXES = (".bin", ".log", ".ulg", ".tlog")


def make_tlog(folder: Path, duration_s: float, vehicle: str, scenario: str) -> Path:
    """A .tlog of ``duration_s`` simulated seconds written by sim_hil's MAVLink endpoint."""
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation

    path = folder / f"{scenario}.tlog"
    sim = Simulation(vehicle, scenario, seed=1)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    rates = {"BATTERY_STATUS": 5.0, "SYS_STATUS": 5.0, "ATTITUDE": 10.0, "LOCAL_POSITION_NED": 10.0,
             "ESC_STATUS": 5.0, "SERVO_OUTPUT_RAW": 5.0}
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{sink.getsockname()[1]}", lockstep=True, tlog_path=path,
                        tlog_epoch_s=1_700_000_000.0, rates_hz=rates)
    try:
        mv.run(duration_s=duration_s)
    finally:
        mv.close()
        sink.close()
    return path


def _timed(fn, repeat: int):
    """(best CPU s, wall s of that run, result) over ``repeat`` runs."""
    best = None
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        c, w = time.process_time() - c0, time.perf_counter() - w0
        if best is None or c < best[0]:
            best = (c, w, out)
    return best


def wanted_types(fmt: str) -> list[str]:
    """The message types (ULog topics) the reader and flightinfo decode from a log of ``fmt``."""
    from flightsw.adapters.logs import dataflash, flightinfo, ulog
    from flightsw.telemetry.assembler import MESSAGES

    if fmt in ("dataflash", "dataflash-text"):
        return sorted(dataflash.WANTED | flightinfo.ArduPilotInfo.TYPES)
    if fmt == "ulog":
        return sorted(set(ulog.TOPICS) | set(flightinfo.ULOG_TOPICS))
    if fmt == "tlog":
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        info = {mav2.mavlink_map[i].msgname for i in flightinfo._TLOG_INFO_IDS if i in mav2.mavlink_map}
        return sorted(set(MESSAGES) | info | {"PARAM_VALUE", "HEARTBEAT"})
    raise ValueError(fmt)


def _text_reader(path: Path):
    """pymavlink's text DataFlash reader; on a log its GPS clock cannot time (ArduCopter 3.0 GPS rows have
    no week: TypeError in DFReaderClock_gps_interpolated) the same parser with rows left untimed (the
    flightsw reader times them from the GPS rows itself)."""
    from pymavlink import DFReader

    try:
        return DFReader.DFReader_text(str(path)), None
    except TypeError as exc:
        class _Untimed(DFReader.DFReaderClock):
            def set_message_timestamp(self, m):
                pass

        class _Text(DFReader.DFReader_text):
            def init_clock(self):
                self._rewind(keep_messages=True)
                self.clock = _Untimed()

        return _Text(str(path)), (f"pymavlink's DFReader_text cannot time {path.name} ({type(exc).__name__}: "
                                  f"{exc}): baseline is its parser with rows untimed")


def raw_parse(path: Path, fmt: str, notes: list | None = None) -> int:
    """The reference parser's own pass over ``path`` decoding ``wanted_types(fmt)``; returns the count."""
    types = wanted_types(fmt)
    if fmt == "ulog":
        from pyulog import ULog

        u = ULog(str(path), message_name_filter_list=types)
        return sum(len(d.data["timestamp"]) for d in u.data_list)
    if fmt == "tlog":
        from pymavlink import mavutil

        from flightsw.telemetry import mavlink_codec

        mavlink_codec.register()  # ESC_STATUS, as the reader
        m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    elif fmt == "dataflash":
        from pymavlink import DFReader

        m = DFReader.DFReader_binary(str(path))
    else:
        m, why = _text_reader(path)
        if why and notes is not None and why not in notes:
            notes.append(why)
    n = 0
    while m.recv_match(type=types) is not None:
        n += 1
    try:
        m.close()
    except Exception:
        pass
    return n


_COLD = """
import sys, tempfile, time
sys.path[:0] = [{repo!r}, {bench!r}]
if {raw!r}:
    import replay as bench
    bench.raw_parse(__import__("pathlib").Path({path!r}), {fmt!r})
else:
    from flightsw.replay import replay_log, write_outputs
    res = replay_log({path!r}, {vehicle!r})
    with tempfile.TemporaryDirectory() as d:
        write_outputs(res, d)
print(time.process_time())
"""


def cold_cpu_s(path: Path, fmt: str, vehicle, raw: bool, repeat: int, cache_dir: str | None = None) -> float:
    """Best CPU time [s] of a fresh interpreter doing only the raw parse or only the replay with its report
    (report pages cached in ``cache_dir``; None: an empty cache directory per run)."""
    import os

    code = _COLD.format(repo=str(REPO), bench=str(Path(__file__).resolve().parent), raw=raw, path=str(path),
                        fmt=fmt, vehicle=vehicle)
    best = None
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as empty:
            env = dict(os.environ, FLIGHTSW_CACHE_DIR=cache_dir if cache_dir is not None else empty)
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
        c = float(out.stdout.strip().splitlines()[-1])
        best = c if best is None else min(best, c)
    return best


def bench_log(path: Path, vehicle, repeat: int, notes: list, cold_repeat: int = 2) -> dict:
    from flightsw.adapters.logs import detect_format
    from flightsw.replay import plots, replay_log, write_outputs
    from flightsw.replay import report as report_mod
    from flightsw.replay.report import write_report

    fmt = detect_format(path)
    raw_parse(path, fmt, notes)  # warm-up: imports, dialect, page cache
    res = replay_log(path, vehicle)
    with tempfile.TemporaryDirectory() as d:
        write_outputs(res, d)
    raw_c, raw_w, n_msgs = _timed(lambda: raw_parse(path, fmt), repeat)
    rep_c, rep_w, res = _timed(lambda: replay_log(path, vehicle), repeat)

    def outputs():
        with tempfile.TemporaryDirectory() as d:
            write_outputs(res, d)

    def report():
        with tempfile.TemporaryDirectory() as d:
            write_report(res, Path(d) / "report.html")

    out_c, out_w, _ = _timed(outputs, repeat)
    html_c, _, _ = _timed(report, repeat)

    def new_structure():  # a structure neither this process nor the disk cache has: bokeh builds the page
        import os

        saved = os.environ.get("FLIGHTSW_CACHE_DIR")
        os.environ["FLIGHTSW_CACHE_DIR"] = ""
        report_mod._PAGES.clear()
        try:
            report()
        finally:
            os.environ["FLIGHTSW_CACHE_DIR"] = saved if saved is not None else ""

    new_c, _, _ = _timed(new_structure, 1)

    def png():
        with tempfile.TemporaryDirectory() as d:
            plots.write_plots(res, Path(d))

    png_c, _, _ = _timed(png, 1)
    cold_raw = cold_rep = cold_rep_empty = None
    if cold_repeat > 0:
        import os

        report()  # this log's page into the bench's disk cache
        cold_raw = cold_cpu_s(path, fmt, vehicle, True, cold_repeat)
        cold_rep = cold_cpu_s(path, fmt, vehicle, False, cold_repeat, os.environ["FLIGHTSW_CACHE_DIR"])
        cold_rep_empty = cold_cpu_s(path, fmt, vehicle, False, cold_repeat, None)
    s = res.summary
    return {
        "log": path.name, "format": fmt, "log_s": s["duration_s"], "types_decoded": len(wanted_types(fmt)),
        "raw_messages": n_msgs, "samples": s["samples"], "steps": s["steps"],
        "raw_parse_cpu_s": raw_c, "raw_parse_wall_s": raw_w,
        "replay_cpu_s": rep_c, "replay_wall_s": rep_w,
        "outputs_cpu_s": out_c, "outputs_wall_s": out_w, "report_html_cpu_s": html_c,
        "replay_with_report_cpu_s": rep_c + out_c,
        "replay_vs_raw_parse": rep_c / raw_c,
        "cost_vs_raw_parse": (rep_c + out_c) / raw_c,
        "cost_vs_raw_parse_wall": (rep_w + out_w) / raw_w,
        "log_s_per_cpu_s": s["duration_s"] / (rep_c + out_c),
        "report_new_structure_cpu_s": new_c, "png_cpu_s": png_c,
        "cold_raw_parse_cpu_s": cold_raw, "cold_replay_with_report_cpu_s": cold_rep,
        "cold_cost_vs_raw_parse": (cold_rep / cold_raw) if cold_rep is not None else None,
        "cold_empty_cache_replay_with_report_cpu_s": cold_rep_empty,
        "cold_empty_cache_cost_vs_raw_parse": (cold_rep_empty / cold_raw) if cold_rep_empty is not None else None,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds in the generated tlog")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cold-repeat", type=int, default=2, help="fresh-interpreter runs per log and side (0: none)")
    ap.add_argument("--vehicle", default="section7-sphere",
                    help="sim_hil's vehicle for the generated tlog (brunel-quadrotor tumbles in sim_hil's "
                         "demo-clouds: its tlog is of a vehicle out of control)")
    ap.add_argument("--scenario", default="demo-clouds")
    ap.add_argument("--data", type=Path, default=DATA, help="folder of real logs (default ../shared/data)")
    args = ap.parse_args(argv)
    import os

    notes = []
    cache = tempfile.TemporaryDirectory(prefix="flightsw-bench-pages-")
    os.environ["FLIGHTSW_CACHE_DIR"] = cache.name  # the bench's own page cache, not the user's
    real = sorted(p for p in args.data.iterdir() if p.suffix.lower() in SUFFIXES) if args.data.is_dir() else []
    if not real:
        notes.append(f"no real logs in {args.data}: the generated tlog only")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        tlog = make_tlog(Path(tmp), args.duration, args.vehicle, args.scenario)
        gen_s = time.perf_counter() - t0
        if not any(p.suffix.lower() == ".tlog" for p in real):
            notes.append("no .tlog among the real logs: a .tlog recorded here from sim_hil stands in")
        rows = [bench_log(p, None, args.repeat, notes, args.cold_repeat) for p in real] + [
            bench_log(tlog, args.vehicle, args.repeat, notes, args.cold_repeat)]
    worst = max(r["cost_vs_raw_parse"] for r in rows)
    tot_raw = sum(r["raw_parse_cpu_s"] for r in rows)
    tot = sum(r["replay_with_report_cpu_s"] for r in rows)
    colds = [r["cold_cost_vs_raw_parse"] for r in rows if r["cold_cost_vs_raw_parse"] is not None]
    colds_empty = [r["cold_empty_cache_cost_vs_raw_parse"] for r in rows
                   if r["cold_empty_cache_cost_vs_raw_parse"] is not None]
    out = {
        "cost_vs_raw_parse": worst,
        "cold_cost_vs_raw_parse": max(colds) if colds else None,
        "cold_empty_cache_cost_vs_raw_parse": max(colds_empty) if colds_empty else None,
        "cost_vs_raw_parse_total": tot / tot_raw,
        "cost_measure": "process CPU time, best of --repeat (wall time is noisy on a shared machine); warm: "
                        "imports done and the log's report page structure built in a warm-up; cold: a fresh "
                        "interpreter per run, imports and the first page build included",
        "target_cost_vs_raw_parse": TARGET,
        "target_met": worst <= TARGET,
        "per_log": rows,
        "tlog_generation_s": gen_s,
        "repeat": args.repeat,
        "notes": notes,
    }
    cache.cleanup()
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in rows:
            cold = (f"; COLD (fresh process, imports included): raw parse {r['cold_raw_parse_cpu_s'] * 1e3:.0f} ms, "
                    f"replay + report {r['cold_replay_with_report_cpu_s'] * 1e3:.0f} ms -> "
                    f"{r['cold_cost_vs_raw_parse']:.2f}x (empty page cache: "
                    f"{r['cold_empty_cache_replay_with_report_cpu_s'] * 1e3:.0f} ms -> "
                    f"{r['cold_empty_cache_cost_vs_raw_parse']:.2f}x)" if r["cold_cost_vs_raw_parse"] is not None else "")
            print(f"{r['log']:38s} {r['format']:14s} {r['log_s']:6.1f} log s, {r['raw_messages']:6d} msgs of "
                  f"{r['types_decoded']:2d} types: WARM raw parse {r['raw_parse_cpu_s'] * 1e3:6.1f} ms; replay "
                  f"{r['replay_cpu_s'] * 1e3:6.1f} ms ({r['replay_vs_raw_parse']:.2f}x), + outputs "
                  f"{r['outputs_cpu_s'] * 1e3:5.1f} ms (report.html {r['report_html_cpu_s'] * 1e3:4.1f} ms; "
                  f"{r['report_new_structure_cpu_s'] * 1e3:.0f} ms for a new page structure) "
                  f"-> {r['cost_vs_raw_parse']:.2f}x raw parse{cold}; PNGs (--png) {r['png_cpu_s'] * 1e3:.0f} ms")
        print(f"WARM: worst {worst:.2f}x, all logs {out['cost_vs_raw_parse_total']:.2f}x raw parse "
              f"(target <= {TARGET}x): {'met' if out['target_met'] else 'NOT met'}")
        if colds:
            print(f"COLD: worst {max(colds):.2f}x raw parse with the page cache on disk, {max(colds_empty):.2f}x "
                  "with an empty one (each side in a fresh interpreter, its imports included)")
        for n in notes:
            print("note:", n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
