"""Rigid-body dynamics, Eq. (1)-(6) and the Section VII longitudinal form."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightsw.physics import rigid_body as rb
from flightsw.vehicle import SHIPPED, load_vehicle, with_overrides

angles = st.floats(-math.pi, math.pi)
pitches = st.floats(-1.5, 1.5)  # away from gimbal lock
vec3 = st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3)


@pytest.fixture(scope="module")
def sphere() -> rb.RigidBodyParams:
    return rb.rigid_body_params(load_vehicle("section7-sphere"))


@settings(max_examples=200, deadline=None)
@given(roll=angles, pitch=angles, yaw=angles)
def test_rotation_orthonormal_det_plus_one(roll, pitch, yaw):
    h = rb.rotation_inertial_to_body(roll, pitch, yaw)
    assert np.allclose(h @ h.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(h) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(rb.rotation_body_to_inertial(roll, pitch, yaw), h.T)


def test_rotation_is_yaw_then_pitch_then_roll():
    # Heading east (yaw 90 deg): north lies on the body's left (-y).
    h = rb.rotation_inertial_to_body(0.0, 0.0, math.pi / 2)
    assert np.allclose(h @ [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], atol=1e-12)
    # Nose up 30 deg: gravity (down) has a component along body -x.
    h = rb.rotation_inertial_to_body(0.0, math.radians(30), 0.0)
    assert np.allclose(h @ [0.0, 0.0, 1.0], [-0.5, 0.0, math.cos(math.radians(30))], atol=1e-12)
    # Product of the three single-angle rotations (Section III).
    r, p, y = 0.3, -0.4, 1.1
    hx = rb.rotation_inertial_to_body(r, 0.0, 0.0)
    hy = rb.rotation_inertial_to_body(0.0, p, 0.0)
    hz = rb.rotation_inertial_to_body(0.0, 0.0, y)
    assert np.allclose(rb.rotation_inertial_to_body(r, p, y), hx @ hy @ hz)
    # Batched angles.
    hs = rb.rotation_inertial_to_body(np.zeros(4), np.zeros(4), np.linspace(0, 1, 4))
    assert hs.shape == (4, 3, 3)


@settings(max_examples=100, deadline=None)
@given(roll=angles, pitch=pitches, rates=vec3)
def test_euler_rate_maps_are_inverse(roll, pitch, rates):
    body = rb.body_rates_from_euler_rates(roll, pitch, rates)
    back = rb.euler_rates_from_body_rates(roll, pitch, body)
    assert np.allclose(back, rates, atol=1e-9 * (1 + 1 / math.cos(pitch) ** 2))


@settings(max_examples=50, deadline=None)
@given(roll=angles, pitch=pitches, yaw=angles, w=vec3)
def test_euler_rates_consistent_with_rotation_kinematics(roll, pitch, yaw, w):
    # dH_I^B/dt = -w~ H_I^B (Section III) when the angles move at L_B^I w.
    rates = rb.euler_rates_from_body_rates(roll, pitch, w)
    dt = 1e-6
    h0 = rb.rotation_inertial_to_body(roll, pitch, yaw)
    h1 = rb.rotation_inertial_to_body(*(np.array([roll, pitch, yaw]) + dt * rates))
    h_m = rb.rotation_inertial_to_body(*(np.array([roll, pitch, yaw]) - dt * rates))
    dh = (h1 - h_m) / (2 * dt)
    assert np.allclose(dh, -rb.skew(w) @ h0, atol=1e-5 * (1 + np.abs(rates).max()))


def test_gimbal_lock_is_refused():
    with pytest.raises(ValueError, match="gimbal"):
        rb.euler_rates_from_body_rates(0.0, math.pi / 2, [0.0, 0.0, 1.0])


@settings(max_examples=50, deadline=None)
@given(a=vec3, b=vec3)
def test_skew_is_cross_product(a, b):
    assert np.allclose(rb.skew(a) @ b, np.cross(a, b))


def test_neutral_buoyancy_rest_is_equilibrium(sphere):
    dx = rb.state_derivative_6dof(0.0, np.zeros(12), [0.0, 0.0], [0.0, 0.0], sphere)
    assert np.allclose(dx, 0.0)


def test_partial_buoyancy_hover_needs_net_weight_thrust():
    v = with_overrides(load_vehicle("brunel-quadrotor"), buoyancy_fraction=0.7)
    p = rb.rigid_body_params(v)
    f_each = 0.3 * v.mass_kg * p.g_m_s2 / 4
    dx = rb.state_derivative_6dof(0.0, np.zeros(12), [f_each] * 4, [0.0] * 4, p)
    assert np.allclose(dx, 0.0, atol=1e-12)
    # Without thrust it sinks at (1 - B/mg) g.
    dx = rb.state_derivative_6dof(0.0, np.zeros(12), [0.0] * 4, [0.0] * 4, p)
    assert dx[5] == pytest.approx(0.3 * p.g_m_s2)


def test_drag_on_air_relative_velocity_and_its_power(sphere):
    x = np.zeros(12)
    x[3] = 4.0  # 4 m/s forward, no wind
    dx = rb.state_derivative_6dof(0.0, x, [0.0, 0.0], [0.0, 0.0], sphere)
    drag = 0.5 * sphere.air_density_kg_m3 * sphere.drag_coefficient * sphere.frontal_area_m2 * 16.0
    assert dx[3] == pytest.approx(-drag / sphere.mass_kg)
    assert dx[0] == pytest.approx(4.0)
    # Kinetic-energy rate equals the (negative) drag power 1/2 rho Cd A v^3 of Section VI.
    assert sphere.mass_kg * x[3] * dx[3] == pytest.approx(-drag * 4.0)
    # Moving with the wind: no drag.
    dx = rb.state_derivative_6dof(0.0, x, [0.0, 0.0], [0.0, 0.0], sphere, wind_ned_m_s=(4.0, 0.0, 0.0))
    assert dx[3] == pytest.approx(0.0)
    # At rest in a wind from the south (blowing north): pushed north.
    dx = rb.state_derivative_6dof(0.0, np.zeros(12), [0.0, 0.0], [0.0, 0.0], sphere, wind_ned_m_s=(3.0, 0.0, 0.0))
    assert dx[3] > 0


def test_tilted_rotors_and_moments(sphere):
    # Rotor 0: lift at +x arm (thrust -z); rotor 1: pusher (tilt 90 deg, thrust +x).
    assert np.allclose(sphere.rotor_axes, [[0, 0, -1], [1, 0, 0]], atol=1e-12)
    l_m = 1.65
    f, m = rb.rotor_wrench_body([10.0, 0.0], [0.0, 0.0], sphere)
    assert np.allclose(f, [0, 0, -10.0]) and np.allclose(m, [0, l_m * 10.0, 0])  # k l w^2 pitch moment
    f, m = rb.rotor_wrench_body([0.0, 5.0], [0.0, 0.0], sphere)
    assert np.allclose(f, [5.0, 0, 0]) and np.allclose(m, 0.0, atol=1e-12)
    # Reaction torque acts along the rotor axis with the rotor's sign.
    f, m = rb.rotor_wrench_body([0.0, 0.0], [0.2, 0.3], sphere)
    assert np.allclose(m, [-0.3, 0.0, -0.2])
    with pytest.raises(ValueError, match="2 rotor"):
        rb.rotor_wrench_body([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], sphere)


def test_quadrotor_layout_balances():
    p = rb.rigid_body_params(load_vehicle("brunel-quadrotor"))
    f, m = rb.rotor_wrench_body([5.0] * 4, [0.1] * 4, p)
    assert np.allclose(f, [0, 0, -20.0]) and np.allclose(m, 0.0, atol=1e-12)  # equal rotors: no moment
    dx = rb.state_derivative_6dof(0.0, np.zeros(12), [6.0, 5.0, 4.0, 5.0], [0.0] * 4, p)
    assert dx[10] != 0.0 and dx[9] == pytest.approx(0.0, abs=1e-12)  # front/back difference pitches only


@settings(max_examples=60, deadline=None)
@given(u=st.floats(-6, 6), w=st.floats(-3, 3), theta=st.floats(-1.2, 1.2), q=st.floats(-1, 1),
       fx=st.floats(-50, 50), fz=st.floats(-50, 50), my=st.floats(-20, 20), wind=st.floats(-4, 4),
       bf=st.floats(0.0, 1.2))
def test_longitudinal_3dof_matches_6dof_in_the_plane(u, w, theta, q, fx, fz, my, wind, bf):
    v = load_vehicle("section7-sphere")
    p = dataclasses.replace(rb.rigid_body_params(v), buoyancy_fraction=bf)
    x3 = np.array([1.0, -2.0, u, w, theta, q])
    d3 = rb.longitudinal_derivative(0.0, x3, [fx, fz], my, p, wind_x_m_s=wind)
    # The same wrench through the 6-DOF model: a custom rotor set producing (fx, 0, fz) and (0, my, 0).
    p6 = dataclasses.replace(p, rotor_positions_m=np.zeros((3, 3)), rotor_axes=np.eye(3),
                             rotor_torque_sign=np.ones(3))
    x6 = np.zeros(12)
    x6[[0, 2, 3, 5, 7, 10]] = [1.0, -2.0, u, w, theta, q]
    d6 = rb.state_derivative_6dof(0.0, x6, [fx, 0.0, fz], [0.0, my, 0.0], p6, wind_ned_m_s=(wind, 0.0, 0.0))
    assert np.allclose(d3, d6[[0, 2, 3, 5, 7, 10]], rtol=1e-10, atol=1e-10)
    assert np.allclose(d6[[1, 4, 6, 8, 9, 11]], 0.0, atol=1e-10)


def test_section7_neutral_buoyancy_longitudinal_rest(sphere):
    d = rb.longitudinal_derivative(0.0, np.array([0, 0, 0, 0, 0.3, 0]), [0.0, 0.0], 0.0, sphere)
    assert np.allclose(d, 0.0)  # B = m g: no attitude-dependent gravity term
    d = rb.longitudinal_derivative(0.0, np.zeros(6), [0.0, 0.0], 2.76, sphere)
    assert d[5] == pytest.approx(1.0)  # q_dot = M / I_B with I_B = 2.76


def test_mechanical_power_eq_6():
    assert rb.mechanical_power_w([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]) == pytest.approx(32.0)
    assert rb.mechanical_power_w([1, 0, 0], [2, 0, 0], [0, 0, 3], [0, 0, 4]) == pytest.approx(14.0)
    f = np.array([[1.0, 0, 0], [0, 2.0, 0]])
    v = np.array([[3.0, 0, 0], [0, 4.0, 0]])
    assert np.allclose(rb.mechanical_power_w(f, v), [3.0, 8.0])


@pytest.mark.parametrize("name", SHIPPED)
def test_params_of_shipped_vehicles(name):
    v = load_vehicle(name)
    p = rb.rigid_body_params(v)
    assert p.rotor_count == v.rotors.count
    assert np.allclose(np.linalg.norm(p.rotor_axes, axis=1), 1.0)
    assert np.allclose(np.linalg.norm(p.rotor_positions_m, axis=1), v.rotors.arm_length_m)
    assert p.mass_kg == v.mass_kg and p.buoyancy_fraction == v.buoyancy_fraction
    with pytest.raises(ValueError, match="inertia"):
        dataclasses.replace(p, inertia_kg_m2=np.array([1.0, -1.0, 1.0]))
