"""Replay throughput vs pymavlink's raw parse of the same file, in the same run.

For each log (the public ArduPilot .bin in ../shared/data when present, and a
.tlog generated here by flying sim_hil behind its MAVLink endpoint):

* raw parse: ``mavutil.mavlink_connection(path)`` + ``recv_match()`` until None;
* reader only: iterate the Samples (no pipeline);
* replay: :func:`flightsw.replay.replay_log` (reader + the live Pipeline on
  every Sample, no output files), with the service's default PipelineConfig
  and again with ``margin_period_s = 1`` (OUQ solved at most once a second).

All timed in process CPU time, best of ``--repeat`` after a warm-up (imports
excluded; wall time on a shared 2-core machine is noise), wall time reported too.
Target: replay costs at most 2x the raw parse (``cost_vs_raw_parse <= 2``).

    .venv/bin/python bench/replay.py [--json] [--duration 60] [--repeat 3] [--outputs]
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED_BIN = REPO.parent / "shared" / "data" / "arducopter-3.1.3-2014-10-18.bin"
TARGET = 2.0


def make_tlog(folder: Path, duration_s: float, vehicle: str, scenario: str) -> Path:
    """A .tlog of ``duration_s`` simulated seconds written by sim_hil's MAVLink endpoint."""
    from sim_hil.mavlink_vehicle import MavlinkVehicle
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


def raw_parse(path: Path) -> tuple[float, float, int]:
    """(CPU s, wall s, messages) of pymavlink's own parse of the whole file."""
    from pymavlink import mavutil

    c0, w0 = time.process_time(), time.perf_counter()
    m = mavutil.mavlink_connection(str(path))
    n = 0
    while m.recv_match() is not None:
        n += 1
    c, w = time.process_time() - c0, time.perf_counter() - w0
    try:
        m.close()
    except Exception:
        pass
    return c, w, n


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


def bench_log(path: Path, vehicle: str, repeat: int, outputs: bool) -> dict:
    from flightsw.adapters.config import load_settings
    from flightsw.adapters.logs import open_log
    from flightsw.replay import replay_log, write_outputs
    from flightsw.vehicle import load_vehicle

    veh = load_vehicle(vehicle)
    raw_parse(path)  # warm-up: imports, dialect, page cache
    replay_log(path, veh)
    raw_c, raw_w, n_msgs = min((raw_parse(path) for _ in range(repeat)), key=lambda x: x[0])
    rd_c, _, n_samples = _timed(lambda: sum(1 for _ in open_log(path, motor_count=veh.rotors.count).samples()),
                                repeat)
    every = load_settings().with_overrides(service={"margin_period_s": 0.0})  # the OUQ margin at every sample
    rep_c, rep_w, res = _timed(lambda: replay_log(path, veh, every), repeat)
    s = res.summary
    m1_c, _, _ = _timed(lambda: replay_log(path, veh, every.with_overrides(service={"margin_period_s": 1.0})),
                        repeat)
    log_s = s["duration_s"]
    row = {
        "log": path.name,
        "format": s["format"],
        "log_s": log_s,
        "messages": n_msgs,
        "samples": n_samples,
        "raw_parse_cpu_s": raw_c,
        "raw_parse_wall_s": raw_w,
        "reader_only_cpu_s": rd_c,
        "replay_cpu_s": rep_c,
        "replay_wall_s": rep_w,
        "pipeline_cpu_s": rep_c - rd_c,
        "pipeline_ms_per_step": 1e3 * (rep_c - rd_c) / max(n_samples, 1),
        "log_s_per_wall_s": log_s / rep_w,
        "log_s_per_cpu_s": log_s / rep_c,
        "msgs_per_s": n_msgs / rep_c,
        "raw_msgs_per_s": n_msgs / raw_c,
        "reader_vs_raw_parse": rd_c / raw_c,
        "cost_vs_raw_parse": rep_c / raw_c,
        "cost_vs_raw_parse_wall": rep_w / raw_w,
        "cost_vs_raw_parse_margin_period_1s": m1_c / raw_c,
    }
    if outputs:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            write_outputs(res, d)
            row["outputs_s"] = time.perf_counter() - t0
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds in the generated tlog")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--vehicle", default="brunel-quadrotor")
    ap.add_argument("--scenario", default="demo-clouds")
    ap.add_argument("--outputs", action="store_true", help="also time writing timeline/summary/plots")
    args = ap.parse_args(argv)
    logs = []
    notes = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        logs.append(make_tlog(Path(tmp), args.duration, args.vehicle, args.scenario))
        gen_s = time.perf_counter() - t0
        if SHARED_BIN.exists():
            logs.append(SHARED_BIN)
        else:
            notes.append(f"public .bin not found at {SHARED_BIN}: tlog only")
        rows = [bench_log(p, args.vehicle, args.repeat, args.outputs) for p in logs]
    tot_log = sum(r["log_s"] for r in rows)
    tot_cpu = sum(r["replay_cpu_s"] for r in rows)
    tot_wall = sum(r["replay_wall_s"] for r in rows)
    tot_msgs = sum(r["messages"] for r in rows)
    worst = max(r["cost_vs_raw_parse"] for r in rows)
    out = {
        "log_s_per_wall_s": tot_log / tot_wall,
        "log_s_per_cpu_s": tot_log / tot_cpu,
        "msgs_per_s": tot_msgs / tot_cpu,
        "cost_vs_raw_parse": worst,
        "cost_measure": "process CPU time, best of --repeat (wall time is noisy on a shared machine)",
        "target_cost_vs_raw_parse": TARGET,
        "target_met": worst <= TARGET,
        "per_log": rows,
        "tlog_generation_s": gen_s,
        "repeat": args.repeat,
        "notes": notes,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in rows:
            print(f"{r['log']:36s} {r['format']:9s} {r['log_s']:6.1f} log s, {r['messages']:6d} msgs, "
                  f"{r['samples']:4d} samples: raw parse {r['raw_parse_cpu_s'] * 1e3:6.1f} ms, reader "
                  f"{r['reader_only_cpu_s'] * 1e3:6.1f} ms, replay {r['replay_cpu_s'] * 1e3:7.1f} ms CPU "
                  f"({r['pipeline_ms_per_step']:.2f} ms/step in the pipeline) -> {r['cost_vs_raw_parse']:.2f}x raw "
                  f"({r['cost_vs_raw_parse_margin_period_1s']:.2f}x with margin_period_s=1), "
                  f"{r['log_s_per_wall_s']:.0f} log s/wall s, {r['msgs_per_s']:.0f} msgs/s"
                  + (f", outputs {r['outputs_s']:.2f} s" if "outputs_s" in r else ""))
        print(f"overall: {out['log_s_per_wall_s']:.0f} log s per wall s, {out['msgs_per_s']:.0f} msgs/s, "
              f"worst cost {worst:.2f}x raw parse (target <= {TARGET}x): {'met' if out['target_met'] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
