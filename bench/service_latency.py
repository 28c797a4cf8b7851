"""Service latency and CPU share against sim_hil over real UDP.

Starts ``python -m sim_hil`` (PX4 identity, PX4 normal-mode stream rates,
real time) in a subprocess on a free UDP port, runs the service in monitor
mode in this process for ``--duration`` wall seconds, and reports:

* latency_p50_ms / latency_p99_ms: from the moment a telemetry message that
  triggers a sample is handed to the service's event loop by MAVSDK, to the
  decision (pipeline step done, mode handled);
* cpu_share: this process's CPU time (service + MAVSDK threads) / wall time,
  as a fraction of one core;
* baseline in the same run: the bare Pipeline.step time on the same samples
  (no I/O), so overhead_ms = latency - pipeline.

    .venv/bin/python bench/service_latency.py [--duration 15] [--rate 10] [--json]
"""
from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0, help="measurement wall seconds (default 15)")
    ap.add_argument("--rate", type=float, default=10.0, help="telemetry_rate_hz asked for (default 10)")
    ap.add_argument("--scenario", default="demo-clouds")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from flightsw.adapters.config import load_settings
    from flightsw.pipeline_factory import pipeline_from_settings
    from flightsw.service import Service

    port = _free_port()
    tmp = tempfile.mkdtemp(prefix="flightsw-bench-")
    sim = subprocess.Popen([sys.executable, "-m", "sim_hil", "--udp", f"udpout:127.0.0.1:{port}", "--scenario",
                            args.scenario, "--speed", "1", "--duration", str(args.duration + 30)],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    settings = load_settings().with_overrides(
        connection={"url": f"udpin://127.0.0.1:{port}", "telemetry_rate_hz": args.rate, "system_wait_s": 20.0,
                    "pv_battery_id": 1, "pv_current_sign": -1.0},
        service={"mode": "monitor", "status_line": False, "ground_reports": True},
        journal={"path": os.path.join(tmp, "j.sqlite"), "synchronous": "NORMAL"})
    samples = []
    lat_all = []   # this step's telemetry -> decision latency, as the service measured it
    win = {}

    def on_step(step, arrival_ns):
        samples.append(step.sample)
        lat_all.append(svc.summary.last_latency_ms)
        if len(samples) == 20:  # skip start-up: measure from the 20th sample on
            win["wall0"] = time.monotonic()
            ru = resource.getrusage(resource.RUSAGE_SELF)
            win["cpu0"] = ru.ru_utime + ru.ru_stime
            win["lat0"] = len(lat_all)

    try:
        from flightsw.vehicle import load_vehicle
        from sim_hil.scenario import load_scenario
        vehicle = load_vehicle(load_scenario(args.scenario).vehicle)
        svc = Service(settings, vehicle, out=io.StringIO(), install_signal_handlers=False, on_step=on_step)

        async def go():
            task = asyncio.ensure_future(svc.run())
            t0 = time.monotonic()
            while "wall0" not in win and time.monotonic() - t0 < 30 and not task.done():
                await asyncio.sleep(0.1)
            await asyncio.sleep(args.duration)
            ru = resource.getrusage(resource.RUSAGE_SELF)
            win["cpu1"] = ru.ru_utime + ru.ru_stime
            win["wall1"] = time.monotonic()
            win["lat1"] = len(lat_all)
            svc.request_stop()
            return await task

        summary = asyncio.run(go())
    finally:
        sim.terminate()
        try:
            sim.wait(10)
        except subprocess.TimeoutExpired:
            sim.kill()
    if "wall1" not in win or "wall0" not in win:
        print(f"bench: the service produced too few samples ({summary.error})", file=sys.stderr)
        return 1
    lat = lat_all[win["lat0"]:win["lat1"]]
    wall = win["wall1"] - win["wall0"]
    cpu_share = (win["cpu1"] - win["cpu0"]) / wall
    # baseline in the same run: the bare pipeline on the same samples
    pipe = pipeline_from_settings(settings, vehicle, "px4")
    pipe_ms = []
    for s in samples:
        t = time.perf_counter()
        pipe.step(s)
        pipe_ms.append((time.perf_counter() - t) * 1e3)
    out = {
        "latency_p50_ms": round(_pct(lat, 0.5), 3), "latency_p99_ms": round(_pct(lat, 0.99), 3),
        "latency_max_ms": round(max(lat), 3) if lat else None,
        "cpu_share": round(cpu_share, 4), "samples": len(lat), "sample_rate_hz": round(len(lat) / wall, 2),
        "wall_s": round(wall, 2), "telemetry_rate_hz": args.rate,
        "baseline_pipeline_p50_ms": round(_pct(pipe_ms, 0.5), 3),
        "baseline_pipeline_p99_ms": round(_pct(pipe_ms, 0.99), 3),
        "overhead_p50_ms": round(_pct(lat, 0.5) - _pct(pipe_ms, 0.5), 3),
        "dropped_samples": svc.link.samples_dropped if svc.link else None,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>26}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
