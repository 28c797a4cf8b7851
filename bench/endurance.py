"""Benchmark (issue 17): one perpetual-flight certificate (3 days, hourly steps) timed, and compared in
the same run with the reference OUQ implementation ``mystic`` on the same problem.

Problems: the Section VII sphere at Brunel (51.5 N, 0.47 W) from 21 June, station keeping, 3 days in
hourly steps, reserve SoC 0.2, the ``flightsw endurance`` command's default uncertainty (clearness in
[0.3, 1] with mean 0.75; consumption factor in [0.9, 1.2]; eta +-10 %; battery energy -5 %/+0 %), and the
same with a second mean constraint (consumption factor mean 1.0: the branch-and-bound bracket).

Times are process CPU time (other load on the machine does not count), median over ``--repeats``:
``ms_certificate`` is one certificate on a sky not seen before (pvlib sun and clear sky included: the
start date moves by a year each repeat), ``ms_certificate_cached_sky`` the same on a memoized sky.
mystic is set up as in bench/ouq_vs_mystic.py (its examples5/ OUQ setup, one function shared), on
the problem with the bounds-only inputs pinned at their corner (the same U and L for this monotone
response; on the full problem its random starts see a flat zero, so U = 0 is also reported); the
value check is |U_ours - U_mystic| and |L_ours - L_mystic| <= 1e-3, and mystic's U (an admissible
measure, up to its 1e-5 mass tolerance) never above our rigorous upper end.

    .venv/bin/python bench/endurance.py [--json] [--repeats N] [--no-mystic] [--step 3600|600]

``--pipeline N``: instead, the live / replay cost of the endurance stage in the pipeline (issue 17): the
pipeline's CPU time per step over N samples at 10 Hz of the test stream (tests/test_pipeline.py: the
sphere cruising at 4 m/s in sun), ``[endurance]`` off and on (the config's defaults, one evaluation per
600 s), best of ``--repeats``, each on a new pipeline (so each pays its own sky: 1728 facets for the
sphere, 64 per step); and one evaluation on a computed sky.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightsw.endurance.certificate import Uncertainty, build_problem, certify  # noqa: E402
from flightsw.endurance.model import spec_from_vehicle  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402

TARGET_MS = 100.0
VALUE_TOL = 1e-3
#: mystic's measures are admissible up to its mass check (np.isclose(mass, 1): rtol 1e-5, weights
#: summing to 1 + 1e-5 are not renormalized), so its U may exceed a rigorous upper end by that much
MYSTIC_MASS_TOL = 1e-5


def _mystic_bound():
    spec = importlib.util.spec_from_file_location("ouq_vs_mystic", ROOT / "bench" / "ouq_vs_mystic.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.mystic_bound


def problems(step_s: float = 3600.0):
    v = load_vehicle("section7-sphere")
    out = []
    for label, wind, cons_mean in (("one mean (CLI defaults)", 1.97, None), ("two means", 2.0, 1.0)):
        s = spec_from_vehicle(v, lat_deg=51.5, lon_deg=-0.47, date=dt.date(2025, 6, 21), days=3, step_s=step_s,
                              airspeed_m_s=wind, reserve_soc=0.2)
        unc = {"clearness": Uncertainty(0.3, 1.0, 0.75), "consumption_factor": Uncertainty(0.9, 1.2, cons_mean),
               "eta": Uncertainty(0.9 * s.eta, 1.1 * s.eta), "battery_wh": Uncertainty(0.95 * s.battery_wh, s.battery_wh)}
        out.append((label, s, unc))
    return out


def reduced(problem, sense: int):
    """The problem with every bounds-only input pinned at its corner (worst for U, best for L): the
    same U and L for a monotone response (one Dirac at the corner is optimal), and what gives mystic's
    search a landscape that is not flat zero (on the full problem its random starts almost never fail)."""
    signs = problem.monotone_signs()
    consts = dict(problem.constants)
    keep = []
    for i in problem.inputs:
        if i.mean is None:
            consts[i.name] = i.upper if sense * signs[i.name] > 0 else i.lower
        else:
            keep.append(i)
    return dataclasses.replace(problem, inputs=tuple(keep), constants=consts)


def _cpu_ms(fn):
    t0 = time.process_time()
    r = fn()
    return (time.process_time() - t0) * 1e3, r


def pipeline_cost(n: int, repeats: int, as_json: bool) -> int:
    """Per-step pipeline CPU time with [endurance] off and on (see the module docstring)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_pipeline import PARAMS, VEHICLE, _samples

    from flightsw.adapters.config import load_settings
    from flightsw.endurance.live import LiveEndurance
    from flightsw.pipeline_factory import pipeline_from_settings
    from flightsw.records import Sample
    samples = _samples(n, dt_s=0.1)
    out: dict = {"samples": n, "log_s": n * 0.1, "vehicle": VEHICLE.name}
    for label, over in (("off", {"enabled": False}), ("on", {})):
        settings = load_settings().with_overrides(endurance=over)
        per = []
        for _ in range(repeats):
            p = pipeline_from_settings(settings, VEHICLE)
            p.note_params(PARAMS)
            t = time.process_time()
            steps = [p.step(x) for x in samples]
            per.append((time.process_time() - t) / n * 1e6)
        out[f"us_per_step_{label}"] = min(per)
        out[f"us_per_step_{label}_all"] = per
        if label == "on":
            out["evaluated_steps"] = sum(1 for x in steps if x.night_certificate_u == x.night_certificate_u)
    out["growth_pct"] = 100.0 * (out["us_per_step_on"] / out["us_per_step_off"] - 1.0)
    pipe = pipeline_from_settings(load_settings(), VEHICLE)
    le = LiveEndurance(VEHICLE, pipe.config.endurance)
    est = pipe.step(samples[0]).estimate
    t = time.process_time()
    le.evaluate_now(est, Sample(t_s=0.0), soc=0.8, speed_m_s=4.0)
    out["ms_sky_and_evaluation"] = (time.process_time() - t) * 1e3
    out["ms_evaluation_on_computed_sky"] = _cpu_ms(lambda: le.evaluate(est, Sample(t_s=0.0), soc=0.8, speed_m_s=4.0))[0]
    if as_json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{n} samples at 10 Hz ({out['log_s']:.0f} s of log), {VEHICLE.name}: pipeline "
              f"{out['us_per_step_off']:.1f} us/step with [endurance] off, {out['us_per_step_on']:.1f} on "
              f"({out['growth_pct']:+.1f} %); one sky + evaluation {out['ms_sky_and_evaluation']:.0f} ms, "
              f"an evaluation on a computed sky {out['ms_evaluation_on_computed_sky']:.2f} ms")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-mystic", action="store_true", help="time flightsw only")
    ap.add_argument("--npop", type=int, default=40)
    ap.add_argument("--maxiter", type=int, default=600)
    ap.add_argument("--step", type=float, default=3600.0,
                    help="time step [s] (default 3600, the issue's hourly; 600 is what certifies, see certificate.py)")
    ap.add_argument("--pipeline", type=int, default=0, metavar="N",
                    help="time the pipeline's endurance stage over N samples instead (see the docstring)")
    args = ap.parse_args(argv)
    if args.pipeline:
        return pipeline_cost(args.pipeline, args.repeats, args.json)
    mystic_bound = None
    if not args.no_mystic:
        try:
            import mystic  # noqa: F401
            mystic_bound = _mystic_bound()
        except ImportError:
            pass
    rows = []
    for label, spec, unc in problems(args.step):
        certify(spec.replace(date=dt.date(2024, 1, 1)), unc)      # imports and first-call costs, not timed
        fresh, cached = [], []
        for i in range(args.repeats):
            s_i = spec.replace(date=dt.date(2026 + i, 6, 21))      # a sky not seen before
            fresh.append(_cpu_ms(lambda: certify(s_i, unc))[0])
        cert = certify(spec, unc)
        for _ in range(args.repeats):
            ms, cert = _cpu_ms(lambda: certify(spec, unc))
            cached.append(ms)
        r = cert.result
        row = {"problem": label, "airspeed_m_s": spec.airspeed_m_s, "steps": spec.n_steps,
               "mean_constrained_inputs": sum(u.mean is not None for u in unc.values()),
               "upper_bound": r.upper_bound, "upper_bound_max": r.upper_bound_max,
               "lower_bound": r.lower_bound, "lower_bound_min": r.lower_bound_min, "bracket_width": r.tolerance,
               "ms_certificate": statistics.median(fresh), "ms_certificate_cached_sky": statistics.median(cached),
               "evaluations": r.evaluations}
        if mystic_bound is not None:
            p = build_problem(spec, unc)
            kw = dict(npop=args.npop, maxiter=args.maxiter, seed=1)
            ms_u, (mu, eu) = _cpu_ms(lambda: mystic_bound(reduced(p, +1), +1, **kw))
            ms_l, (ml, el) = _cpu_ms(lambda: mystic_bound(reduced(p, -1), -1, **kw))
            ms_f, (mf, ef) = _cpu_ms(lambda: mystic_bound(p, +1, **kw))
            row.update(mystic_upper=mu, mystic_lower=ml, mystic_ms_certificate=ms_u + ms_l,
                       mystic_evaluations=eu + el, diff_upper=r.upper_bound - mu, diff_lower=r.lower_bound - ml,
                       mystic_within_rigorous=bool(mu <= r.upper_bound_max + MYSTIC_MASS_TOL),
                       speedup_vs_mystic=(ms_u + ms_l) / row["ms_certificate"],
                       mystic_upper_full_problem=mf, mystic_ms_upper_full_problem=ms_f)
        rows.append(row)
    head = rows[0]
    out = {"ms_certificate": head["ms_certificate"], "ms_certificate_target": TARGET_MS,
           "meets_target": head["ms_certificate"] <= TARGET_MS, "rows": rows, "mystic": mystic_bound is not None}
    if mystic_bound is not None:
        out["max_abs_diff"] = max(max(abs(x["diff_upper"]), abs(x["diff_lower"])) for x in rows)
        out["values_agree_to_1e-3"] = out["max_abs_diff"] <= VALUE_TOL
        out["speedup_vs_mystic"] = min(x["speedup_vs_mystic"] for x in rows)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    for x in rows:
        print(f"{x['problem']:24s} v={x['airspeed_m_s']:g} m/s, {x['steps']} steps: U={x['upper_bound']:.5f} "
              f"(rigorous <= {x['upper_bound_max']:.5f}) L={x['lower_bound']:.5f}  width {x['bracket_width']:.1e}  "
              f"{x['ms_certificate']:.1f} ms/certificate ({x['ms_certificate_cached_sky']:.1f} ms on a cached sky)", end="")
        if mystic_bound is not None:
            print(f"  | mystic U={x['mystic_upper']:.5f} L={x['mystic_lower']:.5f} {x['mystic_ms_certificate']:.0f} ms "
                  f"({x['mystic_evaluations']} evaluations), {x['speedup_vs_mystic']:.0f}x; on the full problem "
                  f"U={x['mystic_upper_full_problem']:.5f}", end="")
        print()
    print(f"ms_certificate = {out['ms_certificate']:.1f} (target {TARGET_MS:g}: {'met' if out['meets_target'] else 'NOT met'})")
    if mystic_bound is not None:
        print(f"max |ours - mystic| = {out['max_abs_diff']:.2e} ({'within' if out['values_agree_to_1e-3'] else 'NOT within'} "
              f"1e-3); speedup_vs_mystic = {out['speedup_vs_mystic']:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
