"""Issue 14, pure core: write discipline and acting only on information (flightsw.control.policy).

Each test reproduces a behaviour seen against real firmware (ArduCopter / PX4 SITL):
PSC_VELXY_I written 0.6, 0.56, 0.546, 0.5411, ... (same value three times), MPC_XY_VEL_D_ACC
written as 1.49012e-09, 14 retunes on the ground on a "prior only" estimate, and a 2 s
confirmation satisfied by a clock jump with two samples 0.1 s apart.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from flightsw.control.autopilot_params import ParamError, ParamMap, ParamSpec
from flightsw.control.policy import PolicyParams, RetunePolicy
from flightsw.estimation import EstimatorParams, PowerEstimator
from flightsw.records import Action, Estimate, Margin, Sample
from flightsw.vehicle import load_vehicle

QUAD = load_vehicle("brunel-quadrotor")
SPHERE = load_vehicle("section7-sphere")
AP_DEFAULTS = {"WPNAV_SPEED": 1000.0, "PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_VELXY_I": 1.0,
               "PSC_VELXY_D": 0.5}
PX4_START = {"MPC_XY_CRUISE": 5.0, "MPC_XY_VEL_MAX": 8.0, "MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8,
             "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2}

#: ArduPilot's table narrowed as the shipped config narrows WPNAV_SPEED (the policy has no envelope of its own)
AP_BOUNDED = ParamMap("ardupilot").with_limits({"WPNAV_SPEED": (100.0, 2000.0)})


def est(t, *, converged=True, degraded=False, why=""):
    return Estimate(t_s=float(t), ipv_a=0.5, ipv_std_a=0.05, pg_w=7.5, pg_std_w=1.0, pc_w=200.0, pc_std_w=3.0,
                    pnon=26.7, pnon_std=1.0, bus_voltage_v=15.0, ipv_bounds_a=(0.35, 0.65),
                    pg_bounds_w=(4.5, 10.5), pc_bounds_w=(191.0, 209.0), degraded=degraded,
                    degraded_reason=why if degraded else "", converged=converged,
                    convergence_reason="" if converged else (why or "not converged: test"))


def failing(t, u=1.0):
    """A margin far outside: no certified speed and an unbounded P_non sup (a copter on a PV budget of ~0)."""
    return Margin(t_s=float(t), upper_bound=u, lower_bound=0.9 * u, epsilon=0.05, pnon_sup=math.inf, ok=False)


def fly(pol, current, n, *, dt=1.0, t0=0.0, u=1.0, estimate=est, sample=None, apply=True):
    """Feed n failing margins; apply each decision's writes (as the autopilot would); return decisions."""
    out = []
    for k in range(n):
        t = t0 + k * dt
        s = sample(t) if sample else Sample(t_s=t, velocity_ned_m_s=(2.0, 0.0, 0.0))
        d = pol.decide(failing(t, u), estimate(t), s, current)
        if apply:
            current.update({w.name: w.value for w in d.writes})
        out.append(d)
    return out


def writes_by_param(decisions):
    seq: dict[str, list] = {}
    for d in decisions:
        for w in d.writes:
            seq.setdefault(w.name, []).append(w)
    return seq


def assert_disciplined(pol, decisions, originals):
    """The write-discipline invariants on one flight's decisions."""
    p = pol.params
    seq = writes_by_param(decisions)
    assert sum(len(v) for v in seq.values()) <= p.max_writes_per_flight
    for name, ws in seq.items():
        assert len(ws) <= p.max_writes_per_param, (name, [w.value for w in ws])
        lo, hi = pol.map.bounds(name)
        res = pol.map.resolution(name)
        for a, b in zip(ws, ws[1:]):
            assert abs(a.value - b.value) >= 0.5 * res, (name, "same value twice in a row")
        for w in ws:
            assert lo <= w.value <= hi
            assert w.value == 0.0 or abs(w.value) >= res, (name, w.value)  # no 1.49e-09
            on_grid = abs(w.value / res - round(w.value / res)) < 1e-6
            assert on_grid or w.value in (lo, hi) or w.value == originals.get(name), (name, w.value)
            if w.previous is not None and w.value != originals.get(name):
                change = abs(w.value - w.previous)
                assert change >= p.deadband_frac * min(hi - lo, max(abs(w.previous), abs(w.value))) - 1e-12
                if w.previous != 0:
                    assert change / abs(w.previous) >= 0.02, (name, w.previous, w.value)


# --- write discipline ---------------------------------------------------------------------------

def test_the_converging_psc_velxy_i_sequence_cannot_happen():
    def flight(params):
        pol = RetunePolicy(params, AP_BOUNDED, QUAD.mass_kg)
        cur = dict(AP_DEFAULTS)
        return pol, fly(pol, cur, 600)

    # without the discipline the same input reproduces the field log's geometric tail
    loose, dec = flight(PolicyParams(deadband_frac=0.0,
                                     max_writes_per_param=1000, max_writes_per_flight=1000))
    tail = [w.value for w in writes_by_param(dec)["PSC_VELXY_I"]]
    assert tail[3:7] == pytest.approx([0.6, 0.56, 0.546, 0.541], abs=1e-3) and len(tail) > 5

    pol, dec = flight(PolicyParams())
    seq = writes_by_param(dec)
    assert_disciplined(pol, dec, AP_DEFAULTS)
    assert not any(0.53 < w.value < 0.56 for w in seq.get("PSC_VELXY_I", []))
    # it ends, holding with a reason, and the counts are reported
    assert not dec[-1].acts and "nothing left to reduce" in dec[-1].reason
    assert pol.write_counts == {n: len(ws) for n, ws in seq.items()}
    assert pol.writes_this_flight == sum(pol.write_counts.values()) == dec[-1].numbers["writes_flight"]
    for n, k in pol.write_counts.items():
        assert dec[-1].numbers[f"writes.{n}"] == k
    assert dec[-1].numbers["writes_param_max"] == 5 and dec[-1].numbers["writes_flight_max"] == 20


def test_the_deadband_alone_ends_a_gain_retune():
    # a budget too large to matter: the deadband must stop the tail by itself
    pol = RetunePolicy(PolicyParams(max_writes_per_param=1000,
                                    max_writes_per_flight=1000), AP_BOUNDED, QUAD.mass_kg)
    dec = fly(pol, dict(AP_DEFAULTS), 600)
    seq = writes_by_param(dec)
    assert_disciplined(pol, dec, AP_DEFAULTS)
    assert [w.value for w in seq["PSC_VELXY_I"]][-1] == pytest.approx(0.56)  # 0.546 is within 3 %: not written
    assert max(len(ws) for ws in seq.values()) <= 5 and not dec[-1].acts and "deadband" in dec[-1].reason


def test_restore_stops_when_the_parameter_budget_is_spent():
    pol = RetunePolicy(PolicyParams(), AP_BOUNDED, QUAD.mass_kg)
    cur = dict(AP_DEFAULTS)
    dec = fly(pol, cur, 300)
    for k in range(300):  # sun: WPNAV_SPEED climbs back 200 cm/s per write, 100 -> 1000 needs 5 of them
        t = 300.0 + k
        d = pol.decide(Margin(t, 0.0, 0.0, 0.05, 0.5, True, certified_speed_m_s=20.0), est(t), Sample(t_s=t), cur)
        cur.update({w.name: w.value for w in d.writes})
        dec.append(d)
    assert_disciplined(pol, dec, AP_DEFAULTS)
    assert pol.write_counts["WPNAV_SPEED"] == 5 and cur["WPNAV_SPEED"] < AP_DEFAULTS["WPNAV_SPEED"]
    assert "WPNAV_SPEED write budget spent (5/5" in dec[-1].reason and pol.degraded


def test_a_gain_retune_keeps_the_budget_it_needs_to_restore():
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), 11.3)
    cur = dict(PX4_START)
    dec = fly(pol, cur, 120)
    recover = []
    for k in range(200):
        d = pol.decide(Margin(120.0 + k, 0.0, 0.0, 0.05, 0.5, True, certified_speed_m_s=20.0), est(120 + k),
                       Sample(t_s=120.0 + k), cur)
        cur.update({w.name: w.value for w in d.writes})
        recover.append(d)
    assert any(d.action is Action.RETUNE_GAINS for d in dec)
    assert any(d.action is Action.RESTORE for d in recover)
    assert_disciplined(pol, dec + recover, PX4_START)
    assert cur == pytest.approx(PX4_START)  # every retune undone within the budget
    assert not pol.degraded


def test_no_tiny_values_from_float32_read_back():
    # PX4 reads back 0.1 as float32 0.10000000149...; one max_step (0.1) down used to give 1.49012e-09
    cur = dict(PX4_START, MPC_XY_CRUISE=3.0, MPC_XY_VEL_MAX=3.0, MPC_XY_VEL_D_ACC=float(np.float32(0.1)))
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), 11.3)
    dec = fly(pol, cur, 60)
    vd = [w.value for w in writes_by_param(dec)["MPC_XY_VEL_D_ACC"]]
    assert vd == [0.0]
    for d in dec:
        for w in d.writes:
            assert w.value == 0.0 or abs(w.value) >= 0.01, w


def test_plan_rounds_to_the_resolution_inside_the_bounds():
    m = ParamMap("px4")
    assert m.plan("MPC_XY_VEL_D_ACC", 1.49012e-09) == 0.0
    assert m.plan("MPC_XY_VEL_MAX", 2.1266) == 2.13
    assert m.plan("MPC_XY_VEL_P_ACC", 1.0) == 1.2  # below the bound: the bound
    assert m.plan("MPC_XY_VEL_MAX", -1e-12) == 0.0 and math.copysign(1, m.plan("MPC_XY_VEL_MAX", -1e-12)) > 0
    # rounding never takes a change past max_step (0.25 for MPC_XY_P): 0.5 -> 0.2496 stays 0.25
    assert m.plan("MPC_XY_P", 0.2496, 0.5) == 0.25
    a = ParamMap("ardupilot")
    assert a.plan("PSC_VELXY_I", 0.539385) == 0.539 and a.plan("WPNAV_SPEED", 283.4) == 283.0
    assert a.with_limits({"PSC_VELXY_I": (0.0, 0.8)}).resolution("PSC_VELXY_I") == 0.001
    with pytest.raises(ParamError, match="resolution"):
        ParamSpec("X", "1", 0.0, 1.0, 0.1, resolution=0.0)


def test_no_same_value_twice_when_writes_are_not_confirmed():
    # live, unconfirmed: the present value never changes, so each decision would re-send the same target
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), 11.3)
    cur = dict(PX4_START)
    dec = fly(pol, cur, 300, apply=False)
    seq = writes_by_param(dec)
    assert seq and all(len({w.value for w in ws}) == len(ws) for ws in seq.values())
    assert_disciplined(pol, dec, PX4_START)


def test_flight_budget_holds_with_a_reason_and_reset_starts_a_new_flight():
    p = PolicyParams(max_writes_per_flight=3)
    pol = RetunePolicy(p, AP_BOUNDED, QUAD.mass_kg)
    cur = dict(AP_DEFAULTS)
    dec = fly(pol, cur, 100)  # 1000 -> 100 cm/s; a gain retune would not leave room for its RESTORE
    assert [w.name for d in dec for w in d.writes] == ["WPNAV_SPEED"]
    for k in range(300):  # sun: 100 -> 1000 cm/s needs 5 change-limited writes, the flight has 2 left
        t = 100.0 + k
        d = pol.decide(Margin(t, 0.0, 0.0, 0.05, 0.5, True, certified_speed_m_s=20.0), est(t), Sample(t_s=t), cur)
        cur.update({w.name: w.value for w in d.writes})
        dec.append(d)
    assert pol.writes_this_flight == 3 == sum(len(d.writes) for d in dec)
    assert "flight write budget spent (3/3)" in dec[-1].reason and dec[-1].numbers["writes_flight"] == 3
    pol.reset()
    assert pol.writes_this_flight == 0 and pol.write_counts == {}


# --- act only on information --------------------------------------------------------------------

def test_no_action_on_a_prior_only_estimate_but_the_margin_is_reported():
    """PX4 SIH: the battery reports no current (NaN) and there is no PV sensor: prior only, forever."""
    est_ = PowerEstimator(QUAD)
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), QUAD.mass_kg)
    cur = dict(PX4_START)
    for k in range(600):
        t = 0.1 * k
        e = est_.update(Sample(t_s=t, battery_voltage_v=15.2 + 0.01 * math.sin(t), battery_current_a=math.nan))
        d = pol.decide(failing(t), e, Sample(t_s=t), cur)
        assert not e.converged and "prior only" in e.convergence_reason
        assert d.action is Action.NONE and not d.writes
        assert d.numbers["U"] == 1.0 and d.numbers["converged"] == 0.0
    assert "not converged" in d.reason and "prior only" in d.reason


def test_estimator_convergence_criterion():
    p = EstimatorParams()
    e_ = PowerEstimator(SPHERE, p)
    seen = []
    for k in range(100):
        t = 0.1 * k
        seen.append(e_.update(Sample(t_s=t, battery_voltage_v=46.0, battery_current_a=-3.0 + 0.01 * (k % 3),
                                     pv_current_a=9.8 + 0.01 * (k % 2))))
    first = next(i for i, e in enumerate(seen) if e.converged)
    assert first + 1 >= p.converge_min_updates
    assert seen[first].t_s - seen[0].t_s >= p.converge_min_time_s - 1e-9
    assert all(e.converged for e in seen[first:])
    assert "vehicle time" in seen[first - 1].convergence_reason and seen[first].convergence_reason == ""
    assert seen[-1].ipv_std_a < p.converge_ipv_std_frac_isc * SPHERE.pv_isc_array_a
    # a clock jump counts as one stale timeout, not as its size
    e2 = PowerEstimator(SPHERE, p)
    times = [0.1 * k for k in range(12)] + [26.0 + 0.1 * k for k in range(3)]
    for t in times:
        last = e2.update(Sample(t_s=t, battery_voltage_v=46.0, battery_current_a=-3.0 + 0.01 * (t % 0.3),
                                pv_current_a=9.8))
    assert not last.converged and "vehicle time" in last.convergence_reason
    with pytest.raises(ValueError, match="converge_min_updates"):
        EstimatorParams(converge_min_updates=2.5)


def test_no_action_before_convergence_with_the_real_estimator():
    est_ = PowerEstimator(SPHERE)
    pol = RetunePolicy(PolicyParams(fail_confirm_s=0.0), ParamMap("px4"), SPHERE.mass_kg)
    cur = dict(PX4_START)
    acted_at = None
    for k in range(200):
        t = 0.1 * k
        e = est_.update(Sample(t_s=t, battery_voltage_v=46.0 + 0.01 * (k % 2), battery_current_a=-3.0 + 0.01 * (k % 3),
                               pv_current_a=9.8 + 0.01 * (k % 2)))
        d = pol.decide(failing(t), e, Sample(t_s=t), cur)
        if d.acts:
            acted_at = t
            assert e.converged
            break
        if not e.converged:
            assert "not converged" in d.reason
    assert acted_at is not None and acted_at >= EstimatorParams().converge_min_time_s - 1e-9


@pytest.mark.parametrize("flags, blocked", [
    (dict(armed=False), "disarmed"), (dict(landed=True), "landed"), (dict(armed=False, landed=True), "disarmed"),
    (dict(armed=True, landed=False), None), (dict(), None),  # None = not reported: never blocks (old logs)
])
def test_no_action_while_disarmed_or_landed(flags, blocked):
    for act_when_disarmed in (False, True):
        pol = RetunePolicy(PolicyParams(act_when_disarmed=act_when_disarmed), ParamMap("ardupilot"), QUAD.mass_kg)
        dec = fly(pol, dict(AP_DEFAULTS), 20, sample=lambda t: Sample(t_s=t, **flags))
        if blocked and not act_when_disarmed:
            assert not any(d.acts for d in dec)
            assert blocked in dec[-1].reason and dec[-1].numbers["U"] == 1.0
        else:
            assert any(d.acts for d in dec)


def test_no_action_on_a_degraded_or_unconverged_estimate():
    for kw, word in ((dict(degraded=True, why="battery_current_a stale"), "degraded"),
                     (dict(converged=False, why="not converged: 3 of 10 I_PV measurement updates"), "not converged")):
        pol = RetunePolicy(PolicyParams(), ParamMap("px4"), 11.3)
        dec = fly(pol, dict(PX4_START), 30, estimate=lambda t: est(t, **kw))
        assert not any(d.acts for d in dec) and word in dec[-1].reason and kw["why"] in dec[-1].reason
    pol = RetunePolicy(PolicyParams(act_on_degraded=True), ParamMap("px4"), 11.3)
    assert any(d.acts for d in fly(pol, dict(PX4_START), 30, estimate=lambda t: est(t, degraded=True, why="x")))
    assert not any(d.acts for d in fly(RetunePolicy(PolicyParams(), ParamMap("px4"), 11.3), dict(PX4_START), 30,
                                       estimate=lambda t: None))


# --- confirmation windows in samples and vehicle time ----------------------------------------------

def test_a_clock_jump_does_not_confirm_the_fail_window():
    """Start-up on a flying vehicle: local time 1.34 s, then the vehicle's boot time 26.03 s, 0.1 s later."""
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), SPHERE.mass_kg)
    cur = dict(PX4_START)
    d1 = pol.decide(failing(1.34), est(1.34), Sample(t_s=1.34), cur)
    d2 = pol.decide(failing(26.03), est(26.03), Sample(t_s=26.03), cur)
    assert not d1.acts and not d2.acts and "confirming" in d2.reason
    # at 10 Hz after the jump: the 2 s window has to elapse on the new time base
    times = [26.03 + 0.1 * k for k in range(1, 40)]
    first = next(t for t in times if pol.decide(failing(t), est(t), Sample(t_s=t), cur).acts)
    assert first >= 26.03 + PolicyParams().fail_confirm_s - 1e-9


def test_the_window_needs_samples_as_well_as_time():
    pol = RetunePolicy(PolicyParams(max_sample_gap_s=math.inf), ParamMap("px4"), 11.3)  # no gap restart
    cur = dict(PX4_START)
    assert not pol.decide(failing(0.0), est(0.0), Sample(t_s=0.0), cur).acts
    d = pol.decide(failing(25.0), est(25.0), Sample(t_s=25.0), cur)  # 25 s > 2 s, but 2 samples < 3
    assert not d.acts and "3 samples needed" in d.reason
    assert pol.decide(failing(25.1), est(25.1), Sample(t_s=25.1), cur).acts


def test_recover_dwell_restarts_after_a_clock_jump():
    p = PolicyParams(min_action_interval_s=0.0)
    pol = RetunePolicy(p, ParamMap("px4"), 11.3)
    cur = dict(PX4_START)
    fly(pol, cur, 5)
    assert pol.degraded

    def sunny(t):
        d = pol.decide(Margin(t, 0.0, 0.0, 0.05, 0.5, True, certified_speed_m_s=20.0), est(t), Sample(t_s=t), cur)
        cur.update({w.name: w.value for w in d.writes})
        return d
    assert not sunny(5.0).acts and not sunny(5.1).acts
    assert not sunny(40.0).acts  # 35 s later on the clock, but a jump: the 30 s dwell starts again
    assert not any(sunny(40.0 + k).acts for k in range(1, 30))
    assert any(sunny(70.0 + k).acts for k in range(0, 3))


def test_discipline_params_are_validated():
    for kw in (dict(deadband_frac=-0.1), dict(deadband_frac=1.0), dict(max_writes_per_param=0),
               dict(max_writes_per_flight=2.5), dict(confirm_min_samples=0), dict(max_sample_gap_s=0.0),
               dict(act_when_disarmed="no")):
        with pytest.raises(ValueError, match=next(iter(kw))):
            PolicyParams(**kw)


# --- property: random margin sequences -------------------------------------------------------------

step_st = st.tuples(
    st.floats(min_value=0.0, max_value=8.0),                                             # dt [s]
    st.one_of(st.floats(0.0, 0.009), st.floats(0.009, 0.06), st.floats(0.05, 1.0)),      # U around the band
    st.one_of(st.none(), st.floats(0.5, 8.0)),                                           # certified speed
    st.sampled_from([math.inf, 1.5, 0.8]),                                               # P_non sup
    st.booleans(),                                                                       # converged
)


@settings(max_examples=150, deadline=None)
@given(st.lists(step_st, min_size=1, max_size=150), st.sampled_from(["px4", "ardupilot"]), st.booleans())
def test_budget_and_bounds_hold_over_random_margin_sequences(raw, autopilot, applied):
    params = PolicyParams(min_action_interval_s=2.0, recover_dwell_s=5.0)
    pm = ParamMap(autopilot)
    start = dict(PX4_START if autopilot == "px4" else AP_DEFAULTS)
    cur = dict(start)
    pol = RetunePolicy(params, pm, 11.3)
    t = 0.0
    dec = []
    for dt, u, cert, sup, conv in raw:
        t += dt
        d = pol.decide(Margin(t, u, 0.0, 0.05, sup, u <= 0.05, certified_speed_m_s=cert), est(t, converged=conv),
                       Sample(t_s=t, velocity_ned_m_s=(3.0, 0.0, 0.0)), cur)
        if d.acts:
            assert conv and d.writes
        if applied:  # the autopilot confirmed the writes, or (live, unconfirmed) it did not
            cur.update({w.name: w.value for w in d.writes})
        dec.append(d)
    assert_disciplined(pol, dec, start)
    assert pol.writes_this_flight == sum(len(d.writes) for d in dec)
    assert all(pol.write_counts[n] <= params.max_writes_per_param for n in pol.write_counts)
