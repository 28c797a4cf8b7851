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
noise of the differenced rotor acceleration through J_m, or, when no
acceleration is known but the duty is, the whole J_m dw/dt that Eq. (12)
implies (a spinning-up rotor is not taken for a steady one).  All forms are
odd in (d, w): reversible rotors (negative duty and speed) are handled.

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

    __slots__ = ("kt", "ke", "r", "b", "c", "j", "eta", "n", "w_max", "last_backemf_a")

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
        #: back-EMF current of the last ``current_a`` / ``electrical_current_a`` call [A]: per motor
        #: the electrical route's bus current f (d V)^2 / (R_a V) - f d K_e w / R_a (Eq. 12 + 15,
        #: f = 1/eta_esc driving, eta_esc regenerating) is a stall current less this back-EMF part
        #: B = sum_i f d_i K_e w_i / R_a, taken with the electrical route's weight in the combined
        #: estimate (0 for the torque and steady routes, which do not difference two large terms).
        #: A plant with K_e' != K_e draws about (1 - K_e'/K_e) B more than the model says (the
        #: estimator's ``backemf_gain``).
        self.last_backemf_a = 0.0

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
        one-sigma omega_rate_std (None = unknown: with duty, the J dw/dt of
        Eq. 8 is taken as uncertain by as much as Eq. 12 implies; without
        duty, quasi-steady, J dw/dt ignored).
        """
        if voltage_v <= 0.1:
            return None
        if omega is None and duty is None:
            return None
        sig_v2 = voltage_var_v2
        p_tot = 0.0
        var_tot = 0.0
        b_tot = 0.0  # back-EMF power of the electrical route, weighted [W]
        w2 = omega_std * omega_std
        d2 = duty_std * duty_std
        eta = self.eta
        inv_eta = 1.0 / eta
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
                if duty is not None:
                    d = duty[i]
                    va = d * voltage_v
                    ia_e = (va - self.ke * w) / self.r
                    if omega_rate is None and self.j > 0.0:
                        # dw/dt unknown (first sample, or no previous speed): the
                        # J dw/dt term of Eq. (8) is unknown, not zero.  Its size is
                        # what Eq. (12) implies, K_t I_a,e - (b_p w + c w|w|) =
                        # K_t (I_a,e - I_a,m): a spinning-up rotor is not mistaken
                        # for a steady one with a tiny variance.
                        sig_ia = abs(ia_e - ia_m)
                dpe = (2.0 * self.r * abs(ia_m) + self.ke * abs(w)) * sig_ia
                var_m += dpe * dpe + 2.0 * (self.r * sig_ia * sig_ia) ** 2
                if duty is not None:
                    p_e = va * ia_e
                    dp_dd = voltage_v * ia_e + va * voltage_v / self.r
                    dp_dw = -va * self.ke / self.r
                    dp_dv = d * ia_e + va * d / self.r
                    var_e = dp_dd * dp_dd * d2 + dp_dw * dp_dw * w2 + dp_dv * dp_dv * sig_v2
                    wm = 1.0 / var_m if var_m > 0 else 1e12
                    we = 1.0 / var_e if var_e > 0 else 1e12
                    p_i = (p_m * wm + p_e * we) / (wm + we)
                    var_i = 1.0 / (wm + we)
                    b_i = we / (wm + we) * va * self.ke * w / self.r
                else:
                    p_i, var_i = p_m, var_m
                    b_i = 0.0
            else:
                b_i = 0.0
                d = duty[i]  # type: ignore[index]
                va = d * voltage_v
                w = self.steady_speed_rad_s(va)
                p_i, dp_m, _ = self.torque_route(w)
                # dw/d(va) at equilibrium, from the implicit quadratic.
                dw_dva = (self.kt / self.r) / (2.0 * self.c * abs(w) + self.b + self.kt * self.ke / self.r)
                sva2 = voltage_v * voltage_v * d2 + d * d * sig_v2
                var_i = (dp_m * dw_dva) ** 2 * sva2
            # ESC: bus power P / eta driving, P * eta regenerating (alpha = -1, Eq. 16).
            f = inv_eta if p_i >= 0.0 else eta
            p_tot += p_i * f
            var_tot += var_i * f * f
            b_tot += b_i * f
        self.last_backemf_a = b_tot / voltage_v
        i_m = p_tot / voltage_v
        var = var_tot / (voltage_v * voltage_v) + (rel_std * i_m) ** 2
        # Voltage uncertainty in the P -> I conversion.
        var += (i_m / voltage_v) ** 2 * sig_v2
        return i_m, var

    def electrical_current_a(self, va: list[float], omega: list[float], omega_var: list[float],
                             voltage_v: float, voltage_var_v2: float, duty_std: float,
                             rel_std: float) -> tuple[float, float]:
        """Motor bus current and variance from armature voltages and *filtered* rotor speeds.

        Per motor two estimates of P = v_a I_a (PWM form of Eq. 15), combined
        by inverse variance:

        * electrical, Eq. (12) at the filtered speed: I_a = (v_a - K_e w) / R_a.
          Exact through transients (J dw/dt is in the filtered speed), but
          I_a moves by 1/R_a per volt of v_a error, so a noisy bus voltage or
          duty hurts it;
        * steady, Eq. (8) + (12) at equilibrium for v_a: insensitive to v_a
          error, wrong by as much as the rotor is away from equilibrium; the
          filtered departure w - w_ss (squared) is taken as its variance, so
          the steady route weighs in only while the rotor is (statistically)
          at equilibrium, e.g. a fast rotor with a noisy bus voltage.

        ``va`` = duty x V_bus [V], ``omega`` the rotor speeds of
        :class:`RotorSpeedFilter` [rad/s] with variances ``omega_var`` [rad^2/s^2],
        ``voltage_var_v2`` the bus-voltage variance [V^2], ``duty_std`` the
        duty's one-sigma [-], ``rel_std`` the model's relative one-sigma [-].
        """
        r = self.r
        ke = self.ke
        eta = self.eta
        inv_eta = 1.0 / eta
        c4 = 4.0 * self.c
        c2 = 2.0 * self.c
        kt_r = self.kt / r
        ke_r = ke / r
        v = voltage_v
        d2v2 = duty_std * duty_std * v * v  # armature-voltage variance from the duty
        vv_rel = voltage_var_v2 / (v * v)
        p_tot = 0.0
        var_tot = 0.0
        b_tot = 0.0  # back-EMF power v_a K_e w / R_a at the routes' weighted speed [W]
        bb = self.b + kt_r * ke
        bb2 = bb * bb
        for i in range(self.n):
            a = va[i]
            w = omega[i]
            var_a = d2v2 + a * a * vv_rel
            ia = (a - ke * w) / r
            p_e = a * ia
            dp_da = ia + a / r
            dp_dw = a * ke_r
            var_e = dp_dw * dp_dw * omega_var[i] + dp_da * dp_da * var_a
            # steady route for the same v_a (cancellation-free root of Eq. 8 + 12)
            cc = kt_r * (a if a >= 0.0 else -a)
            aws = 2.0 * cc / (bb + math.sqrt(bb2 + c4 * cc))  # |w_ss|
            ws = aws if a >= 0.0 else -aws
            ia_s = (a - ke * ws) / r
            p_s = a * ia_s
            dws = kt_r / (c2 * aws + bb)  # dw_ss / dv_a
            dps = ia_s + a * (1.0 - ke * dws) / r
            # its error: the rotor's departure from equilibrium, as the filter sees it
            dp_unst = dp_dw * (w - ws)
            var_s = dps * dps * var_a + dp_unst * dp_unst
            if var_s > 0.0 and var_e > 0.0:
                we = var_s / (var_s + var_e)
                p = we * p_e + (1.0 - we) * p_s
                var = var_e * var_s / (var_s + var_e)
                wb = we * w + (1.0 - we) * ws
            else:
                p, var = (p_e, var_e) if var_e <= var_s else (p_s, var_s)
                wb = w if var_e <= var_s else ws
            f = inv_eta if p >= 0.0 else eta  # ESC, as in current_a()
            p_tot += p * f
            var_tot += var * f * f
            b_tot += f * a * ke_r * wb
        self.last_backemf_a = b_tot / v
        i_m = p_tot / v
        var = var_tot / (v * v) + (rel_std * i_m) ** 2 + (i_m / v) ** 2 * voltage_var_v2
        return i_m, var


class RotorSpeedFilter:
    """Per-rotor scalar Kalman filter on the rotor speed, driven by the motor model.

    Process model, Eq. (8) + (9) + (12) (inductance neglected):
        J dw/dt = K_t (v_a - K_e w) / R_a - b_p w - c w|w|
    with the armature voltage v_a = duty x V_bus known at both ends of the
    sample interval and taken as linear in between.  The mean is integrated
    with the exponential-Euler step (stable for any dt, also when the rotor
    time constant J R_a / (K_t K_e) is far shorter than the sample period),
    exact for the linearized rotor under a v_a ramp (first-order hold, so a
    fast rotor ends on the steady speed of the latest v_a, not a lagged one);
    the variance with the same linearization, plus process noise
    ``accel_psd * dt`` (unmodelled torque) and ``(path_frac * g * dv_a)^2``:
    the unknown v_a path between samples (the ESC updates far faster than
    telemetry) deviates from the straight line by about ``path_frac`` of the
    change, and ``g`` [rad/s per V] is the rotor's response to a constant
    v_a error held over the interval (the reported duty's own resolution
    enters the same way).  So the filter trusts the model while
    the commands are steady and the measurement while they move.

    Used only while the rotor remembers: when the sample interval exceeds
    ``fast_ratio`` rotor time constants (a small, fast rotor at telemetry
    rates) :meth:`step` returns False and the caller uses the equilibrium /
    torque routes of :meth:`MotorLoadModel.current_a`.

    Measurement: the reported rotor speed, variance ``omega_std^2``, gated by
    chi-square; ``reset_count`` consecutive rejections restart the filter on
    the measurement (the model is off, not the sensor).

    Drive-gain error (issue 12).  Each rotor also carries an unknown relative error beta
    of its drive torque K_t v_a / R_a (dw/dt gets beta K_t v_a / (R_a J) more; a random
    walk, ``bias_psd`` [1/s]; prior one-sigma ``bias_std`` [-]): what the plant's K_t,
    R_a, b_p, c differ from the file by, to first order a relative error of the
    equilibrium speed.  (Putting beta on the whole electrical torque K_t (v_a - K_e w) / R_a
    with the R_a tolerance as its prior, physically closer for R_a, measured worse on the
    bench's mismatched plants: calibrated I_PV worst 7.2 % of I_SC against 3.2 %.)  Without it
    the model's mean reversion (time constant J R_a / (K_t K_e), 0.15 s on the sphere)
    made the filter trust the model's equilibrium over the measurement (steady gain
    0.004), so the filtered speed sat on the model's steady speed, 2-4 % off a plant
    within the declared tolerances, and the electrical route turned that into 1.4-4.6 A of
    load error (dI/dw = -K_e d / R_a per motor), changing with the duty, so no learned
    scale absorbed it.  With beta the steady-state speed follows the measurement's mean;
    its effect is proportional to the drive, so a lightly loaded rotor's speed is not
    made noisier (an additive torque bias was: P_c RMSE 8-12 % on an exact model's
    light-load transients against 5 %).

    Plain floats on purpose (one scalar filter per rotor; numpy would cost
    more than the arithmetic).  The power filter is plain floats too.
    """

    __slots__ = ("model", "n", "omega_var", "accel_psd", "path_frac", "gate", "reset_count",
                 "h_max", "fast_ratio", "_lam0", "w", "p", "va", "t", "reject_run", "_kk", "n_rejected",
                 "_consts", "bias_var0", "bias_psd", "tau", "p_wt", "p_tt")

    def __init__(self, model: MotorLoadModel, *, omega_std: float, accel_psd: float,
                 path_frac: float, gate_chi2: float, reset_count: int, h_max_s: float = 0.1,
                 fast_ratio: float = 2.0, bias_std: float = 0.0, bias_psd: float = 0.0) -> None:
        self.model = model
        self.n = model.n
        self.omega_var = omega_std * omega_std
        self.accel_psd = accel_psd
        self.path_frac = path_frac
        self.gate = gate_chi2
        self.reset_count = reset_count
        self.h_max = h_max_s
        # K_t / (R_a J): rotor acceleration per volt of armature voltage [rad/s^2/V]
        self._kk = model.kt / (model.r * model.j) if model.j > 0 else 0.0
        # slowest rotor decay rate (K_t K_e / R_a + b_p) / J [1/s]
        self._lam0 = (model.kt * model.ke / model.r + model.b) / model.j if model.j > 0 else math.inf
        self.fast_ratio = fast_ratio
        self.bias_var0 = bias_std * bias_std  # drive-gain error prior variance [-]
        self.bias_psd = bias_psd  # its random walk [1/s]
        self.n_rejected = 0
        # per-step constants: (K_t K_e / R_a + b_p) / J, 2 c / J, K_t / (R_a J)
        m = model
        if m.j > 0:
            kt_r = m.kt / m.r
            self._consts = ((kt_r * m.ke + m.b) / m.j, 2.0 * m.c / m.j, kt_r / m.j)
        else:
            self._consts = None
        self.reset()

    def reset(self) -> None:
        self.w: list[float] | None = None
        self.p: list[float] = [0.0] * self.n
        self.va: list[float] = [0.0] * self.n
        self.t = -math.inf
        self.reject_run = 0
        self._reset_bias()

    def _reset_bias(self) -> None:
        """Drive-gain error back to its prior (it is the plant's: a restart on the measurement keeps it)."""
        self.tau: list[float] = [0.0] * self.n  # beta [-]
        self.p_wt: list[float] = [0.0] * self.n  # cov(w, beta) [rad/s]
        self.p_tt: list[float] = [self.bias_var0] * self.n  # var(beta) [-]

    @property
    def enabled(self) -> bool:
        """False when the motor has no rotor inertia (no dynamics to filter with)."""
        return self.n > 0 and self.model.j > 0.0

    def step(self, t_s: float, va: list[float], omega: tuple[float, ...] | None,
             max_dt_s: float, va_var: float = 0.0) -> bool:
        """Advance to ``t_s`` with armature voltages ``va`` [V], fuse ``omega``; True if usable.

        ``va_var`` [V^2] is the variance of each reported v_a (duty
        resolution x V_bus).  Without a rotor-speed reading the filter predicts only (variance
        grows); it is restarted when the gap exceeds ``max_dt_s`` or there is
        nothing to start from.
        """
        dt = t_s - self.t
        if dt * self._lam0 > self.fast_ratio or dt <= 0.0:
            # The rotor settles within the interval (or no interval yet): its
            # speed carries no memory between samples, the equilibrium and
            # torque routes of current_a() say all there is.
            self.w = None
            self.t = t_s
            return False
        if self.w is None or dt > max_dt_s:
            if omega is None:
                self.w = None
                return False
            self.w = list(omega)
            self.p = [self.omega_var] * self.n
            self.p_wt = [0.0] * self.n  # a fresh speed is uncorrelated with the bias
            self.va = va
            self.t = t_s
            return True
        a0, c2, bu = self._consts  # bu = df/dv_a [rad/s^2 per V]
        ch = 0.5 * c2  # c / J
        q0 = self.accel_psd * dt
        pf = self.path_frac * self._kk
        w_l, p_l, va0_l = self.w, self.p, self.va
        tau_l, pwt_l, ptt_l = self.tau, self.p_wt, self.p_tt
        qt = self.bias_psd * dt
        r = self.omega_var
        gate = self.gate
        rejected = False
        exp = math.exp
        if dt <= self.h_max:
            nsub, h = 1, dt
        else:
            nsub = int(math.ceil(dt / self.h_max))
            h = dt / nsub
        for i in range(self.n):
            w = w_l[i]
            p = p_l[i]
            tau = tau_l[i]
            pwt = pwt_l[i]
            ptt = ptt_l[i] + qt
            va0 = va0_l[i]
            dva = va[i] - va0
            ud = dva / dt
            bq = bu * (1.0 + tau)
            for k in range(nsub):
                u = va0 + dva * (k / nsub)
                # f = dw/dt = (1 + beta) bu u - bu K_e w - (b_p w + c w|w|) / J
                #           = (1 + beta) bu u - (a0 + c|w|/J) w
                cw = ch * (w if w >= 0.0 else -w)
                lam = a0 + cw + cw  # -df/dw > 0
                f = bq * u - (a0 + cw) * w
                e = exp(-lam * h)
                il = 1.0 / lam
                gh = (1.0 - e) * il * bu * u  # dw_{k+1} / dbeta
                # exact for the linearized rotor driven by a v_a ramp (first-order hold)
                w += il * (f * (1.0 - e) + bq * ud * (lam * h - 1.0 + e) * il)
                # F = [[e, gh], [0, 1]] on (w, beta): P <- F P F'
                p = e * e * p + 2.0 * e * gh * pwt + gh * gh * ptt
                pwt = e * pwt + gh * ptt
            lam = a0 + c2 * (w if w >= 0.0 else -w)
            g = (1.0 - exp(-lam * dt)) / lam  # response to a held v_a error [rad/s per (rad/s^2)]
            gp = pf * g * dva
            gv = bq * g
            p += q0 + gp * gp + gv * gv * va_var
            if omega is not None:
                y = omega[i] - w
                s = p + r
                if y * y <= gate * s:
                    kw, kt = p / s, pwt / s
                    w += kw * y
                    tau += kt * y
                    ptt -= pwt * kt
                    pwt *= r / s
                    p = p * r / s
                else:
                    rejected = True
            w_l[i] = w
            p_l[i] = p
            tau_l[i] = tau
            pwt_l[i] = pwt
            ptt_l[i] = ptt
        self.va = va
        self.t = t_s
        if rejected:
            self.reject_run += 1
            self.n_rejected += 1
            if self.reject_run >= self.reset_count:
                self.w = None
                return self.step(t_s, va, omega, max_dt_s, va_var)
        else:
            self.reject_run = 0
        return True
