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
