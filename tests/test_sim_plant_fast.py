"""The plant's fast step (issue 15: HIL real-time factor) is the physics of flightsw.physics, step by step
over whole flights.

:class:`CheckedPlant` is the plant with every step recomputed independently: the same RK4 step from
the same state, its derivative from :func:`flightsw.physics.rigid_body.state_derivative_6dof` and
:mod:`flightsw.physics.motor` (numpy, the paper's equations as written there), the ESC bus power and
the battery current from the equations of the module doc.  Flights (the built-in cascade flying a
mission with wind and gusts, the sphere's mission leg under clouds, the Section VII 3-DOF model, and
a HIL plant stepped by actuator outputs through a take-off and back to the ground) are flown with
it; every airborne step must agree to 1e-9.  The fast form is also compared with itself unchecked
(the check must not change the flight).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import sim_hil.simulation as simulation
from flightsw.physics import motor as pm
from flightsw.physics import rigid_body as rb
from sim_hil.hil.profile import load_profile
from sim_hil.hil.world import HilWorld
from sim_hil.plant import Plant

TOL = 1e-9


def _close(a, b) -> float:
    """Largest |a - b| / (1 + |b|) (relative for large values, absolute near zero)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b)))) if a.size else 0.0


class CheckedPlant(Plant):
    """Plant whose every free step is recomputed from flightsw.physics and compared."""

    checked = 0
    worst = 0.0

    def _reference_model(self):
        if getattr(self, "_ref_model", None) is None:
            mo = dataclasses.replace(self.vehicle.motor, thrust_constant_n_s2_rad2=self.kf,
                                     prop_drag_nm_s2_rad2=self.cq)
            params = dataclasses.replace(
                rb.rigid_body_params(self.vehicle) if self.n >= 4 else _params_from_layout(self),
                rotor_positions_m=np.array(self.pos), rotor_axes=np.array(self.axes),
                rotor_torque_sign=np.array(self.sign))
            self._ref_model = (mo, params)
        return self._ref_model

    def _reference_derivative(self, x: np.ndarray, volts: np.ndarray) -> tuple[np.ndarray, float]:
        mo, params = self._reference_model()
        w = x[12:]
        ia = pm.armature_current_a(mo, volts, w)
        thrust = pm.thrust_n(mo, w)
        torque = pm.motor_torque_nm(mo, ia)   # rotor_wrench_body applies the reaction sign
        d = np.array(rb.state_derivative_6dof(0.0, x[:12], thrust, torque, params, self.wind_ned), dtype=float)
        if self.lon:
            d[[1, 4, 6, 8, 9, 11]] = 0.0
        pe = volts * ia
        esc = float(np.sum(np.where(pe >= 0.0, pe / self.esc_eff, pe * self.esc_eff)))
        return np.concatenate([d, pm.rotor_accel_rad_s2(mo, w, ia)]), esc

    def step(self, dt, *, frozen=False):
        bat = self.battery
        x0 = np.array(self.x, dtype=float)
        vbus0 = self.out.bus_voltage_v if self.out.bus_voltage_v > 0 else bat.ocv_v()
        ocv, full = bat.ocv_v(), bat.soc_frac >= 1.0
        pv_bus, avionics = self.pv_bus_w, self.avionics_w
        i_mean = super().step(dt, frozen=frozen)
        volts = np.array(self.duty) * vbus0   # the duty the step held (set at its start)
        k1, e1 = self._reference_derivative(x0, volts)
        k2, e2 = self._reference_derivative(x0 + 0.5 * dt * k1, volts)
        k3, e3 = self._reference_derivative(x0 + 0.5 * dt * k2, volts)
        k4, e4 = self._reference_derivative(x0 + dt * k3, volts)
        xn = x0 + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

        def bat_i(esc_p):
            load = esc_p + avionics
            pv = load if full and pv_bus > load else pv_bus
            return bat.current_for_power(load - pv, ocv)[0]

        ref_i = (bat_i(e1) + 2.0 * bat_i(e2) + 2.0 * bat_i(e3) + bat_i(e4)) / 6.0
        free = not frozen and xn[2] < self.ground_d   # no ground contact clamped the result
        if free:
            err = max(_close(self.x, xn), _close([i_mean], [ref_i]))
            assert err <= TOL, f"step at x0={x0.tolist()}: fast and reference differ by {err:.3g}"
            CheckedPlant.checked += 1
            CheckedPlant.worst = max(CheckedPlant.worst, err)
        return i_mean


def _params_from_layout(pl: Plant) -> rb.RigidBodyParams:
    v = pl.vehicle
    return rb.RigidBodyParams(v.mass_kg, v.inertia_kg_m2, v.buoyancy_fraction, v.hull.frontal_area_m2,
                              v.hull.drag_coefficient, v.air_density_kg_m3, pl.pos, pl.axes, pl.sign)


def _checked(monkeypatch, make):
    with monkeypatch.context() as m:
        m.setattr(simulation, "Plant", CheckedPlant)
        obj = make()
    CheckedPlant.checked, CheckedPlant.worst = 0, 0.0
    return obj


@pytest.mark.parametrize("vehicle, scenario, seconds", [
    ("brunel-quadrotor", "gusty", 15.0),          # 6-DOF, the built-in cascade, wind and gusts
    ("section7-sphere", "demo-clouds", 15.0),     # 6-DOF sphere (two rotors) on its mission leg, clouds
    ("section7-sphere", "step-reference", 15.0),  # Section VII 3-DOF longitudinal model
])
def test_every_step_of_a_flight_is_the_physics_modules_step(monkeypatch, vehicle, scenario, seconds):
    sim = _checked(monkeypatch, lambda: simulation.Simulation(vehicle, scenario, seed=3))
    plain = simulation.Simulation(vehicle, scenario, seed=3)
    assert type(sim.plant) is CheckedPlant and type(plain.plant) is Plant
    moved = 0.0
    while sim.t_s < seconds:
        sim.step()
        plain.step()
        moved = max(moved, math.hypot(sim.plant.x[0], sim.plant.x[1]), abs(sim.plant.x[2]))
    n = int(round(seconds / sim.dt_s))
    assert CheckedPlant.checked >= 0.9 * n, (CheckedPlant.checked, n)  # airborne: (nearly) every step checked
    assert sim.plant.x == plain.plant.x   # checking does not change the flight
    assert moved > 1.0  # it flew
    print(f"{vehicle}/{scenario}: {CheckedPlant.checked} steps, worst difference {CheckedPlant.worst:.2g}")


@pytest.mark.parametrize("esc_mode", ["duty", "speed"])
def test_hil_plant_steps_are_the_physics_through_take_off_and_landing(monkeypatch, esc_mode):
    """The HIL path (actuator outputs in, ground friction, sensors out) over a climb, a lean and a
    descent back to the ground, at the PX4 bridge's step, with either kind of ESC."""
    prof = dataclasses.replace(load_profile("section7-sphere"), esc_mode=esc_mode)
    w = _checked(monkeypatch, lambda: HilWorld(prof, "demo-clouds", seed=1, dt_s=0.004))
    assert w.sim.plant.duty_mode == (esc_mode == "duty")
    hover = w.sim.plant.m * w.sim.plant.g_net / (4 * w.fmax_n)
    hover = math.sqrt(hover) if esc_mode == "duty" else hover   # duty ESCs: thrust ~ duty^2
    plan = [(2.0, [0.0] * 4), (6.0, [hover * 1.3] * 4), (8.0, [hover * 1.02, hover, hover * 0.98, hover]),
            (10.0, [hover] * 4), (22.0, [hover * 0.8] * 4)]
    top = 0.0
    for t_end, out in plan:
        while w.t_s < t_end:
            w.step(out, "px4")
            top = max(top, -w.sim.plant.x[2])
    assert top > 2.0 and w.sim.plant.on_ground  # it climbed and came down again
    assert CheckedPlant.checked > 0.5 * w.steps, (CheckedPlant.checked, w.steps)


def test_rotation_cache_follows_the_state():
    """The rotation is cached on the attitude: a state written in place (ground contact, a test,
    a restart) is seen at once."""
    w = HilWorld(load_profile("section7-sphere"), "clear-sky", seed=0)
    pl = w.sim.plant
    r0 = pl.rotation_body_to_ned()
    pl.x[8] = math.pi / 2
    r1 = pl.rotation_body_to_ned()
    assert r1 != r0 and r1[0][0] == pytest.approx(0.0, abs=1e-15) and r1[1][0] == pytest.approx(1.0)
    pl.x[3] = 2.0
    assert pl.velocity_ned() == pytest.approx((0.0, 2.0, 0.0), abs=1e-12)
    pl.x = [0.0] * len(pl.x)
    assert [c for row in pl.rotation_body_to_ned() for c in row] == pytest.approx([1, 0, 0, 0, 1, 0, 0, 0, 1])


def test_duty_escs_apply_the_firmware_output_as_their_duty():
    """esc = "duty" (the sphere's HIL profile): the output a firmware sends is the duty the plant's ESC
    applies (what flightsw reads from the firmware's outputs), v_a = duty x V_bus; thrust ~ duty^2."""
    prof = load_profile("section7-sphere")
    assert prof.esc_mode == "duty"
    w = HilWorld(prof, "clear-sky", seed=0, dt_s=0.004)
    pl = w.sim.plant
    pl.x[2], pl.on_ground = -50.0, False
    lifts = {}
    for u in (0.2, 0.3):
        for _ in range(1500):
            w.step([u] * 4, "px4")
        assert pl.duty == pytest.approx([u] * 4, abs=1e-12)
        assert pl.out.motor_voltage_v == pytest.approx([u * pl.out.bus_voltage_v] * 4, rel=0.01)
        lifts[u] = sum(pl.out.rotor_thrust_n)
    assert lifts[0.3] / lifts[0.2] == pytest.approx((0.3 / 0.2) ** 2, rel=0.1)
    # a speed-loop ESC fed the same output applies another duty (the output is a thrust command)
    ws = HilWorld(dataclasses.replace(prof, esc_mode="speed"), "clear-sky", seed=0, dt_s=0.004)
    ws.sim.plant.x[2], ws.sim.plant.on_ground = -50.0, False
    for _ in range(1500):
        ws.step([0.3] * 4, "px4")
    assert abs(ws.sim.plant.duty[0] - 0.3) > 0.1
    with pytest.raises(ValueError, match="esc_mode"):
        Plant(prof.vehicle, dataclasses.replace(w.scenario.plant, esc_mode="pwm"))
