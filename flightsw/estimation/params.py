"""Tuning of the power estimator: noise levels, gates, timeouts (SI units)."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class EstimatorParams:
    """Parameters of :class:`flightsw.estimation.PowerEstimator`.

    Process noise (random-walk power spectral densities; the variance of a
    state grows by ``q * dt`` while no data arrives):
        q_ipv_a2_s: PV current I_PV [A^2/s]; sized for cloud edges.
        q_load_a2_s: bus load current I_L [A^2/s]; sized for gusts / manoeuvres.
        q_bias_a2_s: battery current sensor bias b [A^2/s] (slow drift).
        q_scale_1_s: motor-model scale s [1/s] (slow drift, temperature).
        q_offset_a2_s: additive load offset a of the motor model [A^2/s]
            (avionics and other loads the model does not see).

    Prior (the state at start and after :meth:`reset`):
        prior_ipv_a: I_PV prior mean [A]; None = vehicle PV model
            ``vehicle.solar_power_w / bus voltage``.
        prior_ipv_std_frac_isc: I_PV prior one-sigma as a fraction of the
            array short-circuit current (wide on purpose).
        prior_load_a: load current prior mean [A]; None = the first sample's
            motor-model load (avionics only until one arrives).
        prior_load_std_a: load current prior one-sigma [A].
        prior_bias_std_a: battery current sensor bias prior one-sigma [A].
        prior_scale_std: motor-model scale prior one-sigma floor [-] (mean 1);
            the prior is the wider of this and the vehicle's ``[uncertainty]``
            propagated through the motor model.
        tolerance_prior_weight: weight [0, 1] of the vehicle's ``[uncertainty]``
            propagated through the motor model (``model_scale_tolerance``) in the
            scale prior and the model's white error: 0 = ``prior_scale_std`` and
            ``motor_model_rel_std`` only (the default for now), 1 = the full
            tolerance (honest where I_PV is unobservable, less accurate where the
            model is exact).
        prior_backemf_std: back-EMF gain k prior one-sigma floor [-] (mean 0); the
            prior is the wider of this and the vehicle's K_e tolerance (uniform,
            weighted by ``tolerance_prior_weight``): k ~ -dK_e / K_e.
        prior_offset_std_w: additive load offset prior one-sigma floor [W]
            (mean 0), combined with the vehicle's avionics-power tolerance.

    Measurement noise (one-sigma):
        battery_current_std_a [A], battery_voltage_std_v [V],
        pv_current_std_a [A], esc_current_std_a [A] (per ESC),
        rotor_speed_std_rad_s [rad/s] (per rotor), duty_std [-] (per motor;
        default: 1 us of PWM on a reversible 1000-2000 us ESC, 0.002 / sqrt(12)),
        avionics_power_std_w [W] (the avionics load the motors do not see),
        motor_model_rel_std [-] (white per-sample error of the Eq. 12-15
        load model, relative), model_match_gain [-] (weight of each new
        squared model-row innovation in the running mean that floors the
        model row's variance while the load is measured; 0.05 ~ 20 samples), irradiance_rel_std [-] (irradiance
        pseudo-measurement).

    Rotor-speed filter (:class:`flightsw.estimation.motor_load.RotorSpeedFilter`,
    used when duty and rotor speed are both reported):
        rotor_accel_psd_rad2_s3: white unmodelled rotor acceleration, the
            speed variance grows by this times dt [rad^2/s^3].
        rotor_drive_error_std: prior one-sigma of each rotor's relative drive-torque
            error (the plant's K_t, R_a, b_p, c against the file's) [-].
        rotor_drive_error_psd_1_s: its random walk [1/s] (it moves with the
            operating point).
        duty_path_frac: the armature voltage between two samples departs
            from the straight line joining them by this fraction of its
            change [-] (sets the process noise while the commands move).

    Robustness:
        gate_chi2: chi-square gate on each scalar normalized innovation
            y^2/S (1 degree of freedom; 10.83 = p 0.001).
        gate_reset_count: after this many consecutive rejections of one
            input the estimator accepts it again with the state variance
            inflated by the innovation (a real step, not an outlier).
        stale_timeout_s: battery, motor and ESC inputs older than this [s]
            count as dropped.
        pv_stale_timeout_s: same for the PV / MPPT current sensor [s].
        stuck_window_s, stuck_min_samples: an input repeating bit-identical
            values for at least this long [s] and this many samples is stuck.
        max_dt_s: longer gaps are predicted in one step but flagged [s].
        bounds_k_sigma: OUQ bounds are mean +- k sigma intersected with the
            physical limits.
        pv_power_margin: the PV bus power never exceeds this multiple of the
            vehicle's nominal P_g = eta G A_PV (sets the I_PV ceiling behind an
            MPPT: max(I_SC, margin P_g / V_bus)).
        pnon_max: P_non is capped here when P_g is ~0 (never inf or NaN).
        voltage_drift_v2_s: bus voltage variance growth while the voltage
            is not measured [V^2/s].
        max_current_a, max_voltage_v: plausibility limits; larger magnitudes
            are counted as bad data.

    Convergence (``Estimate.converged``; the retune policy acts only on a
    converged estimate).  All of these must hold, and an estimate built from
    the prior only (no battery current, PV current or irradiance seen yet) is
    never converged:
        converge_ipv_std_frac_isc: I_PV one-sigma below this fraction of the
            array short-circuit current I_SC [-] (the same threshold names an
            estimate "I_PV uncertain").
        converge_min_updates: at least this many accepted measurement updates
            that inform I_PV (battery current, PV current or irradiance rows
            that passed the gate) [-].
        converge_min_time_s: at least this much vehicle time since the first
            timestamped sample [s], summed over sample intervals each counted
            as at most ``stale_timeout_s`` (a clock jump, e.g. from local time
            to the vehicle's boot time, counts as one timeout, not as its size).
    """

    q_ipv_a2_s: float = 0.05
    q_load_a2_s: float = 2.0
    q_bias_a2_s: float = 1.0e-6
    q_scale_1_s: float = 1.0e-6
    q_offset_a2_s: float = 1.0e-4
    prior_ipv_a: float | None = None
    prior_ipv_std_frac_isc: float = 0.5
    prior_load_a: float | None = None
    prior_load_std_a: float = 10.0
    prior_bias_std_a: float = 0.05
    prior_scale_std: float = 0.05
    prior_offset_std_w: float = 1.0
    prior_backemf_std: float = 0.02
    tolerance_prior_weight: float = 0.0
    battery_current_std_a: float = 0.1
    battery_voltage_std_v: float = 0.05
    pv_current_std_a: float = 0.05
    esc_current_std_a: float = 0.2
    rotor_speed_std_rad_s: float = 5.0
    duty_std: float = 0.0005
    avionics_power_std_w: float = 0.5
    motor_model_rel_std: float = 0.02
    model_match_gain: float = 0.05
    irradiance_rel_std: float = 0.15
    rotor_accel_psd_rad2_s3: float = 1.0
    rotor_drive_error_std: float = 0.1
    rotor_drive_error_psd_1_s: float = 1.0e-5
    duty_path_frac: float = 0.2
    gate_chi2: float = 10.83
    gate_reset_count: int = 5
    stale_timeout_s: float = 2.0
    pv_stale_timeout_s: float = 5.0
    stuck_window_s: float = 3.0
    stuck_min_samples: int = 10
    max_dt_s: float = 60.0
    bounds_k_sigma: float = 3.0
    pv_power_margin: float = 1.2
    pnon_max: float = 1000.0
    voltage_drift_v2_s: float = 0.01
    max_current_a: float = 1000.0
    max_voltage_v: float = 1000.0
    converge_ipv_std_frac_isc: float = 0.1
    converge_min_updates: int = 10
    converge_min_time_s: float = 5.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                if f.name in ("prior_ipv_a", "prior_load_a"):
                    continue
                raise ValueError(f"EstimatorParams.{f.name}: must not be None")
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"EstimatorParams.{f.name}: expected a number, got {v!r}")
            if math.isnan(v):
                raise ValueError(f"EstimatorParams.{f.name}: must not be NaN")
            if math.isinf(v):  # a timeout or gate of inf would switch its check off for good
                raise ValueError(f"EstimatorParams.{f.name}: must be finite, got {v!r}")
            if f.name in ("prior_ipv_a", "prior_load_a"):
                if v < 0:
                    raise ValueError(f"EstimatorParams.{f.name}: must be >= 0, got {v!r}")
            elif f.name.startswith("q_") or f.name == "tolerance_prior_weight":
                if v < 0:
                    raise ValueError(f"EstimatorParams.{f.name}: must be >= 0, got {v!r}")
            elif v <= 0:
                raise ValueError(f"EstimatorParams.{f.name}: must be > 0, got {v!r}")
            hi = _UPPER.get(f.name, DEFAULT_UPPER)
            if v > hi:
                raise ValueError(f"EstimatorParams.{f.name}: must be <= {hi:g}, got {v!r}")
        if int(self.gate_reset_count) != self.gate_reset_count:
            raise ValueError("EstimatorParams.gate_reset_count: must be an integer")
        if int(self.stuck_min_samples) != self.stuck_min_samples or self.stuck_min_samples < 2:
            raise ValueError("EstimatorParams.stuck_min_samples: must be an integer >= 2")
        if int(self.converge_min_updates) != self.converge_min_updates:
            raise ValueError("EstimatorParams.converge_min_updates: must be an integer")


#: Upper limit of every EstimatorParams value unless listed in _UPPER (noise, priors, limits in SI units).
DEFAULT_UPPER = 1e6
#: Tighter upper limits: timeouts and windows [s], gates, fractions and multiples [-].
_UPPER = {
    "stale_timeout_s": 3600.0, "pv_stale_timeout_s": 3600.0, "stuck_window_s": 86400.0, "max_dt_s": 3600.0,
    "gate_chi2": 1e6, "gate_reset_count": 1e6, "stuck_min_samples": 1e6, "bounds_k_sigma": 100.0,
    "pv_power_margin": 100.0, "prior_ipv_std_frac_isc": 100.0, "prior_scale_std": 10.0, "prior_backemf_std": 10.0, "duty_std": 1.0,
    "motor_model_rel_std": 10.0, "model_match_gain": 1.0, "tolerance_prior_weight": 1.0, "irradiance_rel_std": 10.0, "duty_path_frac": 10.0, "pnon_max": 1e9,
}
