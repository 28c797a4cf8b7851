"""The plant stepped by a flight controller's actuator outputs, and the sensors it reads.

Pure (no sockets, no clocks): :class:`HilWorld` wraps :class:`sim_hil.simulation.Simulation`
(plant, environment, PV, battery, scenario noise and faults) with its built-in autopilot bypassed
(``Simulation.step(rotor_thrust_n)``) and computes what an IMU, magnetometer, barometer and GPS on
the vehicle read.  The bridges (:mod:`sim_hil.hil.ardupilot_json`, :mod:`sim_hil.hil.px4_simulator`)
only encode it.

Conventions (both firmwares use them): positions and velocities NED [m, m/s] from home; body frame
FRD (x forward, y right, z down); quaternion (w, x, y, z) rotating body to NED; gyro = body rates
(p, q, r) [rad/s]; accelerometer = specific force in the body frame [m/s^2], i.e. kinematic
acceleration minus gravity (the buoyancy and ground reaction are felt, gravity is not): at rest
level it reads (0, 0, -g).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from flightsw.vehicle import GRAVITY_M_S2

from sim_hil.hil.profile import HilProfile
from sim_hil.scenario import Reference, Scenario, load_scenario
from sim_hil.simulation import Simulation
from sim_hil.simulation import _quat as quat_wxyz  # body->NED (w, x, y, z) of ZYX Euler angles

#: Earth's field at the shipped scenarios' home (Uxbridge, 51.53 N 0.48 W, WMM 2025 rounded):
#: declination +1.0 deg, inclination 66.4 deg, 0.49 gauss.  Fixed: the vehicle never leaves the area.
MAG_DECLINATION_RAD = math.radians(1.0)
MAG_INCLINATION_RAD = math.radians(66.4)
MAG_TOTAL_GAUSS = 0.49
ACCEL_NOISE_M_S2 = 0.02      # one-sigma accelerometer noise (no scenario field measures it)
MAG_NOISE_GAUSS = 0.002
BARO_NOISE_PA = 1.0
SEA_LEVEL_PA = 101325.0
SEA_LEVEL_K = 288.15


def mag_field_ned_gauss() -> tuple[float, float, float]:
    h = MAG_TOTAL_GAUSS * math.cos(MAG_INCLINATION_RAD)
    return (h * math.cos(MAG_DECLINATION_RAD), h * math.sin(MAG_DECLINATION_RAD),
            MAG_TOTAL_GAUSS * math.sin(MAG_INCLINATION_RAD))


def isa_pressure_pa(alt_amsl_m: float) -> float:
    """ISA troposphere static pressure [Pa] at an altitude AMSL [m]."""
    return SEA_LEVEL_PA * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def isa_temperature_c(alt_amsl_m: float) -> float:
    return SEA_LEVEL_K - 0.0065 * alt_amsl_m - 273.15


def hil_scenario(scenario: Scenario | str | None, esc_mode: str = "speed") -> Scenario:
    """The scenario for HIL: environment, sensors, faults and seed kept; the vehicle starts on the
    ground, disarmed, with no reference of its own (the firmware flies it), one-way ESCs of the
    profile's kind (``esc_mode``, :class:`sim_hil.plant.PlantConfig`)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    plant = dataclasses.replace(sc.plant, reversible_rotors=False, rotor_positions_m=(), rotor_axes=(),
                                rotor_torque_sign=(), esc_mode=esc_mode)
    return dataclasses.replace(sc, reference=Reference(), plant=plant, params={})


class HilWorld:
    """``HilWorld(profile, scenario).step(outputs, "px4")``; :meth:`imu` etc. read the sensors."""

    def __init__(self, profile: HilProfile, scenario: Scenario | str | None = None, *, seed: int | None = None,
                 dt_s: float | None = None) -> None:
        self.profile = profile
        self.scenario = hil_scenario(scenario, profile.esc_mode)
        self.seed = seed
        self.resets = 0
        self._dt_override = dt_s
        self._build()

    def _build(self) -> None:
        self.sim = Simulation(self.profile.vehicle, self.scenario, seed=self.seed)
        if self._dt_override:
            self.sim.dt_s = float(self._dt_override)
        pl = self.sim.plant
        self.fmax_n = pl.fmax
        self._net_weight_n = pl.m * pl.g_net
        self.steps = 0
        self.outputs = [0.0] * pl.n
        self.accel_ned = (0.0, 0.0, 0.0)
        self._power_acc = [0.0, 0.0, 0.0, 0.0]  # integral of (I_b, V_bus, I_PV) dt, and the time [s]
        self.rng = np.random.default_rng(np.random.SeedSequence([self.sim.seed, 15, self.resets]))
        self.gyro_sigma = float(self.scenario.sensors.noise.get("body_rates_rad_s", 0.0))
        self._mag_ned = mag_field_ned_gauss()

    def reset(self) -> None:
        """A firmware restart: the vehicle back on the ground at home, time from zero."""
        self.resets += 1
        self._build()

    @property
    def t_s(self) -> float:
        return self.sim.t_s

    @property
    def dt_s(self) -> float:
        return self.sim.dt_s

    def set_dt(self, dt_s: float) -> None:
        """Change the step (the firmware asked for another rate); simulated time stays monotonic."""
        sim = self.sim
        if abs(dt_s - sim.dt_s) < 1e-12:
            return
        t = sim.t_s
        sim.dt_s = dt_s
        sim.steps = int(math.ceil(t / dt_s - 1e-9))
        sim.t_s = sim.steps * dt_s

    def step(self, outputs: list[float], firmware: str) -> None:
        """One plant step with normalised actuator outputs (0..1 of each firmware output: the ESC's
        duty, or its share of the rotor's maximum thrust, by the profile's ``esc_mode``)."""
        order = self.profile.motor_map[firmware]
        n = len(order)
        thrust = [0.0] * n
        for k, rotor in enumerate(order):
            u = outputs[k] if k < len(outputs) else 0.0
            u = 0.0 if not math.isfinite(u) else min(1.0, max(0.0, u))
            thrust[rotor] = u * self.fmax_n
        fmax = self.fmax_n
        self.outputs = [f / fmax for f in thrust]
        pl = self.sim.plant
        v0 = pl.velocity_ned()
        was_down = pl.on_ground
        n0, e0 = pl.x[0], pl.x[1]
        self.sim.step(thrust)
        lift = sum(pl.out.rotor_thrust_n) if pl.duty_mode else sum(thrust)  # duty: the command is no thrust
        if was_down and pl.on_ground and lift < self._net_weight_n:
            # resting on the ground: friction holds it where it is (wind drag does not slide it)
            x = pl.x
            x[0], x[1] = n0, e0
            x[3] = x[4] = x[5] = x[9] = x[10] = x[11] = 0.0
        v1 = pl.velocity_ned()
        dt = self.sim.dt_s
        self.accel_ned = ((v1[0] - v0[0]) / dt, (v1[1] - v0[1]) / dt, (v1[2] - v0[2]) / dt)
        o, acc = pl.out, self._power_acc
        acc[0] += o.battery_current_a * dt
        acc[1] += o.bus_voltage_v * dt
        acc[2] += o.pv_bus_current_a * dt
        acc[3] += dt
        self.steps += 1

    # -- sensors (truth + scenario noise) ---------------------------------------------------------
    def _to_body(self, vec_ned: tuple[float, float, float]) -> tuple[float, float, float]:
        r0, r1, r2 = self.sim.plant.rotation_body_to_ned()  # body -> NED; its transpose maps NED -> body
        a, b, c = vec_ned
        return (r0[0] * a + r1[0] * b + r2[0] * c, r0[1] * a + r1[1] * b + r2[1] * c,
                r0[2] * a + r1[2] * b + r2[2] * c)

    def specific_force_body(self) -> tuple[float, float, float]:
        """True accelerometer reading [m/s^2]: (a - g) in the body frame."""
        a = self.accel_ned
        return self._to_body((a[0], a[1], a[2] - GRAVITY_M_S2))

    def imu(self, noisy: bool = True) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(gyro body rates [rad/s], accelerometer specific force [m/s^2])."""
        x = self.sim.plant.x
        gyro = (x[9], x[10], x[11])
        acc = self.specific_force_body()
        if noisy:
            z0, z1, z2, z3, z4, z5 = self.rng.standard_normal(6).tolist()
            sg, sa = self.gyro_sigma, ACCEL_NOISE_M_S2
            gyro = (gyro[0] + sg * z0, gyro[1] + sg * z1, gyro[2] + sg * z2)
            acc = (acc[0] + sa * z3, acc[1] + sa * z4, acc[2] + sa * z5)
        return gyro, acc

    def mag_body_gauss(self, noisy: bool = True) -> tuple[float, float, float]:
        m = self._to_body(self._mag_ned)
        if noisy:
            z = self.rng.standard_normal(3)
            m = tuple(c + MAG_NOISE_GAUSS * float(z[i]) for i, c in enumerate(m))
        return m

    def position_ned(self) -> tuple[float, float, float]:
        x = self.sim.plant.x
        return (x[0], x[1], x[2])

    def velocity_ned(self) -> tuple[float, float, float]:
        return self.sim.plant.velocity_ned()

    def attitude_rpy(self) -> tuple[float, float, float]:
        x = self.sim.plant.x
        return (x[6], x[7], x[8])

    def quaternion_wxyz(self) -> tuple[float, float, float, float]:
        return quat_wxyz(*self.attitude_rpy())

    def altitude_amsl_m(self) -> float:
        return self.sim.home[2] - self.sim.plant.x[2]

    def global_position(self) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of the vehicle."""
        return self.sim.ned_to_global(*self.position_ned())

    def baro(self, noisy: bool = True) -> tuple[float, float, float]:
        """(static pressure [Pa], pressure altitude [m], temperature [C])."""
        alt = self.altitude_amsl_m()
        p = isa_pressure_pa(alt)
        if noisy:
            p += BARO_NOISE_PA * float(self.rng.standard_normal())
        return p, alt, isa_temperature_c(alt)

    def airspeed_m_s(self) -> float:
        v = self.velocity_ned()
        w = self.sim.plant.wind_ned
        return math.sqrt((v[0] - w[0]) ** 2 + (v[1] - w[1]) ** 2 + (v[2] - w[2]) ** 2)

    def power_reading(self):
        """What a power module and an MPPT report now: the scenario's measured state
        (:meth:`sim_hil.simulation.Simulation.measure`) with the battery current, bus voltage and
        MPPT output current replaced by their means since the last reading (the same noise and
        bias kept: measured - true instantaneous value is added to the mean); resets the means.

        A power module averages its ADC samples between reports (ArduPilot's analog monitor reads
        ``voltage_average()``, a DroneCAN node the same), so its current is the charge drawn over
        the period.  The plant's instantaneous battery current is not that: with open-loop duty
        ESCs and no armature inductance (Eq. 12), a duty change of a 100 Hz flight-control loop
        moves it by tens of amperes for a few milliseconds (ArduCopter on demo-clouds: one 5 Hz
        snapshot read 54 A where the mean was 2 A), and a snapshot aliases that ripple into
        the readings.  With no step since the last reading the instantaneous values are kept; a
        stuck or dropped-out sensor (scenario faults) stays stuck or absent.
        """
        st = self.sim.measure()
        acc = self._power_acc
        if acc[3] <= 0.0:
            return st
        o = self.sim.plant.out
        mean_ib, mean_v, mean_pv = acc[0] / acc[3], acc[1] / acc[3], acc[2] / acc[3]
        self._power_acc = [0.0, 0.0, 0.0, 0.0]
        t = self.sim.t_s
        stuck = {f.field for f in self.scenario.faults if f.kind == "sensor_stuck" and f.active(t)}
        kw = {}
        for name, mean, inst in (("battery_current_a", mean_ib, o.battery_current_a),
                                 ("battery_voltage_v", mean_v, o.bus_voltage_v),
                                 ("pv_current_a", mean_pv, o.pv_bus_current_a)):
            got = getattr(st, name, None)
            if got is not None and math.isfinite(got) and name not in stuck:  # a stuck reading stays stuck
                kw[name] = mean + (got - inst)
        if kw.get("pv_current_a") is not None and kw.get("battery_voltage_v") is not None:
            kw["pv_power_w"] = kw["battery_voltage_v"] * kw["pv_current_a"]
        return dataclasses.replace(st, **kw)

    def battery(self) -> tuple[float, float, float]:
        """(bus voltage [V], battery current [A], positive discharging; state of charge 0..1)."""
        o = self.sim.plant.out
        return o.bus_voltage_v, o.battery_current_a, self.sim.plant.battery.soc_frac
