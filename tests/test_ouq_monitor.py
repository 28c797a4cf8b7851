"""MarginMonitor: the onboard OUQ margin from an Estimate (never raises, warm-started)."""
from __future__ import annotations

import math

import pytest

from flightsw.ouq import MarginMonitor, MonitorParams, upper_bound
from flightsw.records import Estimate, Margin
from flightsw.vehicle import load_vehicle


def est(pg=120.0, pg_b=(90.0, 150.0), pc=60.0, pc_b=(50.0, 75.0), t=1.0, **kw):
    return Estimate(t_s=t, ipv_a=pg / 14.8, ipv_std_a=0.2, pg_w=pg, pg_std_w=10.0, pc_w=pc, pc_std_w=5.0,
                    pnon=pc / pg if pg else math.inf, pnon_std=0.05, bus_voltage_v=14.8,
                    ipv_bounds_a=(0.0, 10.0), pg_bounds_w=pg_b, pc_bounds_w=pc_b, **kw)


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle("section7-sphere")


def test_margin_fields_and_consistency(vehicle):
    mon = MarginMonitor(vehicle, MonitorParams(epsilon=0.05))
    m = mon.evaluate(est(), speed_m_s=2.0)
    assert isinstance(m, Margin)
    assert 0.0 <= m.lower_bound <= m.upper_bound <= 1.0
    assert m.epsilon == 0.05 and m.ok == (m.upper_bound <= 0.05)
    # P_c at most 75 W against P_g at least 90 W: never fails at the present speed
    assert m.upper_bound == 0.0 and m.certified
    assert m.pnon_sup == pytest.approx(75.0 / 90.0, rel=1e-9)
    assert m.certified_speed_m_s is not None and m.certified_speed_m_s > 2.0


def test_certified_speed_is_where_upper_bound_crosses_epsilon(vehicle):
    params = MonitorParams(epsilon=0.1, speed_tol_m_s=0.01)
    mon = MarginMonitor(vehicle, params)
    e = est()
    m = mon.evaluate(e, speed_m_s=1.0)
    prob, _ = mon.problem(e, speed_m_s=1.0)
    v = m.certified_speed_m_s
    assert upper_bound(prob.with_constant("v_m_s", v), thorough=True).value <= 0.1 + 1e-9
    assert upper_bound(prob.with_constant("v_m_s", v + 0.02), thorough=True).value > 0.1


def test_less_solar_power_lowers_certified_speed_and_raises_u(vehicle):
    mon = MarginMonitor(vehicle)
    hi = mon.evaluate(est(pg=120.0, pg_b=(90.0, 150.0)), speed_m_s=3.0)
    mon2 = MarginMonitor(vehicle)
    lo = mon2.evaluate(est(pg=70.0, pg_b=(50.0, 100.0)), speed_m_s=3.0)
    assert lo.upper_bound >= hi.upper_bound
    assert (lo.certified_speed_m_s or 0.0) <= hi.certified_speed_m_s


def test_warm_started_sequence_matches_cold(vehicle):
    warm = MarginMonitor(vehicle)
    for i in range(15):
        e = est(pg=80.0 + 2 * i, pg_b=(50.0 + 2 * i, 110.0 + 2 * i), pc=70.0, pc_b=(55.0, 95.0), t=float(i))
        mw = warm.evaluate(e, speed_m_s=2.5)
        mc = MarginMonitor(vehicle).evaluate(e, speed_m_s=2.5)
        assert mw.upper_bound == pytest.approx(mc.upper_bound, abs=1e-6)
        assert mw.lower_bound == pytest.approx(mc.lower_bound, abs=1e-6)
        assert mw.certified_speed_m_s == pytest.approx(mc.certified_speed_m_s, abs=0.06)


@pytest.mark.parametrize("e, why", [
    (est(pg=0.0, pg_b=(0.0, 0.0)), "no solar"),
    (est(pg=float("nan"), pg_b=(float("nan"), float("nan"))), "unusable"),
    (est(pc=float("nan"), pc_b=(float("nan"), 1.0)), "unusable"),
])
def test_degenerate_estimates_never_raise(vehicle, e, why):
    m = MarginMonitor(vehicle).evaluate(e, speed_m_s=1.0)
    assert m.upper_bound == 1.0 and not m.ok and why in m.note


def test_zero_width_bounds_are_deterministic(vehicle):
    mon = MarginMonitor(vehicle)
    fail = mon.evaluate(est(pg=50.0, pg_b=(50.0, 50.0), pc=60.0, pc_b=(60.0, 60.0)), speed_m_s=0.0)
    assert fail.upper_bound == 1.0 and fail.lower_bound == 1.0 and fail.pnon_sup == pytest.approx(1.2)
    safe = mon.evaluate(est(pg=80.0, pg_b=(80.0, 80.0), pc=60.0, pc_b=(60.0, 60.0)), speed_m_s=0.0)
    assert safe.upper_bound == 0.0 and safe.lower_bound == 0.0 and safe.certified


def test_model_source_eta_irradiance(vehicle):
    mon = MarginMonitor(vehicle, MonitorParams(pg_source="model", eta_rel_uncertainty=0.3))
    m = mon.evaluate(est(pc=200.0, pc_b=(150.0, 260.0)), speed_m_s=1.0)
    assert 0.0 <= m.lower_bound <= m.upper_bound <= 1.0 and m.note == "" or "numerical" in m.note
    more = MarginMonitor(vehicle, MonitorParams(pg_source="model", eta_rel_uncertainty=0.3))
    m2 = more.evaluate(est(pc=300.0, pc_b=(250.0, 360.0)), speed_m_s=1.0)
    assert m2.upper_bound >= m.upper_bound


def test_bad_speed_input_does_not_raise(vehicle):
    m = MarginMonitor(vehicle).evaluate(est(), speed_m_s=float("nan"), accel_m_s2=float("inf"))
    assert 0.0 <= m.upper_bound <= 1.0


# --- the exact fast path (flightsw.ouq.fast) against the general solver ------------------------

import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from flightsw.ouq import lower_bound, pnon_sup  # noqa: E402
from flightsw.ouq.fast import sup_p_diff_ge  # noqa: E402


def _interval3(draw, hi_max):
    """(lower, mean, upper) with lower <= mean <= upper, often degenerate (zero width, mean at an end)."""
    pts = sorted(draw(st.lists(st.floats(0.0, hi_max, allow_nan=False), min_size=3, max_size=3)))
    lo, m, hi = pts
    kind = draw(st.sampled_from(["free", "free", "free", "mean_lo", "mean_hi", "point"]))
    if kind == "mean_lo":
        m = lo
    elif kind == "mean_hi":
        m = hi
    elif kind == "point":
        lo = m = hi
    return lo, m, hi


@st.composite
def monitor_inputs(draw):
    pc = _interval3(draw, 600.0)
    pg = _interval3(draw, 300.0)
    v = draw(st.one_of(st.just(0.0), st.floats(0.0, 8.0)))
    accel = draw(st.one_of(st.just(0.0), st.floats(0.0, 2.0)))
    eps = draw(st.sampled_from([0.0, 0.01, 0.05, 0.2, 0.5]))
    return pc, pg, v, accel, eps


def _est_from(pc, pg):
    lo, m, hi = pc
    glo, gm, ghi = pg
    return est(pg=gm, pg_b=(glo, ghi), pc=m, pc_b=(lo, hi))


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(monitor_inputs())
def test_fast_path_equals_general_solver(vehicle, case):
    pc, pg, v, accel, eps = case
    e = _est_from(pc, pg)
    mon = MarginMonitor(vehicle, MonitorParams(epsilon=eps, compute_certified_speed=False))
    assert mon.fast_path_applies(v, accel)
    m = mon.evaluate(e, speed_m_s=v, accel_m_s2=accel)
    prob, why = mon.problem(e, speed_m_s=v, accel_m_s2=accel)
    if prob is None:   # unusable / no sun: same early answer as the general path
        assert m.upper_bound == 1.0 and why in m.note
        return
    for sense, fast, solver in ((+1, m.upper_bound, upper_bound), (-1, m.lower_bound, lower_bound)):
        r = solver(prob, thorough=True)
        if r.certified:
            assert fast == pytest.approx(r.value, abs=1e-9), (sense, case)
        else:   # numerical optimum: the exact value lies between it and the rigorous bracket end
            lo_, hi_ = sorted((r.value, r.rigorous))
            assert lo_ - 1e-9 <= fast <= hi_ + 1e-9, (sense, case, r)
    sup, _, _ = pnon_sup(prob)
    assert (math.isinf(m.pnon_sup) and math.isinf(sup)) or m.pnon_sup == pytest.approx(sup, rel=1e-12)
    assert m.certified and 0.0 <= m.lower_bound <= m.upper_bound <= 1.0


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(monitor_inputs())
def test_fast_certified_speed_is_the_general_solvers_crossing(vehicle, case):
    pc, pg, v, accel, eps = case
    eps = max(eps, 0.01)
    params = MonitorParams(epsilon=eps)
    mon = MarginMonitor(vehicle, params)
    e = _est_from(pc, pg)
    m = mon.evaluate(e, speed_m_s=v, accel_m_s2=accel)
    prob, _ = mon.problem(e, speed_m_s=v, accel_m_s2=accel)
    if prob is None:
        return
    lo, hi = params.speed_bracket_m_s
    s = m.certified_speed_m_s
    if s is None:
        assert upper_bound(prob.with_constant("v_m_s", lo), thorough=True).value > eps
        return
    assert upper_bound(prob.with_constant("v_m_s", s), thorough=True).value <= eps + 1e-12
    if s < hi:
        assert upper_bound(prob.with_constant("v_m_s", s + 2e-3), thorough=True).value > eps


def _brute_sup(a1, m1, b1, a2, m2, b2, c, n=21):
    """max of P[X - Y >= c] over every pair of two-point measures drawn from fine support sets.

    Support sets: an n-point grid of each interval, its mean, and the threshold crossings of the
    other input's grid and mean (x = y + c, y = x - c), as an exhaustive OUQ check would place them.
    """
    gx, gy = np.linspace(a1, b1, n), np.linspace(a2, b2, n)
    sx = np.concatenate([gx, [m1, m2 + c], gy + c])
    sy = np.concatenate([gy, [m2, m1 - c], gx - c])

    def pairs(s, a, m, b):
        g = np.unique(s[(s >= a) & (s <= b)])
        lo, hi = np.meshgrid(g[g <= m], g[g >= m], indexing="ij")
        lo, hi = lo.ravel(), hi.ravel()
        w = np.where(hi > lo, (m - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0)   # weight on hi
        return lo, hi, w
    x1, x2, px = pairs(sx, a1, m1, b1)
    y1, y2, qy = pairs(sy, a2, m2, b2)
    tot = np.zeros((x1.size, y1.size))
    for xs, wx in ((x1, 1 - px), (x2, px)):
        for ys, wy in ((y1, 1 - qy), (y2, qy)):
            tot += wx[:, None] * wy[None, :] * (xs[:, None] - ys[None, :] >= c - 1e-9)
    return float(tot.max())


@pytest.mark.parametrize("seed", range(30))
def test_closed_form_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    a1, b1 = sorted(rng.uniform(0, 10, 2))
    a2, b2 = sorted(rng.uniform(0, 10, 2))
    m1, m2 = rng.uniform(a1, b1), rng.uniform(a2, b2)
    if seed % 5 == 0:
        m1 = a1 if seed % 10 else b1      # mean at an end: a Dirac
    # c spread over the range where the answer is strictly between 0 and 1
    c = rng.uniform(min(m1 - m2, a1 - b2), b1 - a2)
    exact = sup_p_diff_ge(a1, m1, b1, a2, m2, b2, c)
    assert exact == pytest.approx(_brute_sup(a1, m1, b1, a2, m2, b2, c), abs=1e-9), (a1, m1, b1, a2, m2, b2, c)


def test_unbounded_sup_is_inf_and_json_safe(vehicle):
    from flightsw.adapters.journal import _dumps

    for params in (MonitorParams(), MonitorParams(compute_certified_speed=False)):
        m = MarginMonitor(vehicle, params).evaluate(est(pg=40.0, pg_b=(0.0, 90.0)), speed_m_s=1.0)
        assert m.pnon_sup == math.inf and m.pnon_sup != sys.float_info.max
        back = json.loads(_dumps(m), parse_constant=lambda s: pytest.fail(f"non-standard JSON {s}"))
        assert back["pnon_sup"] == "inf"
    # the general path (pg_source="model" is not on the fast path) reports inf too
    prob, _ = MarginMonitor(vehicle).problem(est(pg=40.0, pg_b=(0.0, 90.0)), speed_m_s=1.0)
    assert pnon_sup(prob)[0] == math.inf
    assert dataclasses.asdict(m)["pnon_sup"] == math.inf


def test_drag_cost_is_calibrated_from_the_measured_power_while_cruising(vehicle):
    """P_c = avionics + (mechanical drag / 0.4) at 2 m/s: the certified speed must use the 0.4, not 1."""
    k_mech = 0.5 * vehicle.air_density_kg_m3 * vehicle.hull.drag_coefficient * vehicle.hull.frontal_area_m2
    v_now, eff, pg = 2.0, 0.4, 300.0
    pc = vehicle.avionics_power_w + k_mech * v_now**3 / eff
    e = est(pg=pg, pg_b=(pg - 1e-6, pg + 1e-6), pc=pc, pc_b=(pc - 1e-6, pc + 1e-6))
    calibrated = MarginMonitor(vehicle, MonitorParams(speed_tol_m_s=1e-3)).evaluate(e, speed_m_s=v_now)
    mechanical = MarginMonitor(vehicle, MonitorParams(speed_tol_m_s=1e-3, min_drag_efficiency=1.0)
                               ).evaluate(e, speed_m_s=v_now)
    v_true = ((pg - vehicle.avionics_power_w) * eff / k_mech) ** (1 / 3)
    assert calibrated.certified_speed_m_s == pytest.approx(v_true, abs=0.01)
    assert mechanical.certified_speed_m_s > v_true * 1.2  # drag alone would promise far more speed
    # below the calibration speed the paper's mechanical drag is used
    hover = MarginMonitor(vehicle, MonitorParams(speed_tol_m_s=1e-3)).evaluate(e, speed_m_s=0.5)
    assert hover.certified_speed_m_s > v_true * 1.2
