"""Force-PID <-> autopilot mapping and bounded writes (flightsw.control.autopilot_params)."""
import math

import pytest
from hypothesis import assume, given, settings, strategies as st

from flightsw.control.autopilot_params import (
    ParamError, ParamMap, force_pid_to_px4, px4_to_force_pid,
)

# 0 or a physically meaningful gain (subnormal floats underflow in any cascade formula)
gain = st.one_of(st.just(0.0), st.floats(min_value=1e-6, max_value=2000.0))
kd_gain = st.floats(min_value=0.01, max_value=2000.0)
mass = st.floats(min_value=0.2, max_value=100.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(gain, gain, kd_gain, mass, st.sampled_from(["px4", "ardupilot"]), st.sampled_from(["xy", "z"]))
def test_round_trip(kp, ki, kd, m, autopilot, axis):
    assume(kp * kp >= 4.0 * kd * ki)  # a real cascade exists (see the next test)
    pm = ParamMap(autopilot)
    params = pm.gains_to_params(kp, ki, kd, m, axis)
    assert set(params) == set(pm.gain_names(axis))
    kp2, ki2, kd2 = pm.params_to_gains(params, m, axis)
    scale = max(kp, ki, kd, 1.0)
    assert kp2 == pytest.approx(kp, rel=1e-9, abs=1e-9 * scale)
    assert ki2 == pytest.approx(ki, rel=1e-9, abs=1e-9 * scale)
    assert kd2 == pytest.approx(kd, rel=1e-12)


def test_gains_no_cascade_can_realize_are_refused():
    with pytest.raises(ParamError, match="k_P,F\\^2 >= 4 k_D,F k_I,F"):
        force_pid_to_px4(10.0, 10.0, 10.0, 11.3)


def test_px4_mapping_matches_api_formulas():
    m = 11.3
    p = force_pid_to_px4(122.8, 10.8, 150.8, m)
    vp, P, vi = p["MPC_XY_VEL_P_ACC"], p["MPC_XY_P"], p["MPC_XY_VEL_I_ACC"]
    assert vp == pytest.approx(150.8 / m)
    # forward relations of the exact cascade expansion: kP = m (VP P + VI), kI = m VI P, kD = m VP
    assert m * (vp * P + vi) == pytest.approx(122.8)
    assert m * vi * P == pytest.approx(10.8)
    assert p["MPC_XY_VEL_D_ACC"] == 0.0
    z = force_pid_to_px4(100, 0, 100, m, axis="z")
    assert set(z) == {"MPC_Z_P", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC", "MPC_Z_VEL_D_ACC"}
    assert px4_to_force_pid(z, m, axis="z") == pytest.approx((100, 0, 100))


def test_ardupilot_names_and_units():
    ap = ParamMap("ardupilot")
    assert ap.speed_params(5.0) == {"WPNAV_SPEED": 500.0}
    assert ap.accel_params(1.5) == {"WPNAV_ACCEL": 150.0}
    assert ap.speed_limit_m_s({"WPNAV_SPEED": 320.0}) == pytest.approx(3.2)
    assert set(ap.gains_to_params(10, 1, 20, 5.0)) == {"PSC_POSXY_P", "PSC_VELXY_P", "PSC_VELXY_I", "PSC_VELXY_D"}
    px4 = ParamMap("px4")
    assert px4.speed_params(4.0) == {"MPC_XY_CRUISE": 4.0, "MPC_XY_VEL_MAX": 4.0}


def test_bad_inputs_named():
    pm = ParamMap("px4")
    with pytest.raises(ParamError, match="MPC_XY_P"):
        pm.plan("MPC_XY_P", math.nan, 0.5)
    with pytest.raises(ParamError, match="NOT_A_PARAM"):
        pm.plan("NOT_A_PARAM", 1.0)
    with pytest.raises(ParamError, match="NOT_A_PARAM"):   # a [bounds] name neither table knows
        pm.with_limits(bounds={"NOT_A_PARAM": (0.0, 1.0)})
    assert pm.with_limits(bounds={"WPNAV_SPEED": (100.0, 500.0)}).names == pm.names  # the other autopilot's
    with pytest.raises(ParamError, match="kd_f"):
        force_pid_to_px4(1.0, 0.0, 0.0, 11.3)
    with pytest.raises(ParamError, match="autopilot"):
        ParamMap("inav")
    with pytest.raises(ParamError, match="MPC_XY_CRUISE"):
        pm.with_limits(bounds={"MPC_XY_CRUISE": (50.0, 60.0)})


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


@st.composite
def map_and_name(draw):
    pm = ParamMap(draw(st.sampled_from(["px4", "ardupilot"])))
    if draw(st.booleans()):
        name = draw(st.sampled_from(pm.names))
        lo, hi = pm.bounds(name)
        a = draw(st.floats(min_value=lo, max_value=hi))
        b = draw(st.floats(min_value=a, max_value=hi))
        pm = pm.with_limits(bounds={name: (a, b)}, max_step={name: draw(st.floats(0.001, 100.0))})
    return pm, draw(st.sampled_from(pm.names))


@settings(max_examples=300, deadline=None)
@given(map_and_name(), finite, st.one_of(st.none(), finite), st.one_of(st.none(), finite))
def test_plan_never_leaves_bounds_and_is_idempotent(mn, target, previous, original):
    pm, name = mn
    spec = pm.spec(name)
    lo, hi = pm.bounds(name)
    v = pm.plan(name, target, previous, original)
    assert lo <= v <= hi
    if previous is not None and lo <= previous <= hi:
        up_or_limited = v > previous or spec.safe_direction != "down"
        if up_or_limited:  # lowering a speed cap is the safe direction: no step limit down
            assert abs(v - previous) <= spec.max_step * (1 + 1e-9) + 1e-9
        # the writer applies the same plan to the policy's value: it changes nothing
        assert pm.plan(name, v, previous, original) == v


def test_speed_cap_steps_down_at_once_but_up_by_max_step():
    pm = ParamMap("px4").with_limits({"MPC_XY_VEL_MAX": (1.0, 12.0)}, {"MPC_XY_VEL_MAX": 4.0})
    assert pm.spec("MPC_XY_VEL_MAX").safe_direction == "down"
    assert pm.plan("MPC_XY_VEL_MAX", 1.5, present=12.0) == 1.5
    assert pm.plan("MPC_XY_VEL_MAX", 12.0, present=1.5) == 5.5
    assert pm.plan("MPC_XY_P", 0.2, present=0.95) == 0.7   # a gain: 0.25 per write both ways
    assert pm.plan("MPC_XY_VEL_MAX", 0.2, present=12.0) == 1.0   # the configured minimum


def test_config_bounds_narrow_the_table_and_step_limit():
    pm = ParamMap("px4").with_limits({"MPC_XY_CRUISE": (1.0, 12.0), "MPC_XY_P": (0.2, 2.0)},
                                     {"MPC_XY_CRUISE": 4.0})
    assert pm.bounds("MPC_XY_CRUISE") == (1.0, 12.0)          # the policy may go down to the configured 1.0
    assert pm.plan("MPC_XY_CRUISE", 1.0, present=5.0) == 1.0
    assert pm.plan("MPC_XY_P", 0.16, present=0.2) == 0.2       # never below the configured minimum
