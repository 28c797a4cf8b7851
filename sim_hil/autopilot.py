"""PX4-style cascaded multicopter controller (the autopilot the simulator emulates).

Cascade (names are PX4's, read from the :class:`~sim_hil.params.ParamStore`
every step, so a parameter change acts at the next step):

1. Position P:  v_sp = MPC_XY_P * (p_sp - p) (+ velocity feed-forward), horizontal
   norm limited to MPC_XY_VEL_MAX (auto modes: the cruise speed, MPC_XY_CRUISE or
   MAV_CMD_DO_CHANGE_SPEED); vertical v_sp = MPC_Z_P * e_z limited to
   MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN (takeoff: MPC_TKO_SPEED, land: MPC_LAND_SPEED).
   In auto modes v_sp is slewed at MPC_ACC_HOR (PX4's trajectory generator).
2. Velocity PID: a_sp = VP (v_sp - v) + VI int(v_sp - v) dt - VD dv/dt with
   VP, VI, VD = MPC_XY_VEL_P_ACC, _I_ACC, _D_ACC (z: MPC_Z_VEL_*).  The D term acts
   on the measured acceleration, as PX4 does (no derivative kick on set-point steps).
   a_sp limited by MPC_ACC_HOR_MAX (horizontal), MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX
   (vertical); the integrator stops when the output saturates (anti-windup).
3. Force: F = m a_sp + (1 - B/mg) m g up (feed-forward of the weight the hull does
   not carry; PX4 uses MPC_THR_HOVER for the same, 0 for a neutrally buoyant hull).
4. Thrust and attitude: a multicopter (parallel rotor axes, full moment authority)
   leans its thrust axis towards the horizontal force by atan(F_h / F_up) (tilt limit
   MPC_TILTMAX_AIR; blended to level as F_up goes to 0, the neutrally buoyant case) and
   sets the collective for F_up (vertical priority); angle P (MC_ROLL_P, MC_PITCH_P,
   MC_YAW_P, at most half the rate P, square-root law beyond the axis' braking
   authority) -> rate set-point (MC_*RATE_MAX) -> rate PID (MC_*RATE_P/I/D, here in
   angular acceleration per rate error, scaled by the inertia) -> moments; a mixer
   (pseudo-inverse of the rotor allocation matrix) gives rotor thrusts, desaturated
   roll/pitch first, yaw with what is left, never below 0 on one-way ESCs.  A force-only vehicle (rotor thrust lines through the CG,
   the Section VII sphere) applies F directly in body axes; a vehicle with both
   force and moment authority gets the full wrench with a level attitude.

Mapping to the paper's force-PID gains: :mod:`flightsw.control.autopilot_params`
(``force_pid_to_px4`` / ``px4_to_force_pid``, re-exported here).  With no limit
active (raise the MPC_*_VEL_MAX and MPC_ACC_* limits to reproduce the paper's
unconstrained PID), k_P,F = m (VP P + VI), k_I,F = m VI P, k_D,F = m VP, up to the
constant -m VI Delta r a reference step leaves in the velocity integrator
(measured in tests/test_sim_autopilot.py).

Modes: TAKEOFF, HOLD, MISSION, OFFBOARD, LAND, RTL; ``armed`` and ``landed`` are
states.  Landed and in HOLD or LAND, the rotors idle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightsw.control.autopilot_params import force_pid_to_px4, px4_to_force_pid  # noqa: F401 (re-export)
from sim_hil.params import ParamStore

MODES = ("HOLD", "TAKEOFF", "MISSION", "OFFBOARD", "LAND", "RTL")

# MAVLink MAV_CMD ids used in missions
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178


@dataclass(frozen=True)
class MissionItem:
    """One mission item (MAVLink MISSION_ITEM_INT semantics, frame relative altitude).

    command: MAV_CMD (16 waypoint, 22 takeoff, 21 land, 20 RTL, 178 change speed).
    speed_m_s: for 178 (param2), or a per-item speed for waypoints (None = keep).
    acceptance_radius_m: None = NAV_ACC_RAD.  hold_s: loiter time at the item (param1).
    """

    latitude_deg: float = 0.0
    longitude_deg: float = 0.0
    relative_altitude_m: float = 0.0
    command: int = MAV_CMD_NAV_WAYPOINT
    speed_m_s: float | None = None
    acceptance_radius_m: float | None = None
    hold_s: float = 0.0
    seq: int = -1


@dataclass
class _Target:
    n: float = 0.0
    e: float = 0.0
    d: float = 0.0
    vn: float | None = None  # velocity set-point / feed-forward
    ve: float | None = None
    vd: float | None = None
    pos_xy: bool = True
    pos_z: bool = True


class Autopilot:
    """Mode logic + cascade; ``update`` returns per-rotor thrust commands [N]."""

    def __init__(self, vehicle, params: ParamStore, layout, *, reversible: bool, fmin_n: float, fmax_n: float,
                 lon_only: bool = False) -> None:
        self.vehicle = vehicle
        self.params = params
        self.m = vehicle.mass_kg
        self.inertia = vehicle.inertia_kg_m2
        self.g_net = 9.80665 * (1.0 - vehicle.buoyancy_fraction)
        self.reversible = reversible
        self.fmin, self.fmax = fmin_n, fmax_n
        self.lon_only = lon_only
        n = len(layout.axes)
        a = np.zeros((6, n))
        yaw_k = vehicle.motor.prop_drag_nm_s2_rad2 / vehicle.motor.thrust_constant_n_s2_rad2
        for i, (pos, ax, s) in enumerate(zip(layout.positions, layout.axes, layout.torque_sign)):
            a[0:3, i] = ax
            a[3:6, i] = np.cross(pos, ax) + s * yaw_k * np.asarray(ax)
        self.alloc = a
        rank_m = int(np.linalg.matrix_rank(a[3:6], tol=1e-9))
        ax0 = np.asarray(layout.axes[0])
        parallel = all(abs(abs(float(np.dot(ax0, layout.axes[i]))) - 1.0) < 1e-9 for i in range(n))
        if rank_m == 0:
            self.kind = "force"
            self.mix = np.linalg.pinv(a[0:3])
        elif parallel and rank_m >= 3:
            self.kind = "tilt"
            self.thrust_axis = tuple(float(c) for c in ax0)  # body axis of the collective
            sub = np.vstack([ax0 @ a[0:3], a[3:6]])  # collective along ax0 + 3 moments
            self.mix = np.linalg.pinv(sub)
        else:
            self.kind = "wrench"
            self.mix = np.linalg.pinv(a)
        self._mix = [list(map(float, row)) for row in self.mix]
        # angular acceleration authority per body axis [rad/s^2]: every rotor swinging over half its
        # thrust range around the middle, times its moment arm, over the inertia
        half = 0.5 * (fmax_n - fmin_n)
        self.alpha_max = tuple(
            (float(np.sum(np.abs(a[3 + k]))) * half / self.inertia[k]) if self.inertia[k] > 0 else math.inf
            for k in range(3))
        self.armed = False
        self.mode = "HOLD"
        self.landed = True
        self.home = (0.0, 0.0, 0.0)
        self.target = _Target()
        self.offboard_sp: _Target | None = None
        self.offboard_yaw: float | None = None
        self.yaw_sp = 0.0
        self.mission: list[MissionItem] = []
        self.mission_ned: list[tuple[float, float, float]] = []
        self.mission_index = 0
        self.mission_reached_seq = -1
        self.mission_finished = False
        self.speed_override: float | None = None
        self._hold_until: float | None = None
        self._ground_time = 0.0
        self._landed_time = 0.0
        self._reset_integrators()
        self._v_sp_prev: tuple[float, float, float] | None = None
        self._v_prev: tuple[float, float, float] | None = None
        self._rate_prev = (0.0, 0.0, 0.0)
        self.last = {}  # diagnostics: set-points and force

    def _reset_integrators(self) -> None:
        self.iv = [0.0, 0.0, 0.0]
        self.ir = [0.0, 0.0, 0.0]
        self._mz_f = 0.0

    # -- commands -------------------------------------------------------------------
    def arm(self) -> bool:
        if self.armed:
            return True
        if not self.landed:
            return False
        self.armed = True
        self._landed_time = 0.0
        self._reset_integrators()
        return True

    def disarm(self, *, force: bool = False) -> bool:
        if not self.armed:
            return True
        if not self.landed and not force:
            return False  # PX4 refuses to disarm in flight
        self.armed = False
        if self.mode in ("TAKEOFF", "LAND", "MISSION", "RTL"):
            self.mode = "HOLD"
        return True

    def set_mode(self, mode: str, pos_ned: tuple[float, float, float], t_s: float) -> bool:
        mode = mode.upper()
        if mode not in MODES:
            return False
        if mode == "OFFBOARD" and self.offboard_sp is None:
            return False  # PX4 needs a set-point stream first
        if mode == "MISSION" and not self.mission:
            return False
        if mode in ("TAKEOFF", "LAND", "RTL") and not self.armed:
            return False
        self._enter(mode, pos_ned, t_s)
        return True

    def _enter(self, mode: str, pos: tuple[float, float, float], t_s: float) -> None:
        n, e, d = pos
        self.mode = mode
        self._v_sp_prev = None
        if mode == "HOLD":
            self.target = _Target(n, e, d)
        elif mode == "TAKEOFF":
            alt = self._takeoff_alt
            self.target = _Target(n, e, self.home[2] - alt)
        elif mode == "LAND":
            self.target = _Target(n, e, d, vd=self.params.values["MPC_LAND_SPEED"], pos_z=False)
        elif mode == "RTL":
            self._rtl_phase = 0
            self.target = _Target(self.home[0], self.home[1], d)
        elif mode == "MISSION":
            self.mission_finished = False
            if self.mission_index >= len(self.mission):
                self.mission_index = 0
            self._hold_until = None
            self._mission_climb = self.landed

    _takeoff_alt = 2.5

    def takeoff(self, alt_m: float | None, pos: tuple[float, float, float], t_s: float) -> bool:
        if not self.armed:
            return False
        self._takeoff_alt = self.params.values["MIS_TAKEOFF_ALT"] if alt_m is None else float(alt_m)
        self._enter("TAKEOFF", pos, t_s)
        return True

    def set_offboard(self, position_ned_m=None, velocity_ned_m_s=None, yaw_rad=None) -> None:
        if position_ned_m is None and velocity_ned_m_s is None:
            raise ValueError("offboard set-point needs position_ned_m or velocity_ned_m_s")
        tg = _Target()
        if position_ned_m is not None:
            tg.n, tg.e, tg.d = (float(c) for c in position_ned_m)
        else:
            tg.pos_xy = tg.pos_z = False
        if velocity_ned_m_s is not None:
            tg.vn, tg.ve, tg.vd = (float(c) for c in velocity_ned_m_s)
        for c in (tg.n, tg.e, tg.d, tg.vn or 0.0, tg.ve or 0.0, tg.vd or 0.0):
            if not math.isfinite(c):
                raise ValueError("offboard set-point must be finite")
        self.offboard_sp = tg
        if yaw_rad is not None:
            self.offboard_yaw = float(yaw_rad)

    def set_mission(self, items: list[MissionItem], ned: list[tuple[float, float, float]]) -> None:
        self.mission = list(items)
        self.mission_ned = list(ned)
        self.mission_index = 0
        self.mission_reached_seq = -1
        self.mission_finished = False
        self.speed_override = None

    def change_speed(self, speed_m_s: float) -> bool:
        if not math.isfinite(speed_m_s):
            return False
        if speed_m_s < 0:  # -1: back to the default
            self.speed_override = None
            return True
        if speed_m_s == 0 or speed_m_s > self.params.values["MPC_XY_VEL_MAX"]:
            return False
        self.speed_override = float(speed_m_s)
        return True

    # -- mode logic -------------------------------------------------------------------
    def _cruise(self) -> float:
        p = self.params.values
        s = self.speed_override if self.speed_override is not None else p["MPC_XY_CRUISE"]
        return min(s, p["MPC_XY_VEL_MAX"])

    def _mission_target(self, pos, t_s: float) -> tuple[_Target, float]:
        p = self.params.values
        while self.mission_index < len(self.mission):
            it = self.mission[self.mission_index]
            if it.command == MAV_CMD_DO_CHANGE_SPEED:
                if it.speed_m_s and it.speed_m_s > 0:
                    self.speed_override = min(float(it.speed_m_s), p["MPC_XY_VEL_MAX"])
                self.mission_reached_seq = self.mission_index
                self.mission_index += 1
                continue
            break
        if self.mission_index >= len(self.mission):
            self.mission_finished = True
            self._enter("HOLD", pos, t_s)
            return self.target, self._cruise()
        it = self.mission[self.mission_index]
        tn, te, td = self.mission_ned[self.mission_index]
        if it.command == MAV_CMD_NAV_LAND:
            return _Target(tn, te, pos[2], vd=p["MPC_LAND_SPEED"], pos_z=False), self._cruise()
        if it.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._enter("RTL", pos, t_s)
            return self.target, self._cruise()
        if it.command == MAV_CMD_NAV_TAKEOFF or getattr(self, "_mission_climb", False):
            tgt = _Target(pos[0] if it.command == MAV_CMD_NAV_TAKEOFF else pos[0],
                          pos[1], td)
            if abs(pos[2] - td) < p["NAV_MC_ALT_RAD"]:
                self._mission_climb = False
                if it.command == MAV_CMD_NAV_TAKEOFF:
                    self._advance_item()
            return tgt, self._cruise()
        speed = self._cruise() if it.speed_m_s is None or not it.speed_m_s > 0 else min(it.speed_m_s, p["MPC_XY_VEL_MAX"])
        acc = it.acceptance_radius_m if it.acceptance_radius_m else p["NAV_ACC_RAD"]
        dh = math.hypot(tn - pos[0], 0.0 if self.lon_only else te - pos[1])
        if dh < acc and abs(td - pos[2]) < p["NAV_MC_ALT_RAD"]:
            if self._hold_until is None:
                self._hold_until = t_s + it.hold_s
            if t_s >= self._hold_until:
                self._hold_until = None
                self._advance_item()
        return _Target(tn, te, td), speed

    def _advance_item(self) -> None:
        self.mission_reached_seq = self.mission_index
        self.mission_index += 1

    # -- control -----------------------------------------------------------------------
    def update(self, t_s: float, dt: float, pos, vel, rpy, rates, on_ground: bool) -> list[float]:
        """One control step; returns rotor thrust commands [N]."""
        p = self.params.values
        nrot = len(self._mix)
        # landed detection: on the ground and not climbing away
        if on_ground:
            self._ground_time += dt
        else:
            self._ground_time = 0.0
            self.landed = False
        if on_ground and self._ground_time > 0.3 and (self.mode in ("LAND", "HOLD") or not self.armed):
            self.landed = True
        if not self.armed:
            self._reset_integrators()
            self.last = {}
            return [0.0] * nrot
        if self.landed and self.mode in ("LAND", "HOLD", "RTL"):
            if self.mode in ("LAND", "RTL"):
                self.mode = "HOLD"
            self._landed_time += dt
            dl = p["COM_DISARM_LAND"]
            if dl >= 0 and self._landed_time >= max(dl, 0.01):
                self.disarm()
            self._reset_integrators()
            self.target = _Target(*pos)
            self.last = {}
            return [0.0] * nrot
        self._landed_time = 0.0
        auto = True
        vmax_xy = p["MPC_XY_VEL_MAX"]
        vup, vdn = p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"]
        mode = self.mode
        if mode == "TAKEOFF":
            tg = self.target
            vup = min(vup, p["MPC_TKO_SPEED"])
            if abs(pos[2] - tg.d) < 0.1 * max(1.0, abs(self.home[2] - tg.d)) and abs(vel[2]) < 0.3:
                self._enter("HOLD", (tg.n, tg.e, tg.d), t_s)
                tg = self.target
        elif mode == "MISSION":
            tg, vmax_xy = self._mission_target(pos, t_s)
        elif mode == "OFFBOARD":
            tg = self.offboard_sp or _Target(*pos)
            auto = False
        elif mode == "LAND":
            tg = self.target
        elif mode == "RTL":
            tg = self.target
            vmax_xy = self._cruise()
            if math.hypot(pos[0] - self.home[0], pos[1] - self.home[1]) < p["NAV_ACC_RAD"]:
                self._enter("LAND", pos, t_s)
                tg = self.target
        else:
            tg = self.target
        if self.mode == "MISSION" and tg.vd is not None and not tg.pos_z:
            pass
        # 1. position P -> velocity set-point
        kxy, kz = p["MPC_XY_P"], p["MPC_Z_P"]
        if tg.pos_xy:
            vsn = kxy * (tg.n - pos[0]) + (tg.vn or 0.0)
            vse = kxy * (tg.e - pos[1]) + (tg.ve or 0.0)
        else:
            vsn, vse = tg.vn or 0.0, tg.ve or 0.0
        if tg.pos_z:
            vsd = kz * (tg.d - pos[2]) + (tg.vd or 0.0)
        else:
            vsd = tg.vd or 0.0
        if self.lon_only:
            vse = 0.0
        h = math.hypot(vsn, vse)
        if h > vmax_xy > 0:
            vsn, vse = vsn * vmax_xy / h, vse * vmax_xy / h
        elif vmax_xy <= 0:
            vsn = vse = 0.0
        vsd = min(vdn, max(-vup, vsd))
        if auto and self._v_sp_prev is not None:  # trajectory slew at MPC_ACC_HOR (auto modes)
            amax = p["MPC_ACC_HOR"] * dt
            pn, pe, pd = self._v_sp_prev
            dn, de = vsn - pn, vse - pe
            dh = math.hypot(dn, de)
            if dh > amax:
                vsn, vse = pn + dn * amax / dh, pe + de * amax / dh
            az = (p["MPC_ACC_UP_MAX"] if vsd < pd else p["MPC_ACC_DOWN_MAX"]) * dt
            vsd = pd + min(az, max(-az, vsd - pd))
        self._v_sp_prev = (vsn, vse, vsd)
        # 2. velocity PID -> acceleration set-point
        en, ee, ed = vsn - vel[0], vse - vel[1], vsd - vel[2]
        if self._v_prev is None:
            acc_meas = (0.0, 0.0, 0.0)
        else:
            acc_meas = tuple((vel[k] - self._v_prev[k]) / dt for k in range(3))
        self._v_prev = tuple(vel)
        vp, vi, vd = p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_D_ACC"]
        zp, zi, zd = p["MPC_Z_VEL_P_ACC"], p["MPC_Z_VEL_I_ACC"], p["MPC_Z_VEL_D_ACC"]
        iv = self.iv
        an = vp * en + vi * iv[0] - vd * acc_meas[0]
        ae = vp * ee + vi * iv[1] - vd * acc_meas[1]
        ad = zp * ed + zi * iv[2] - zd * acc_meas[2]
        amax_h = p["MPC_ACC_HOR_MAX"]
        ah = math.hypot(an, ae)
        sat_h = ah > amax_h
        if sat_h:
            an, ae = an * amax_h / ah, ae * amax_h / ah
        up, dn = p["MPC_ACC_UP_MAX"], p["MPC_ACC_DOWN_MAX"]
        sat_z = ad < -up or ad > dn
        ad = min(dn, max(-up, ad))
        # 3. force in NED; rotor limits checked after the mix
        fn, fe, fd = self.m * an, self.m * ae, self.m * ad - self.m * self.g_net
        # anti-windup: integrate only when not saturated (or when it unwinds)
        if not sat_h:
            iv[0] += en * dt
            iv[1] += ee * dt
        if not sat_z or (ad >= dn and ed < 0) or (ad <= -up and ed > 0):
            iv[2] += ed * dt
        if self.lon_only:
            fe = 0.0
            iv[1] = 0.0
        # yaw set-point
        if mode == "OFFBOARD" and self.offboard_yaw is not None:
            self.yaw_sp = self.offboard_yaw
        elif mode != "OFFBOARD" and not hasattr(self, "_yaw_hold_init"):
            self._yaw_hold_init = True
            self.yaw_sp = rpy[2]
        thrust = self._thrust_attitude((fn, fe, fd), rpy, rates, dt)
        self.last = {"v_sp_ned": (vsn, vse, vsd), "a_sp_ned": (an, ae, ad), "force_ned_n": (fn, fe, fd),
                     "p_sp_ned": (tg.n, tg.e, tg.d)}
        return thrust

    def _thrust_attitude(self, f_ned, rpy, rates, dt) -> list[float]:
        p = self.params.values
        roll, pitch, yaw = rpy
        cf, sf, ct, st, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
        # H_I^B rows
        h = ((ct * cp, ct * sp, -st),
             (sf * st * cp - cf * sp, sf * st * sp + cf * cp, sf * ct),
             (cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct))
        fb = tuple(h[k][0] * f_ned[0] + h[k][1] * f_ned[1] + h[k][2] * f_ned[2] for k in range(3))
        if self.kind == "force":
            cmd = [sum(self._mix[i][k] * fb[k] for k in range(3)) for i in range(len(self._mix))]
            return self._clip(cmd)
        if self.kind == "tilt":
            roll_sp, pitch_sp, coll = self._tilt_setpoint(f_ned, rpy)
            mom = self._attitude(roll_sp, pitch_sp, self.yaw_sp, rpy, rates, dt)
            # yaw moment low-passed (YAW_MOMENT_TAU_S): see the constant
            a = dt / (self.YAW_MOMENT_TAU_S + dt)
            self._mz_f += a * (mom[2] - self._mz_f)
            return self._mix_tilt(coll, (mom[0], mom[1], self._mz_f))
        mom = self._attitude(0.0, 0.0, self.yaw_sp, rpy, rates, dt)
        w = fb + mom
        cmd = [sum(self._mix[i][k] * w[k] for k in range(6)) for i in range(len(self._mix))]
        return self._clip(cmd)

    #: below this vertical force per kilogram [m/s^2] a tilt vehicle's attitude set-point blends to level
    TILT_BLEND_ACC = 1.0

    #: time constant of the yaw moment command of a parallel-rotor vehicle [s].  Its yaw moment is
    #: the propellers' drag (K_Q / K_T = 1/80 m here); near zero thrust (a neutrally buoyant hull
    #: hovers with the rotors almost stopped) a small drag torque needs a large rotor speed
    #: (w = sqrt(f / k)), and spinning a rotor up reacts on the hull at once (J dw/dt): the yaw rate
    #: loop had an infinite small-signal gain there and chattered at the control rate (duties
    #: +-0.35 every 5 ms, 75 A, measured in HOLD after a take-off).  Filtered, the command changes
    #: slowly enough for the reaction torque to stay small.
    YAW_MOMENT_TAU_S = 0.5

    def _tilt_setpoint(self, f_ned, rpy) -> tuple[float, float, float]:
        """(roll_sp, pitch_sp, collective) of a parallel-rotor vehicle for the force set-point F (NED).

        The thrust axis leans towards the horizontal force by atan(|F_h| / F_up) (tilt-limited); the
        collective then gives the vertical force F_up at the present tilt (vertical priority, as PX4).
        A neutrally buoyant vehicle has F_up near 0: the direction of F is then near horizontal and its
        vertical sign flips with every altitude correction, which before flipped the set-point between
        +- MPC_TILTMAX_AIR every few control steps (rate loop saturated, duties at +-1, the vehicle
        flipped).  The lean is therefore scaled down to level as |F_up| falls below m TILT_BLEND_ACC,
        continuously through 0 (reversible rotors: below 0 the axis leans away and the collective
        pushes down, still moving the vehicle along F_h).  With parallel rotors the thrust is along the
        body axis only: a neutrally buoyant one can get a horizontal force only together with a
        vertical one, so it holds station but cannot cruise at constant altitude within the tilt limit.
        """
        p = self.params.values
        fn, fe, fd = f_ned
        f_up = -fd
        fh = math.hypot(fn, fe)
        f0 = self.m * self.TILT_BLEND_ACC
        s = f_up / f0
        s = min(1.0, max(-1.0 if self.reversible else 0.0, s))
        tilt = s * math.atan2(fh, max(abs(f_up), f0))
        tilt_max = math.radians(p["MPC_TILTMAX_AIR"])
        tilt = min(tilt_max, max(-tilt_max, tilt))
        if fh > 1e-9:
            st = math.sin(tilt) / fh
            tn, te = st * fn, st * fe
        else:
            tn = te = 0.0
        bz = math.cos(tilt)  # up component of the thrust axis
        cy, sy = math.cos(self.yaw_sp), math.sin(self.yaw_sp)
        bx = cy * tn + sy * te
        by = -sy * tn + cy * te
        pitch_sp = math.atan2(-bx, bz)
        roll_sp = math.atan2(by, math.hypot(bx, bz))
        # collective along the body thrust axis for the vertical force at the present attitude
        cos_now = math.cos(rpy[0]) * math.cos(rpy[1])
        coll = f_up / max(0.5, cos_now) if cos_now > 0 else 0.0
        if not self.reversible:
            coll = max(0.0, coll)
        return roll_sp, pitch_sp, coll

    def _mix_tilt(self, coll: float, mom: tuple[float, float, float]) -> list[float]:
        """Rotor thrusts for (collective, roll, pitch, yaw moments) within [fmin, fmax], desaturated
        as PX4's mixer does: roll/pitch first (scaled to fit the range, then the collective shifted
        into it), yaw only as far as the rotors have room left (a quadrotor's yaw authority is
        the propellers' drag, 1/80 of the roll/pitch arm here).  On one-way ESCs (fmin = 0) no rotor
        is ever commanded below 0: the collective rises instead until the roll/pitch moment fits (PX4's
        airmode), so a correction at zero collective lifts the vehicle a little."""
        lo, hi = self.fmin, self.fmax
        mix = self._mix
        n = len(mix)
        col = [r[0] for r in mix]
        base = [c * coll for c in col]
        rp = [r[1] * mom[0] + r[2] * mom[1] for r in mix]
        yw = [r[3] * mom[2] for r in mix]
        span = max(rp) - min(rp)
        if span > hi - lo:
            k = (hi - lo) / span
            rp = [k * x for x in rp]
        v = [b + x for b, x in zip(base, rp)]
        cmax = max(col)
        if cmax > 0:
            w = [c / cmax for c in col]  # collective shift direction (all ones for a symmetric layout)
            d = 0.0
            lo_gap = max(((lo - x) / wi for x, wi in zip(v, w) if wi > 0), default=0.0)
            hi_gap = min(((hi - x) / wi for x, wi in zip(v, w) if wi > 0), default=0.0)
            if lo_gap > 0:
                d = min(lo_gap, max(0.0, hi_gap))
            elif hi_gap < 0:
                d = max(hi_gap, min(0.0, lo_gap))
            v = [x + d * wi for x, wi in zip(v, w)]
        ky = 1.0
        for x, y in zip(v, yw):
            if y > 1e-12:
                ky = min(ky, (hi - x) / y)
            elif y < -1e-12:
                ky = min(ky, (lo - x) / y)
        ky = max(0.0, ky)
        v = [x + ky * y for x, y in zip(v, yw)]
        return self._clip(v) if n else []

    #: share of an axis' angular acceleration authority the angle loop plans its stops with
    ALPHA_USE = 0.5

    @staticmethod
    def _angle_rate_sp(err: float, k_angle: float, k_rate: float, alpha_max: float) -> float:
        """Rate set-point for an angle error: P, but (1) never faster than the rate loop can follow
        with damping (effective P <= rate P / 2: the cascade's damping ratio >= 0.7; PX4's defaults,
        MC_ROLL_P 6.5 over a rate loop of 6 1/s, gave 0.48 and overshot into the saturated rotors)
        and (2) beyond the linear region a square-root law, the rate from which the axis can still
        stop within the error at ALPHA_USE of its angular acceleration authority (ArduPilot's
        sqrt_controller).  A large, slow hull (brunel-quadrotor: 17-35 N m for 6.7 kg m^2 in pitch,
        under 0.8 N m for 8.7 kg m^2 in yaw) otherwise asked for rates it could not brake from."""
        k = min(k_angle, 0.5 * k_rate)
        if k <= 0:
            return 0.0
        a = Autopilot.ALPHA_USE * alpha_max
        if not math.isfinite(a):
            return k * err
        if a <= 0:
            return 0.0
        lin = a / (k * k)  # error where the linear and square-root laws meet in slope
        ae = abs(err)
        if ae <= lin:
            return k * err
        return math.copysign(math.sqrt(2.0 * a * (ae - 0.5 * lin)), err)

    def _attitude(self, roll_sp, pitch_sp, yaw_sp, rpy, rates, dt) -> tuple[float, float, float]:
        p = self.params.values
        e_yaw = (yaw_sp - rpy[2] + math.pi) % (2 * math.pi) - math.pi
        errs = (roll_sp - rpy[0], pitch_sp - rpy[1], e_yaw)
        kang = (p["MC_ROLL_P"], p["MC_PITCH_P"], p["MC_YAW_P"])
        lim = [math.radians(p["MC_ROLLRATE_MAX"]), math.radians(p["MC_PITCHRATE_MAX"]), math.radians(p["MC_YAWRATE_MAX"])]
        names = ("ROLL", "PITCH", "YAW")
        out = []
        for k in range(3):
            kp, ki, kd = p[f"MC_{names[k]}RATE_P"], p[f"MC_{names[k]}RATE_I"], p[f"MC_{names[k]}RATE_D"]
            r_sp = self._angle_rate_sp(errs[k], kang[k], kp, self.alpha_max[k])
            r_sp = min(lim[k], max(-lim[k], r_sp))
            e = r_sp - rates[k]
            d_rate = (rates[k] - self._rate_prev[k]) / dt
            self.ir[k] = min(1.0, max(-1.0, self.ir[k] + e * dt))
            out.append(self.inertia[k] * (kp * e + ki * self.ir[k] - kd * d_rate))
        self._rate_prev = tuple(rates)
        return tuple(out)

    def _clip(self, cmd: list[float]) -> list[float]:
        lo, hi = self.fmin, self.fmax
        return [lo if c < lo else (hi if c > hi else c) for c in cmd]
