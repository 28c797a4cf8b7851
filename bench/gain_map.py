"""Benchmark: the batch 101 x 101 gain map vs per-pair scipy.integrate.solve_ivp.

Both integrate the same closed loop (flightsw.control.closed_loop) and sample
it on the same time grid.  The baseline integrates a seeded random sample of
pairs (plus the grid corners) with solve_ivp (RK45, rtol 1e-8) and its time is
scaled to the full grid; only the integration is timed for the baseline (its
metric evaluation is not), which favours the baseline.  max_rel_diff compares
max P_non of the sampled pairs: |batch - scipy| / max(scipy, 1e-3).

    .venv/bin/python bench/gain_map.py [--n 101] [--sample 40] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightsw.control.closed_loop import (  # noqa: E402
    PlantParams, SimConfig, integrate_pair_scipy, metrics_from_trajectory, step, time_grid,
)
from flightsw.control.gain_map import compute_gain_map  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=101)
    ap.add_argument("--sample", type=int, default=40, help="pairs integrated by the solve_ivp baseline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", type=float, default=50.0, help="speed-up target")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    plant = PlantParams.from_vehicle(load_vehicle("section7-sphere"))
    config = SimConfig()
    ref = step()

    t0 = time.perf_counter()
    gmap = compute_gain_map(args.n, 1000.0, 1000.0, reference=ref, plant=plant, config=config)
    batch_s = time.perf_counter() - t0
    pnon = gmap.pnon()

    rng = np.random.default_rng(args.seed)
    n = args.n
    picks = {(0, 0), (0, n - 1), (n - 1, 0), (n - 1, n - 1)}
    while len(picks) < max(args.sample, 4):
        picks.add((int(rng.integers(n)), int(rng.integers(n))))
    picks = sorted(picks)
    base_s = 0.0
    rel = []
    for r, c in picks:
        kp, kd = float(gmap.kp_f[c]), float(gmap.kd_f[r])
        t1 = time.perf_counter()
        t, x, v, ie = integrate_pair_scipy(kp, kd, 0.0, reference=ref, plant=plant, config=config)
        base_s += time.perf_counter() - t1
        m = metrics_from_trajectory(t, x, v, ie, kp, 0.0, kd, reference=ref, plant=plant, config=config)
        ref_p = float(m.max_pnon)
        rel.append(abs(float(pnon[r, c]) - ref_p) / max(abs(ref_p), 1e-3))
    per_pair = base_s / len(picks)
    baseline_full_s = per_pair * n * n
    speedup = baseline_full_s / batch_s
    out = {
        "benchmark": "gain_map",
        "grid": [n, n],
        "time_steps": int(len(time_grid(config, ref)) - 1),
        "seconds": batch_s,
        "baseline": "scipy.integrate.solve_ivp RK45 rtol=1e-8 per pair, timed on a sample and scaled",
        "baseline_sample_pairs": len(picks),
        "baseline_seconds_per_pair": per_pair,
        "baseline_seconds_full_grid_est": baseline_full_s,
        "speedup_vs_solve_ivp": speedup,
        "max_rel_diff": max(rel),
        "target_speedup": args.target,
        "meets_target": bool(speedup >= args.target and max(rel) <= 0.01),
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"batch {n}x{n} map: {batch_s:.2f} s ({out['time_steps']} RK4 steps)")
        print(f"solve_ivp: {per_pair * 1e3:.1f} ms/pair over {len(picks)} pairs -> {baseline_full_s:.0f} s for the grid")
        print(f"speed-up {speedup:.0f}x (target {args.target:g}x); max rel diff of max P_non {max(rel):.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
