"""The simulator facade (API.md): plant + environment + PX4-style autopilot + sensors.

Lockstep: each :meth:`Simulation.step` advances ``dt_s`` of simulated time
(environment -> faults -> reference -> autopilot -> plant RK4 -> sensors);
nothing reads a clock, so the same scenario and seed give the same run.
Pacing to the wall clock is the caller's business (the MAVLink endpoint).

``truth()`` is the exact state; ``measure()`` the same fields as sensors report
them (scenario noise, biases, dropouts, stuck values; None where the scenario
has no such sensor).  Noise is drawn once per step from the seeded generator,
so calling ``measure()`` any number of times does not change the run.

Sign conventions: NED positions/velocities; battery current positive when
discharging; PV current positive into the bus; ``pv_current_a`` is the MPPT
output current into the bus (Eq. 16's I_PV), ``pv_array_current_a`` and
``pv_voltage_v`` the array side.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Callable

import numpy as np

from flightsw.telemetry.conventions import geodetic_to_ned as global_to_ned, ned_to_geodetic as ned_to_global
from flightsw.vehicle import Vehicle, load_vehicle

from sim_hil.autopilot import MAV_CMD_NAV_WAYPOINT, Autopilot, MissionItem
from sim_hil.environment import Environment
from sim_hil.params import ParamError, ParamStore
from sim_hil.plant import Plant
from sim_hil.scenario import MEASURED_FIELDS, Scenario, load_scenario, profile_value


__all__ = ["Simulation", "VehicleState", "MissionItem", "ned_to_global", "global_to_ned"]


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One snapshot of the vehicle (truth or measured).  SI units; None = no sensor."""

    t_s: float
    position_ned_m: tuple[float, float, float] | None
    velocity_ned_m_s: tuple[float, float, float] | None
    attitude_quat_wxyz: tuple[float, float, float, float] | None
    attitude_rpy_rad: tuple[float, float, float] | None
    body_rates_rad_s: tuple[float, float, float] | None
    armed: bool
    mode: str
    landed: bool
    battery_voltage_v: float | None
    battery_current_a: float | None
    battery_remaining_frac: float | None
    battery_consumed_ah: float | None
    pv_voltage_v: float | None
    pv_current_a: float | None
    pv_power_w: float | None
    load_power_w: float | None
    motor_duty: tuple[float, ...] | None
    rotor_speed_rad_s: tuple[float, ...] | None
    esc_current_a: tuple[float, ...] | None
    esc_voltage_v: float | None
    irradiance_w_m2: float | None
    cell_temp_c: float | None
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    # --- extras for telemetry / scoring ---
    latitude_deg: float | None = None
    longitude_deg: float | None = None
    altitude_amsl_m: float | None = None
    relative_altitude_m: float | None = None
    airspeed_m_s: float | None = None
    groundspeed_m_s: float | None = None
    heading_deg: float | None = None
    pv_array_current_a: float | None = None
    pv_available_w: float | None = None
    battery_ocv_v: float | None = None
    battery_capacity_ah: float = 0.0
    battery_cells: int = 0
    motor_voltage_v: tuple[float, ...] | None = None
    armature_current_a: tuple[float, ...] | None = None
    rotor_thrust_n: tuple[float, ...] | None = None
    mech_power_w: float | None = None  # Eq. (6) P_c of the rotor thrust
    shaft_power_w: float | None = None
    esc_power_w: float | None = None
    pg_w: float | None = None  # truth P_g = PV power into the bus (available)
    pnon_mech: float | None = None  # mech_power_w / pg_w
    pnon_elec: float | None = None  # (load_power_w) / pg_w
    poa_irradiance_w_m2: float | None = None
    sun_elevation_rad: float | None = None
    sun_azimuth_rad: float | None = None
    wind_ned_m_s: tuple[float, float, float] | None = None
    mission_current_seq: int = 0
    mission_reached_seq: int = -1
    mission_finished: bool = False
    mission_count: int = 0
    speed_setpoint_m_s: float | None = None
    position_setpoint_ned_m: tuple[float, float, float] | None = None
    velocity_setpoint_ned_m_s: tuple[float, float, float] | None = None
    force_setpoint_ned_n: tuple[float, float, float] | None = None


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


_VEC_FIELDS = {"position_ned_m", "velocity_ned_m_s", "attitude_rpy_rad", "body_rates_rad_s",
               "rotor_speed_rad_s", "esc_current_a"}


class Simulation:
    """Vehicle + scenario in lockstep.  See API.md for the contract."""

    def __init__(self, vehicle: Vehicle | str | None = None, scenario: Scenario | str | None = None, *,
                 seed: int | None = None, model: str | None = None) -> None:
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        if vehicle is None:
            vehicle = scenario.vehicle
        if not isinstance(vehicle, Vehicle):
            vehicle = load_vehicle(vehicle)
        self.vehicle = vehicle
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        self.model = model or scenario.model
        self.dt_s = scenario.dt_s
        self.t_s = 0.0
        self.steps = 0
        self.home = (scenario.home.latitude_deg, scenario.home.longitude_deg, scenario.home.altitude_m)
        ss = np.random.SeedSequence(self.seed)
        env_seed, noise_seed = ss.spawn(2)
        self.env = Environment(scenario.environment, np.random.default_rng(env_seed))
        self._rng = np.random.default_rng(noise_seed)
        self.plant = Plant(vehicle, scenario.plant, model=self.model)
        self.params = ParamStore()
        self.params.update(self._vehicle_params())
        self.params.update(scenario.params)
        pl = self.plant
        self.autopilot = Autopilot(vehicle, self.params, pl.layout, reversible=pl.reversible,
                                   fmin_n=pl.fmin, fmax_n=pl.fmax, lon_only=self.model == "3dof")
        self.autopilot.home = (0.0, 0.0, pl.ground_d)
        self._listeners: list[Callable[["Simulation"], None]] = []
        self._sun = (0.0, 0.0)
        self._irr = 0.0
        self._next_pv_t = 0.0
        self._stuck: dict[int, object] = {}
        self._noise_keys = [k for k in MEASURED_FIELDS if scenario.sensors.noise.get(k, 0.0) > 0]
        self._noise = {}
        self._ref_origin = (0.0, 0.0, 0.0)
        r0 = scenario.reference
        self._follow_reference = r0.auto and not r0.waypoints and (r0.x.kind != "none" or r0.z.kind != "none")
        self._update_environment(force_pv=True)
        ref = scenario.reference
        if ref.waypoints:
            self.set_mission([
                MissionItem(*ned_to_global(self.home, w.north_m, w.east_m, 0.0)[:2], w.alt_m, MAV_CMD_NAV_WAYPOINT,
                            w.speed_m_s, w.acceptance_radius_m, w.hold_s, i)
                for i, w in enumerate(ref.waypoints)
            ])
        if ref.auto:
            self._start_airborne(ref.start_alt_m)
            if ref.waypoints:
                self.start_mission()
            else:
                self._ref_origin = (0.0, 0.0, -ref.start_alt_m)
                self._apply_reference()
                self.set_mode("OFFBOARD")
        self._draw_noise()

    # -- setup ---------------------------------------------------------------------------
    def _vehicle_params(self) -> dict[str, float]:
        b = self.vehicle.battery
        return {
            "BAT1_N_CELLS": b.cells_series, "BAT1_CAPACITY": b.capacity_ah * 1000.0,
            "BAT1_V_CHARGED": b.cell_voltage_full_v, "BAT1_V_EMPTY": b.cell_voltage_empty_v,
            "BAT1_R_INTERNAL": b.internal_resistance_ohm,
        }

    def _start_airborne(self, alt_m: float) -> None:
        x = self.plant.x
        x[2] = self.plant.ground_d - alt_m
        self.plant.on_ground = alt_m <= 0
        ap = self.autopilot
        ap.landed = alt_m <= 0
        ap.armed = True
        ap._enter("HOLD", (x[0], x[1], x[2]), 0.0)

    def add_listener(self, fn: Callable[["Simulation"], None]) -> None:
        """Call ``fn(sim)`` after every step (truth log, telemetry)."""
        self._listeners.append(fn)

    # -- API: stepping ----------------------------------------------------------------------
    def step(self, rotor_thrust_n: list[float] | None = None) -> None:
        """One step of ``dt_s``.  ``rotor_thrust_n``: per-rotor thrust commands [N] from an external
        flight controller (hardware in the loop, :mod:`sim_hil.hil`); the built-in autopilot is then
        not run and the vehicle is never frozen (ground contact holds it)."""
        dt = self.dt_s
        t = self.t_s
        self._update_environment()
        self._apply_faults(t)
        pl, ap = self.plant, self.autopilot
        if rotor_thrust_n is None:
            if self._follow_reference and ap.mode == "OFFBOARD":
                self._apply_reference()
            x = pl.x
            vel = pl.velocity_ned()
            cmd = ap.update(t, dt, (x[0], x[1], x[2]), vel, (x[6], x[7], x[8]), (x[9], x[10], x[11]), pl.on_ground)
            pl.command_thrust(cmd)
            pl.step(dt, frozen=(not ap.armed and pl.on_ground))
        else:
            pl.command_thrust(rotor_thrust_n)
            pl.step(dt)
        self.steps += 1
        self.t_s = self.steps * dt
        self._draw_noise()
        self._capture_stuck()
        for fn in self._listeners:
            fn(self)

    def _capture_stuck(self) -> None:
        """Freeze a stuck sensor at its measured value of the step its fault starts."""
        for idx, f in enumerate(self.scenario.faults):
            if f.kind == "sensor_stuck" and f.active(self.t_s) and idx not in self._stuck:
                self._stuck[idx] = getattr(self.measure(), f.field)

    def run_until(self, t_s: float) -> None:
        while self.t_s < t_s - 1e-9:
            self.step()

    def _update_environment(self, force_pv: bool = False) -> None:
        t = self.t_s
        env = self.env
        self.plant.wind_ned = env.wind_ned_m_s(t)
        if force_pv or t >= self._next_pv_t - 1e-12:
            self._next_pv_t = t + self.plant.cfg.pv_update_s
            el, az = env.sun_rad(t)
            g = env.irradiance_w_m2(t)
            self._sun, self._irr = (el, az), g
            x = self.plant.x
            pv = self.plant.pv
            beam, diff = pv.incidence(el, az, x[6], x[7], x[8])
            df = env.cfg.irradiance.diffuse_fraction
            poa = g * ((1.0 - df) * beam + df * diff)
            va = self.plant.velocity_ned()
            wn = self.plant.wind_ned
            air = math.sqrt((va[0] - wn[0]) ** 2 + (va[1] - wn[1]) ** 2 + (va[2] - wn[2]) ** 2)
            tc = pv.cell_temp_c(env.cfg.ambient_temp_c, poa, max(0.5, air))
            v, i, p = pv.operate(poa, tc)
            self.plant.set_pv(v, i, p, poa, tc)

    def _apply_faults(self, t: float) -> None:
        lost = 0
        for f in self.scenario.faults:
            if f.kind == "pv_string_loss" and f.active(t):
                lost += f.strings
        pv = self.plant.pv
        lost = min(lost, pv.strings)
        if lost != pv.strings_lost:
            pv.strings_lost = lost
            self._next_pv_t = t  # MPPT re-evaluates now

    def _apply_reference(self) -> None:
        ref = self.scenario.reference
        tau = self.t_s - ref.t_start_s
        n0, e0, d0 = self._ref_origin
        self.autopilot.set_offboard(position_ned_m=(n0 + profile_value(ref.x, tau), e0, d0 - profile_value(ref.z, tau)))

    # -- API: commands -----------------------------------------------------------------------
    def _pos(self) -> tuple[float, float, float]:
        x = self.plant.x
        return (x[0], x[1], x[2])

    def arm(self) -> bool:
        return self.autopilot.arm()

    def disarm(self) -> bool:
        return self.autopilot.disarm()

    def takeoff(self, alt_m: float | None = None) -> bool:
        if alt_m is not None and not (math.isfinite(alt_m) and alt_m > 0):
            return False
        return self.autopilot.takeoff(alt_m, self._pos(), self.t_s)

    def land(self) -> bool:
        return self.autopilot.set_mode("LAND", self._pos(), self.t_s)

    def hold(self) -> bool:
        return self.autopilot.set_mode("HOLD", self._pos(), self.t_s)

    def return_to_launch(self) -> bool:
        return self.autopilot.set_mode("RTL", self._pos(), self.t_s)

    def set_mode(self, mode: str) -> bool:
        return self.autopilot.set_mode(mode, self._pos(), self.t_s)

    def set_offboard_setpoint(self, *, position_ned_m=None, velocity_ned_m_s=None, yaw_rad=None) -> None:
        self.autopilot.set_offboard(position_ned_m, velocity_ned_m_s, yaw_rad)

    def set_mission(self, items: list[MissionItem]) -> None:
        ned = [global_to_ned(self.home, it.latitude_deg, it.longitude_deg, self.home[2] + it.relative_altitude_m)
               for it in items]
        self.autopilot.set_mission(items, ned)

    @property
    def mission(self) -> list[MissionItem]:
        return list(self.autopilot.mission)

    def clear_mission(self) -> None:
        self.autopilot.set_mission([], [])

    def set_current_mission_item(self, seq: int) -> bool:
        if not 0 <= seq < len(self.autopilot.mission):
            return False
        self.autopilot.mission_index = seq
        self.autopilot.mission_finished = False
        return True

    def start_mission(self) -> bool:
        return self.autopilot.set_mode("MISSION", self._pos(), self.t_s)

    def change_speed(self, speed_m_s: float) -> bool:
        return self.autopilot.change_speed(speed_m_s)

    def set_param(self, name: str, value: float) -> bool:
        try:
            self.params.set(name, value)
        except ParamError:
            return False
        return True

    def get_param(self, name: str) -> float:
        return self.params.get(name)

    # -- API: state ---------------------------------------------------------------------------
    def truth(self) -> VehicleState:
        pl, ap, o = self.plant, self.autopilot, self.plant.out
        x = pl.x
        n = pl.n
        pos = (x[0], x[1], x[2])
        vel = pl.velocity_ned()
        rpy = (x[6], x[7], x[8])
        bat = pl.battery
        lat, lon, alt = ned_to_global(self.home, *pos)
        wn = pl.wind_ned
        air = math.sqrt((vel[0] - wn[0]) ** 2 + (vel[1] - wn[1]) ** 2 + (vel[2] - wn[2]) ** 2)
        pg = o.pv_available_w
        last = ap.last
        return VehicleState(
            t_s=self.t_s, position_ned_m=pos, velocity_ned_m_s=vel, attitude_quat_wxyz=_quat(*rpy),
            attitude_rpy_rad=rpy, body_rates_rad_s=(x[9], x[10], x[11]), armed=ap.armed, mode=ap.mode,
            landed=ap.landed, battery_voltage_v=o.bus_voltage_v, battery_current_a=o.battery_current_a,
            battery_remaining_frac=bat.soc_frac, battery_consumed_ah=bat.consumed_ah,
            pv_voltage_v=o.pv_voltage_v, pv_current_a=o.pv_bus_current_a, pv_power_w=o.pv_bus_power_w,
            load_power_w=o.load_power_w, motor_duty=tuple(o.duty), rotor_speed_rad_s=tuple(x[12:12 + n]),
            esc_current_a=tuple(o.esc_current_a), esc_voltage_v=o.bus_voltage_v, irradiance_w_m2=self._irr,
            cell_temp_c=o.cell_temp_c, home_lat_deg=self.home[0], home_lon_deg=self.home[1], home_alt_m=self.home[2],
            latitude_deg=lat, longitude_deg=lon, altitude_amsl_m=alt, relative_altitude_m=pl.ground_d - pos[2],
            airspeed_m_s=air, groundspeed_m_s=math.hypot(vel[0], vel[1]),
            heading_deg=math.degrees(rpy[2]) % 360.0, pv_array_current_a=o.pv_array_current_a,
            pv_available_w=pg, battery_ocv_v=bat.ocv_v(), battery_capacity_ah=bat.capacity_ah,
            battery_cells=self.vehicle.battery.cells_series, motor_voltage_v=tuple(o.motor_voltage_v),
            armature_current_a=tuple(o.armature_current_a), rotor_thrust_n=tuple(o.rotor_thrust_n),
            mech_power_w=o.mech_power_w, shaft_power_w=o.shaft_power_w, esc_power_w=o.esc_power_w, pg_w=pg,
            pnon_mech=(o.mech_power_w / pg) if pg > 1e-9 else None,
            pnon_elec=(o.load_power_w / pg) if pg > 1e-9 else None,
            poa_irradiance_w_m2=o.poa_irradiance_w_m2, sun_elevation_rad=self._sun[0], sun_azimuth_rad=self._sun[1],
            wind_ned_m_s=wn, mission_current_seq=min(ap.mission_index, max(0, len(ap.mission) - 1)),
            mission_reached_seq=ap.mission_reached_seq, mission_finished=ap.mission_finished,
            mission_count=len(ap.mission),
            speed_setpoint_m_s=ap._cruise() if ap.mode in ("MISSION", "RTL") else None,
            position_setpoint_ned_m=last.get("p_sp_ned"), velocity_setpoint_ned_m_s=last.get("v_sp_ned"),
            force_setpoint_ned_n=last.get("force_ned_n"),
        )

    def _draw_noise(self) -> None:
        """One standard-normal draw per measured component for this step."""
        z = self._rng.standard_normal(3 * len(self._noise_keys) + 2 * 8)
        self._z = z

    def measure(self) -> VehicleState:
        """Truth with the scenario's sensor noise, biases, dropouts and stuck values."""
        tr = self.truth()
        sc = self.scenario.sensors
        noise, bias = sc.noise, sc.bias
        z = self._z
        j = 0
        ch: dict[str, object] = {}
        for k in self._noise_keys:
            val = getattr(tr, k)
            s = noise[k]
            b = bias.get(k, 0.0)
            if val is None:
                j += 3
                continue
            if isinstance(val, tuple):
                vals = []
                for i, c in enumerate(val):
                    zz = z[j + i] if i < 3 else z[(j + i * 7) % len(z)]
                    vals.append(c + b + s * float(zz))
                ch[k] = tuple(vals)
            else:
                ch[k] = val + b + s * float(z[j])
            j += 3
        for k, b in bias.items():
            if k not in ch and getattr(tr, k) is not None:
                v = getattr(tr, k)
                ch[k] = tuple(c + b for c in v) if isinstance(v, tuple) else v + b
        if "battery_remaining_frac" in ch:
            ch["battery_remaining_frac"] = min(1.0, max(0.0, ch["battery_remaining_frac"]))
        if "pv_voltage_v" in ch or "pv_current_a" in ch:
            pv_v = ch.get("pv_voltage_v", tr.pv_voltage_v)
            pv_i = ch.get("pv_current_a", tr.pv_current_a)
            ch["pv_power_w"] = tr.battery_voltage_v * pv_i if pv_i is not None else None
            del pv_v
        if not sc.pv:
            ch.update(pv_voltage_v=None, pv_current_a=None, pv_power_w=None, pv_array_current_a=None)
        t = self.t_s
        for idx, f in enumerate(self.scenario.faults):
            if f.kind == "pv_string_loss":
                continue
            if f.active(t):
                if f.kind == "sensor_dropout":
                    ch[f.field] = None
                elif idx in self._stuck:  # captured in step() when the fault began
                    ch[f.field] = self._stuck[idx]
        # truth-only fields are not measured
        ch.update(pg_w=None, pnon_mech=None, pnon_elec=None, mech_power_w=None, wind_ned_m_s=None,
                  pv_available_w=None, shaft_power_w=None, poa_irradiance_w_m2=None, rotor_thrust_n=None,
                  armature_current_a=None, battery_ocv_v=None)
        return replace(tr, **ch)

    # -- helpers ----------------------------------------------------------------------------------
    def ned_to_global(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        return ned_to_global(self.home, n, e, d)

    def global_to_ned(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        return global_to_ned(self.home, lat, lon, alt)


STATE_FIELDS = tuple(f.name for f in fields(VehicleState))
