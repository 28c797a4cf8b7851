"""Vehicle plant: rigid body (6-DOF or Section VII 3-DOF longitudinal), rotors
through the DC-motor model, ESCs, battery, PV array and the bus balance.

Integration: classic RK4 with a fixed step ``dt_s`` over the state
``[n, e, d, u, v, w, roll, pitch, yaw, p, q, r, omega_1 .. omega_n]``; inputs
(ESC duty, wind, PV power) are held over a step (zero-order hold, as a
discrete autopilot drives a real vehicle).  The arithmetic is plain floats
and ``math`` on purpose: numpy on 3-vectors costs more than the maths.  The
equations are the ones of :mod:`flightsw.physics.rigid_body` and
:mod:`flightsw.physics.motor`, and ``tests/test_sim_plant.py`` checks this
fast form against them:

- Eq. (1)-(2): dv_B/dt = F_B/m + H_I^B g_net - w x v_B, dw_B/dt = I^-1 (M_B - w x I w)
  with gravity minus buoyancy g_net = (1 - B/mg) g, drag -1/2 rho Cd A |v_rel| v_rel;
  optional centre of gravity ``cg_below_cb_m`` below the centre of buoyancy
  (pendulum restoring moment; 0 = the paper's CB at the CG).
- Eq. (3)-(5): rotor i pushes f_i = k w_i|w_i| along alpha_i at r_i; moment
  r_i x f_i alpha_i + s_i T_i alpha_i with T_i = K_t I_a,i.
- Eq. (8), (9), (12): J dw/dt = K_t I_a - b_p w - c w|w|, I_a = (v_a - K_e w)/R_a
  (inductance neglected as Eq. 12 allows: L_a/R_a is below a millisecond).
- ESC: v_a = duty * V_bus; duty from the commanded rotor speed (steady-state
  feed-forward of Eq. 13 plus a speed loop of bandwidth ``esc_bandwidth_rad_s``),
  current-limited to ``esc_current_limit_a`` (|v_a - K_e w| <= I_max R_a).  With ``esc_mode
  = "duty"`` the ESC is open-loop instead: duty = commanded thrust / maximum thrust (a flight
  controller's throttle output, as hobby ESCs take it), current-limited the same way.
  Bus current of an ESC = v_a I_a / (eta_esc V_bus) when driving, times eta_esc
  when regenerating (alpha = -1 of Eq. 16).
- Eq. (16): I_b = alpha I_a - I_PV on the bus: battery current = (motor ESC
  power + avionics - PV power into the bus) / V_bus, V_bus = OCV(SoC) - R I_b.
- Eq. (18)-(20): the PV array is :func:`flightsw.physics.pv.array_model`
  operated at its maximum power point by an MPPT, at plane-of-array
  irradiance (beam x cos(incidence) + diffuse) and cell temperature; the
  model's derate makes the power at 1000 W/m^2 and 25 C equal the paper's
  P_g = eta G A_PV (eta is the overall system efficiency incl. the MPPT,
  Section IV).  PV string loss scales the array current.
- Eq. (6): mechanical power P_c = F_thrust . v + M_thrust . w (the paper's
  Section VIII P_c), reported with the electrical powers.

3-DOF mode: the Section VII longitudinal model is the 6-DOF one restricted
to the x-z plane (v = p = r = roll = yaw = 0 and their rates forced to zero),
which is exactly the longitudinal equations of Section VII.

Rotor layout: :func:`flightsw.physics.rigid_body.rigid_body_params`, except for
vehicles with fewer than four rotors (the Section VII two-rotor sphere), where
each thrust line is taken through the CG (lift rotor under the hull, pusher
behind it) and reaction torques cancel (counter-rotating coaxial pairs): the
paper's Section VIII "equivalent motor along each axis".  Such a vehicle has
thrust only along its rotor axes and no attitude actuation; its attitude
stays where it is unless the CG offset or a scenario layout says otherwise.
A scenario may give the layout explicitly ([plant] rotor_positions_m, ...).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from flightsw.vehicle import GRAVITY_M_S2, Vehicle

from sim_hil.battery import BatteryModel

from flightsw.physics import rigid_body as _rb


@dataclass(frozen=True)
class PlantConfig:
    """Plant options (scenario table ``[plant]``)."""

    reversible_rotors: bool | None = None  # None: reversible (3D ESC) when buoyancy_fraction >= 0.9
    cg_below_cb_m: float = 0.0
    esc_bandwidth_rad_s: float = 25.0
    esc_current_limit_a: float = 120.0  # ESC current limiting per motor [A]
    rotor_positions_m: tuple[tuple[float, float, float], ...] = ()
    rotor_axes: tuple[tuple[float, float, float], ...] = ()
    rotor_torque_sign: tuple[float, ...] = ()
    pv_incidence: str = "auto"  # "auto" (sphere: projected area, else flat top), "flat", "sphere", "none"
    pv_derate: float | None = None  # None: match eta G A_PV at nominal irradiance
    initial_soc: float = 0.6  # headroom so PV can charge (a full pack makes the MPPT curtail)
    ground_alt_m: float = 0.0  # ground below home [m], >= 0 (NED down of the ground)
    pv_update_s: float = 0.1  # MPPT update period
    #: "speed": the ESC closes a rotor-speed loop on the commanded thrust (Eq. 13 feed-forward);
    #: "duty": an open-loop ESC, as a hobby ESC driven by a flight controller's throttle: the
    #: command's fraction of the rotor's maximum thrust is the PWM duty (v_a = duty V_bus), so
    #: steady thrust grows about as duty^2 (HIL: the firmware's outputs are the duty the ESCs apply)
    esc_mode: str = "speed"


@dataclass
class Layout:
    positions: list[tuple[float, float, float]]
    axes: list[tuple[float, float, float]]
    torque_sign: list[float]


def rotor_layout(vehicle: Vehicle, cfg: PlantConfig) -> Layout:
    """Rotor positions / axes / reaction-torque signs used by the plant (see module doc)."""
    n = vehicle.rotors.count
    if cfg.rotor_positions_m or cfg.rotor_axes or cfg.rotor_torque_sign:
        if not (len(cfg.rotor_positions_m) == len(cfg.rotor_axes) == len(cfg.rotor_torque_sign) == n):
            raise ValueError(
                f"plant.rotor_positions_m / rotor_axes / rotor_torque_sign: need {n} entries each "
                f"(the vehicle has {n} rotors)"
            )
        axes = []
        for a in cfg.rotor_axes:
            nrm = math.sqrt(sum(c * c for c in a))
            if nrm <= 0:
                raise ValueError("plant.rotor_axes: every axis must be non-zero")
            axes.append(tuple(c / nrm for c in a))
        return Layout([tuple(map(float, p)) for p in cfg.rotor_positions_m], axes, [float(s) for s in cfg.rotor_torque_sign])
    tilt = vehicle.rotors.tilt_deg or (0.0,) * n
    if n < 4:
        l = vehicle.rotors.arm_length_m
        pos, axes = [], []
        for t in tilt:
            a = (math.sin(math.radians(t)), 0.0, -math.cos(math.radians(t)))
            a = tuple(0.0 if abs(c) < 1e-12 else c for c in a)
            axes.append(a)
            pos.append((-l * a[0], -l * a[1], -l * a[2]))  # behind / below the CG on its own axis
        return Layout(pos, axes, [0.0] * n)
    p = _rb.rigid_body_params(vehicle)
    return Layout(
        [tuple(float(c) for c in r) for r in p.rotor_positions_m],
        [tuple(float(c) for c in r) for r in p.rotor_axes],
        [float(s) for s in p.rotor_torque_sign],
    )


# --- PV --------------------------------------------------------------------------

class PVSystem:
    """PV array + MPPT: bus power from plane-of-array irradiance and cell temperature.

    :func:`flightsw.physics.pv.array_model` already folds the paper's overall
    eta (MPPT included) into a current derate, so the MPP power is the power
    into the bus.  MPP solutions are cached on (irradiance to 0.5 W/m^2, cell
    temperature to 0.05 C): the solve costs milliseconds, the cache hit nothing.
    """

    def __init__(self, vehicle: Vehicle, cfg: PlantConfig) -> None:
        from flightsw.physics import pv as _pv

        self.vehicle = vehicle
        self.strings = vehicle.pv.strings_parallel
        self.strings_lost = 0
        mode = cfg.pv_incidence
        if mode == "auto":
            mode = "sphere" if vehicle.hull.shape == "sphere" else "flat"
        if mode not in ("flat", "sphere", "none"):
            raise ValueError(f"plant.pv_incidence: must be auto, flat, sphere or none, got {cfg.pv_incidence!r}")
        self.incidence_mode = mode
        self._pv = _pv
        self.model = _pv.array_model(vehicle)
        self.extra_derate = 1.0 if cfg.pv_derate is None else float(cfg.pv_derate)
        self.pg_nominal_w = vehicle.pv.efficiency * vehicle.irradiance_w_m2 * vehicle.pv.area_m2
        self._cache: dict[tuple[int, int], tuple[float, float]] = {}

    def incidence(self, sun_el: float, sun_az: float, roll: float, pitch: float, yaw: float) -> tuple[float, float]:
        """(beam factor, diffuse factor) for the panel attitude.

        sphere: PV over the hull, seen by the sun as the projected disc pi r^2
        whatever the attitude (Section VII: PV area = pi 1.25^2), so beam factor 1.
        flat: a panel on the body's top face, cos(angle of incidence); diffuse
        with the isotropic sky view factor (1 + cos tilt) / 2.
        """
        if self.incidence_mode in ("sphere", "none"):
            return (1.0 if sun_el > 0 else 0.0), 1.0
        nz = _body_up_ned(roll, pitch, yaw)
        ce = math.cos(sun_el)
        s = (ce * math.cos(sun_az), ce * math.sin(sun_az), -math.sin(sun_el))
        beam = nz[0] * s[0] + nz[1] * s[1] + nz[2] * s[2]
        beam = 0.0 if sun_el <= 0 else min(1.0, max(0.0, beam))
        tilt_cos = math.cos(roll) * math.cos(pitch)
        return beam, 0.5 * (1.0 + tilt_cos)

    def operate(self, poa_w_m2: float, cell_temp_c: float) -> tuple[float, float, float]:
        """(array voltage V, array current A, bus power W) at the MPP."""
        frac = (self.strings - self.strings_lost) / self.strings
        g = max(0.0, poa_w_m2) * self.extra_derate
        if g <= 0.0 or frac <= 0.0:
            return 0.0, 0.0, 0.0
        key = (int(round(g * 2.0)), int(round(cell_temp_c * 20.0)))
        hit = self._cache.get(key)
        if hit is None:
            vmp, imp, _ = self._pv.max_power_point(self.model, irradiance_w_m2=key[0] / 2.0, cell_temp_c=key[1] / 20.0)
            hit = (float(vmp), float(imp))
            if len(self._cache) > 4096:
                self._cache.clear()
            self._cache[key] = hit
        vmp, imp = hit
        imp *= frac
        return vmp, imp, vmp * imp

    def cell_temp_c(self, ambient_c: float, poa_w_m2: float, wind_m_s: float) -> float:
        """Faiman model of :func:`flightsw.physics.pv.cell_temperature_c` (inlined: floats)."""
        return ambient_c + max(0.0, poa_w_m2) / (25.0 + 6.84 * max(0.0, wind_m_s))


def _body_up_ned(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """Body -z axis in NED (the top face normal)."""
    cf, sf, ct, st, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    # third column of H_B^I, negated
    return (-(cf * st * cp + sf * sp), -(cf * st * sp - sf * cp), -(cf * ct))


# --- plant -----------------------------------------------------------------------

@dataclass
class PlantOutputs:
    """Electrical and mechanical quantities at the present state (after a step)."""

    rotor_thrust_n: list[float] = field(default_factory=list)
    armature_current_a: list[float] = field(default_factory=list)
    motor_voltage_v: list[float] = field(default_factory=list)
    duty: list[float] = field(default_factory=list)
    esc_current_a: list[float] = field(default_factory=list)
    esc_power_w: float = 0.0
    load_power_w: float = 0.0
    shaft_power_w: float = 0.0
    mech_power_w: float = 0.0
    thrust_force_body_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    thrust_moment_body_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bus_voltage_v: float = 0.0
    battery_current_a: float = 0.0
    pv_bus_power_w: float = 0.0
    pv_available_w: float = 0.0
    pv_voltage_v: float = 0.0
    pv_array_current_a: float = 0.0
    pv_bus_current_a: float = 0.0
    poa_irradiance_w_m2: float = 0.0
    cell_temp_c: float = 25.0
    accel_body_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Plant:
    """The vehicle: state, RK4 step, rotors, ESCs, battery, PV, bus balance."""

    def __init__(self, vehicle: Vehicle, cfg: PlantConfig | None = None, *, model: str = "6dof") -> None:
        if model not in ("6dof", "3dof"):
            raise ValueError(f"model: must be '6dof' or '3dof', got {model!r}")
        self.vehicle = vehicle
        self.cfg = cfg = cfg or PlantConfig()
        self.model = model
        self.lon = model == "3dof"
        v = vehicle
        self.m = v.mass_kg
        self.ixx, self.iyy, self.izz = v.inertia_kg_m2
        self.bf = v.buoyancy_fraction
        self.g = GRAVITY_M_S2
        self.g_net = self.g * (1.0 - self.bf)
        self.kdrag = 0.5 * v.air_density_kg_m3 * v.hull.drag_coefficient * v.hull.frontal_area_m2
        self.h_cg = cfg.cg_below_cb_m
        lay = rotor_layout(v, cfg)
        self.layout = lay
        self.n = v.rotors.count
        self.axes = lay.axes
        self.pos = lay.positions
        self.sign = lay.torque_sign
        # r_i x alpha_i (moment per newton of thrust)
        self.arm = [_cross(p, a) for p, a in zip(lay.positions, lay.axes)]
        mo = v.motor
        self.kt, self.ke, self.ra = mo.kt_nm_a, mo.ke_v_s_rad, mo.resistance_ohm
        self.jm, self.bp, self.cq = mo.rotor_inertia_kg_m2, mo.prop_damping_nm_s_rad, mo.prop_drag_nm_s2_rad2
        self.kf, self.wmax = mo.thrust_constant_n_s2_rad2, mo.max_speed_rad_s
        self.esc_eff = mo.esc_efficiency
        rev = cfg.reversible_rotors
        self.reversible = (v.buoyancy_fraction >= 0.9) if rev is None else bool(rev)
        self.fmax = self.kf * self.wmax**2
        self.fmin = -self.fmax if self.reversible else 0.0
        if cfg.esc_mode not in ("speed", "duty"):
            raise ValueError(f"plant.esc_mode: must be 'speed' or 'duty', got {cfg.esc_mode!r}")
        self.duty_mode = cfg.esc_mode == "duty"
        self.duty_cmd = [0.0] * v.rotors.count   # duty mode: the commanded duty of each ESC
        # ESC speed loop gain [V per rad/s] for the closed-loop bandwidth
        self.k_esc = cfg.esc_bandwidth_rad_s * self.ra * self.jm / self.kt
        self.v_ilim = cfg.esc_current_limit_a * self.ra
        self.battery = BatteryModel(v.battery, initial_soc=cfg.initial_soc)
        self.pv = PVSystem(v, cfg)
        self.avionics_w = v.avionics_power_w
        self.ground_d = cfg.ground_alt_m
        # per-rotor constants of the step, looked up once (alpha_i, r_i x alpha_i, reaction sign)
        self._rotors = [(a[0], a[1], a[2], c[0], c[1], c[2], sg) for a, c, sg in zip(self.axes, self.arm, self.sign)]
        self._rot_key: tuple[float, float, float] | None = None
        self._rot_val: tuple[tuple[float, float, float], ...] = ()
        # state
        self.x = [0.0] * (12 + self.n)
        self.on_ground = True
        self.omega_cmd = [0.0] * self.n
        self.duty = [0.0] * self.n
        self.wind_ned = (0.0, 0.0, 0.0)
        self.pv_bus_w = 0.0
        self.out = PlantOutputs()
        self._last_accel = (0.0, 0.0, 0.0)
        self._refresh_outputs()

    # -- commands ---------------------------------------------------------------
    def command_thrust(self, thrust_n: list[float]) -> None:
        """Per-rotor thrust commands [N] (clipped to the rotor's range) -> rotor speed set-points."""
        kf = self.kf
        for i, f in enumerate(thrust_n):
            f = min(self.fmax, max(self.fmin, f))
            self.omega_cmd[i] = math.copysign(math.sqrt(abs(f) / kf), f)
            if self.duty_mode:
                self.duty_cmd[i] = f / self.fmax

    def _esc_duty(self, vbus: float) -> None:
        """ESC: duty from Eq. (13) feed-forward at the commanded speed plus a speed loop."""
        x = self.x
        lo = -1.0 if self.reversible else 0.0
        for i in range(self.n):
            wc = self.omega_cmd[i]
            w = x[12 + i]
            if self.duty_mode:
                v = self.duty_cmd[i] * vbus
            else:
                q = self.bp * wc + self.cq * wc * abs(wc)
                v = self.ra * q / self.kt + self.ke * wc + self.k_esc * (wc - w)
            emf = self.ke * w
            if v > emf + self.v_ilim:  # ESC current limit: |v_a - K_e w| <= I_max R_a
                v = emf + self.v_ilim
            elif v < emf - self.v_ilim:
                v = emf - self.v_ilim
            d = v / vbus if vbus > 1e-3 else 0.0
            self.duty[i] = lo if d < lo else (1.0 if d > 1.0 else d)

    # -- dynamics -------------------------------------------------------------------
    def derivative(self, x: list[float], volts: list[float]) -> tuple[list[float], float]:
        """(dx/dt, ESC bus power [W]) at state x with motor terminal voltages ``volts``.

        Called four times a plant step (RK4): locals, no attribute look-ups in the rotor loop and
        one list built at the end; the arithmetic is term for term that of the equations above
        (tests/test_sim_plant_fast.py checks it against the straightforward form to the bit).
        """
        u, v, w = x[3], x[4], x[5]
        phi, th, psi = x[6], x[7], x[8]
        p, q, r = x[9], x[10], x[11]
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(th), math.sin(th)
        cp, sp = math.cos(psi), math.sin(psi)
        h00 = ct * cp; h01 = ct * sp; h02 = -st
        h10 = sf * st * cp - cf * sp; h11 = sf * st * sp + cf * cp; h12 = sf * ct
        h20 = cf * st * cp + sf * sp; h21 = cf * st * sp - sf * cp; h22 = cf * ct
        wn, we, wd = self.wind_ned
        ur = u - (h00 * wn + h01 * we + h02 * wd)
        vr = v - (h10 * wn + h11 * we + h12 * wd)
        wr = w - (h20 * wn + h21 * we + h22 * wd)
        sp_air = math.sqrt(ur * ur + vr * vr + wr * wr)
        kd = -self.kdrag * sp_air
        fx, fy, fz = kd * ur, kd * vr, kd * wr
        mx = my = mz = 0.0
        esc_p = 0.0
        kt, ke, ra, kf = self.kt, self.ke, self.ra, self.kf
        bp, cq, jm, eff = self.bp, self.cq, self.jm, self.esc_eff
        dom = []
        for (a0, a1, a2, c0, c1, c2, sg), wi, va in zip(self._rotors, x[12:], volts):
            ia = (va - ke * wi) / ra  # Eq. (12)
            tm = kt * ia  # Eq. (9)
            aw = abs(wi)
            dom.append((tm - bp * wi - cq * wi * aw) / jm)  # Eq. (8)
            f = kf * wi * aw  # Eq. (5)
            fx += f * a0; fy += f * a1; fz += f * a2
            s = sg * tm
            mx += f * c0 + s * a0; my += f * c1 + s * a1; mz += f * c2 + s * a2
            pe = va * ia
            esc_p += pe / eff if pe >= 0.0 else pe * eff
        if self.h_cg:
            b = self.bf * self.m * self.g * self.h_cg
            mx -= b * h12
            my += b * h02
        m, gn = self.m, self.g_net
        du = fx / m + gn * h02 - (q * w - r * v)
        dw = fz / m + gn * h22 - (p * v - q * u)
        ixx, iyy, izz = self.ixx, self.iyy, self.izz
        dq = (my - (r * p * ixx - p * r * izz)) / iyy
        tt = st / ct
        if self.lon:
            return [h00 * u + h10 * v + h20 * w, 0.0, h02 * u + h12 * v + h22 * w, du, 0.0, dw,
                    0.0, cf * q - sf * r, 0.0, 0.0, dq, 0.0, *dom], esc_p
        dv = fy / m + gn * h12 - (r * u - p * w)
        dp = (mx - (q * r * izz - r * q * iyy)) / ixx
        dr = (mz - (p * q * iyy - q * p * ixx)) / izz
        return [h00 * u + h10 * v + h20 * w, h01 * u + h11 * v + h21 * w, h02 * u + h12 * v + h22 * w,
                du, dv, dw, p + sf * tt * q + cf * tt * r, cf * q - sf * r, (sf * q + cf * r) / ct,
                dp, dq, dr, *dom], esc_p

    def step(self, dt: float, *, frozen: bool = False) -> float:
        """Advance one RK4 step of ``dt`` [s]; returns the mean battery current over the step [A].

        ``frozen``: the vehicle rests on the ground (disarmed): only rotors and electrics evolve.
        """
        bat = self.battery
        vbus0 = self.out.bus_voltage_v if self.out.bus_voltage_v > 0 else bat.ocv_v()
        self._esc_duty(vbus0)
        volts = [d * vbus0 for d in self.duty]
        ocv = bat.ocv_v()
        x0 = self.x
        full = bat.soc_frac >= 1.0  # the SoC moves only after the step
        avionics, pv_bus = self.avionics_w, self.pv_bus_w
        current_for_power = bat.current_for_power

        def bat_i(esc_p: float) -> float:
            load = esc_p + avionics
            pv = pv_bus
            if full and pv > load:
                pv = load  # MPPT curtails: the pack is full
            return current_for_power(load - pv, ocv)[0]

        k1, e1 = self.derivative(x0, volts)
        hd = 0.5 * dt
        k2, e2 = self.derivative([a + hd * b for a, b in zip(x0, k1)], volts)
        k3, e3 = self.derivative([a + hd * b for a, b in zip(x0, k2)], volts)
        k4, e4 = self.derivative([a + dt * b for a, b in zip(x0, k3)], volts)
        h6 = dt / 6.0
        xn = [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x0, k1, k2, k3, k4)]
        i_mean = (bat_i(e1) + 2.0 * bat_i(e2) + 2.0 * bat_i(e3) + bat_i(e4)) / 6.0
        # body acceleration (for the autopilot's D term and an accelerometer)
        self._last_accel = ((xn[3] - x0[3]) / dt, (xn[4] - x0[4]) / dt, (xn[5] - x0[5]) / dt)
        if frozen:
            xn[:12] = x0[:12]
        self.x = xn
        self._ground_contact()
        bat.advance(i_mean, dt)
        self._refresh_outputs()
        return i_mean

    def _ground_contact(self) -> None:
        """Ground at NED down = ground_alt_m: no penetration, sticky contact."""
        x = self.x
        if x[2] >= self.ground_d:
            # velocity down in NED
            vd = self.velocity_ned()[2]
            x[2] = self.ground_d
            if vd >= 0.0:
                for j in (3, 4, 5, 9, 10, 11):
                    x[j] = 0.0
                x[6] = x[7] = 0.0
            self.on_ground = True
        else:
            self.on_ground = x[2] > self.ground_d - 0.05

    def _refresh_outputs(self) -> None:
        """Electrical / mechanical outputs at the present state with the held duty."""
        o = PlantOutputs()
        bat = self.battery
        vbus_prev = self.out.bus_voltage_v if self.out.bus_voltage_v > 0 else bat.ocv_v()
        x = self.x
        fx = fy = fz = mx = my = mz = 0.0
        esc_p = shaft = 0.0
        ke, ra, kt, kf, eff = self.ke, self.ra, self.kt, self.kf, self.esc_eff
        thrust, arm_i, volts, esc_in = o.rotor_thrust_n, o.armature_current_a, o.motor_voltage_v, []
        duty = self.duty
        for (a0, a1, a2, c0, c1, c2, sg), wi, d in zip(self._rotors, x[12:], duty):
            va = d * vbus_prev
            ia = (va - ke * wi) / ra
            tm = kt * ia
            f = kf * wi * abs(wi)
            s = sg * tm
            fx += f * a0; fy += f * a1; fz += f * a2
            mx += f * c0 + s * a0; my += f * c1 + s * a1; mz += f * c2 + s * a2
            pe = va * ia
            pin = pe / eff if pe >= 0.0 else pe * eff
            esc_p += pin
            shaft += tm * wi
            thrust.append(f)
            arm_i.append(ia)
            volts.append(va)
            esc_in.append(pin)  # divided by V_bus below
        o.duty = list(duty)
        load = esc_p + self.avionics_w
        pv = self.pv_bus_w
        if bat.soc_frac >= 1.0 and pv > load:
            pv = load
        ib, vbus = bat.current_for_power(load - pv)
        bat.voltage_v = vbus
        o.esc_current_a = [p / vbus for p in esc_in]
        o.esc_power_w = esc_p
        o.load_power_w = load
        o.shaft_power_w = shaft
        o.bus_voltage_v = vbus
        o.battery_current_a = ib
        o.pv_bus_power_w = pv
        o.pv_available_w = self.pv_bus_w
        o.pv_bus_current_a = pv / vbus
        u, v, w, p, q, r = x[3], x[4], x[5], x[9], x[10], x[11]
        o.mech_power_w = fx * u + fy * v + fz * w + mx * p + my * q + mz * r  # Eq. (6)
        o.thrust_force_body_n = (fx, fy, fz)
        o.thrust_moment_body_nm = (mx, my, mz)
        o.accel_body_m_s2 = self._last_accel
        prev = self.out
        o.pv_voltage_v, o.pv_array_current_a = prev.pv_voltage_v, prev.pv_array_current_a
        o.poa_irradiance_w_m2, o.cell_temp_c = prev.poa_irradiance_w_m2, prev.cell_temp_c
        self.out = o

    def set_pv(self, v_array: float, i_array: float, p_bus: float, poa: float, t_cell: float) -> None:
        """Hold the MPPT operating point for the next steps."""
        self.pv_bus_w = p_bus
        self.out.pv_voltage_v, self.out.pv_array_current_a = v_array, i_array
        self.out.poa_irradiance_w_m2, self.out.cell_temp_c = poa, t_cell

    # -- state views ------------------------------------------------------------------
    def rotation_body_to_ned(self) -> tuple[tuple[float, float, float], ...]:
        x = self.x
        key = (x[6], x[7], x[8])
        if key == self._rot_key:  # several readers a step (velocity, sensors, ground contact)
            return self._rot_val
        cf, sf, ct, st, cp, sp = math.cos(x[6]), math.sin(x[6]), math.cos(x[7]), math.sin(x[7]), math.cos(x[8]), math.sin(x[8])
        rot = (
            (ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp),
            (ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp),
            (-st, sf * ct, cf * ct),
        )
        self._rot_key, self._rot_val = key, rot
        return rot

    def velocity_ned(self) -> tuple[float, float, float]:
        r0, r1, r2 = self.rotation_body_to_ned()
        x = self.x
        u, v, w = x[3], x[4], x[5]
        return (r0[0] * u + r0[1] * v + r0[2] * w, r1[0] * u + r1[1] * v + r1[2] * w,
                r2[0] * u + r2[1] * v + r2[2] * w)

    def accel_ned(self) -> tuple[float, float, float]:
        """Kinematic acceleration in NED [m/s^2] (body-rate term neglected; for control D terms)."""
        rb = self.rotation_body_to_ned()
        a = self._last_accel
        return tuple(rb[k][0] * a[0] + rb[k][1] * a[1] + rb[k][2] * a[2] for k in range(3))


def _cross(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
