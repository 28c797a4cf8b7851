"""brunel-quadrotor in sim_hil's own PX4-like cascade (sim_hil/autopilot.py).

Before the fix the shipped (neutrally buoyant) quadrotor diverged from t = 0 of demo-clouds: the
thrust-direction attitude set-point of a vehicle whose force set-point is nearly horizontal flipped
between +- MPC_TILTMAX_AIR every few steps, duties alternated at +-1, it flipped over by 5 s and
drew 330 A.  These flights check attitude, hold, duty and battery current on the plant's truth.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flightsw.vehicle import load_vehicle
from sim_hil.scenario import load_scenario
from sim_hil.simulation import Simulation

# the vehicle's physical battery current range: four motors at full speed draw about 15 A each
# (steady torque b w + c w^2 at 1100 rad/s over K_t), so about 66 A from the bus with the
# avionics; the PV can push at most its MPP power back into the pack
STEADY_MAX_A = 70.0
# charging: the PV's 6 A into the pack, plus a few amperes braking a reversing rotor (3D ESCs); the
# old cascade 'charged' at -70 to -83 A with the rotors chattering through zero
REGEN_MIN_A = -15.0


def _vehicle(buoyancy: float | None = None):
    v = load_vehicle("brunel-quadrotor")
    return v if buoyancy is None else dataclasses.replace(v, buoyancy_fraction=buoyancy)


def _scenario(*, airborne: bool = True, reversible: bool | None = None):
    sc = load_scenario("demo-clouds")
    if not airborne:
        sc = dataclasses.replace(sc, reference=dataclasses.replace(sc.reference, auto=False, waypoints=()))
    if reversible is not None:
        sc = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, reversible_rotors=reversible))
    return sc


class _Watch:
    """Extremes of the truth over a flight (after ``settle_s`` for the battery current: the plant
    starts airborne with the rotors stopped, and spinning four rotors up from rest at the ESC
    current limit is a start transient, not flight)."""

    def __init__(self, sim: Simulation, settle_s: float = 2.0) -> None:
        self.sim, self.settle = sim, settle_s
        self.att = 0.0
        self.duty_min = math.inf
        self.i_max, self.i_min = -math.inf, math.inf
        self.z_err = 0.0
        self.z_ref: float | None = None
        self.i_peak = 0.0
        self.t_over = 0.0  # time above the steady range [s]
        sim.add_listener(self._on_step)

    def _on_step(self, sim: Simulation) -> None:
        x, o = sim.plant.x, sim.plant.out
        self.att = max(self.att, abs(x[6]), abs(x[7]))
        self.duty_min = min(self.duty_min, min(o.duty))
        self.i_peak = max(self.i_peak, abs(o.battery_current_a))
        if abs(o.battery_current_a) > STEADY_MAX_A:
            self.t_over += sim.dt_s
        if sim.t_s >= self.settle:
            self.i_max = max(self.i_max, o.battery_current_a)
            self.i_min = min(self.i_min, o.battery_current_a)
        if self.z_ref is not None:
            self.z_err = max(self.z_err, abs(x[2] - self.z_ref))


@pytest.mark.parametrize("upset", [False, True])
def test_shipped_quadrotor_holds_demo_clouds_60s(upset):
    """Shipped vehicle (buoyancy 1.0), demo-clouds from 10 m for 60 s: level, on station, battery
    current in the vehicle's range (before the fix: roll -165 rad, 330 A, duty +-1).  Undisturbed it
    never drives a rotor backwards; upset (0.2 rad off level in roll and pitch, 0.3 rad in yaw) it is
    level again within 10 s: the plant gives this hull 3D ESCs (buoyancy >= 0.9), and at zero
    collective a moment needs a rotor reversed."""
    sim = Simulation(_vehicle(), _scenario())
    if upset:
        sim.plant.x[6], sim.plant.x[7], sim.plant.x[8] = 0.2, -0.2, 0.3
    w = _Watch(sim)
    w.z_ref = sim.plant.x[2]
    n0, e0 = sim.plant.x[0], sim.plant.x[1]
    sim.run_until(10.0)
    assert max(abs(sim.plant.x[6]), abs(sim.plant.x[7])) < 0.02
    sim.run_until(60.0)
    x = sim.plant.x
    assert w.att < (0.21 if upset else 0.5)
    if not upset:
        assert w.duty_min >= 0.0
    assert w.duty_min >= -1.0
    assert REGEN_MIN_A <= w.i_min and w.i_max <= STEADY_MAX_A
    assert w.z_err < 0.5
    assert math.hypot(x[0] - n0, x[1] - e0) < 0.5
    assert abs(x[8] - (0.3 if upset else 0.0)) < 0.05
    assert all(math.isfinite(c) for c in x)


def test_one_way_escs_fly_the_demo_leg():
    """With net weight (buoyancy 0.8, as the HIL profile flies it; one-way ESCs by the plant's
    rule) the cascade flies demo-clouds' leg north at the scenario's 2.8 m/s cruise at 10 m, and no
    rotor is ever driven backwards."""
    sim = Simulation(_vehicle(0.8), _scenario())
    assert not sim.plant.reversible and sim.autopilot.fmin == 0.0
    w = _Watch(sim)
    sim.run_until(10.0)
    w.z_ref = -10.0
    sim.run_until(60.0)
    x = sim.plant.x
    vn = sim.plant.velocity_ned()[0]
    assert w.duty_min >= 0.0
    assert w.att < math.radians(sim.params.values["MPC_TILTMAX_AIR"]) + 0.05
    assert w.i_max <= STEADY_MAX_A
    assert w.z_err < 0.5
    assert x[0] > 130.0 and abs(vn - 2.8) < 0.1 and abs(x[1]) < 0.5


def test_shipped_quadrotor_takes_off_holds_and_lands():
    """From the ground: arm, take off to 10 m, hold 20 s level, land and disarm (buoyancy 1.0: the
    3D ESCs push it down to land).  Battery current: the spin-ups from rest at take-off and landing
    run the four ESCs at their current limit for a few steps; otherwise within the steady range (the
    yaw loop at zero thrust chattered at 75 A in HOLD before the yaw moment was filtered)."""
    sim = Simulation(_vehicle(), _scenario(airborne=False))
    w = _Watch(sim, settle_s=math.inf)
    assert sim.arm() and sim.takeoff(10.0)
    sim.run_until(12.0)
    assert sim.autopilot.mode == "HOLD"
    w.z_ref = -10.0
    sim.run_until(30.0)
    assert w.z_err < 0.2 and w.att < 0.05
    w.z_ref = None
    assert sim.land()
    sim.run_until(60.0)
    assert sim.autopilot.landed and not sim.autopilot.armed
    assert w.att < 0.05
    assert w.i_peak <= 4 * sim.plant.cfg.esc_current_limit_a
    assert w.t_over < 0.25


@pytest.mark.parametrize("reversible", [False, True])
def test_mixer_stays_in_the_rotor_range_and_keeps_roll_pitch_first(reversible):
    """The tilt mixer on random (collective, moments): every rotor within [fmin, fmax] (0 on one-way
    ESCs: never a reverse command), and when yaw has no room the roll/pitch moment is still the one
    asked for (desaturation takes yaw first)."""
    sim = Simulation(_vehicle(), _scenario(reversible=reversible))
    ap = sim.autopilot
    assert ap.kind == "tilt"
    rng = np.random.default_rng(3)
    lo, hi = ap.fmin, ap.fmax
    assert lo == (-hi if reversible else 0.0)
    alloc = ap.alloc
    for _ in range(400):
        coll = float(rng.uniform(-30.0, 60.0))
        mom = tuple(float(c) for c in rng.normal(0.0, [20.0, 20.0, 2.0]))
        f = ap._mix_tilt(coll if reversible else max(0.0, coll), mom)
        assert all(lo - 1e-9 <= c <= hi + 1e-9 for c in f)
    # a small roll/pitch moment with a large yaw demand: roll/pitch exact, yaw limited
    f = ap._mix_tilt(20.0, (5.0, -4.0, 50.0))
    m = alloc[3:6] @ np.asarray(f)
    assert m[0] == pytest.approx(5.0, abs=1e-6) and m[1] == pytest.approx(-4.0, abs=1e-6)
    assert 0.0 < m[2] < 50.0
