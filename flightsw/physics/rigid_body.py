"""Rigid-body dynamics of a buoyancy-assisted multirotor, paper Section III and VII.

Frames: inertial I is NED (x north, y east, z down) [m]; body B is FRD
(x forward, y right, z down).  Euler angles are yaw psi about z_I, then pitch
theta about y_1, then roll phi about x_2 (Section III).

Equations implemented:

- H_I^B = H_2^B(phi) H_1^2(theta) H_I^1(psi) and its transpose H_B^I;
- Euler-rate transforms L_I^B (Euler rates -> body rates) and L_B^I;
- dr_I/dt = H_B^I v_B, dTheta/dt = L_B^I w_B;
- Eq. (1): dv_B/dt = F_B/m + H_I^B g_I - w~ v_B;
- Eq. (2): dw_B/dt = I_B^-1 (M_B - w~ I_B w_B);
- Eq. (3)-(4): F_B, M_B from rotor thrust along each rotor's unit axis alpha_i
  (tilted rotors), moments r_i x f_i plus the propeller reaction torques T_i
  along alpha_i, aerodynamic drag and buoyancy;
- Eq. (5): f_i = k w_i^2 (see :mod:`flightsw.physics.motor`);
- Eq. (6): P_c = F_I . v_I + M_I . w_I;
- Section VII: the longitudinal (x-z plane) 3-DOF form.

Added (virtual) mass and inertia are folded into ``mass_kg`` and
``inertia_kg_m2`` (the vehicle files already give the totals, Section III/VII);
the same m is used for gravity, and buoyancy is B = buoyancy_fraction * m g
upward, so buoyancy_fraction = 1 is the paper's neutral buoyancy B = m g.

Drag acts on the air-relative velocity v_rel = v_B - H_I^B wind_I as
F_aero = -1/2 rho C_d A |v_rel| v_rel (the paper's per-axis 1/2 C_d rho A u^2
written as one vector so that the drag power is 1/2 rho C_d A |v_rel|^3 in
every direction, as Section VI uses).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

__all__ = [
    "rotation_inertial_to_body",
    "rotation_body_to_inertial",
    "body_rates_from_euler_rates",
    "euler_rates_from_body_rates",
    "skew",
    "RigidBodyParams",
    "rigid_body_params",
    "rotor_wrench_body",
    "state_derivative_6dof",
    "longitudinal_derivative",
    "mechanical_power_w",
]

#: Pitch angles this close to +-90 deg make L_B^I singular (gimbal lock).
_GIMBAL_EPS = 1e-9


def rotation_inertial_to_body(roll: Any, pitch: Any, yaw: Any) -> np.ndarray:
    """H_I^B(phi, theta, psi), yaw-pitch-roll [rad] -> (3, 3) (or (..., 3, 3) for arrays).

    r_B = H_I^B r_I (Section III).  Orthonormal with determinant +1.
    """
    cf, sf = np.cos(roll), np.sin(roll)
    ct, st = np.cos(pitch), np.sin(pitch)
    cp, sp = np.cos(yaw), np.sin(yaw)
    cf, sf, ct, st, cp, sp = np.broadcast_arrays(cf, sf, ct, st, cp, sp)
    h = np.empty(cf.shape + (3, 3))
    h[..., 0, 0] = ct * cp
    h[..., 0, 1] = ct * sp
    h[..., 0, 2] = -st
    h[..., 1, 0] = sf * st * cp - cf * sp
    h[..., 1, 1] = sf * st * sp + cf * cp
    h[..., 1, 2] = sf * ct
    h[..., 2, 0] = cf * st * cp + sf * sp
    h[..., 2, 1] = cf * st * sp - sf * cp
    h[..., 2, 2] = cf * ct
    return h


def rotation_body_to_inertial(roll: Any, pitch: Any, yaw: Any) -> np.ndarray:
    """H_B^I = (H_I^B)^T [-] (Section III): r_I = H_B^I r_B."""
    return np.swapaxes(rotation_inertial_to_body(roll, pitch, yaw), -1, -2)


def body_rates_from_euler_rates(roll: float, pitch: float, euler_rates: Sequence[float]) -> np.ndarray:
    """[p, q, r] = L_I^B [phi_dot, theta_dot, psi_dot] [rad/s] (Section III)."""
    cf, sf = math.cos(roll), math.sin(roll)
    ct, st = math.cos(pitch), math.sin(pitch)
    l_ib = np.array([[1.0, 0.0, -st], [0.0, cf, sf * ct], [0.0, -sf, cf * ct]])
    return l_ib @ np.asarray(euler_rates, dtype=float)


def euler_rates_from_body_rates(roll: float, pitch: float, body_rates: Sequence[float]) -> np.ndarray:
    """[phi_dot, theta_dot, psi_dot] = L_B^I [p, q, r] [rad/s] (Section III).

    Raises ValueError at pitch = +-90 deg, where L_B^I is singular.
    """
    cf, sf = math.cos(roll), math.sin(roll)
    ct, st = math.cos(pitch), math.sin(pitch)
    if abs(ct) < _GIMBAL_EPS:
        raise ValueError(f"pitch {pitch!r} rad is at gimbal lock (+-pi/2): Euler rates undefined")
    tt = st / ct
    l_bi = np.array([[1.0, sf * tt, cf * tt], [0.0, cf, -sf], [0.0, sf / ct, cf / ct]])
    return l_bi @ np.asarray(body_rates, dtype=float)


def skew(w: Sequence[float]) -> np.ndarray:
    """Cross-product matrix w~ with w~ v = w x v (Section III)."""
    wx, wy, wz = (float(c) for c in w)
    return np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])


def _ro(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class RigidBodyParams:
    """Parameters of Eq. (1)-(5).

    mass_kg: m including added mass [kg]; inertia_kg_m2: principal moments
    (I_xx, I_yy, I_zz) including added inertia [kg m^2]; buoyancy_fraction:
    B / (m g) [-]; frontal_area_m2: A [m^2]; drag_coefficient: C_d [-];
    air_density_kg_m3: rho; rotor_positions_m: (n, 3) rotor hub positions in
    the body frame relative to the CG [m]; rotor_axes: (n, 3) unit thrust
    directions alpha_i in the body frame (direction cosines cos alpha_ix, ...);
    rotor_torque_sign: (n,) +1 / -1, the propeller's reaction torque on the
    body acts along rotor_torque_sign_i * alpha_i; g_m_s2: gravity.
    """

    mass_kg: float
    inertia_kg_m2: np.ndarray
    buoyancy_fraction: float
    frontal_area_m2: float
    drag_coefficient: float
    air_density_kg_m3: float
    rotor_positions_m: np.ndarray
    rotor_axes: np.ndarray
    rotor_torque_sign: np.ndarray
    g_m_s2: float = 9.80665

    def __post_init__(self) -> None:
        inertia = _ro(self.inertia_kg_m2)
        pos = _ro(self.rotor_positions_m).reshape(-1, 3)
        axes = np.array(self.rotor_axes, dtype=float).reshape(-1, 3)
        sign = _ro(self.rotor_torque_sign).reshape(-1)
        if not (self.mass_kg > 0):
            raise ValueError(f"mass_kg must be > 0, got {self.mass_kg!r}")
        if inertia.shape != (3,) or np.any(inertia <= 0):
            raise ValueError(f"inertia_kg_m2 needs three positive moments, got {self.inertia_kg_m2!r}")
        if not (pos.shape == axes.shape and sign.shape == (pos.shape[0],)):
            raise ValueError("rotor_positions_m (n,3), rotor_axes (n,3) and rotor_torque_sign (n,) disagree on n")
        norms = np.linalg.norm(axes, axis=1)
        if np.any(norms <= 0):
            raise ValueError("rotor_axes: every rotor needs a non-zero thrust direction")
        axes = axes / norms[:, None]  # unit direction cosines
        axes.setflags(write=False)
        object.__setattr__(self, "inertia_kg_m2", inertia)
        object.__setattr__(self, "rotor_positions_m", pos)
        object.__setattr__(self, "rotor_axes", axes)
        object.__setattr__(self, "rotor_torque_sign", sign)

    @property
    def rotor_count(self) -> int:
        """Number of rotors n."""
        return int(self.rotor_positions_m.shape[0])


def rigid_body_params(vehicle: Any) -> RigidBodyParams:
    """RigidBodyParams of a :class:`flightsw.vehicle.Vehicle`.

    Rotor layout (the vehicle files give only count, arm length l and tilt):
    rotor i sits at azimuth 2 pi i / n on a circle of radius l in the body
    x-y plane (rotor 0 on +x); its thrust axis is tilted by tilt_deg[i] from
    body -z toward body +x: alpha_i = (sin t, 0, -cos t).  Reaction-torque
    signs alternate +1, -1, ... .
    """
    n = int(vehicle.rotors.count)
    l_m = float(vehicle.rotors.arm_length_m)
    az = 2.0 * np.pi * np.arange(n) / n
    pos = np.stack([l_m * np.cos(az), l_m * np.sin(az), np.zeros(n)], axis=1)
    pos[np.abs(pos) < 1e-12] = 0.0
    tilt = np.radians(np.asarray(vehicle.rotors.tilt_deg or (0.0,) * n, dtype=float))
    axes = np.stack([np.sin(tilt), np.zeros(n), -np.cos(tilt)], axis=1)
    axes[np.abs(axes) < 1e-12] = 0.0
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    return RigidBodyParams(
        mass_kg=float(vehicle.mass_kg),
        inertia_kg_m2=np.asarray(vehicle.inertia_kg_m2, dtype=float),
        buoyancy_fraction=float(vehicle.buoyancy_fraction),
        frontal_area_m2=float(vehicle.hull.frontal_area_m2),
        drag_coefficient=float(vehicle.hull.drag_coefficient),
        air_density_kg_m3=float(vehicle.air_density_kg_m3),
        rotor_positions_m=pos,
        rotor_axes=axes,
        rotor_torque_sign=sign,
    )


def rotor_wrench_body(rotor_thrust_n: Any, rotor_torque_nm: Any, params: RigidBodyParams) -> tuple[np.ndarray, np.ndarray]:
    """Thrust force and moment in the body frame [N], [N m], Eq. (3)-(4) thrust terms.

    F = sum f_i alpha_i;  M = sum r_i x (f_i alpha_i) + sum s_i T_i alpha_i.
    """
    f = np.asarray(rotor_thrust_n, dtype=float).reshape(-1)
    tq = np.asarray(rotor_torque_nm, dtype=float).reshape(-1)
    n = params.rotor_count
    if f.shape != (n,) or tq.shape != (n,):
        raise ValueError(f"expected {n} rotor thrusts and torques, got {f.shape[0]} and {tq.shape[0]}")
    fi = f[:, None] * params.rotor_axes
    force = fi.sum(axis=0)
    moment = np.cross(params.rotor_positions_m, fi).sum(axis=0) + (
        (params.rotor_torque_sign * tq)[:, None] * params.rotor_axes
    ).sum(axis=0)
    return force, moment


def state_derivative_6dof(
    t_s: float,
    x: Any,
    rotor_thrust_n: Any,
    rotor_torque_nm: Any,
    params: RigidBodyParams,
    wind_ned_m_s: Sequence[float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """d/dt of the 12-state x = [x, y, z (NED, m), u, v, w (body, m/s),
    roll, pitch, yaw (rad), p, q, r (rad/s)], Eq. (1)-(5).

    rotor_thrust_n: (n,) f_i [N] along each rotor axis; rotor_torque_nm: (n,)
    propeller reaction torques T_i [N m]; wind_ned_m_s: air velocity in NED.
    Forces: thrust, drag -1/2 rho C_d A |v_rel| v_rel, gravity m g down and
    buoyancy buoyancy_fraction m g up.  t_s is unused (time-invariant plant)
    but kept for ODE-solver signatures.
    """
    del t_s
    s = np.asarray(x, dtype=float).reshape(-1)
    if s.shape != (12,):
        raise ValueError(f"6-DOF state needs 12 entries, got {s.shape[0]}")
    v_b = s[3:6]
    roll, pitch, yaw = s[6], s[7], s[8]
    w_b = s[9:12]
    h_ib = rotation_inertial_to_body(roll, pitch, yaw)

    f_thr, m_thr = rotor_wrench_body(rotor_thrust_n, rotor_torque_nm, params)
    v_rel = v_b - h_ib @ np.asarray(wind_ned_m_s, dtype=float)
    speed = math.sqrt(float(v_rel @ v_rel))
    f_aero = -0.5 * params.air_density_kg_m3 * params.drag_coefficient * params.frontal_area_m2 * speed * v_rel
    m_kg = params.mass_kg
    # Gravity minus buoyancy, both along inertial z (down), in body axes.
    g_net_b = h_ib[:, 2] * (params.g_m_s2 * (1.0 - params.buoyancy_fraction))

    dv = (f_thr + f_aero) / m_kg + g_net_b - np.cross(w_b, v_b)  # Eq. (1)
    inertia = params.inertia_kg_m2
    dw = (m_thr - np.cross(w_b, inertia * w_b)) / inertia  # Eq. (2), principal axes
    dpos = h_ib.T @ v_b
    deul = euler_rates_from_body_rates(roll, pitch, w_b)
    return np.concatenate([dpos, dv, deul, dw])


def longitudinal_derivative(
    t_s: float,
    x: Any,
    force_body_xz_n: Any,
    moment_y_nm: float,
    params: RigidBodyParams,
    wind_x_m_s: float = 0.0,
) -> np.ndarray:
    """Section VII longitudinal 3-DOF: x = [x_I, z_I (down), u, w, theta, q] -> dx/dt.

    du/dt = F_x/m - g sin(theta) + (B/m) sin(theta) - q w + drag_x/m
    dw/dt = F_z/m + g cos(theta) - (B/m) cos(theta) + q u + drag_z/m
    dq/dt = M_y / I_yy;  dtheta/dt = q
    dx_I/dt = u cos(theta) + w sin(theta);  dz_I/dt = -u sin(theta) + w cos(theta)
    with B = buoyancy_fraction m g and drag -1/2 rho C_d A |v_rel| v_rel on the
    air-relative body velocity (horizontal wind wind_x_m_s along x_I).
    force_body_xz_n: (F_x, F_z) actuator force in body axes [N]; moment_y_nm [N m].
    """
    del t_s
    s = np.asarray(x, dtype=float).reshape(-1)
    if s.shape != (6,):
        raise ValueError(f"longitudinal state needs 6 entries, got {s.shape[0]}")
    fx, fz = (float(c) for c in np.asarray(force_body_xz_n, dtype=float).reshape(2))
    _, _, u, w, theta, q = s
    ct, st = math.cos(theta), math.sin(theta)
    m_kg = params.mass_kg
    g = params.g_m_s2
    b_over_m = params.buoyancy_fraction * g
    ur = u - wind_x_m_s * ct
    wr = w - wind_x_m_s * st
    k = 0.5 * params.air_density_kg_m3 * params.drag_coefficient * params.frontal_area_m2 * math.hypot(ur, wr)
    du = fx / m_kg - g * st + b_over_m * st - q * w - k * ur / m_kg
    dw = fz / m_kg + g * ct - b_over_m * ct + q * u - k * wr / m_kg
    dq = float(moment_y_nm) / params.inertia_kg_m2[1]
    dx = u * ct + w * st
    dz = -u * st + w * ct
    return np.array([dx, dz, du, dw, q, dq])


def mechanical_power_w(force_i_n: Any, velocity_i_m_s: Any, moment_i_nm: Any = 0.0, omega_i_rad_s: Any = 0.0) -> Any:
    """P_c = F_I . v_I + M_I . w_I [W], Eq. (6).  Vectors along the last axis."""
    f = np.asarray(force_i_n, dtype=float)
    v = np.asarray(velocity_i_m_s, dtype=float)
    p = np.sum(f * v, axis=-1)
    mo = np.asarray(moment_i_nm, dtype=float)
    om = np.asarray(omega_i_rad_s, dtype=float)
    mw = mo * om
    p = p + (np.sum(mw, axis=-1) if mw.ndim else mw)
    p = np.asarray(p, dtype=float)
    return float(p) if p.ndim == 0 else p
