"""Benchmark: flightsw.ouq bounds vs the reference OUQ implementation ``mystic`` on the same problems.

mystic (benchmark-only extra) is set up the way its own OUQ examples are (examples5/ of the
mystic repository): a product_measure of Dirac masses (two per mean-constrained input),
DifferentialEvolutionSolver2 with Best1Exp, ChangeOverGeneration termination, strict bounds,
and a constraints function that normalizes the weights and imposes each input's mean
(``bounded_mean``); the cost is -pof (sup) or +pof (inf) with the failure function
threshold - P_non (mystic counts f <= 0 as failure: the closure, as for our supremum).

Measured in the same run (process CPU time, so other load on the machine does not count): ms per bound of flightsw.ouq warm-started (the onboard loop; the
problem drifts between calls) and cold thorough, mystic's ms per bound, and the largest
|U_ours - U_mystic|, |L_ours - L_mystic|.

    .venv/bin/python bench/ouq_vs_mystic.py [--json] [--full]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightsw.ouq import load_problem, lower_bound, upper_bound  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def mystic_bound(problem, sense: int, *, npop: int, maxiter: int, seed: int) -> tuple[float, int]:
    from mystic.math.discrete import bounded_mean, product_measure
    from mystic.solvers import DifferentialEvolutionSolver2
    from mystic.strategy import Best1Exp
    from mystic.termination import ChangeOverGeneration as COG
    from mystic.tools import random_seed

    random_seed(seed)
    inputs = problem.inputs
    npts = tuple(2 if i.mean is not None else 1 for i in inputs)
    lb, ub = [], []
    for i, n in zip(inputs, npts):
        lb += [0.0] * n + [i.lower] * n
        ub += [1.0] * n + [i.upper] * n
    names = [i.name for i in inputs]
    t = problem.threshold

    def model(x):   # mystic: failure when model(x) <= 0
        y = float(problem.evaluate(**dict(zip(names, x))))
        if sense > 0:
            return t - y          # failure: P_non >= t (closure: the supremum)
        return -1.0 if y > t else 1.0   # failure: P_non > t (open set: the infimum)

    def constraints(rv):
        c = product_measure().load(rv, npts)
        for meas, inp in zip(c, inputs):
            if not np.isclose(float(meas.mass), 1.0):
                meas.normalize()
            if inp.mean is not None and len(meas.positions) > 1:
                meas.positions = list(bounded_mean(inp.mean, meas.positions, inp.lower, inp.upper,
                                                   meas.weights))
        return c.flatten()

    def cost(rv):
        c = product_measure().load(rv, npts)
        for meas, inp in zip(c, inputs):   # reject what the constraints could not repair
            if inp.mean is not None and abs(float(meas.mean) - inp.mean) > 1e-6 * max(1.0, abs(inp.mean)):
                return np.inf
        return -sense * c.pof(model)

    solver = DifferentialEvolutionSolver2(len(lb), npop)
    solver.SetRandomInitialPoints(min=lb, max=ub)
    solver.SetStrictRanges(min=lb, max=ub)
    solver.SetEvaluationLimits(maxiter, 1e7)
    solver.SetConstraints(constraints)
    solver.Solve(cost, termination=COG(1e-6, 40), strategy=Best1Exp, CrossProbability=0.9, ScalingFactor=0.9)
    return float(-sense * solver.bestEnergy), int(solver.evaluations)


def ours_timing(problem, *, calls: int) -> tuple[float, float, float, float]:
    """Cold thorough (U, L) and warm-started ms per bound over a drifting sequence of the problem."""
    t0 = time.process_time()
    u = upper_bound(problem, thorough=True)
    low = lower_bound(problem, thorough=True)
    cold_ms = (time.process_time() - t0) * 1e3 / 2
    wu, wl = u.scenario, low.scenario
    key = "v_m_s" if "v_m_s" in problem.constants else None
    t0 = time.process_time()
    for i in range(calls):
        q = problem.with_constant(key, problem.constants[key] * (1 + 0.01 * np.sin(i))) if key else problem
        r1 = upper_bound(q, warm_start=wu, rotate=i)
        r2 = lower_bound(q, warm_start=wl, rotate=i)
        wu, wl = r1.scenario, r2.scenario
    warm_ms = (time.process_time() - t0) * 1e3 / (2 * calls)
    return u.value, low.value, cold_ms, warm_ms


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--full", action="store_true", help="all example problems and more mystic iterations")
    ap.add_argument("--calls", type=int, default=50, help="warm-started calls per problem")
    args = ap.parse_args(argv)
    files = ["section7_sphere_steady.toml", "four_inputs.toml"]
    if args.full:
        files += ["pv_current.toml", "octorotor_efficiency.toml"]
    npop, maxiter = (40, 1000) if args.full else (40, 600)
    try:
        import mystic  # noqa: F401
        have_mystic = True
    except ImportError:
        have_mystic = False
    rows = []
    for f in files:
        p = load_problem(ROOT / "examples" / "ouq" / f)
        u, low, cold_ms, warm_ms = ours_timing(p, calls=args.calls)
        row = {"problem": f, "inputs": len(p.inputs), "upper_bound": u, "lower_bound": low,
               "ms_per_bound_warm": warm_ms, "ms_per_bound_cold": cold_ms}
        if have_mystic:
            t0 = time.process_time()
            mu, eu = mystic_bound(p, +1, npop=npop, maxiter=maxiter, seed=1)
            ml, el = mystic_bound(p, -1, npop=npop, maxiter=maxiter, seed=1)
            row.update(mystic_upper=mu, mystic_lower=ml, mystic_ms_per_bound=(time.process_time() - t0) * 1e3 / 2,
                       mystic_evaluations=eu + el, diff_upper=u - mu, diff_lower=low - ml)
        rows.append(row)
    four = [r for r in rows if r["inputs"] >= 4]
    ms = max(r["ms_per_bound_warm"] for r in (four or rows))
    out = {"ms_per_bound": ms, "ms_per_bound_target": 5.0, "rows": rows, "mystic": have_mystic}
    if have_mystic:
        out["max_abs_diff"] = max(max(abs(r["diff_upper"]), abs(r["diff_lower"])) for r in rows)
        out["speedup_vs_mystic"] = min(r["mystic_ms_per_bound"] / r["ms_per_bound_warm"] for r in rows)
        out["speedup_vs_mystic_cold"] = min(r["mystic_ms_per_bound"] / r["ms_per_bound_cold"] for r in rows)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in rows:
            print(f"{r['problem']:32s} k={r['inputs']}  U={r['upper_bound']:.5f} L={r['lower_bound']:.5f}  "
                  f"warm {r['ms_per_bound_warm']:.2f} ms/bound, cold {r['ms_per_bound_cold']:.1f} ms/bound", end="")
            if have_mystic:
                print(f"  | mystic U={r['mystic_upper']:.5f} L={r['mystic_lower']:.5f} "
                      f"{r['mystic_ms_per_bound']:.0f} ms/bound", end="")
            print()
        print(f"ms_per_bound (4 inputs, warm) = {ms:.2f} (target 5)")
        if have_mystic:
            print(f"speedup_vs_mystic = {out['speedup_vs_mystic']:.0f}x (cold: {out['speedup_vs_mystic_cold']:.0f}x), "
                  f"max_abs_diff = {out['max_abs_diff']:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
