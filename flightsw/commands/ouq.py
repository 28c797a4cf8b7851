"""``flightsw ouq PROBLEM.toml [--json]``: OUQ bounds on P[P_non > threshold] for a problem file."""
from __future__ import annotations

import argparse
import json
import sys

from flightsw.telemetry.conventions import json_safe

HELP = "OUQ bounds U, L on P[P_non > 1], extremal scenario and certified speed for a problem file (Section V)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("problem", help="problem file (.toml or .json)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--epsilon", type=float, default=None,
                        help="admissible failure probability for the certified speed (default: the file's, else 0)")
    parser.add_argument("--no-inverse", action="store_true", help="skip the certified-speed search")


def run(args: argparse.Namespace) -> int:
    from flightsw.ouq.bounds import inverse_solve, solve
    from flightsw.ouq.problems import ProblemError, load_problem

    try:
        problem = load_problem(args.problem)
    except ProblemError as exc:
        print(f"flightsw ouq: error: {exc}", file=sys.stderr)
        return 2
    eps = problem.epsilon if args.epsilon is None else args.epsilon
    if not 0.0 <= eps <= 1.0:
        print(f"flightsw ouq: error: --epsilon: must be in [0, 1], got {eps!r}", file=sys.stderr)
        return 2
    result = solve(problem)
    inv = None
    if problem.inverse is not None and not args.no_inverse:
        inv = inverse_solve(problem, epsilon=eps, spec=problem.inverse, warm_start=result.upper_scenario)
    out = result.to_dict()
    out["problem"] = {"name": problem.name or args.problem, "response": problem.response.name,
                      "inputs": {i.name: {"bounds": [i.lower, i.upper], "mean": i.mean, "relation": i.relation}
                                 for i in problem.inputs}, "constants": dict(problem.constants)}
    out["epsilon"] = eps
    out["certified_speed_m_s"] = inv.value if (inv and problem.inverse.variable == "v_m_s") else None
    out["inverse"] = inv.to_dict() if inv else None
    if args.json:
        print(json.dumps(json_safe(out), indent=2))
        return 0
    print(f"problem: {out['problem']['name']}  (response {problem.response.name}, threshold {problem.threshold:g})")
    print(f"U(A) = sup P[P_non > {problem.threshold:g}] = {result.upper_bound:.6f}"
          f"   {'certified' if result.certified_upper else f'numerical, rigorous <= {result.upper_bound_max:.6f}'}")
    print(f"L(A) = inf P[P_non > {problem.threshold:g}] = {result.lower_bound:.6f}"
          f"   {'certified' if result.certified_lower else f'numerical, rigorous >= {result.lower_bound_min:.6f}'}")
    print("extremal scenario (U):")
    sc = result.upper_scenario
    for name in sc.points:
        pts = ", ".join(f"{x:.6g} (w {w:.4f})" for x, w in zip(sc.points[name], sc.weights[name]))
        print(f"  {name}: {pts}")
    where = ", ".join(f"{k} = {v:.6g}" for k, v in result.pnon_sup_at.items())
    print(f"epsilon = 0: sup P_non over the box = {result.pnon_sup:.6g} at {where}"
          f"{'' if result.pnon_sup_certified else ' (numerical)'}")
    if inv is not None:
        label = "certified speed" if problem.inverse.variable == "v_m_s" else f"certified {inv.variable}"
        if inv.value is None:
            print(f"{label}: none in [{inv.bracket[0]:g}, {inv.bracket[1]:g}] ({inv.note})")
        else:
            unit = " m/s" if inv.variable == "v_m_s" else ""
            print(f"{label} (U <= {eps:g}): {inv.value:.4f}{unit}  "
                  f"{'(rigorous)' if inv.certified else '(numerical)'}  {inv.note}")
    for n in result.notes:
        print(f"note: {n}")
    return 0
