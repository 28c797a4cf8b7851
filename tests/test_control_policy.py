"""Retune policy: hysteresis, dwell, bounds, battery, restore (flightsw.control.policy)."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from flightsw.control.autopilot_params import ParamMap
from flightsw.control.policy import PolicyParams, RetunePolicy
from flightsw.records import Action, Estimate, Margin, Sample

MASS = 11.3
PX4_START = {"MPC_XY_CRUISE": 5.0, "MPC_XY_VEL_MAX": 8.0, "MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8,
             "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2}
AP_START = {"WPNAV_SPEED": 500.0, "PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_VELXY_I": 1.0, "PSC_VELXY_D": 0.5}


def margin(t, u, cert=None, pnon_sup=1.2):
    return Margin(t_s=float(t), upper_bound=u, lower_bound=0.0, epsilon=0.05, pnon_sup=pnon_sup,
                  ok=u <= 0.05, certified_speed_m_s=cert)


def informed(t):
    """A converged, healthy estimate: the policy acts only on information (issue 14)."""
    return Estimate(t_s=float(t), ipv_a=5.0, ipv_std_a=0.05, pg_w=230.0, pg_std_w=2.5, pc_w=200.0, pc_std_w=3.0,
                    pnon=0.87, pnon_std=0.02, bus_voltage_v=46.0, ipv_bounds_a=(4.85, 5.15),
                    pg_bounds_w=(222.5, 237.5), pc_bounds_w=(191.0, 209.0), converged=True)


def sample(t, soc=0.9, speed=4.0):
    return Sample(t_s=float(t), battery_remaining_frac=soc, velocity_ned_m_s=(speed, 0.0, 0.0))


def run(policy, steps, current):
    """Feed (t, U, soc, cert) steps; apply writes as the autopilot would; return decisions."""
    out = []
    for t, u, soc, cert in steps:
        d = policy.decide(margin(t, u, cert), informed(t), sample(t, soc), current)
        out.append((t, u, soc, d, dict(current)))
        current.update({w.name: w.value for w in d.writes})
    return out


step_st = st.tuples(
    st.floats(min_value=0.0, max_value=6.0),                                  # dt
    st.one_of(st.floats(0.0, 0.009), st.floats(0.009, 0.06), st.floats(0.05, 1.0)),  # U around the band
    st.one_of(st.none(), st.floats(0.0, 1.0)),                                # SoC
    st.one_of(st.none(), st.floats(0.5, 8.0)),                                # certified speed
)


@settings(max_examples=150, deadline=None)
@given(st.lists(step_st, min_size=1, max_size=120), st.sampled_from(["px4", "ardupilot"]))
def test_policy_invariants_over_random_margin_sequences(raw, autopilot):
    params = PolicyParams()
    pm = ParamMap(autopilot)
    eff = pm
    current = dict(PX4_START if autopilot == "px4" else AP_START)
    pol = RetunePolicy(params, pm, MASS)
    t = 0.0
    steps = []
    for dt, u, soc, cert in raw:
        t += dt
        steps.append((t, u, soc, cert))
    hist = run(pol, steps, current)
    action_times = []
    for i, (t, u, soc, d, before) in enumerate(hist):
        assert d.reason
        for w in d.writes:  # never out of bounds, never more than one step up
            lo, hi = eff.bounds(w.name)
            assert lo <= w.value <= hi
            lowering_a_speed_cap = w.name in eff.speed_names() and w.value < before[w.name]
            if not lowering_a_speed_cap:  # the safe direction is not rate-limited (policy._writes)
                assert abs(w.value - before[w.name]) <= eff.spec(w.name).max_step * (1 + 1e-9)
            if d.action in (Action.LIMIT_SPEED, Action.RETUNE_GAINS) and w.name in eff.speed_names():
                assert w.value <= before[w.name]  # limiting never speeds the vehicle up
        if d.action in (Action.LIMIT_SPEED, Action.RETUNE_GAINS):
            assert u > params.epsilon_fail * params.low_soc_epsilon_scale
            if soc is None or soc >= params.low_soc_frac:
                assert u > params.epsilon_fail
        if d.action is Action.RESTORE:
            # recovered for the whole dwell before it
            assert u < params.epsilon_recover
            window = [h for h in hist[: i + 1] if h[0] >= t - params.recover_dwell_s]
            assert all(h[1] < params.epsilon_recover for h in window)
            assert any(h[0] <= t - params.recover_dwell_s for h in hist[:i + 1])
        if d.acts:
            assert d.writes
            action_times.append(t)
    gaps = [b - a for a, b in zip(action_times, action_times[1:])]
    assert all(g >= params.min_action_interval_s * params.low_soc_interval_scale - 1e-9 for g in gaps)
    # deterministic: the same sequence gives the same decisions
    again = run(RetunePolicy(params, pm, MASS), steps, dict(PX4_START if autopilot == "px4" else AP_START))
    assert [(h[3].action, h[3].writes) for h in hist] == [(h[3].action, h[3].writes) for h in again]


def test_hysteresis_band_does_nothing_and_fail_then_restore_returns_originals():
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), MASS)
    cur = dict(PX4_START)
    band = run(pol, [(t, 0.03, 0.9, None) for t in range(0, 100)], cur)
    assert all(not h[3].acts for h in band) and cur == PX4_START
    assert "hysteresis band" in band[-1][3].reason
    seq = [(100 + t, 0.3, 0.9, 3.5) for t in range(0, 60)] + [(160 + t, 0.001, 0.9, 10.0) for t in range(0, 200)]
    hist = run(pol, seq, cur)
    acts = [h[3] for h in hist if h[3].acts]
    assert acts[0].action is Action.LIMIT_SPEED
    assert acts[0].numbers["U"] == pytest.approx(0.3)
    assert acts[0].numbers["target_speed_m_s"] == pytest.approx(0.9 * 3.5)
    assert any(a.action is Action.RETUNE_GAINS for a in acts)
    assert acts[-1].action is Action.RESTORE
    assert cur == pytest.approx(PX4_START)
    assert not pol.degraded


def test_restore_stops_at_what_the_certified_speed_allows():
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), MASS)
    cur = dict(PX4_START)
    seq = [(t, 0.3, 0.9, 3.5) for t in range(0, 60)] + [(60 + t, 0.001, 0.9, 6.0) for t in range(0, 300)]
    hist = run(pol, seq, cur)
    assert any(h[3].action is Action.RESTORE for h in hist)
    cap = 0.9 * 6.0  # not back to the original 8 m/s; within min_restore_step_frac of the cap
    assert cap * (1 - PolicyParams().min_restore_step_frac) <= cur["MPC_XY_VEL_MAX"] <= cap
    assert pol.degraded  # still below the originals: a later, sunnier margin restores the rest
    assert "certified speed" in hist[-1][3].reason


def test_confirmation_and_dwell():
    p = PolicyParams(fail_confirm_s=3.0, min_action_interval_s=10.0)
    pol = RetunePolicy(p, ParamMap("px4"), MASS)
    hist = run(pol, [(t * 0.5, 0.5, 0.9, 3.5) for t in range(0, 60)], dict(PX4_START))
    times = [h[0] for h in hist if h[3].acts]
    assert times[0] == pytest.approx(3.0)  # U > eps since t = 0, confirmed after 3 s
    assert all(b - a >= 10.0 for a, b in zip(times, times[1:]))
    assert "confirming" in hist[1][3].reason


def test_low_soc_acts_sooner():
    seq = [(t, 0.04, None, 3.5) for t in range(0, 30)]  # between 0.5 eps_fail and eps_fail
    high = run(RetunePolicy(PolicyParams(), ParamMap("px4"), MASS),
               [(t, u, 0.9, c) for t, u, _, c in seq], dict(PX4_START))
    low = run(RetunePolicy(PolicyParams(), ParamMap("px4"), MASS),
              [(t, u, 0.1, c) for t, u, _, c in seq], dict(PX4_START))
    assert not any(h[3].acts for h in high)
    first = next(h for h in low if h[3].acts)
    assert first[0] == 0 and "low SoC" in first[3].reason and first[3].numbers["low_soc"] == 1.0


def test_restore_to_given_originals_and_bad_input():
    orig = dict(PX4_START, MPC_XY_CRUISE=4.0)
    pol = RetunePolicy(PolicyParams(), ParamMap("px4"), MASS, originals=orig)
    cur = dict(PX4_START)
    run(pol, [(t, 0.5, 0.9, 3.5) for t in range(0, 15)] + [(15 + t, 0.0, 0.9, None) for t in range(0, 120)], cur)
    assert cur == pytest.approx(orig)
    d = pol.decide(margin(500, math.nan), informed(500), sample(500), cur)
    assert d.action is Action.NONE and "not usable" in d.reason
    with pytest.raises(ValueError, match="epsilon_recover"):
        PolicyParams(epsilon_fail=0.01, epsilon_recover=0.02)


def test_configured_bounds_are_respected():
    # 0.95 -> 0.6 in steps of 0.05 takes 7 writes (and 7 more to restore): a budget that allows them,
    # so that this test is about the bounds (tests/test_policy_discipline.py tests the default budget)
    p = PolicyParams(max_writes_per_param=20, max_writes_per_flight=60)
    # the policy decides inside the table narrowed by the config's [bounds] (no envelope of its own)
    eff = ParamMap("px4").with_limits({"MPC_XY_P": (0.6, 1.2), "MPC_XY_CRUISE": (3.0, 12.0),
                                       "MPC_XY_VEL_MAX": (3.0, 12.0)}, {"MPC_XY_P": 0.05})
    pol = RetunePolicy(p, eff, MASS)
    cur = dict(PX4_START, MPC_XY_CRUISE=3.0, MPC_XY_VEL_MAX=3.0)  # speed at its floor: only gains can move
    hist = run(pol, [(t, 0.9, 0.9, 3.0) for t in range(0, 300)], cur)
    writes = [w for h in hist for w in h[3].writes if w.name == "MPC_XY_P"]
    assert writes and all(0.6 <= w.value <= 1.2 for w in writes)
    assert all(abs(w.value - w.previous) <= 0.05 + 1e-12 for w in writes)
    assert cur["MPC_XY_P"] == pytest.approx(0.6)
    assert "nothing left to reduce" in hist[-1][3].reason or not hist[-1][3].acts


def test_limit_speed_never_raises_a_speed_below_the_minimum(autopilot="px4", names=("MPC_XY_CRUISE", "MPC_XY_VEL_MAX")):
    """Issue 13: a speed the vehicle holds below the effective minimum (set by hand, or a wider old
    config) is pulled up by the write plan's clamp; 'limit the speed' must never write that raise.
    Removing the lower_only filter of RetunePolicy._writes fails this test."""
    pm = ParamMap(autopilot)
    lows = {n: pm.spec(n).lo + 0.5 * (pm.spec(n).hi - pm.spec(n).lo) for n in names}
    eff = pm.with_limits({n: (lows[n], pm.spec(n).hi) for n in names})
    pol = RetunePolicy(PolicyParams(), eff, MASS)
    start = dict(PX4_START if autopilot == "px4" else AP_START)
    below = {n: 0.5 * lows[n] for n in names}          # held below the effective minimum
    cur = dict(start, **below)
    hist = run(pol, [(t, 0.9, 0.9, 0.5 * min(below.values())) for t in range(0, 600)], cur)
    speed_writes = [w for h in hist for w in h[3].writes if w.name in names]
    assert all(w.value <= w.previous for w in speed_writes), speed_writes
    assert all(cur[n] <= below[n] for n in names), cur
    # it did act on the failing margin (gains), so the test is not vacuous
    assert any(h[3].acts for h in hist), [h[3].reason for h in hist[:5]]
