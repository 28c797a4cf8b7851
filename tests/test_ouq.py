"""OUQ bounds (Section V, Eq. 21-23): closed forms, brute force, monotonicity, inverse, files, CLI."""
from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightsw.ouq import (Input, OUQProblem, ProblemError, RESPONSES, certified_speed_m_s, inverse_solve,
                          load_problem, lower_bound, pnon_sup, problem_from_dict, response_from_callable,
                          solve, upper_bound)

ROOT = Path(__file__).resolve().parents[1]

SECTION7 = {
    "response": "steady_flight", "threshold": 1.0,
    "constants": {"rho_kg_m3": 1.2, "cd": 1.0, "area_m2": 4.909, "mass_kg": 11.3, "accel_m_s2": 0.0,
                  "avionics_w": 20.0, "pv_area_m2": 4.909, "v_m_s": 5.0},
    "inputs": {"eta": {"bounds": [0.05, 0.15], "mean": 0.10},
               "irradiance_w_m2": {"bounds": [600.0, 1000.0], "mean": 850.0}},
}


def brute_force(p: OUQProblem, supports: dict[str, np.ndarray], sense: int) -> float:
    """Exhaustive search over two-point measures (l <= m <= h) drawn from the given support sets."""
    per = []
    for inp in p.inputs:
        a, b, m = inp.lower, inp.upper, inp.mean
        s = np.unique(np.concatenate([supports[inp.name], [a, b, m]]))
        s = s[(s >= a) & (s <= b)]
        lo, hi = np.meshgrid(s[s <= m], s[s >= m], indexing="ij")
        lo, hi = lo.ravel(), hi.ravel()
        w = np.where(hi > lo, (m - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0)
        per.append((lo, hi, w))
    idx = [g.ravel() for g in np.meshgrid(*[np.arange(len(x[0])) for x in per], indexing="ij")]
    t, tol = p.threshold, 1e-9 * max(1.0, abs(p.threshold))
    total = np.zeros(idx[0].size)
    for corner in itertools.product([0, 1], repeat=len(per)):
        kw, wt = {}, np.ones(idx[0].size)
        for j, (inp, (lo, hi, w)) in enumerate(zip(p.inputs, per)):
            kw[inp.name] = (hi if corner[j] else lo)[idx[j]]
            wt = wt * (w if corner[j] else 1 - w)[idx[j]]
        y = p.evaluate(**kw)
        total += wt * ((y >= t - tol) if sense > 0 else (y > t + tol))
    return float(total.max() if sense > 0 else total.min())


def rescore(p: OUQProblem, scen, sense: int) -> float:
    """Failure probability of a reported scenario, recomputed independently of the solver."""
    names = list(scen.points)
    t, tol = p.threshold, 1e-9 * max(1.0, abs(p.threshold))
    total = 0.0
    for combo in itertools.product(*[range(len(scen.points[n])) for n in names]):
        vals = {n: scen.points[n][i] for n, i in zip(names, combo)}
        w = math.prod(scen.weights[n][i] for n, i in zip(names, combo))
        y = float(p.evaluate(**vals))
        total += w * ((y >= t - tol) if sense > 0 else (y > t + tol))
    return total


# --- closed forms, one input -------------------------------------------------------

@pytest.mark.parametrize("t", [0.06, 0.08, 0.095])
def test_one_input_closed_form_sup_p_eta_below(t):
    # P_non = t / eta > 1  <=>  eta < t: sup P[eta < t] = (b - m) / (b - t) for a <= t < m
    a, b, m = 0.05, 0.15, 0.10
    resp = response_from_callable(lambda eta: t / np.asarray(eta), name="t_over_eta", monotone={"eta": -1})
    p = OUQProblem(inputs=(Input("eta", a, b, m),), response=resp, threshold=1.0)
    r = solve(p)
    assert r.upper_bound == pytest.approx((b - m) / (b - t), abs=1e-8)
    assert r.certified_upper and r.certified_lower
    assert r.lower_bound == 0.0
    assert rescore(p, r.upper_scenario, +1) == pytest.approx(r.upper_bound, abs=1e-9)
    # the sup is reached with mass at the threshold and at b
    assert sorted(r.upper_scenario.points["eta"]) == pytest.approx([t, b], abs=1e-9)


def test_one_input_markov_form_and_mean_inequality():
    # P_non = x / t > 1 <=> x > t with E[x] = m < t: sup P[x > t] = (m - a) / (t - a)
    a, b, m, t = 0.0, 10.0, 2.0, 5.0
    resp = response_from_callable(lambda x: np.asarray(x) / t, monotone={"x": 1})
    p = OUQProblem(inputs=(Input("x", a, b, m),), response=resp)
    assert upper_bound(p).value == pytest.approx((m - a) / (t - a), abs=1e-9)
    # E[x] <= m gives the same sup; E[x] >= m lets all mass sit above t
    assert upper_bound(OUQProblem(inputs=(Input("x", a, b, m, "<="),), response=resp)).value == \
        pytest.approx((m - a) / (t - a), abs=1e-9)
    assert upper_bound(OUQProblem(inputs=(Input("x", a, b, m, ">="),), response=resp)).value == 1.0
    # inf with the mean above t: all mass can stay at or below t only with probability mass on b
    p2 = OUQProblem(inputs=(Input("x", a, b, 7.0),), response=resp)
    assert lower_bound(p2).value == pytest.approx((7.0 - t) / (b - t), abs=1e-9)


def test_section7_problem_matches_one_input_closed_form_when_irradiance_fixed():
    d = json.loads(json.dumps(SECTION7))
    d["inputs"]["irradiance_w_m2"] = {"bounds": [850.0, 850.0]}
    p = problem_from_dict(d)
    pc = 0.5 * 1.2 * 1.0 * 4.909 * 5.0**3 + 20.0
    t = pc / (850.0 * 4.909)               # eta threshold
    r = solve(p)
    assert r.upper_bound == pytest.approx((0.15 - 0.10) / (0.15 - t), abs=1e-9)
    assert r.certified


# --- brute force, two and three inputs -----------------------------------------------

def _step(x1, x2, x3=0.0):
    return np.floor(4 * np.asarray(x1)) / 4 + 0.7 * np.floor(4 * np.asarray(x2)) / 4 \
        + 0.4 * np.floor(4 * np.asarray(x3)) / 4


@pytest.mark.parametrize("seed", range(6))
def test_brute_force_step_response_two_and_three_inputs_exact(seed):
    # a staircase response: the extremal supports are jump points, ends or means, so an exhaustive
    # search over those (plus the points just left of each jump) is the exact answer
    rng = np.random.default_rng(seed)
    k = 2 if seed < 3 else 3
    inputs = tuple(Input(f"x{j + 1}", 0.0, 1.0, float(rng.choice(np.arange(1, 8) / 8))) for j in range(k))
    resp = response_from_callable(_step, monotone={"x1": 1, "x2": 1, "x3": 1}, name="staircase")
    p = OUQProblem(inputs=inputs, response=resp, constants={} if k == 3 else {"x3": 0.0},
                   threshold=float(rng.uniform(0.4, 1.4)))
    jumps = np.concatenate([np.arange(5) / 4, np.arange(1, 5) / 4 - 1e-9])
    sup = {i.name: jumps for i in inputs}
    r = solve(p)
    assert r.upper_bound == pytest.approx(brute_force(p, sup, +1), abs=1e-7)
    assert r.lower_bound == pytest.approx(brute_force(p, sup, -1), abs=1e-7)
    assert rescore(p, r.upper_scenario, +1) == pytest.approx(r.upper_bound, abs=1e-9)
    assert rescore(p, r.lower_scenario, -1) == pytest.approx(r.lower_bound, abs=1e-9)


@pytest.mark.parametrize("v", [4.0, 5.0, 6.0])
def test_brute_force_steady_flight_two_inputs_fine_grid(v):
    d = json.loads(json.dumps(SECTION7))
    d["constants"]["v_m_s"] = v
    p = problem_from_dict(d)
    r = solve(p)
    coarse = {"eta": np.linspace(0.05, 0.15, 21), "irradiance_w_m2": np.linspace(600.0, 1000.0, 21)}
    fine = {"eta": np.linspace(0.05, 0.15, 61), "irradiance_w_m2": np.linspace(600.0, 1000.0, 61)}
    bu_c, bu_f = brute_force(p, coarse, +1), brute_force(p, fine, +1)
    bl_f = brute_force(p, fine, -1)
    # the optimizer places points exactly on the threshold, so it is never worse than a grid,
    # and refining the grid closes the gap toward it
    assert bu_f - 1e-9 <= r.upper_bound <= bu_f + 0.03
    assert r.upper_bound - bu_f <= r.upper_bound - bu_c + 1e-12
    assert bl_f - 0.03 <= r.lower_bound <= bl_f + 1e-9
    assert rescore(p, r.upper_scenario, +1) == pytest.approx(r.upper_bound, abs=1e-9)


def test_brute_force_steady_flight_three_inputs():
    d = json.loads(json.dumps(SECTION7))
    del d["constants"]["cd"]
    d["inputs"]["cd"] = {"bounds": [0.5, 1.0], "mean": 0.8}
    d["constants"]["v_m_s"] = 4.5
    p = problem_from_dict(d)
    r = solve(p)
    grids = {"eta": np.linspace(0.05, 0.15, 9), "irradiance_w_m2": np.linspace(600.0, 1000.0, 9),
             "cd": np.linspace(0.5, 1.0, 9)}
    bu = brute_force(p, grids, +1)
    assert bu - 1e-9 <= r.upper_bound <= bu + 0.06
    assert rescore(p, r.upper_scenario, +1) == pytest.approx(r.upper_bound, abs=1e-9)


def test_non_monotone_response_uses_grid_and_matches_brute_force():
    # P_non = 4 x (1 - x) + y / 2: not monotone in x; fails in a middle band of x
    resp = response_from_callable(lambda x, y: 4 * np.asarray(x) * (1 - np.asarray(x)) + 0.5 * np.asarray(y))
    p = OUQProblem(inputs=(Input("x", 0.0, 1.0, 0.2), Input("y", 0.0, 1.0, 0.3)), response=resp, threshold=1.0)
    assert p.monotone_signs()["x"] == 0
    r = solve(p)
    bu_c = brute_force(p, {"x": np.linspace(0, 1, 21), "y": np.linspace(0, 1, 21)}, +1)
    bu_f = brute_force(p, {"x": np.linspace(0, 1, 81), "y": np.linspace(0, 1, 81)}, +1)
    assert bu_c - 1e-9 <= bu_f - 1e-9 <= r.upper_bound <= bu_f + 0.05
    assert rescore(p, r.upper_scenario, +1) == pytest.approx(r.upper_bound, abs=1e-9)
    assert not r.certified_upper


# --- monotonicity -------------------------------------------------------------------

def test_more_pv_efficiency_never_raises_upper_bound():
    prev = None
    for m in np.linspace(0.06, 0.14, 9):
        d = json.loads(json.dumps(SECTION7))
        d["inputs"]["eta"]["mean"] = float(m)
        u = solve(problem_from_dict(d)).upper_bound
        if prev is not None:
            assert u <= prev + 1e-9
        prev = u
    # shifting the whole efficiency interval up never raises U either
    prev = None
    for shift in (0.0, 0.01, 0.02, 0.05):
        d = json.loads(json.dumps(SECTION7))
        d["inputs"]["eta"] = {"bounds": [0.05 + shift, 0.15 + shift], "mean": 0.10 + shift}
        u = solve(problem_from_dict(d)).upper_bound
        if prev is not None:
            assert u <= prev + 1e-9
        prev = u


def test_bounds_ordered_and_speed_monotone():
    prev = 0.0
    for v in (2.0, 3.0, 3.6, 4.0, 5.0, 7.0):
        d = json.loads(json.dumps(SECTION7))
        d["constants"]["v_m_s"] = v
        r = solve(problem_from_dict(d))
        assert 0.0 <= r.lower_bound <= r.upper_bound <= 1.0
        assert r.upper_bound >= prev - 1e-9
        prev = r.upper_bound


# --- epsilon = 0 and the inverse question ---------------------------------------------

def test_epsilon_zero_case_sup_over_box_and_certified_speed():
    p = problem_from_dict(SECTION7)
    sup, at, cert = pnon_sup(p)
    pc = 0.5 * 1.2 * 1.0 * 4.909 * 125.0 + 20.0
    assert cert and at == {"eta": 0.05, "irradiance_w_m2": 600.0}
    assert sup == pytest.approx(pc / (0.05 * 600.0 * 4.909))
    # epsilon = 0: the certified speed is where P_non = 1 at the worst corner (P_g = eta_min G_min A)
    inv = certified_speed_m_s(p, epsilon=0.0, tol=1e-4)
    pg = 0.05 * 600.0 * 4.909
    v0 = ((pg - 20.0) / (0.5 * 1.2 * 4.909)) ** (1 / 3)
    assert inv.value == pytest.approx(v0, abs=2e-4)
    assert inv.certified
    assert upper_bound(p.with_constant("v_m_s", v0 - 1e-3)).value == 0.0
    assert upper_bound(p.with_constant("v_m_s", v0 + 1e-3)).value > 0.0


def test_inverse_speed_epsilon_and_smallest_efficiency():
    p = problem_from_dict(SECTION7)
    v0 = certified_speed_m_s(p, epsilon=0.0).value
    v2 = certified_speed_m_s(p, epsilon=0.2).value
    v5 = certified_speed_m_s(p, epsilon=0.5).value
    assert v0 <= v2 <= v5
    assert upper_bound(p.with_constant("v_m_s", v5)).value <= 0.5
    assert upper_bound(p.with_constant("v_m_s", v5 + 0.01)).value > 0.5
    # smallest mean efficiency with U <= 0.1 at 5 m/s
    from flightsw.ouq import InverseSpec
    inv = inverse_solve(p, epsilon=0.1, spec=InverseSpec("eta", "min", (0.05, 0.15), 1e-5))
    assert inv.value is not None
    p_lo = p.with_input(Input("eta", 0.05, 0.15, inv.value - 1e-4))
    p_hi = p.with_input(Input("eta", 0.05, 0.15, inv.value))
    assert upper_bound(p_hi).value <= 0.1 < upper_bound(p_lo).value


def test_warm_start_reproduces_cold_answer():
    p = problem_from_dict(SECTION7)
    cold = upper_bound(p)
    warm = upper_bound(p, warm_start=cold.scenario)
    assert warm.value == pytest.approx(cold.value, abs=1e-12)


# --- files and errors -----------------------------------------------------------------

def test_problem_file_errors_name_the_key(tmp_path):
    def bad(mut, key):
        d = json.loads(json.dumps(SECTION7))
        mut(d)
        path = tmp_path / "p.json"
        path.write_text(json.dumps(d))
        with pytest.raises(ProblemError, match=key):
            load_problem(path)

    bad(lambda d: d["inputs"]["eta"].update(bounds=[0.2, 0.1]), r"inputs\.eta\.bounds")
    bad(lambda d: d["inputs"]["eta"].update(mean=0.5), r"inputs\.eta\.mean")
    bad(lambda d: d["inputs"]["eta"].update(mena=0.1), r"inputs\.eta\.mena")
    bad(lambda d: d["constants"].pop("v_m_s"), r"constants\.v_m_s")
    bad(lambda d: d["constants"].update(speed=1.0), r"constants\.speed")
    bad(lambda d: d.update(response="warp_drive"), r"response")
    bad(lambda d: d.update(threshold="one"), r"threshold")
    bad(lambda d: d["constants"].update(cd="x"), r"constants\.cd")
    bad(lambda d: d.update(extra=1), r"extra")
    path = tmp_path / "broken.toml"
    path.write_text("response = ")
    with pytest.raises(ProblemError, match="broken.toml"):
        load_problem(path)


def test_problem_file_lists_every_problem_with_its_key_path(tmp_path):
    """Three errors in three tables and an unknown key: one ProblemError lists all four (issue 13)."""
    path = tmp_path / "three.toml"
    path.write_text('response = "steady_flight"\nepsilon = 2.0\nspeed = 3\n'
                    '[constants]\nrho_kg_m3 = "thick"\n'
                    '[inputs.eta]\nbounds = [0.05, 0.15]\nmean = 0.5\n'
                    '[inverse]\ntol = 0.0\n')
    with pytest.raises(ProblemError) as ei:
        load_problem(path)
    keys = [k for k, _ in ei.value.problems]
    assert sorted(keys) == ["constants.rho_kg_m3", "epsilon", "inputs.eta.mean", "inverse.tol", "speed"], str(ei.value)
    lines = str(ei.value).splitlines()
    assert len(lines) == 5 and all(ln.startswith(f"{path}: ") for ln in lines), lines
    assert f"{path}: speed: unknown key (known: response, threshold, epsilon," in str(ei.value)
    # the problem as a whole (response arguments, inputs) is checked in one pass too
    doc = {**SECTION7, "constants": {k: v for k, v in SECTION7["constants"].items() if k != "cd"} | {"spin": 1.0},
           "inputs": {**SECTION7["inputs"], "eta": {"bounds": [0.2, 0.1]}}}
    with pytest.raises(ProblemError) as ei:
        problem_from_dict(doc)
    assert [k for k, _ in ei.value.problems] == ["inputs.eta.bounds"], str(ei.value)
    doc["inputs"] = SECTION7["inputs"]
    with pytest.raises(ProblemError) as ei:
        problem_from_dict(doc)
    assert [k for k, _ in ei.value.problems] == ["constants.spin", "constants.cd"], str(ei.value)


def test_toml_and_python_api_agree(tmp_path):
    path = ROOT / "examples" / "ouq" / "section7_sphere_steady.toml"
    from_file = solve(load_problem(path))
    api = OUQProblem(inputs=(Input("eta", 0.05, 0.15, 0.10), Input("irradiance_w_m2", 600.0, 1000.0, 850.0)),
                     response=RESPONSES["steady_flight"], constants=SECTION7["constants"])
    assert solve(api).upper_bound == pytest.approx(from_file.upper_bound, abs=1e-12)


def test_examples_load():
    files = sorted((ROOT / "examples" / "ouq").glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        load_problem(f)


def test_cli_json(tmp_path):
    path = tmp_path / "problem.toml"
    path.write_text((ROOT / "examples" / "ouq" / "section7_sphere_steady.toml").read_text())
    out = subprocess.run([sys.executable, "-m", "flightsw", "ouq", str(path), "--json"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    direct = solve(load_problem(path))
    assert data["upper_bound"] == pytest.approx(direct.upper_bound, abs=1e-12)
    assert data["lower_bound"] == pytest.approx(direct.lower_bound, abs=1e-12)
    for key in ("extremal_scenario", "certified", "certified_speed_m_s", "pnon_sup"):
        assert key in data
    assert data["certified_speed_m_s"] > 0
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text().replace("mean = 0.10", "mean = 0.90"))
    out = subprocess.run([sys.executable, "-m", "flightsw", "ouq", str(bad)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "inputs.eta.mean" in out.stderr


def _sup_two_point_grid(a1, m1, b1, a2, m2, b2, c, n=81):
    """sup of P[X - Y >= c] over two-point measures on an n x n x n x n grid (a lower bound of U)."""
    x1, x2 = np.meshgrid(np.linspace(a1, m1, n), np.linspace(m1, b1, n), indexing="ij")
    with np.errstate(divide="ignore", invalid="ignore"):
        px2 = np.where(x2 > x1, (m1 - x1) / (x2 - x1), 1.0)      # mass at x2 (mean m1)
    best = 0.0
    for y1 in np.linspace(a2, m2, n):
        for y2 in np.linspace(m2, b2, n):
            qy1 = (y2 - m2) / (y2 - y1) if y2 > y1 else 1.0     # mass at y1 (mean m2)
            p = ((1 - px2) * qy1 * (x1 - y1 >= c) + (1 - px2) * (1 - qy1) * (x1 - y2 >= c)
                 + px2 * qy1 * (x2 - y1 >= c) + px2 * (1 - qy1) * (x2 - y2 >= c))
            best = max(best, float(p.max()))
    return best


def test_fast_path_pattern_where_two_cells_bind_decides_u():
    """Issue 13: the closed form's pattern 5 (all cells but (x1, y2) fail, both x - y = c binding)
    is the one that decides U here: patterns 1-4 reach 0.273 at most, the grid search over
    two-point measures (independent of the closed form) finds 0.381; deleting pattern 5 from
    flightsw.ouq.fast fails this test."""
    from flightsw.ouq.fast import sup_p_diff_ge
    args = (0.0, 0.6, 6.0, 0.0, 4.7, 5.3, -2.5)
    u = sup_p_diff_ge(*args)
    grid = _sup_two_point_grid(*args)
    assert grid - 1e-12 <= u <= grid + 0.01, (u, grid)
    assert u > 0.35   # above what the single-cell patterns give (0.2727)
