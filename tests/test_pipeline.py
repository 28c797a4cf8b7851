"""The shared pipeline object: deterministic, robust to bad samples, bounded writes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flightsw.control.autopilot_params import param_map
from flightsw.pipeline import Pipeline, PipelineConfig
from flightsw.records import Action, Sample
from flightsw.vehicle import load_vehicle

VEHICLE = load_vehicle("section7-sphere")

#: Plausible present PX4 values (cruise near the solar-powered speed).
PARAMS = {
    "MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 8.0, "MPC_XY_VEL_I_ACC": 0.8, "MPC_XY_VEL_D_ACC": 0.0,
    "MPC_XY_VEL_MAX": 6.0, "MPC_XY_CRUISE": 5.0, "MPC_ACC_HOR": 1.0, "MPC_ACC_HOR_MAX": 2.0,
}


def _samples(n: int, *, seed: int = 1, sun_drop_at_s: float | None = None, dt_s: float = 0.5):
    """A cruise at 4 m/s (P_non ~ 0.66 in sun); P_c from drag, PV current measured; optional cloud."""
    rng = np.random.default_rng(seed)
    v_bus = 46.0
    out = []
    for i in range(n):
        t = i * dt_s
        sun = 0.25 if (sun_drop_at_s is not None and t >= sun_drop_at_s) else 1.0
        ipv = VEHICLE.solar_power_w * sun / v_bus
        p_load = 0.5 * 1.2 * 1.0 * VEHICLE.hull.frontal_area_m2 * 4.0**3 / 0.6 + VEHICLE.avionics_power_w
        ibat = p_load / v_bus - ipv
        out.append(Sample(
            t_s=t,
            battery_voltage_v=v_bus + rng.normal(0, 0.05),
            battery_current_a=ibat + rng.normal(0, 0.1),
            battery_remaining_frac=0.8,
            pv_current_a=ipv + rng.normal(0, 0.05),
            pv_voltage_v=30.0,
            velocity_ned_m_s=(4.0 + rng.normal(0, 0.05), 0.0, 0.0),
            source="synthetic",
        ))
    return out


def _run(samples, config=None):
    p = Pipeline(VEHICLE, config)
    p.note_params(PARAMS)
    return p, [p.step(s) for s in samples]


def test_same_samples_give_same_steps():
    s = _samples(80)
    _, a = _run(s)
    _, b = _run(s)
    assert [x.estimate for x in a] == [x.estimate for x in b]
    assert [x.margin.upper_bound for x in a] == [x.margin.upper_bound for x in b]
    assert [x.decision.action for x in a] == [x.decision.action for x in b]


def test_garbage_samples_never_make_nan_outputs():
    s = _samples(40)
    bad = [
        Sample(t_s=8.1, battery_voltage_v=math.nan, battery_current_a=math.inf),
        Sample(t_s=8.1),  # duplicate time, nothing reported
        Sample(t_s=3.0, battery_voltage_v=46.0, battery_current_a=2.0),  # out of order
        Sample(t_s=8.3, battery_voltage_v=-1e9, battery_current_a=1e9, pv_current_a=-5.0),
    ]
    p, _ = _run(s)
    for smp in bad:
        st = p.step(smp)
        for x in (st.estimate.ipv_a, st.estimate.pg_w, st.estimate.pc_w, st.estimate.pnon,
                  st.margin.upper_bound, st.margin.lower_bound):
            assert math.isfinite(x), st
        assert 0.0 <= st.margin.lower_bound <= st.margin.upper_bound <= 1.0


@pytest.fixture(scope="module")
def cloud_samples():
    return _samples(240, sun_drop_at_s=40.0)


def test_cloud_raises_the_bound_and_policy_acts_within_bounds(cloud_samples):
    p, steps = _run(cloud_samples)
    before = [st.margin.upper_bound for st in steps if 20.0 <= st.sample.t_s < 40.0]
    after = [st.margin.upper_bound for st in steps if st.sample.t_s >= 60.0]
    assert max(before) < p.config.policy.epsilon_fail
    assert min(after) > p.config.policy.epsilon_fail
    acted = [st.decision for st in steps if st.decision.acts]
    assert acted, "the policy never acted on a lasting cloud"
    assert acted[0].action in (Action.LIMIT_SPEED, Action.RETUNE_GAINS)
    assert acted[0].t_s >= 40.0
    m = param_map("px4")
    for d in acted:
        for w in d.writes:
            lo, hi = m.bounds(w.name)
            assert lo <= w.value <= hi, w


def test_margin_period_carries_the_last_margin_forward():
    s = _samples(50)
    _, every = _run(s)
    _, decimated = _run(s, PipelineConfig(margin_period_s=1.0))
    # samples every 0.5 s, a margin every 1.0 s: every other step carries the last one forward
    # (it used to check a solve_ms that was always 0: a test that could not fail)
    assert [st.margin.note == "carried forward" for st in decimated[:8]] == [False, True] * 4
    assert not any(st.margin.note == "carried forward" for st in every)
    assert len({st.margin.t_s for st in decimated}) == len(decimated)  # one margin per sample
    assert decimated[-1].margin.upper_bound == pytest.approx(every[-1].margin.upper_bound, abs=0.05)


def test_bad_config_is_refused_with_the_key():
    with pytest.raises(ValueError, match="autopilot"):
        PipelineConfig(autopilot="betaflight")
    with pytest.raises(ValueError, match="margin_period_s"):
        PipelineConfig(margin_period_s=-1.0)


def test_assumed_writes_step_the_speed_cap_down_instead_of_repeating(cloud_samples):
    _, live = _run(cloud_samples)  # nothing confirms the writes: every write starts from the same value
    _, replay = _run(cloud_samples, PipelineConfig(assume_writes_applied=True))
    w_live = [w for st in live for w in st.decision.writes if w.name == "MPC_XY_VEL_MAX"]
    w_replay = [w for st in replay for w in st.decision.writes if w.name == "MPC_XY_VEL_MAX"]
    assert len(w_live) > 1 and {w.previous for w in w_live} == {PARAMS["MPC_XY_VEL_MAX"]}
    assert w_replay[0].previous == PARAMS["MPC_XY_VEL_MAX"]
    assert all(b.previous == a.value for a, b in zip(w_replay, w_replay[1:]))  # each builds on the last
