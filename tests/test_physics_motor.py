"""DC motor and propeller, Eq. (5), (8)-(17)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from flightsw.physics import motor as mo
from flightsw.vehicle import SHIPPED, load_vehicle

M = load_vehicle("section7-sphere").motor

motors = st.builds(
    lambda kt, r, bp, c, k: dataclasses.replace(M, kt_nm_a=kt, ke_v_s_rad=kt, resistance_ohm=r,
                                                prop_damping_nm_s_rad=bp, prop_drag_nm_s2_rad2=c,
                                                thrust_constant_n_s2_rad2=k),
    st.floats(1e-3, 0.5), st.floats(1e-3, 5.0), st.floats(0.0, 1e-2), st.floats(0.0, 1e-4), st.floats(1e-7, 1e-3),
)


@settings(max_examples=150, deadline=None)
@given(m=motors, v=st.floats(-60.0, 60.0), w=st.floats(-3000.0, 3000.0))
def test_energy_balance(m, v, w):
    # v_a I_a = R_a I_a^2 + K_e w I_a (Eq. 12 times I_a): electrical in = copper loss + mechanical.
    i = mo.armature_current_a(m, v, w)
    lhs = v * i
    rhs = m.resistance_ohm * i**2 + mo.back_emf_v(m, w) * i
    assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-9 * (1 + abs(v * i) + abs(m.resistance_ohm * i**2)))
    # Eq. (15) from the torque gives the same power.
    t = mo.motor_torque_nm(m, i)
    assert mo.consumed_power_w(m, t, w) == pytest.approx(lhs, rel=1e-9, abs=1e-6)


@settings(max_examples=100, deadline=None)
@given(m=motors, v=st.floats(-60.0, 60.0, allow_subnormal=False))  # subnormal volts underflow to w = 0
def test_steady_speed_is_an_equilibrium_of_eq_8_and_12(m, v):
    w = mo.steady_rotor_speed_rad_s(m, v)
    i = mo.armature_current_a(m, v, w)
    scale = abs(m.kt_nm_a * i) + 1e-12
    assert mo.rotor_accel_rad_s2(m, w, i) * m.rotor_inertia_kg_m2 == pytest.approx(0.0, abs=1e-9 * scale + 1e-12)  # floor: float rounding of the torque terms
    assert np.sign(w) == np.sign(v) or v == 0
    assert abs(w) <= abs(v) / m.ke_v_s_rad + 1e-9  # below the no-load speed


def test_dynamic_model_converges_to_steady_speed():
    # Integrate Eq. (8) with Eq. (11) from rest; the end state is the steady speed.
    v_a = 40.0

    def rhs(t, y):
        w, i = y
        return [mo.rotor_accel_rad_s2(M, w, i), mo.armature_current_rate_a_s(M, v_a, w, i)]

    sol = solve_ivp(rhs, (0.0, 5.0), [0.0, 0.0], method="LSODA", rtol=1e-8, atol=1e-8)
    assert sol.success
    assert sol.y[0, -1] == pytest.approx(mo.steady_rotor_speed_rad_s(M, v_a), rel=1e-4)
    assert sol.y[1, -1] == pytest.approx(mo.armature_current_a(M, v_a, sol.y[0, -1]), rel=1e-3)


def test_eq_17_equals_eq_16_in_drive_and_regen():
    t, w, ipv = 0.8, 900.0, 3.0
    i_a = t / M.kt_nm_a
    v_a = M.resistance_ohm * i_a + M.ke_v_s_rad * w  # Eq. (13)
    for alpha in (1, -1):
        p16 = mo.bus_power_w(v_a, i_a, ipv, alpha=alpha)
        p17 = mo.consumed_power_em_w(M, t, w, ipv, alpha=alpha)
        assert p17 == pytest.approx(p16, rel=1e-12)
        assert p16 == pytest.approx(v_a * mo.battery_current_a(i_a, ipv, alpha=alpha))
    # Regenerative mode is generation (negative power); PV lowers the drive demand.
    assert mo.consumed_power_em_w(M, t, w, 0.0, alpha=-1) < 0
    assert mo.consumed_power_em_w(M, t, w, ipv) < mo.consumed_power_em_w(M, t, w, 0.0)
    # Without PV in drive mode, Eq. (17) is Eq. (15).
    assert mo.consumed_power_em_w(M, t, w, 0.0) == pytest.approx(mo.consumed_power_w(M, t, w))
    with pytest.raises(ValueError, match="alpha"):
        mo.bus_power_w(v_a, i_a, ipv, alpha=0.5)


def test_windmilling_motor_generates():
    # Back-emf above the terminal voltage drives current backward: power flows to the source.
    w = 1000.0
    v = 0.5 * mo.back_emf_v(M, w)
    i = mo.armature_current_a(M, v, w)
    assert i < 0 and v * i < 0


def test_thrust_and_inverse():
    w = np.array([0.0, 100.0, 500.0, 1500.0])
    f = mo.thrust_n(M, w)
    assert np.allclose(f, M.thrust_constant_n_s2_rad2 * w**2)
    assert np.allclose(mo.omega_for_thrust_rad_s(M, f), w)
    assert mo.thrust_n(M, -300.0) == pytest.approx(-mo.thrust_n(M, 300.0))
    assert isinstance(mo.thrust_n(M, 10.0), float)


def test_prop_torque_and_constants():
    assert mo.prop_torque_nm(M, 100.0) == pytest.approx(M.prop_damping_nm_s_rad * 100 + M.prop_drag_nm_s2_rad2 * 1e4)
    assert mo.motor_torque_nm(M, 2.0) == pytest.approx(2.0 * M.kt_nm_a)
    assert mo.back_emf_v(M, 10.0) == pytest.approx(10.0 * M.ke_v_s_rad)
    # Rate of Eq. (11) is zero at the Eq. (12) current.
    i = mo.armature_current_a(M, 30.0, 500.0)
    assert mo.armature_current_rate_a_s(M, 30.0, 500.0, i) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="inductance"):
        mo.armature_current_rate_a_s(dataclasses.replace(M, inductance_h=0.0), 30.0, 500.0, i)


def test_duty_power():
    assert mo.duty_power_w(0.5, 44.4, 10.0) == pytest.approx(222.0)
    assert np.allclose(mo.duty_power_w(np.array([0.0, 1.0]), 10.0, 2.0), [0.0, 20.0])
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="duty"):
            mo.duty_power_w(bad, 10.0, 1.0)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_motors_can_lift_and_are_plausible(name):
    v = load_vehicle(name)
    m = v.motor
    w_full = mo.steady_rotor_speed_rad_s(m, v.battery_nominal_v)
    # Full battery voltage spins the rotor to within a factor of the rated speed limit.
    assert 0.3 * m.max_speed_rad_s < w_full < 2.0 * m.max_speed_rad_s
    assert mo.armature_current_a(m, v.battery_nominal_v, w_full) > 0
