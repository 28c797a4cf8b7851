"""Autopilot emulation: the paper's gains on the step reference, the force-PID mapping,
parameter changes acting at once, modes."""
from __future__ import annotations

import math

import pytest

from flightsw.vehicle import load_vehicle
from sim_hil.autopilot import MissionItem, force_pid_to_px4, px4_to_force_pid
from sim_hil.scenario import load_scenario, scenario_from_dict
from sim_hil.simulation import Simulation

SPHERE = load_vehicle("section7-sphere")
M = SPHERE.mass_kg
CALM = {"irradiance": {"profile": "constant"}, "sensors": {"noise": {}}}


def _run_step(gains: tuple[float, float, float] | None, t_end: float = 12.0):
    sim = Simulation(SPHERE, "step-reference")
    if gains is not None:
        for axis in ("xy", "z"):
            for k, v in force_pid_to_px4(*gains, M, axis).items():
                assert sim.set_param(k, v)
    rows = []
    while sim.t_s < t_end:
        sim.step()
        rows.append(sim.truth())
    return sim, rows


def test_mapping_round_trip_and_table1_values():
    p = force_pid_to_px4(122.8, 10.8, 150.8, M, "z")
    assert p["MPC_Z_VEL_P_ACC"] == pytest.approx(150.8 / M)
    assert px4_to_force_pid(p, M, "z") == pytest.approx((122.8, 10.8, 150.8))
    sc = load_scenario("step-reference")  # ships the Table 1 step gains
    assert px4_to_force_pid(dict(sc.params), M, "xy") == pytest.approx((122.8, 10.8, 150.8), rel=1e-9)


def test_table1_step_gains_keep_pnon_at_most_one():
    sim, rows = _run_step(None)
    pnon = [r.pnon_mech for r in rows]
    assert max(pnon) <= 1.0
    assert max(pnon) > 0.01  # the step does demand power
    alt = [-r.position_ned_m[2] for r in rows]
    assert alt[-1] == pytest.approx(6.0, abs=0.02)  # 1 m step from 5 m
    # electrical demand is recorded too (motor copper loss and static thrust cost)
    assert all(math.isfinite(r.pnon_elec) for r in rows)
    assert max(r.load_power_w for r in rows) > max(r.mech_power_w for r in rows)


def test_kp_kd_100_no_overshoot_and_pnon_at_most_one():
    sim, rows = _run_step((100.0, 0.0, 100.0))
    assert max(r.pnon_mech for r in rows) <= 1.0
    alt = [-r.position_ned_m[2] for r in rows]
    assert max(alt) <= 6.0 + 1e-3  # no overshoot
    assert alt[-1] == pytest.approx(6.0, abs=0.01)


def _force_residual(rows, dt, kp, ki, kd, extra):
    integ = 0.0
    worst = 0.0
    for prev, r in zip(rows, rows[1:]):  # the force of step r was computed from the state of prev
        e = -r.position_setpoint_ned_m[2] + prev.position_ned_m[2]  # altitude error (up)
        d_ref = 1.0 if prev.t_s > 1.0 - 1e-9 else 0.0  # the 1 m step at t = 1 s
        pid = kp * e + ki * integ - kd * (-prev.velocity_ned_m_s[2]) + extra(e, d_ref)
        worst = max(worst, abs(-r.force_setpoint_ned_n[2] - pid))
        integ += e * dt
    return worst


def test_cascade_force_equals_paper_pid_when_ki_is_zero():
    """k_I,F = 0: the PX4 cascade's vertical force is exactly k_P e - k_D v (API.md mapping)."""
    sim, rows = _run_step((100.0, 0.0, 100.0), t_end=6.0)
    assert _force_residual(rows, sim.dt_s, 100.0, 0.0, 100.0, lambda e, dr: 0.0) < 1e-6


def test_cascade_force_with_integral_has_the_documented_extra_term():
    """k_I,F > 0: F = m(VP P + VI) e + m VI P int(e) - m VP v - m VI (Delta r) (autopilot doc)."""
    sim, rows = _run_step(None, t_end=6.0)
    g = {k: sim.get_param(k) for k in ("MPC_Z_P", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC")}
    p, vp, vi = g["MPC_Z_P"], g["MPC_Z_VEL_P_ACC"], g["MPC_Z_VEL_I_ACC"]
    exact = _force_residual(rows, sim.dt_s, M * (vp * p + vi), M * vi * p, M * vp, lambda e, dr: -M * vi * dr)
    assert exact < 0.05  # integral discretisation only
    # the shipped params are Table 1's gains through the mapping: the paper's PID plus the offset
    table1 = _force_residual(rows, sim.dt_s, 122.8, 10.8, 150.8, lambda e, dr: -M * vi * dr)
    assert table1 < 0.05
    # without the integrator's offset term the forms differ by m VI Delta r (a real difference)
    assert _force_residual(rows, sim.dt_s, 122.8, 10.8, 150.8, lambda e, dr: 0.0) > 5.0


def test_param_change_takes_effect_at_next_step():
    a = Simulation(SPHERE, "step-reference")
    b = Simulation(SPHERE, "step-reference")
    a.run_until(1.5)
    b.run_until(1.5)
    assert a.truth().force_setpoint_ned_n == b.truth().force_setpoint_ned_n
    assert b.set_param("MPC_Z_VEL_P_ACC", 2.0)
    assert b.get_param("MPC_Z_VEL_P_ACC") == 2.0
    a.step()
    b.step()
    assert a.truth().force_setpoint_ned_n[2] != pytest.approx(b.truth().force_setpoint_ned_n[2], rel=1e-3)
    assert not b.set_param("MPC_Z_VEL_P_ACC", -1.0)  # out of range: refused
    assert not b.set_param("NO_SUCH_PARAM", 1.0)


def test_arm_takeoff_hold_land_disarm():
    sim = Simulation(SPHERE, scenario_from_dict(CALM))
    assert not sim.takeoff(3.0)  # not armed
    assert sim.arm()
    assert sim.takeoff(3.0)
    sim.run_until(15.0)
    s = sim.truth()
    assert s.mode == "HOLD" and not s.landed
    assert s.relative_altitude_m == pytest.approx(3.0, abs=0.15)
    assert not sim.disarm()  # refused in the air
    assert sim.land()
    sim.run_until(40.0)
    s = sim.truth()
    assert s.landed and not s.armed  # COM_DISARM_LAND
    assert s.relative_altitude_m == pytest.approx(0.0, abs=1e-6)


def test_mission_and_change_speed():
    sim = Simulation(SPHERE, scenario_from_dict({**CALM, "reference": {"auto": True, "start_alt_m": 5.0}}))
    lat, lon, _ = sim.ned_to_global(150.0, 0.0, 0.0)
    sim.set_mission([MissionItem(lat, lon, 5.0)])
    assert sim.global_to_ned(lat, lon, sim.home[2]) == pytest.approx((150.0, 0.0, 0.0), abs=1e-6)
    assert sim.start_mission()
    assert sim.change_speed(1.5)
    sim.run_until(25.0)
    v = sim.truth().velocity_ned_m_s[0]
    assert v == pytest.approx(1.5, abs=0.05)
    assert sim.change_speed(2.5)
    sim.run_until(50.0)  # drag is taken up by the velocity integrator (VI = 0.4): slow
    assert sim.truth().velocity_ned_m_s[0] == pytest.approx(2.5, abs=0.1)
    sim.run_until(110.0)
    s = sim.truth()
    assert s.mission_finished and s.mode == "HOLD"
    assert s.position_ned_m[0] == pytest.approx(150.0, abs=2.5)


def test_offboard_velocity_setpoint_and_speed_limit():
    sim = Simulation(SPHERE, scenario_from_dict({**CALM, "reference": {"auto": True, "start_alt_m": 5.0}}))
    assert not sim.set_mode("OFFBOARD") or sim.truth().mode == "OFFBOARD"
    sim.set_offboard_setpoint(velocity_ned_m_s=(4.0, 0.0, 0.0))
    assert sim.set_mode("OFFBOARD")
    sim.set_param("MPC_XY_VEL_MAX", 2.0)
    sim.run_until(20.0)
    assert sim.truth().velocity_ned_m_s[0] == pytest.approx(2.0, abs=0.05)
