"""Issue 17: the branch-and-bound bracket on U and L with several mean-constrained inputs
(flightsw/endurance/bracket.py), checked against closed forms and brute force it did not compute."""
from __future__ import annotations

import datetime as dt
import itertools

import numpy as np
import pytest

from flightsw.endurance.bracket import lower_bracket, upper_bracket
from flightsw.ouq.problems import Input, OUQProblem
from flightsw.ouq.responses import Response

WIDTH = 1e-3


def _toy(kind: str, inputs, thresholds):
    """P_non = max_i x_i / t_i ("any": fails when one input reaches its threshold) or min_i ("all"),
    times a bounds-only factor z in [0.5, 1] (worst corner z = 1); failure P_non >= 1."""
    names = [i.name for i in inputs]

    def f(**kw):
        r = np.stack(np.broadcast_arrays(*[np.asarray(kw[n], float) / t for n, t in zip(names, thresholds)]))
        return np.asarray(kw["z"], float) * (r.max(axis=0) if kind == "any" else r.min(axis=0))
    resp = Response(f"toy_{kind}", f, tuple(names) + ("z",), {}, {n: 1 for n in names + ["z"]})
    return OUQProblem(tuple(inputs) + (Input("z", 0.5, 1.0),), resp, {}, threshold=1.0)


def _scenario_probability(problem, scen, target_fails=True):
    """The failure probability of a product of Dirac mixtures by enumerating every support combination;
    U's failure set is the closure {P_non >= t} up to flightsw.ouq's relative 1e-11 (a supremum's
    scenario puts points on the threshold), L's the open set {P_non > t}."""
    names = list(scen.points)
    combos = list(itertools.product(*[range(len(scen.points[n])) for n in names]))
    x = {n: np.array([scen.points[n][c[i]] for c in combos]) for i, n in enumerate(names)}
    w = np.array([np.prod([scen.weights[n][c[i]] for i, n in enumerate(names)]) for c in combos])
    y = problem.evaluate(**x)
    t = problem.threshold
    fails = y >= t - 1e-11 * max(1.0, abs(t)) if target_fails else y > t
    for n in names:       # the scenario is admissible: weights sum to 1, the mean is met, inside bounds
        inp = problem.input(n)
        assert sum(scen.weights[n]) == pytest.approx(1.0, abs=1e-12)
        assert all(inp.lower - 1e-12 <= p <= inp.upper + 1e-12 for p in scen.points[n])
        if inp.mean is not None:
            assert scen.mean(n) == pytest.approx(inp.mean, abs=1e-9)
    return float(np.dot(w, fails))


@pytest.mark.parametrize("k", [2, 3])
def test_closed_form_u_with_two_and_three_mean_constrained_inputs(k):
    a = [0.0, 0.2, 1.0][:k]
    b = [2.0, 3.0, 4.0][:k]
    m = [0.5, 0.9, 1.8][:k]
    t = [1.4, 2.0, 3.1][:k]
    inputs = [Input(f"x{i}", a[i], b[i], m[i]) for i in range(k)]
    # sup P[X >= t] with E X = m < t on [a, b] is (m - a) / (t - a) (Markov's bound, attained)
    q = [(m[i] - a[i]) / (t[i] - a[i]) for i in range(k)]
    for kind, exact in (("any", 1 - np.prod([1 - qi for qi in q])), ("all", np.prod(q))):
        p = _toy(kind, inputs, t)
        br = upper_bracket(p, width=WIDTH)
        assert br.converged and br.width <= WIDTH
        assert br.lower - 1e-9 <= exact <= br.upper + 1e-9, (kind, br, exact)
        assert _scenario_probability(p, br.scenario) >= br.lower - 1e-12      # the lower end is attained


def test_closed_form_l_with_three_mean_constrained_inputs():
    a, b, m, t = [0.0, 0.5, 1.0], [2.0, 3.0, 4.0], [1.5, 2.2, 3.0], [1.0, 1.5, 2.5]
    inputs = [Input(f"x{i}", a[i], b[i], m[i]) for i in range(3)]
    p = _toy("all", inputs, t)
    # inf P[X > t] with E X = m > t: mass at t (not failing) and b, (m - t) / (b - t); the z factor
    # sits at its best corner 0.5 for L, where nothing fails: L = 0 ... so pin z to 1 for this check
    p = p.with_input(Input("z", 1.0, 1.0))
    exact = np.prod([(m[i] - t[i]) / (b[i] - t[i]) for i in range(3)])
    br = lower_bracket(p, width=WIDTH)
    assert br.converged and br.width <= WIDTH
    assert br.lower - 1e-9 <= exact <= br.upper + 1e-9
    assert _scenario_probability(p, br.scenario, target_fails=False) <= br.upper + 1e-12   # attained


# --- the endurance response ---------------------------------------------------------------------

pvlib = pytest.importorskip("pvlib")

from flightsw.endurance.certificate import Uncertainty, build_problem, certify  # noqa: E402
from flightsw.endurance.model import spec_from_vehicle  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402


def _spec(wind):
    return spec_from_vehicle(load_vehicle("section7-sphere"), lat_deg=51.5, lon_deg=-0.47, date=dt.date(2025, 6, 21),
                             days=3, step_s=3600, airspeed_m_s=wind, initial_soc=0.8, reserve_soc=0.2)


UNC2 = {"clearness": Uncertainty(0.3, 1.0, 0.75), "consumption_factor": Uncertainty(0.9, 1.2, 1.0),
        "eta": Uncertainty(0.09, 0.11), "battery_wh": Uncertainty(420.0, 444.0)}
UNC3 = dict(UNC2, eta=Uncertainty(0.08, 0.11, 0.10))


@pytest.mark.parametrize("wind", [2.0, 2.1])
def test_endurance_bracket_against_brute_force_over_two_point_measures(wind):
    p = build_problem(_spec(wind), UNC2)
    br = upper_bracket(p, width=WIDTH)
    assert br.converged and br.width <= WIDTH and 0.05 < br.lower < 0.95     # not a trivial 0 or 1
    assert _scenario_probability(p, br.scenario) >= br.lower - 1e-12
    # brute force: support points on a grid either side of each mean, every pair of pairs
    n = 41
    grids = {}
    for name in ("clearness", "consumption_factor"):
        u = UNC2[name]
        grids[name] = (np.linspace(u.lower, u.mean, n), np.linspace(u.mean, u.upper, n))
    pts = {k: np.concatenate(v) for k, v in grids.items()}
    X, Y = np.meshgrid(pts["clearness"], pts["consumption_factor"], indexing="ij")
    y = p.evaluate(clearness=X.ravel(), consumption_factor=Y.ravel(), eta=np.full(X.size, 0.09),
                   battery_wh=np.full(X.size, 420.0)).reshape(X.shape)
    F = (y >= -1e-11).astype(float)          # failure: reserve - min SoC >= 0 (the closure)

    def w_low(name):
        lo, hi = grids[name]
        m = UNC2[name].mean
        L, H = np.meshgrid(lo, hi, indexing="ij")
        return np.where(H > L, (H - m) / np.where(H > L, H - L, 1.0), 1.0)   # weight on the low point
    w1, w2 = w_low("clearness"), w_low("consumption_factor")          # (n, n): [low index, high index]
    FLL, FLH, FHL, FHH = F[:n, :n], F[:n, n:], F[n:, :n], F[n:, n:]
    # P[l1, h1, l2, h2] = sum over the four support combinations
    P = (w1[:, :, None, None] * w2[None, None] * FLL[:, None, :, None]
         + w1[:, :, None, None] * (1 - w2[None, None]) * FLH[:, None, None, :]
         + (1 - w1[:, :, None, None]) * w2[None, None] * FHL[None, :, :, None]
         + (1 - w1[:, :, None, None]) * (1 - w2[None, None]) * FHH[None, :, None, :])
    brute = float(P.max())
    assert brute <= br.upper + 1e-9                  # no admissible measure beats the rigorous end
    assert brute >= br.lower - 0.02                  # and the grid gets close to the attained one


def test_endurance_bracket_three_mean_constrained_inputs_and_certificate_wiring():
    s = _spec(2.05)
    p = build_problem(s, UNC3)
    br = upper_bracket(p, width=WIDTH)
    assert br.converged and br.width <= WIDTH and 0.05 < br.lower < 0.95
    assert _scenario_probability(p, br.scenario) >= br.lower - 1e-12
    # random admissible product measures (two points for every mean-constrained input) never beat it
    rng = np.random.default_rng(1)
    for _ in range(150):
        pts, wts = {}, {}
        for k, u in UNC3.items():
            if u.mean is None:
                pts[k], wts[k] = ((u.lower if k != "consumption_factor" else u.upper),), (1.0,)
                continue
            lo, hi = rng.uniform(u.lower, u.mean), rng.uniform(u.mean, u.upper)
            w = (hi - u.mean) / (hi - lo)
            pts[k], wts[k] = (lo, hi), (w, 1 - w)
        from flightsw.ouq.bounds import Scenario
        assert _scenario_probability(p, Scenario(pts, wts, 0.0)) <= br.upper + 1e-9
    c = certify(s, UNC3, thorough=False)
    r = c.result
    assert r.tolerance <= WIDTH                            # the certificate reports the bracket, not <= 1
    assert r.upper_bound_max - r.upper_bound <= WIDTH and 0.05 < r.upper_bound < 0.95
    assert r.upper_bound <= br.upper + 1e-9 and r.upper_bound_max >= br.lower - 1e-9
    assert _scenario_probability(p, r.upper_scenario) >= r.upper_bound - 1e-9
    assert c.to_dict()["bracket_width"] <= WIDTH


# --- all four endurance inputs mean-constrained (the 600 s step the certificate defaults to) --------

UNC4 = {"clearness": Uncertainty(0.3, 1.0, 0.75), "consumption_factor": Uncertainty(0.9, 1.2, 1.0),
        "eta": Uncertainty(0.08, 0.11, 0.10), "battery_wh": Uncertainty(400.0, 444.0, 430.0)}


def _spec600(wind):
    return spec_from_vehicle(load_vehicle("section7-sphere"), lat_deg=51.5, lon_deg=-0.47, date=dt.date(2025, 6, 21),
                             days=3, step_s=600, airspeed_m_s=wind, initial_soc=0.8, reserve_soc=0.2)


def _search_two_point_measures(problem, unc, rng, starts=300, rounds=25):
    """The best failure probability found by random search then local refinement over product
    measures of two points per mean-constrained input (bounds-only inputs at their worst corner),
    computed by enumerating the support combinations (independent of bracket.py)."""
    from flightsw.ouq.bounds import Scenario
    names = [k for k, u in unc.items() if u.mean is not None]
    fixed = {k: ((u.upper if k == "consumption_factor" else u.lower),) for k, u in unc.items() if u.mean is None}

    def scen(x):       # x: (lo fraction, hi fraction) per input -> a Scenario meeting the means
        pts, wts = dict(fixed), {k: (1.0,) for k in fixed}
        for i, k in enumerate(names):
            u = unc[k]
            lo = u.mean - x[2 * i] * (u.mean - u.lower)
            hi = u.mean + x[2 * i + 1] * (u.upper - u.mean)
            w = (hi - u.mean) / (hi - lo) if hi > lo else 1.0
            pts[k], wts[k] = (lo, hi), (w, 1.0 - w)
        return Scenario(pts, wts, 0.0)

    def value(x):
        return _scenario_probability(problem, scen(np.clip(x, 0.0, 1.0)))
    xs = rng.uniform(0.0, 1.0, (starts, 2 * len(names)))
    vals = [value(x) for x in xs]
    best_x, best = xs[int(np.argmax(vals))], max(vals)
    for r in range(rounds):
        for x in best_x + rng.normal(0.0, 0.3 * 0.8 ** r, (12, 2 * len(names))):
            v = value(x)
            if v > best:
                best, best_x = v, np.clip(x, 0.0, 1.0)
    return best


def test_four_mean_constrained_inputs_bracket_within_1e3_against_search():
    """The issue's case: all four inputs with a mean at a 600 s step.  Before the split rule weighed the
    box's gap by the side's width, this bracket stopped 0.04 wide at the certificate's box budget."""
    from flightsw.endurance.certificate import BRACKET_MAX_BOXES
    p = build_problem(_spec600(2.0), UNC4)
    br = upper_bracket(p, width=5e-4, max_boxes=BRACKET_MAX_BOXES)
    assert br.converged and br.width <= 5e-4 and 0.05 < br.lower < 0.95, br
    assert _scenario_probability(p, br.scenario) >= br.lower - 1e-12      # the lower end is attained
    found = _search_two_point_measures(p, UNC4, np.random.default_rng(3))
    assert found <= br.upper + 1e-9                                        # nothing admissible beats it
    assert found > 0.2                                # a search that finds failing measures (0.257 seen)
    lb = lower_bracket(p, width=5e-4, max_boxes=BRACKET_MAX_BOXES)
    assert lb.converged and lb.width <= 5e-4
