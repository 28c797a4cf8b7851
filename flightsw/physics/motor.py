"""DC motor and propeller model, paper Section IV, Eq. (5), (8)-(17).

All functions are pure and accept floats or numpy arrays (broadcasting).  ``m``
is a :class:`flightsw.vehicle.Motor` (per-rotor constants, SI units):

- ``kt_nm_a``: K_t [N m/A]; ``ke_v_s_rad``: K_e [V s/rad] (K_t = K_e in SI for
  an ideal DC machine, Section IV);
- ``resistance_ohm``: R_a [ohm]; ``inductance_h``: L_a [H];
- ``rotor_inertia_kg_m2``: J_m [kg m^2];
- ``prop_damping_nm_s_rad``: b_p of Eq. (8) [N m s/rad];
- ``prop_drag_nm_s2_rad2``: c, a quadratic propeller torque term [N m s^2/rad^2].
  The paper's Eq. (8) has only the linear b_p; real propellers load the motor
  roughly with c w^2, so the load torque used here is b_p w + c w|w|.  With
  c = 0 every function reduces exactly to the paper's form.
- ``thrust_constant_n_s2_rad2``: k of Eq. (5) [N s^2/rad^2].

Sign conventions: alpha = 1 is the drive mode, alpha = -1 the regenerative
mode (Eq. 16-17); a negative power means generation.  I_PV is the PV current
into the bus [A] (positive = the array supplies the bus).
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "thrust_n",
    "prop_torque_nm",
    "armature_current_a",
    "motor_torque_nm",
    "back_emf_v",
    "rotor_accel_rad_s2",
    "armature_current_rate_a_s",
    "steady_rotor_speed_rad_s",
    "consumed_power_w",
    "bus_power_w",
    "consumed_power_em_w",
    "duty_power_w",
    "battery_current_a",
    "omega_for_thrust_rad_s",
]


def _out(x: Any) -> Any:
    """Return a Python float for 0-d results, the array otherwise."""
    a = np.asarray(x, dtype=float)
    return float(a) if a.ndim == 0 else a


def _check_alpha(alpha: Any) -> np.ndarray:
    a = np.asarray(alpha, dtype=float)
    if not np.all(np.isin(a, (1.0, -1.0))):
        raise ValueError(f"alpha must be 1 (drive mode) or -1 (regenerative mode), got {alpha!r}")
    return a


def thrust_n(m: Any, omega_rad_s: Any) -> Any:
    """Propeller thrust f = k w^2 [N], Eq. (5).

    Sign-preserving (k w|w|): equals Eq. (5) for w >= 0; a reversed propeller
    pushes the other way.
    """
    w = np.asarray(omega_rad_s, dtype=float)
    return _out(m.thrust_constant_n_s2_rad2 * w * np.abs(w))


def omega_for_thrust_rad_s(m: Any, thrust_n_: Any) -> Any:
    """Inverse of Eq. (5): rotor speed [rad/s] giving thrust f [N] (sign-preserving)."""
    f = np.asarray(thrust_n_, dtype=float)
    return _out(np.sign(f) * np.sqrt(np.abs(f) / m.thrust_constant_n_s2_rad2))


def prop_torque_nm(m: Any, omega_rad_s: Any) -> Any:
    """Propeller load torque b_p w + c w|w| [N m] (Eq. 8 load, plus quadratic term)."""
    w = np.asarray(omega_rad_s, dtype=float)
    return _out(m.prop_damping_nm_s_rad * w + m.prop_drag_nm_s2_rad2 * w * np.abs(w))


def armature_current_a(m: Any, voltage_v: Any, omega_rad_s: Any) -> Any:
    """Armature current I_a = (v_a - K_e w) / R_a [A], Eq. (12) (inductance neglected)."""
    v = np.asarray(voltage_v, dtype=float)
    w = np.asarray(omega_rad_s, dtype=float)
    return _out((v - m.ke_v_s_rad * w) / m.resistance_ohm)


def motor_torque_nm(m: Any, current_a: Any) -> Any:
    """Motor torque T = K_t I_a [N m], Eq. (9)."""
    return _out(m.kt_nm_a * np.asarray(current_a, dtype=float))


def back_emf_v(m: Any, omega_rad_s: Any) -> Any:
    """Back-emf e = K_e w [V], Eq. (10)."""
    return _out(m.ke_v_s_rad * np.asarray(omega_rad_s, dtype=float))


def rotor_accel_rad_s2(m: Any, omega_rad_s: Any, current_a: Any) -> Any:
    """Rotor acceleration dw/dt = (K_t I_a - b_p w - c w|w|) / J_m [rad/s^2], Eq. (8)."""
    w = np.asarray(omega_rad_s, dtype=float)
    i = np.asarray(current_a, dtype=float)
    load = m.prop_damping_nm_s_rad * w + m.prop_drag_nm_s2_rad2 * w * np.abs(w)
    return _out((m.kt_nm_a * i - load) / m.rotor_inertia_kg_m2)


def armature_current_rate_a_s(m: Any, voltage_v: Any, omega_rad_s: Any, current_a: Any) -> Any:
    """dI_a/dt = (v_a - R_a I_a - K_e w) / L_a [A/s], Eq. (11).

    Raises ValueError when L_a = 0: the circuit is then algebraic, use
    :func:`armature_current_a` (Eq. 12).
    """
    if m.inductance_h <= 0:
        raise ValueError("motor.inductance_h is 0: the armature is algebraic, use armature_current_a (Eq. 12)")
    v = np.asarray(voltage_v, dtype=float)
    w = np.asarray(omega_rad_s, dtype=float)
    i = np.asarray(current_a, dtype=float)
    return _out((v - m.resistance_ohm * i - m.ke_v_s_rad * w) / m.inductance_h)


def steady_rotor_speed_rad_s(m: Any, voltage_v: Any) -> Any:
    """Equilibrium rotor speed [rad/s] at terminal voltage v_a [V], Eq. (8) + (12).

    Solves K_t (v_a - K_e w)/R_a = b_p w + c w|w| for w (odd in v_a).  The
    quadratic root is written in the cancellation-free form
    w = 2 C / (B + sqrt(B^2 + 4 c C)), B = b_p + K_t K_e / R_a, C = K_t |v_a| / R_a.
    Not clipped at ``max_speed_rad_s``.
    """
    v = np.asarray(voltage_v, dtype=float)
    b = m.prop_damping_nm_s_rad + m.kt_nm_a * m.ke_v_s_rad / m.resistance_ohm
    c_lin = m.kt_nm_a * np.abs(v) / m.resistance_ohm
    w = 2.0 * c_lin / (b + np.sqrt(b * b + 4.0 * m.prop_drag_nm_s2_rad2 * c_lin))
    return _out(np.sign(v) * w)


def consumed_power_w(m: Any, torque_nm: Any, omega_rad_s: Any) -> Any:
    """Power drawn from the source P_ci = (R_a T/K_t + K_e w) T/K_t [W], Eq. (15).

    Equals v_a I_a = R_a I_a^2 + K_e w I_a (copper loss + mechanical power).
    """
    t = np.asarray(torque_nm, dtype=float)
    w = np.asarray(omega_rad_s, dtype=float)
    i = t / m.kt_nm_a
    return _out((m.resistance_ohm * i + m.ke_v_s_rad * w) * i)


def bus_power_w(voltage_v: Any, armature_current_a_: Any, pv_current_a: Any, alpha: Any = 1) -> Any:
    """Battery-side power P_ci = v_a I_b = v_a (alpha I_a - I_PV) [W], Eq. (16)."""
    a = _check_alpha(alpha)
    v = np.asarray(voltage_v, dtype=float)
    return _out(v * (a * np.asarray(armature_current_a_, dtype=float) - np.asarray(pv_current_a, dtype=float)))


def consumed_power_em_w(m: Any, torque_nm: Any, omega_rad_s: Any, pv_current_a: Any, alpha: Any = 1) -> Any:
    """P_ci = (R_a T/K_t + K_e w)(alpha T/K_t - I_PV) [W], Eq. (17) (Eq. 16 via Eq. 9, 13)."""
    a = _check_alpha(alpha)
    t = np.asarray(torque_nm, dtype=float)
    w = np.asarray(omega_rad_s, dtype=float)
    v_a = m.resistance_ohm * t / m.kt_nm_a + m.ke_v_s_rad * w  # Eq. (13)
    return _out(v_a * (a * t / m.kt_nm_a - np.asarray(pv_current_a, dtype=float)))


def duty_power_w(duty: Any, voltage_v: Any, armature_current_a_: Any) -> Any:
    """PWM power P_ci = duty x v_a I_a [W] (Section IV, ESC duty-cycle form).

    duty is a fraction in [0, 1] (not a percentage); values outside raise ValueError.
    """
    d = np.asarray(duty, dtype=float)
    if not np.all(np.isfinite(d)) or np.any(d < 0.0) or np.any(d > 1.0):
        raise ValueError(f"duty must be a fraction in [0, 1], got {duty!r}")
    return _out(d * np.asarray(voltage_v, dtype=float) * np.asarray(armature_current_a_, dtype=float))


def battery_current_a(armature_current_a_total: Any, pv_current_a: Any, alpha: Any = 1) -> Any:
    """Battery current I_b = alpha I_a - I_PV [A] (Eq. 16); positive = discharge."""
    a = _check_alpha(alpha)
    return _out(a * np.asarray(armature_current_a_total, dtype=float) - np.asarray(pv_current_a, dtype=float))
