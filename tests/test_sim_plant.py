"""Plant: RK4 accuracy, agreement with flightsw.physics, bus/energy balance, buoyancy."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flightsw.physics import motor as pm
from flightsw.physics import rigid_body as rb
from flightsw.vehicle import load_vehicle, with_overrides
from sim_hil.plant import Plant, PlantConfig
from sim_hil.scenario import scenario_from_dict
from sim_hil.simulation import Simulation

SPHERE = load_vehicle("section7-sphere")
CALM = {"irradiance": {"profile": "constant"}, "sensors": {"noise": {}}}


def _coast_error(dt: float) -> float:
    """Drag-only deceleration from 4 m/s: m du/dt = -k u^2 has x(t) = (m/k) ln(1 + k u0 t / m)."""
    pl = Plant(SPHERE, PlantConfig(), model="6dof")
    pl.x[2] = -10.0  # airborne
    pl.on_ground = False
    u0, t_end = 4.0, 2.0
    pl.x[3] = u0
    for _ in range(round(t_end / dt)):
        pl.step(dt)
    k, m = pl.kdrag, pl.m
    exact = (m / k) * math.log(1.0 + k * u0 * t_end / m)
    return abs(pl.x[0] - exact)


def test_rk4_converges_with_fourth_order():
    e1, e2, e3 = _coast_error(0.4), _coast_error(0.2), _coast_error(0.1)
    assert e1 > e2 > e3
    order = math.log2(e2 / e3)
    assert 3.5 < order < 4.6, (e1, e2, e3, order)


def test_fast_derivative_matches_physics_module():
    quad = load_vehicle("brunel-quadrotor")  # four rotors: layout from rigid_body_params
    pl = Plant(quad, PlantConfig(), model="6dof")
    params = rb.rigid_body_params(quad)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = list(rng.normal(0, 0.5, 12 + 4))
        x[12:] = list(rng.uniform(200, 900, 4))
        volts = list(rng.uniform(5, 15, 4))
        wind = tuple(rng.normal(0, 2, 3))
        pl.wind_ned = wind
        dx, _ = pl.derivative(x, volts)
        w = np.array(x[12:])
        ia = pm.armature_current_a(quad.motor, np.array(volts), w)
        thrust = pm.thrust_n(quad.motor, w)
        torque = pm.motor_torque_nm(quad.motor, ia)
        ref = rb.state_derivative_6dof(0.0, x[:12], thrust, torque, params, wind)
        np.testing.assert_allclose(dx[:12], ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(dx[12:], pm.rotor_accel_rad_s2(quad.motor, w, ia), rtol=1e-9)


def test_3dof_is_the_longitudinal_model():
    pl = Plant(SPHERE, PlantConfig(), model="3dof")
    params = rb.rigid_body_params(SPHERE)
    x = [1.0, 0.0, -3.0, 1.5, 0.0, -0.4, 0.0, 0.2, 0.0, 0.0, 0.1, 0.0, 800.0, -600.0]
    volts = [20.0, -10.0]
    pl.wind_ned = (1.0, 0.0, 0.0)
    dx, _ = pl.derivative(x, volts)
    w = np.array(x[12:])
    thrust = pm.thrust_n(SPHERE.motor, w)
    fb = sum(t * np.array(a) for t, a in zip(thrust, pl.axes))
    my = sum(t * c[1] for t, c in zip(thrust, pl.arm))
    ref = rb.longitudinal_derivative(0.0, [x[0], x[2], x[3], x[5], x[7], x[10]], (fb[0], fb[2]), my, params, 1.0)
    np.testing.assert_allclose([dx[0], dx[2], dx[3], dx[5], dx[7], dx[10]], ref, rtol=1e-9, atol=1e-12)
    assert dx[1] == dx[4] == dx[6] == dx[8] == dx[9] == dx[11] == 0.0


def test_bus_balance_and_charge_integral():
    sc = scenario_from_dict({**CALM, "reference": {"auto": True, "start_alt_m": 5.0,
                                                   "x": {"kind": "step", "amplitude_m": 3.0}}})
    sim = Simulation(SPHERE, sc)
    charge_ah = 0.0
    q0 = sim.plant.battery.consumed_ah
    for _ in range(600):
        sim.step()
        s = sim.truth()
        # Eq. (16): V I_b = load - PV into the bus; V = OCV - R I_b
        assert s.battery_voltage_v * s.battery_current_a == pytest.approx(s.load_power_w - s.pv_power_w, abs=1e-6)
        assert s.battery_voltage_v == pytest.approx(s.battery_ocv_v - SPHERE.battery.internal_resistance_ohm * s.battery_current_a, abs=1e-9)
        assert s.load_power_w == pytest.approx(s.esc_power_w + SPHERE.avionics_power_w)
        assert s.battery_voltage_v * sum(s.esc_current_a) == pytest.approx(s.esc_power_w, rel=1e-9, abs=1e-9)
        charge_ah += sim.plant.battery.current_a * sim.dt_s / 3600.0
    assert sim.plant.battery.consumed_ah - q0 == pytest.approx(charge_ah, rel=1e-12, abs=1e-12)
    assert max(abs(c) for c in sim.truth().rotor_thrust_n) >= 0.0


def test_neutral_buoyancy_holds_and_partial_buoyancy_sinks():
    sc = scenario_from_dict({**CALM, "reference": {"auto": True, "start_alt_m": 10.0}})
    sim = Simulation(SPHERE, sc)
    sim.disarm()  # refused in flight (PX4), so force the rotors off instead:
    sim.autopilot.disarm(force=True)
    sim.run_until(10.0)
    s = sim.truth()
    assert s.position_ned_m[2] == pytest.approx(-10.0, abs=1e-9)  # B = m g: no net force
    assert max(abs(c) for c in s.velocity_ned_m_s) < 1e-9
    heavy = with_overrides(SPHERE, buoyancy_fraction=0.9)
    sim = Simulation(heavy, sc)
    sim.autopilot.disarm(force=True)
    sim.run_until(0.5)
    # free fall of the unbuoyed weight: d = 1/2 (1 - B/mg) g t^2 (drag is tiny at these speeds)
    drop = sim.truth().position_ned_m[2] + 10.0
    assert drop == pytest.approx(0.5 * 0.1 * 9.80665 * 0.25, rel=0.02)


def test_hover_on_neutral_buoyancy_draws_only_avionics():
    sc = scenario_from_dict({**CALM, "reference": {"auto": True, "start_alt_m": 8.0}})
    sim = Simulation(SPHERE, sc)
    sim.run_until(5.0)
    s = sim.truth()
    assert s.position_ned_m[2] == pytest.approx(-8.0, abs=1e-3)
    assert s.load_power_w == pytest.approx(SPHERE.avionics_power_w, abs=0.5)
    assert s.pv_power_w > 0.8 * SPHERE.solar_power_w * 0.9  # near eta G A_PV (hot cells lose a little)
