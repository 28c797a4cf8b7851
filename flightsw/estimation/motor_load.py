"""Motor-load pseudo-measurement: bus current drawn by the motors, Eq. (8)-(15).

For motor i with duty d_i, rotor speed w_i and bus voltage V (armature
voltage v_a = d_i V, the PWM form of Section IV):

* torque route (Eq. 8-9, prop load b_p w + c w|w|, dw/dt differenced):
      T_i = J_m dw_i/dt + b_p w_i + c w_i |w_i|,   I_ai = T_i / K_t
* electrical route (Eq. 12, inductance neglected):
      I_ai = (d_i V - K_e w_i) / R_a
* steady route when no rotor speed is reported (Eq. 8 + 12 at equilibrium):
      c w^2 + (b_p + K_t K_e / R_a) w - K_t d_i V / R_a = 0
* power drawn from the bus (Eq. 15 / PWM form, ESC efficiency eta_esc):
      P_ci = (R_a I_ai + K_e w_i) I_ai = d_i V I_ai,   I_m = sum_i P_ci / (eta_esc V)

The two routes are combined per motor by inverse variance; each variance
comes from first-order propagation of the rotor-speed, duty and voltage noise
(the electrical route is ill-conditioned in w: dI/dw = -K_e/R_a, so it only
weighs in when the rotor speed is precise); the torque route carries the
noise of the differenced rotor acceleration through J_m.  All forms are odd
in (d, w): reversible rotors (negative duty and speed) are handled.

The arithmetic is the closed form of ``flightsw.physics.motor`` (same
equations; tests check the two agree) in plain floats, because this runs
for every sample and numpy calls on 4-element arrays cost more than they do.
"""
from __future__ import annotations

import math

from flightsw.vehicle import Motor


class MotorLoadModel:
    """Bus current of all motors from duty, rotor speed and bus voltage.

    ``current_a(duty, omega, voltage_v, ...) -> (I_m [A], var [A^2])`` or
    ``None`` when the inputs do not determine the load.
    """

    __slots__ = ("kt", "ke", "r", "b", "c", "j", "eta", "n", "w_max")

    def __init__(self, motor: Motor, count: int) -> None:
        self.kt = motor.kt_nm_a
        self.ke = motor.ke_v_s_rad
        self.r = motor.resistance_ohm
        self.b = motor.prop_damping_nm_s_rad
        self.c = motor.prop_drag_nm_s2_rad2
        self.j = motor.rotor_inertia_kg_m2
        self.eta = motor.esc_efficiency
        self.n = count
        self.w_max = motor.max_speed_rad_s

    def steady_speed_rad_s(self, armature_voltage_v: float) -> float:
        """Equilibrium rotor speed for armature voltage d V (Eq. 8 + 12) [rad/s], odd in d V."""
        va = abs(armature_voltage_v)
        bb = self.b + self.kt * self.ke / self.r
        cc = self.kt * va / self.r
        w = 2.0 * cc / (bb + math.sqrt(bb * bb + 4.0 * self.c * cc))  # cancellation-free root
        return w if armature_voltage_v >= 0.0 else -w

    def torque_route(self, w: float, accel: float = 0.0) -> tuple[float, float, float]:
        """(P [W], dP/dw [W s/rad], I_a [A]) from the rotor torque balance (Eq. 8-9, 15).

        T = J dw/dt + b_p w + c w|w| (signed: reversible rotors), I_a = T / K_t.
        """
        t = self.j * accel + self.b * w + self.c * w * abs(w)
        ia = t / self.kt
        p = (self.r * ia + self.ke * w) * ia
        dia = (self.b + 2.0 * self.c * abs(w)) / self.kt
        dp = (2.0 * self.r * ia + self.ke * w) * dia + self.ke * ia
        return p, dp, ia

    def current_a(self, duty: tuple[float, ...] | None, omega: tuple[float, ...] | None,
                  voltage_v: float, voltage_var_v2: float, *, duty_std: float,
                  omega_std: float, rel_std: float,
                  omega_rate: tuple[float, ...] | None = None,
                  omega_rate_std: float = 0.0) -> tuple[float, float] | None:
        """Total motor bus current and its variance; None if not determined.

        duty: per-motor duty in [-1, 1] (negative = reversed) or None; omega:
        per-rotor signed speed [rad/s] or None; voltage_v: bus voltage [V] with
        variance voltage_var_v2; omega_rate: per-rotor dw/dt [rad/s^2] with
        one-sigma omega_rate_std (None = quasi-steady, J dw/dt ignored).
        """
        if voltage_v <= 0.1:
            return None
        if omega is None and duty is None:
            return None
        sig_v2 = voltage_var_v2
        p_tot = 0.0
        var_tot = 0.0
        w2 = omega_std * omega_std
        d2 = duty_std * duty_std
        eta = self.eta
        for i in range(self.n):
            if omega is not None:
                w = omega[i]
                acc = omega_rate[i] if omega_rate is not None else 0.0
                p_m, dp_m, ia_m = self.torque_route(w, acc)
                var_m = dp_m * dp_m * w2
                # J dw/dt of Eq. (8): its noise (or its neglect) -> power error.
                # P is quadratic in I_a: keep the second-order term R sig_I^2 so a
                # linearization at I_a ~ 0 (rotor reversal) does not look exact.
                sig_ia = self.j / self.kt * (omega_rate_std if omega_rate is not None else 0.0)
                dpe = (2.0 * self.r * abs(ia_m) + self.ke * abs(w)) * sig_ia
                var_m += dpe * dpe + 2.0 * (self.r * sig_ia * sig_ia) ** 2
                if duty is not None:
                    d = duty[i]
                    va = d * voltage_v
                    ia_e = (va - self.ke * w) / self.r
                    p_e = va * ia_e
                    dp_dd = voltage_v * ia_e + va * voltage_v / self.r
                    dp_dw = -va * self.ke / self.r
                    dp_dv = d * ia_e + va * d / self.r
                    var_e = dp_dd * dp_dd * d2 + dp_dw * dp_dw * w2 + dp_dv * dp_dv * sig_v2
                    wm = 1.0 / var_m if var_m > 0 else 1e12
                    we = 1.0 / var_e if var_e > 0 else 1e12
                    p_i = (p_m * wm + p_e * we) / (wm + we)
                    var_i = 1.0 / (wm + we)
                else:
                    p_i, var_i = p_m, var_m
            else:
                d = duty[i]  # type: ignore[index]
                va = d * voltage_v
                w = self.steady_speed_rad_s(va)
                p_i, dp_m, _ = self.torque_route(w)
                # dw/d(va) at equilibrium, from the implicit quadratic.
                dw_dva = (self.kt / self.r) / (2.0 * self.c * abs(w) + self.b + self.kt * self.ke / self.r)
                sva2 = voltage_v * voltage_v * d2 + d * d * sig_v2
                var_i = (dp_m * dw_dva) ** 2 * sva2
            # ESC: bus power P / eta driving, P * eta regenerating (alpha = -1, Eq. 16).
            if p_i >= 0.0:
                p_tot += p_i / eta
                var_tot += var_i / (eta * eta)
            else:
                p_tot += p_i * eta
                var_tot += var_i * eta * eta
        i_m = p_tot / voltage_v
        var = var_tot / (voltage_v * voltage_v) + (rel_std * i_m) ** 2
        # Voltage uncertainty in the P -> I conversion.
        var += (i_m / voltage_v) ** 2 * sig_v2
        return i_m, var
