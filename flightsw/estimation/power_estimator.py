"""Power-balance estimator: I_PV, P_g, P_c and P_non from telemetry (Section IV).

State (linear Kalman filter; the measurement update is :func:`kalman_update`, plain floats)::

    x = [ I_PV   PV current into the bus                         [A]
          I_L    bus load current (motors + avionics)            [A]
          b      battery-current sensor bias                     [A]
          s      motor-model scale error (Eq. 12-15 is s-times off) [-]
          a      additive load offset the model does not see (avionics
                 power error, other loads) [A]
          k      back-EMF gain: the part of the plant's load proportional to the
                 motors' back-EMF current B (Eq. 12) the model does not see [-] ]

Measured beats modelled (issue 12): the motor-model row is I_L = I_av + a + s I_m + k B;
s, a and k are estimated while I_L is measured (ESC currents, or the battery current
with I_PV known: PV sensor, or a vehicle without PV), otherwise held as consider
states with priors from the vehicle's ``[uncertainty]`` (``model_scale_tolerance``,
weighted by ``tolerance_prior_weight``).  While the load is measured, the model
row's variance is floored by the running mean of its squared innovation
(covariance matching), so a model that is off lets the measurements pin P_c.

Why k (issue 12).  Per motor the PWM form of Eq. (12) + (15) gives the bus current
f (d V)(d V - K_e w) / (R_a V): a stall current f (d V)^2 / (R_a V) less a back-EMF current
f d K_e w / R_a, both far larger than their difference near the back-EMF balance (the
sphere's lightly loaded rotors: a back-EMF current of 20-220 A for I_m of 0-15 A).  A
plant whose K_e, R_a, eta_esc differ from the file draws s1 I_m + s1 (1 - K_e'/K_e) B
with s1 = R_a eta / (R_a' eta'), exactly on the electrical route: one scale on I_m learned
at some duties does not carry to others (bench plant 7, pv-sensor-stuck, no ESC current:
learned at low load before the sensor sticks, 10 A off in a climb, I_PV 8.9 % of I_SC),
the pair (s, k) does (0.69 %; tests/test_estimation_real.py).  B is
:attr:`MotorLoadModel.last_backemf_a` (the electrical route's share of the combined
estimate); k has the same observability as s.
A measured row outside the gate is a glitch only if no other evidence vouches for
it (see ``_gate``).  A vehicle without PV has I_PV = 0 with zero variance, P_g = 0,
and ignores PV readings (counted as ``pv_ignored_no_pv``).

Process model: every state is a random walk, x_k = x_{k-1} + w,
``Q = diag(q) dt`` with the sample's own dt, plus the input-driven load
step B u = s (I_m,k - I_m,k-1) (irregular sampling is exact
for a random walk).  The scale and offset random walks are switched on only
while they are observable (below); otherwise they are held, so their prior
uncertainty stays in the covariance instead of drifting.  The bias is always
held (below).

The predict (F = I, so P + Q dt on the diagonal) is done in plain floats;
the update fuses all accepted rows at once (:func:`kalman_update`: R is
diagonal, so the scalar updates one after the other are the batch update;
the same result as filterpy's ``KalmanFilter.update`` to rounding, tested).
x and P are plain Python lists (P flat, row-major): at 6 x 6, numpy calls
cost more than the arithmetic.

Measurements (each a row of H; all fused in one update):

* Bus balance, Eq. (16) with alpha = 1 (I_b = alpha I_a - I_PV, MAVLink
  sign: positive = discharging), the battery current sensor reads
  ``z_b = I_L - I_PV + b``.
* Motor model, Eq. (8)-(15) (see :mod:`flightsw.estimation.motor_load`):
  the motor bus current I_m computed from duty, rotor speed and bus voltage
  is a pseudo-measurement of the load.  When duty and rotor speed are both
  reported and the rotor is slow enough to remember its speed between
  samples, the speeds are first filtered through the rotor dynamics of
  Eq. (8) + (12) driven by the commanded armature voltage
  (:class:`~flightsw.estimation.motor_load.RotorSpeedFilter`, process noise
  scaled by the change of the command), and I_m follows from Eq. (12) + (15)
  at the filtered speed: exact through rotor transients, where the old
  differenced-acceleration torque route lagged.  The pseudo-measurement is
  ``I_av = I_L - s I_m`` with I_av the avionics current (vehicle.avionics_power_w / V); H = [0, 1, 0, -I_m] is
  linear in the state because I_m is an input.  Its variance propagates the
  duty / rotor-speed / voltage noise through the model.
* ESC current telemetry when reported: ``sum_i I_esc,i + I_av = I_L``.
* PV / MPPT current sensor when reported: ``z_pv = I_PV``.
* Pyranometer when reported: ``eta G A_PV / V = I_PV`` (the vehicle's PV
  model of Section VI, P_g = eta G A_PV), with a wide relative variance.

Prior on I_PV: the vehicle PV model, ``vehicle.solar_power_w / V``, with a
one-sigma of ``prior_ipv_std_frac_isc * I_SC`` (wide).  Prior on I_L (unless
``prior_load_a`` is given): centred on the first sample's motor-model load,
one-sigma ``prior_load_std_a``; a flying vehicle's load is not first gated
against a hover-avionics guess.  On that first sample the rotor acceleration
is unknown (no previous speed), so the J dw/dt term of Eq. (8) gets the
variance Eq. (12) implies instead of zero (see ``MotorLoadModel.current_a``):
without a PV sensor or ESC current, a confident wrong load there was never
corrected (the bus balance then puts the error into I_PV).

Observability.  I_L is observable from the motor model (and ESC current).
Without a PV sensor I_PV is observable only through the bus balance, where
it appears as ``b - I_PV``.  The sensor bias b is never observable apart
from the load (battery - PV = I_L + b; battery - PV - ESC = b + a): it is
always held at its prior, a consider state (its one-sigma stays in I_L's or
I_PV's variance: an honest floor); learned, it let a wrong motor model move a
measured load.  The scale s is observable when an independent reference of I_L
exists (ESC current, or PV sensor + battery current); then its random walk
runs.  Without one it is weakly observable from load variation alone and is
held, although the filter still learns it where the data really inform it.

Outputs (Section V): P_g = V I_PV, P_c = V I_L (Eq. 7: the sum of the motor
powers plus avionics), P_non = P_c / P_g = I_L / I_PV, with first-order
(delta-method) standard deviations using the bus-voltage variance, and OUQ
bounds = mean +- k sigma intersected with the physical limits
0 <= I_PV <= I_PV,max, 0 <= P_g <= I_PV,max V, |P_c| <= stall power (P_c < 0:
regeneration, alpha = -1 of Eq. 16).

Robustness: non-finite / implausible inputs are dropped and counted; a
sample with a duplicate or older timestamp is dropped and counted (the last
estimate is returned); each scalar innovation is gated by chi-square on
y^2 / S; an input repeating bit-identical values is declared stuck; an input
silent beyond its timeout is stale.  While data is missing the random walks
keep growing the covariance (capped at the physical range).  The estimate
is never NaN: a non-finite filter result is rolled back and counted.  A
missing motor input degrades the estimate only when nothing else measures
the load (ESC current, or the PV sensor with the battery current).

Convergence (``Estimate.converged``, the criterion in
:class:`~flightsw.estimation.params.EstimatorParams` ``converge_*``): I_PV
informed by a measurement (never from the prior only), its one-sigma below a
fraction of I_SC, a minimum of accepted I_PV-informing updates, and a minimum
of vehicle time whose intervals count at most ``stale_timeout_s`` each (a
clock jump is not convergence time).  A dropped sample (duplicate, old or
invalid time) repeats the last estimate, flagged degraded.
"""
from __future__ import annotations

import math

import numpy as np

from flightsw.estimation.channels import ABSENT, BAD, OK, STUCK, Channel, finite_scalar, finite_tuple
from flightsw.estimation.motor_load import MotorLoadModel, RotorSpeedFilter
from flightsw.estimation.params import EstimatorParams
from flightsw.records import Estimate, Sample
from flightsw.vehicle import Vehicle

STATE_NAMES = ("ipv_a", "load_a", "ibat_bias_a", "motor_scale", "load_offset_a", "backemf_gain")
IPV, LOAD, BIAS, SCALE, OFFSET, KEMF = 0, 1, 2, 3, 4, 5
NX = 6
# Measurement rows (H) and their nonzero columns, built once.  P is flat row-major NX x NX:
# P[i][j] = Pl[6 i + j] (the hot paths index it with literals).
_H_BAT, _NZ_BAT = (-1.0, 1.0, 1.0, 0.0, 0.0, 0.0), (IPV, LOAD, BIAS)
_H_ESC, _NZ_ESC = (0.0, 1.0, 0.0, 0.0, -1.0, 0.0), (LOAD, OFFSET)
_H_IPV, _NZ_IPV = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0), (IPV,)
_NZ_MOTOR = (LOAD, SCALE, OFFSET, KEMF)
#: row bits of measured channels (battery 1, ESC 4, PV 8, irradiance 16); the motor model is 2
_MEASURED_BITS = 29
_STATUS_WORD = {BAD: "bad", STUCK: "stuck"}

class PowerEstimator:
    """Kalman filter turning each :class:`Sample` into an :class:`Estimate`.

    ``update(sample)`` never raises on bad data and never returns NaN.
    Counters of dropped and rejected data are in :attr:`stats`; the last
    normalized innovation squared and its degrees of freedom in
    :attr:`last_nis` / :attr:`last_nis_dof` (for consistency scoring).
    """

    def __init__(self, vehicle: Vehicle, params: EstimatorParams | None = None) -> None:
        if not isinstance(vehicle, Vehicle):
            raise TypeError(f"PowerEstimator: vehicle must be a flightsw.vehicle.Vehicle, got {type(vehicle).__name__}")
        if params is not None and not isinstance(params, EstimatorParams):
            raise TypeError(f"PowerEstimator: params must be EstimatorParams, got {type(params).__name__}")
        self.vehicle = vehicle
        self.params = p = params if params is not None else EstimatorParams()
        self._n = vehicle.rotors.count
        self._motor = MotorLoadModel(vehicle.motor, self._n)
        self._rotor = RotorSpeedFilter(self._motor, omega_std=p.rotor_speed_std_rad_s,
                                       accel_psd=p.rotor_accel_psd_rad2_s3, path_frac=p.duty_path_frac,
                                       gate_chi2=p.gate_chi2, reset_count=int(p.gate_reset_count),
                                       bias_std=p.rotor_drive_error_std,
                                       bias_psd=p.rotor_drive_error_psd_1_s)
        self._has_pv = vehicle.has_pv
        self._isc = vehicle.pv_isc_array_a
        self._ip_floor = max(1.0e-6 * self._isc, 1.0e-9)  # P_non denominator floor [A]
        bat = vehicle.battery
        self._v_nom = vehicle.battery_nominal_v
        self._v_span = bat.cells_series * (bat.cell_voltage_full_v - bat.cell_voltage_empty_v)
        self._v_hi = bat.cells_series * bat.cell_voltage_full_v * 1.05
        # Physical ceiling of the PV current into the bus: the array's I_SC for a
        # direct connection; behind an MPPT stepping down to V_bus < V_mp the bus
        # current can exceed I_SC, up to (max PV bus power) / V_bus.
        self._pv_pmax_w = p.pv_power_margin * vehicle.solar_power_w
        self._ipv_max = max(self._isc, self._pv_pmax_w / max(self._v_nom - 0.5 * self._v_span, 1.0))
        m = vehicle.motor
        self._load_max = self._n * self._v_hi / m.resistance_ohm + vehicle.avionics_power_w / max(
            self._v_nom - self._v_span, 1.0)
        self._w_lim = 2.0 * m.max_speed_rad_s
        # Model tolerances (vehicle [uncertainty]) -> priors of the model scale s and offset a.
        self.model_scale_std, self.model_spread_rel = model_scale_tolerance(vehicle, self._motor)
        # Full tolerance without PV (I_PV = 0 is known, so s and a are observable
        # from the battery current and a wide prior costs nothing); with PV, weighted.
        w_tol = p.tolerance_prior_weight if self._has_pv else 1.0
        self._scale_std0 = max(p.prior_scale_std, w_tol * self.model_scale_std)
        u = vehicle.uncertainty
        self._offset_std0_w = math.hypot(p.prior_offset_std_w, u.avionics_power_w * vehicle.avionics_power_w / _SQRT3)
        self._scale0, self._offset0_w = 1.0, 0.0
        # back-EMF gain k: a back-EMF constant error (k ~ -dK_e / K_e, see "Why k").  Until the
        # load is first measured (k observable) it stays out of the filter's P (variance 0): its
        # uncertainty is the K_e row of the systematic error (_systematic_var), as the scale's
        # beyond its floor is; in P it weakened the model row on every sample (same-model
        # quadrotor: I_PV 0.96 A RMSE against 0.09 A).  When learning starts its variance opens
        # to the K_e tolerance (uniform), floored by prior_backemf_std.
        self._kemf0 = 0.0
        self._kemf_std0 = max(p.prior_backemf_std, u.ke_v_s_rad / _SQRT3)
        self._kemf_std_tol = self._kemf_std0  # the K_e tolerance's k (a calibrated file keeps it)
        self._kemf_in_p0 = False  # k's variance is in P from the start (a calibrated file)
        self._scale_kemf_corr0 = 0.0
        # a vehicle file calibrated from real logs (``flightsw calibrate``): the learned
        # scale and offset, their one-sigmas and the model residual seen then
        self._calibrated = u.calibrated
        if u.calibrated:
            self._scale0, self._scale_std0 = u.motor_current_scale, u.motor_current_scale_std
            self._offset0_w, self._offset_std0_w = u.load_offset_w, max(u.load_offset_std_w, 1e-3)
            if u.backemf_gain_std > 0.0:
                self._kemf0, self._kemf_std0 = u.backemf_gain, u.backemf_gain_std
                self._scale_kemf_corr0 = u.scale_backemf_correlation
                self._kemf_in_p0 = True
        # Unobservable-subspace error (see "Observability"): the model error a plant
        # within the declared tolerances has, per parameter over |duty|, and what of it a
        # learned (s, a, k) leaves (used once k is in P)
        self._err_tab, self._err_tab_learned = model_error_tables(vehicle, self._motor)
        self._du_rel2 = self.model_scale_std ** 2 + self.model_spread_rel ** 2  # [-]
        # the part of a load step's error no learned constant scale absorbs (the spread
        # of the tolerance-driven error over operating points): kept after learning
        self._du_rel2_learned = self.model_spread_rel ** 2  # [-]
        self._du_rel2_step = self._du_rel2
        self._av_tol_w2 = (u.avionics_power_w * vehicle.avionics_power_w) ** 2 / 3.0
        # physical range of the scale: the prior's, or the declared tolerances' where wider
        s_span = 4.0 * max(self._scale_std0, self.model_scale_std)
        self._scale_lo = max(0.05, self._scale0 - s_span)
        self._scale_hi = self._scale0 + s_span
        k_span = 4.0 * max(self._kemf_std0, u.ke_v_s_rad / _SQRT3, 0.01)
        self._kemf_lo, self._kemf_hi = self._kemf0 - k_span, self._kemf0 + k_span
        # white model-form error: the configured floor and the spread of the
        # tolerance-driven error over operating points (not a constant scale)
        self._model_rel = math.hypot(p.motor_model_rel_std, w_tol * self.model_spread_rel)
        q_ipv = p.q_ipv_a2_s if self._has_pv else 0.0
        # process noise by observability: (bias b, scale s, offset a) estimated or held
        self._q_sets = {(eb, es, ea): [q_ipv, p.q_load_a2_s, p.q_bias_a2_s if eb else 0.0,
                                       p.q_scale_1_s if es else 0.0, p.q_offset_a2_s if ea else 0.0,
                                       p.q_scale_1_s if es else 0.0]
                        for eb in (False, True) for es in (False, True) for ea in (False, True)}
        # states held as consider states, by (bias, scale, offset) observability
        self._held = {(eb, es, ea): tuple(i for i, on in ((BIAS, eb), (SCALE, es), (OFFSET, ea), (KEMF, es))
                                          if not on)
                      for eb in (False, True) for es in (False, True) for ea in (False, True)}
        self._var_cap = np.array([self._ipv_max**2, self._load_max**2, 1.0e4,
                                  (self._scale_hi - self._scale_lo) ** 2, self._load_max**2,
                                  (self._kemf_hi - self._kemf_lo) ** 2])
        self._var_cap_l = self._var_cap.tolist()
        self._r_bat = p.battery_current_std_a**2
        self._r_v = p.battery_voltage_std_v**2
        self._v_var_max = (0.5 * self._v_span) ** 2 + self._r_v  # voltage unknown: half the span
        self._rotor_on = self._rotor.enabled
        self._h_cache: dict[int, tuple[str, ...]] = {}  # row-set key -> inputs used
        self._r_pv = p.pv_current_std_a**2
        self._r_esc = self._n * p.esc_current_std_a**2
        self._duty_var = p.duty_std**2
        self._avionics_w = vehicle.avionics_power_w
        self._eta_area = vehicle.pv.efficiency * vehicle.pv.area_m2
        st, sw, sm = p.stale_timeout_s, p.stuck_window_s, int(p.stuck_min_samples)
        self._ch = {
            "battery_current_a": Channel("battery_current_a", st, sw, sm),
            "battery_voltage_v": Channel("battery_voltage_v", st, sw, sm),
            "pv_current_a": Channel("pv_current_a", p.pv_stale_timeout_s, sw, sm),
            "motor_duty": Channel("motor_duty", st, sw, sm),
            "rotor_speed_rad_s": Channel("rotor_speed_rad_s", st, sw, sm),
            "esc_current_a": Channel("esc_current_a", st, sw, sm),
            "irradiance_w_m2": Channel("irradiance_w_m2", p.pv_stale_timeout_s, sw, sm),
        }
        self._c_pv = self._ch["pv_current_a"]
        self._c_esc = self._ch["esc_current_a"]
        self._c_v = self._ch["battery_voltage_v"]
        self._c_duty = self._ch["motor_duty"]
        self._c_omega = self._ch["rotor_speed_rad_s"]
        self._c_bat = self._ch["battery_current_a"]
        self._c_g = self._ch["irradiance_w_m2"]
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything: back to the prior, counters zeroed."""
        # State and covariance as Python lists (6x6 numpy ops cost more than the maths).
        self._x: list[float] | None = None
        self._P: list[float] | None = None  # flat, row-major 6x6
        self._t: float | None = None
        self._v = self._v_nom
        self._v_var = (0.5 * self._v_span) ** 2
        self._v_t = -math.inf
        self._omega_prev: tuple[float, ...] | None = None
        self._i_m_prev: float | None = None
        self._b_emf_prev = 0.0  # back-EMF current B of the last motor-model row [A]
        self._omega_prev_t = -math.inf
        self._rotor.reset()
        self._last_acc: dict[str, tuple] = {}  # channel -> (t, z, I_m) of its last accepted row
        self._last_seen: dict[str, tuple] = {}  # channel -> (t, z, I_m) of its last gated row, accepted or not
        self._model_y2 = 0.0  # mean squared model-row innovation while the load is measured [A^2]
        # vehicle time the load was measured (scale and offset learned) [s]; a calibrated
        # vehicle file starts learned, with its residual as the model's error
        self._learned_s = self.params.converge_min_time_s if self._calibrated else 0.0
        self._measured_s = 0.0  # ... in this flight only [s]
        if self._calibrated:
            self._model_y2 = self.vehicle.uncertainty.model_residual_a ** 2
        self._sys_var = 0.0  # systematic load-error variance in the reported covariance [A^2]
        self._sys_battery = False  # ... added along I_L + I_PV (battery measured), else along I_L
        self._learn_rows = 0  # motor-model rows fused while the load was measured (calibration evidence)
        # sums of B and B^2 over those rows [A, A^2]: the back-EMF currents learned at (a
        # calibrated file carries their mean and spread as one pseudo-row each side of the mean)
        self._b_learn1 = self._b_learn2 = 0.0
        self._b_rows = 0
        if self._calibrated:
            u = self.vehicle.uncertainty
            m, sd = u.backemf_learned_mean_a, u.backemf_learned_std_a
            if m != 0.0 or sd > 0.0:
                self._b_rows = 2
                self._b_learn1 = 2.0 * m
                self._b_learn2 = (m - sd) ** 2 + (m + sd) ** 2
        self._last: Estimate | None = None
        self._nis = 0.0
        self._model_consider = False  # the motor-model row is a consider update this sample (_gate)
        self.last_nis_dof = 0
        self._counts = {"samples": 0, "duplicate": 0, "out_of_order": 0, "bad_time": 0,
                        "numeric_reset": 0, "gap": 0, "model_disagrees": 0, "measured_agree": 0,
                        "pv_ignored_no_pv": 0}
        # convergence bookkeeping (EstimatorParams.converge_*)
        self._ipv_updates = 0
        self._informed_time_s = 0.0
        for ch in self._ch.values():
            ch.reset()

    def _init_state(self, v_bus: float) -> None:
        p = self.params
        ipv0 = p.prior_ipv_a if p.prior_ipv_a is not None else self.vehicle.solar_power_w / v_bus
        ipv0 = min(max(ipv0, 0.0), self._ipv_max) if self._has_pv else 0.0  # no PV: I_PV = 0 exactly
        load0 = p.prior_load_a if p.prior_load_a is not None else self.vehicle.avionics_power_w / v_bus
        self._x = [ipv0, load0, 0.0, self._scale0, self._offset0_w / v_bus, self._kemf0]
        # Without a user prior the load mean is a placeholder (avionics only):
        # the first motor-model value re-centres it (see update).
        self._load_from_model = p.prior_load_a is None
        P = np.diag([(p.prior_ipv_std_frac_isc * self._isc) ** 2, p.prior_load_std_a**2,
                     p.prior_bias_std_a**2, self._scale_std0**2,
                     (self._offset_std0_w / v_bus) ** 2, self._kemf_std0**2 if self._kemf_in_p0 else 0.0])
        self._kemf_open = self._kemf_in_p0
        # a calibrated file's (s, k) correlation: B and I_m move together
        P[SCALE, KEMF] = P[KEMF, SCALE] = self._scale_kemf_corr0 * self._scale_std0 * self._kemf_std0
        self._P = P.ravel().tolist()

    @property
    def last_nis(self) -> float:
        """Normalized innovation squared y' S^-1 y of the last update's fused rows (0 if none) [-].

        From :func:`kalman_update` (the sum of its scalar updates' y_k^2 / S_k); the
        motor-model row fused as a consider update (below) has the same y and S.
        """
        return self._nis

    def learned(self) -> dict[str, float]:
        """What the filter learned of the motor model (for ``flightsw calibrate``).

        ``motor_current_scale`` s, ``load_offset_a`` a and ``backemf_gain`` k of
        I_L = I_av + a + s I_m + k B with their one-sigmas, ``scale_backemf_correlation``, ``model_residual_a`` (RMS motor-model innovation
        while the load was measured), ``learned_s`` (vehicle time the load was
        measured) and ``learning_rows`` (motor-model rows fused then: with few,
        s and a are still their prior).
        """
        x, P = self._x, self._P
        if x is None or P is None:
            self._init_state(self._v)
            x, P = self._x, self._P
        b_mean, b_sd = self._b_learned()
        sd_s = math.sqrt(max(P[NX * SCALE + SCALE], 0.0))
        sd_k = math.sqrt(max(P[NX * KEMF + KEMF], 0.0))
        corr = P[NX * SCALE + KEMF] / (sd_s * sd_k) if sd_s > 0.0 and sd_k > 0.0 else 0.0
        return {"motor_current_scale": x[SCALE], "motor_current_scale_std": sd_s,
                "load_offset_a": x[OFFSET], "load_offset_std_a": math.sqrt(max(P[NX * OFFSET + OFFSET], 0.0)),
                "backemf_gain": x[KEMF], "backemf_gain_std": sd_k,
                "scale_backemf_correlation": max(-1.0, min(1.0, corr)),
                "model_residual_a": math.sqrt(self._model_y2), "learned_s": self._learned_s,
                "learning_rows": self._learn_rows, "backemf_learned_mean_a": b_mean,
                "backemf_learned_std_a": b_sd}

    def _b_learned(self) -> tuple[float, float]:
        """(mean, standard deviation) of the back-EMF current B over the rows learned from [A] ((0, 0): none)."""
        n = self._b_rows
        if not n:
            return 0.0, 0.0
        m = self._b_learn1 / n
        var = self._b_learn2 / n - m * m
        return m, math.sqrt(var) if var > 0.0 else 0.0

    def learned_load_std_a(self) -> float:
        """One-sigma of the motor-model load I_av + a + s I_m + k B the learned (s, a, k) leave at the
        last motor-model operating point [A] (their covariance, cross terms included; 0 before a sample)."""
        P = self._P
        if P is None or self._i_m_prev is None:
            return 0.0
        h = {SCALE: self._i_m_prev, OFFSET: 1.0, KEMF: self._b_emf_prev}
        var = sum(hi * hj * P[NX * i + j] for i, hi in h.items() for j, hj in h.items())
        return math.sqrt(var) if var > 0.0 else 0.0

    @property
    def stats(self) -> dict[str, int]:
        """Counters: samples, duplicate, out_of_order, bad_time, numeric_reset, gap,
        and per input ``<name>.bad`` / ``.stuck`` / ``.rejected``."""
        out = dict(self._counts)
        for name, ch in self._ch.items():
            out[f"{name}.bad"] = ch.n_bad
            out[f"{name}.stuck"] = ch.n_stuck
            out[f"{name}.rejected"] = ch.n_rejected
        return out

    # ----------------------------------------------------------------- update
    def update(self, sample: Sample) -> Estimate:
        """Fuse one sample; return the estimate at ``sample.t_s``."""
        t = getattr(sample, "t_s", None)
        if not (type(t) is float and -1.0e12 <= t <= 1.0e12):  # fast path; NaN fails it
            t = finite_scalar(t, 1.0e12)
            if t is None:
                self._counts["bad_time"] += 1
                return self._stale_estimate("invalid timestamp dropped")
        t_prev = self._t
        if t_prev is not None:
            if t == t_prev:
                self._counts["duplicate"] += 1
                return self._stale_estimate("duplicate timestamp dropped")
            if t < t_prev:
                self._counts["out_of_order"] += 1
                return self._stale_estimate("out-of-order timestamp dropped")
            dt = t - t_prev
        else:
            dt = 0.0
        self._t = t
        self._counts["samples"] += 1
        p = self.params
        # vehicle time towards convergence: a clock jump counts as one timeout at most
        self._informed_time_s += dt if dt < p.stale_timeout_s else p.stale_timeout_s
        reasons: list[str] = []
        notes: list[str] | None = None  # said with the reasons, not a degradation
        used: list[str] = []

        # --- bus voltage (an input to every model, not a state)
        c_v = self._c_v
        v_in = getattr(sample, "battery_voltage_v", None)
        v_raw = v_in if type(v_in) is float and 0.5 < v_in <= p.max_voltage_v else finite_scalar(
            v_in, p.max_voltage_v)
        if v_raw is not None and v_raw <= 0.5:
            v_raw = None
            c_v.bad()
        st = c_v.observe(v_raw, t) if v_raw is not None else (ABSENT if v_in is None else c_v.bad())
        if st == OK:
            self._v = v_raw  # type: ignore[assignment]
            self._v_var = self._r_v
            self._v_t = t
            used.append("battery_voltage_v")
        else:
            self._v_var = min(self._v_var + p.voltage_drift_v2_s * dt, self._v_var_max)
            if st == STUCK:
                # Bit-identical (a SITL's or bench supply's constant, or a frozen sensor): the held value
                # stays the models' input with its variance growing to the pack's half span; the wider
                # P_c / P_g is the information lost, not a degradation (issue 14: ArduCopter SITL's 12.6 V).
                notes = ["battery_voltage_v stuck (held, variance growing)"]
            elif st != ABSENT:
                reasons.append(f"battery_voltage_v {_STATUS_WORD[st]}")
            elif c_v.stale(t) or not c_v.seen:
                reasons.append("battery_voltage_v stale" if c_v.seen else "no battery_voltage_v")
        v = self._v

        if self._x is None:
            self._init_state(v)
        xl = list(self._x)  # type: ignore[arg-type]
        Pl = list(self._P)  # type: ignore[arg-type]  # flat, row-major 6x6

        # --- predict (random walk, exact for any dt): P' = P + Q dt on the diagonal.
        c_pv = self._c_pv
        c_esc = self._c_esc
        c_bat = self._c_bat
        pv_fresh = (self._has_pv and c_pv.seen and not c_pv.stuck
                    and not t - c_pv.last_good_t > c_pv.stale_timeout_s)
        esc_fresh = c_esc.seen and not t - c_esc.last_good_t > c_esc.stale_timeout_s
        bat_fresh = c_bat.seen and not t - c_bat.last_good_t > c_bat.stale_timeout_s
        # I_L has a measured reference (module docstring, "Observability"): the
        # ESC currents, or the battery current with I_PV known (PV sensor, or no PV).
        load_measured = bat_fresh and (pv_fresh or not self._has_pv)
        # The battery-current bias b is never separable from the load: every measured
        # combination (battery - PV: I_L + b; battery - PV - ESC: b + a) carries it with
        # the load or the model's offset a.  Learned, it let a wrong motor model move a
        # measured load (mismatched plant: b drifted 0.9 A, 17 sigma of its prior), so it
        # is always a consider state: its prior one-sigma stays in I_L's (or I_PV's) variance.
        est_bias = False
        est_scale = load_measured or esc_fresh
        if est_scale and not self._kemf_open:
            # k becomes observable: its prior variance enters P (see __init__), uncorrelated
            for j in range(NX):
                Pl[6 * KEMF + j] = Pl[6 * j + KEMF] = 0.0
            Pl[35] = self._kemf_std0 * self._kemf_std0
            self._kemf_open = True
        est_offset = load_measured
        if load_measured or esc_fresh:
            self._learned_s += dt if dt < p.stale_timeout_s else p.stale_timeout_s
            self._measured_s += dt if dt < p.stale_timeout_s else p.stale_timeout_s
        learned = self._learned_s >= p.converge_min_time_s
        if dt > 0.0:
            if dt > p.max_dt_s:
                self._counts["gap"] += 1
                reasons.append(f"time gap {dt:.1f} s")
            q = self._q_sets[(est_bias, est_scale, est_offset)]
            Pl[0] += q[0] * dt
            Pl[7] += q[1] * dt
            Pl[14] += q[2] * dt
            Pl[21] += q[3] * dt
            Pl[28] += q[4] * dt
            Pl[35] += q[5] * dt
            cap = self._var_cap_l
            if (Pl[0] > cap[0] or Pl[7] > cap[1] or Pl[14] > cap[2] or Pl[21] > cap[3] or Pl[28] > cap[4]
                    or Pl[35] > cap[5]):
                Pl = _cap_variance(np.array(Pl).reshape(NX, NX), self._var_cap).ravel().tolist()

        # --- measurement rows: (name, z, h, r, nonzero indices of h, channel whose
        # gate this row counts, bit of the row in the row-set key)
        rows: list[tuple] = []
        i_av = self._avionics_w / v
        var_av = (p.avionics_power_std_w / v) ** 2 + (i_av / v) ** 2 * self._v_var

        ib = self._scalar(c_bat, sample, p.max_current_a, t, reasons)
        if ib is not None:
            rows.append(("battery_current_a", ib, _H_BAT, self._r_bat, _NZ_BAT, c_bat, 1))

        duty = self._tuple(self._c_duty, sample, -1.0 - 1e-6, 1.0 + 1e-6, t, reasons)
        omega = self._tuple(self._c_omega, sample, -self._w_lim, self._w_lim, t, reasons)
        if duty is not None:
            dmax = max(duty)
            dmin = min(duty)
            if dmax > 1.0 or dmin < -1.0:
                duty = tuple(min(max(d_, -1.0), 1.0) for d_ in duty)
                dmax, dmin = min(dmax, 1.0), max(dmin, -1.0)
        v_ok = st == OK or st == STUCK or c_v.seen and not t - c_v.last_good_t > c_v.stale_timeout_s
        mres = None
        rf = self._rotor
        rel = self._model_rel
        if duty is not None and v_ok and self._rotor_on:
            # Preferred route: rotor speeds filtered through the motor dynamics
            # (Eq. 8 + 12) driven by the commanded armature voltage, then Eq. (12)
            # + (15) at the filtered speed: exact through transients.
            va = [d_ * v for d_ in duty]
            dm2 = dmax * dmax if dmax > -dmin else dmin * dmin
            if rf.step(t, va, omega, p.stale_timeout_s, self._duty_var * v * v + self._v_var * dm2):
                mres = self._motor.electrical_current_a(va, rf.w, rf.p, v, self._v_var,  # type: ignore[arg-type]
                                                        p.duty_std, rel)
        elif rf.w is not None:
            rf.reset()
        if omega is not None:
            rate = None
            rate_std = 0.0
            if mres is None and self._omega_prev is not None and 0.0 < t - self._omega_prev_t <= p.stale_timeout_s:
                h = 1.0 / (t - self._omega_prev_t)
                rate = tuple((a - b) * h for a, b in zip(omega, self._omega_prev))
                rate_std = 1.4142135623730951 * p.rotor_speed_std_rad_s * h
            self._omega_prev = omega
            self._omega_prev_t = t
            if mres is None:
                # Fallback: rotor speed without a usable duty (torque route,
                # differenced acceleration), with the duty when there is one.
                mres = self._motor.current_a(duty if v_ok else None, omega, v, self._v_var,
                                             duty_std=p.duty_std, omega_std=p.rotor_speed_std_rad_s,
                                             rel_std=rel, omega_rate=rate,
                                             omega_rate_std=rate_std)
        elif mres is None and duty is not None and v_ok:
            # Fallback: duty without rotor speed (steady route).
            mres = self._motor.current_a(duty, None, v, self._v_var, duty_std=p.duty_std,
                                         omega_std=p.rotor_speed_std_rad_s, rel_std=rel)
        if mres is not None:
            i_m, var_m = mres
            b_emf = self._motor.last_backemf_a
            s_ = xl[SCALE]
            # Input-driven prediction of the load (B u term of the predict):
            # the load moves with the modelled motor current, so rotor transients
            # are predicted rather than gated away as outliers.
            if self._load_from_model:
                # First load information since the prior: start the load there
                # (prior variance kept) instead of gating a flying vehicle's
                # load against the hover-avionics placeholder for several samples.
                xl[LOAD] = i_av + xl[OFFSET] + s_ * i_m + xl[KEMF] * b_emf
                self._load_from_model = False
            elif self._i_m_prev is not None and dt > 0.0:
                du = i_m - self._i_m_prev
                da = b_emf - self._b_emf_prev
                xl[LOAD] += s_ * du + xl[KEMF] * da
                # x_L += s du + k dB is linear in the scale and back-EMF states:
                # F = I + e_L (du e_s + dB e_k)', P' = F P F' (their uncertainty moves
                # the load with it).  While s, k are held (consider) states only their
                # variance is added: a cross-covariance would let the update move I_L
                # "through s" and then put s back.
                if (du != 0.0 or da != 0.0) and est_scale:
                    for j in range(NX):
                        Pl[6 + j] += du * Pl[18 + j] + da * Pl[30 + j]
                    for i in range(NX):
                        Pl[6 * i + 1] += du * Pl[6 * i + 3] + da * Pl[6 * i + 5]
                elif du != 0.0 or da != 0.0:
                    Pl[7] += du * du * Pl[21] + 2.0 * du * da * Pl[23] + da * da * Pl[35]
                # a load step the model predicts is off by the model's relative error:
                # its white part, and, while the load has never been measured, the
                # vehicle's declared tolerances (a step is as wrong as the model)
                Pl[7] += (rel * du) ** 2 + var_m + (self._du_rel2_step if not learned else self._du_rel2_learned) * du * du
            self._i_m_prev = i_m
            self._b_emf_prev = b_emf
            rows.append(("motor_model", i_av, (0.0, 1.0, 0.0, -i_m, -1.0, -b_emf), s_ * s_ * var_m + var_av,
                         _NZ_MOTOR, self._c_duty, 2))
        else:
            self._i_m_prev = None

        esc = self._tuple(c_esc, sample, -p.max_current_a, p.max_current_a, t, reasons)
        if esc is not None:
            rows.append(("esc_current_a", sum(esc) + i_av, _H_ESC, self._r_esc + var_av, _NZ_ESC, c_esc, 4))

        ipv_m = self._scalar(c_pv, sample, p.max_current_a, t, reasons)
        if ipv_m is not None:
            if self._has_pv:
                rows.append(("pv_current_a", ipv_m, _H_IPV, self._r_pv, _NZ_IPV, c_pv, 8))
            else:
                self._counts["pv_ignored_no_pv"] += 1
                ipv_m = None

        if mres is None and self._n > 0 and self._counts["samples"] > 1 and not (
                esc is not None or (ib is not None and (ipv_m is not None or not self._has_pv))):
            # degraded only when nothing else measures the load: ESC current, or the
            # battery current with I_PV known (PV sensor, or no PV), carry it without the model
            reasons.append("no motor load input")

        c_g = self._c_g
        if self._has_pv and (getattr(sample, "irradiance_w_m2", None) is not None or c_g.seen):
            g = self._scalar(c_g, sample, 5000.0, t, reasons)
            if g is not None and g >= 0.0:
                i_g = self._eta_area * g / v
                rows.append(("irradiance_w_m2", i_g, _H_IPV,
                             (p.irradiance_rel_std * i_g) ** 2 + (0.02 * self._isc) ** 2, _NZ_IPV, c_g, 16))

        # --- gate each scalar innovation (plain floats: numpy is slower at 6x6),
        # then one update with the accepted rows.
        self._nis, self.last_nis_dof = 0.0, 0
        updated = False
        mask = 0
        if rows:
            acc, ys, mask, Pl = self._gate(rows, xl, Pl, reasons, self._held[(est_bias, est_scale, est_offset)])
            if acc:
                nacc = len(acc)
                # The inputs-used list from a template cached per row set: rows come
                # in a fixed order, so the accepted-row bits and which motor inputs
                # fed the model row identify it.
                mflags = (omega is not None) + 2 * (duty is not None and v_ok)
                key = 4 * mask + mflags
                names_used = self._h_cache.get(key)
                if names_used is None:  # at most 4 x 2^5 row sets exist
                    nu: list[str] = []
                    for r in acc:
                        if r[0] == "motor_model":
                            nu += ["rotor_speed_rad_s"] * (mflags & 1) + ["motor_duty"] * (mflags >> 1)
                        else:
                            nu.append(r[0])
                    names_used = self._h_cache[key] = tuple(nu)
                try:
                    if mask & 2 and self._model_consider and nacc > 1:
                        # Measured beats modelled: while measured rows carry the load (ESC
                        # current, or battery current with I_PV known), the motor-model row
                        # teaches only its own parameters (s, a): it is fused after the
                        # measured rows as a consider update of I_PV, I_L and b (their means
                        # and block put back), so a model off by a persistent bias (its error
                        # is not white: covariance matching cannot weigh it) does not pull a
                        # measured load.
                        meas = [r for r in acc if r[6] != 2]
                        xm, Pm, nis = kalman_update(xl, Pl, meas)
                        xn, Pn, nis_m = kalman_update(xm, Pm, [r for r in acc if r[6] == 2])
                        nis += nis_m
                        xn[0], xn[1], xn[2] = xm[0], xm[1], xm[2]
                        for i in (0, 1, 2):
                            Pn[6 * i: 6 * i + 3] = Pm[6 * i: 6 * i + 3]
                    else:
                        xn, Pn, nis = kalman_update(xl, Pl, acc)
                except (ZeroDivisionError, OverflowError):  # S = 0 (cannot happen with R > 0): skip, below
                    xn, Pn, nis = [math.nan] * NX, list(Pl), 0.0
                held = self._held[(est_bias, est_scale, est_offset)]
                if held:
                    # Schmidt "consider" states (unobservable now): the optimal update
                    # with their mean and their variance block put back (the
                    # cross-covariances keep the optimal update's values; adding the
                    # PSD difference of the block back keeps P PSD).
                    for i in held:
                        xn[i] = xl[i]
                        for j in held:
                            Pn[NX * i + j] = Pl[NX * i + j]
                if math.isfinite(sum(xn) + sum(Pn)):
                    self._nis = nis
                    self.last_nis_dof = nacc
                    xl, Pl = xn, Pn
                    used.extend(names_used)
                    updated = True
                else:
                    self._counts["numeric_reset"] += 1
                    reasons.append("numerical failure: update skipped")

        # --- keep the state physical (projection of the mean onto the limits).
        # kalman_update keeps P exactly symmetric.
        if not updated and not math.isfinite(sum(xl) + sum(Pl)):
            self._counts["numeric_reset"] += 1
            reasons.append("numerical failure: reset to prior")
            self._init_state(v)
            xl, Pl = list(self._x), list(self._P)  # type: ignore[arg-type]
        c0 = xl[IPV]
        c0 = 0.0 if c0 < 0.0 else (self._ipv_max if c0 > self._ipv_max else c0)
        c1 = xl[LOAD]  # < 0: regeneration
        lm = self._load_max
        c1 = -lm if c1 < -lm else (lm if c1 > lm else c1)
        c3 = xl[SCALE]
        lo, hi = self._scale_lo, self._scale_hi
        c3 = lo if c3 < lo else (hi if c3 > hi else c3)
        c4 = xl[OFFSET]
        c4 = -lm if c4 < -lm else (lm if c4 > lm else c4)
        c5 = xl[KEMF]
        c5 = self._kemf_lo if c5 < self._kemf_lo else (self._kemf_hi if c5 > self._kemf_hi else c5)
        xl[IPV], xl[LOAD], xl[SCALE], xl[OFFSET], xl[KEMF] = c0, c1, c3, c4, c5
        self._x, self._P = xl, Pl
        # --- honest when it cannot know: while nothing measures the load (no ESC
        # current, no PV sensor with the battery current), the load's error is the
        # model's systematic error, which the data cannot reveal; the reported
        # covariance carries it there (_systematic_var, _with_systematic).
        # The last one computed is kept while the model input is missing (losing data
        # does not make the model right); it is dropped once the load is measured.
        Pr = Pl
        if load_measured or esc_fresh:
            self._sys_var = 0.0
        else:
            if mres is not None:
                self._sys_var = self._systematic_var(duty, mres[0], v)
                self._sys_battery = self._has_pv and (bat_fresh or bool(mask & 1))
            if self._sys_var > 0.0 and math.isfinite(self._sys_var):
                Pr = self._with_systematic(Pl, self._sys_var, self._sys_battery)
        self._load_from_model = False  # only the first sample's model value re-centres
        prior_only = not (c_bat.seen or (self._has_pv and (c_pv.seen or c_g.seen)))
        if prior_only:
            reasons.append("no I_PV information yet (prior only)")
        if updated and mask & 25:  # battery current (1), PV current (8), irradiance (16) rows accepted
            self._ipv_updates += 1
        if updated and mask & 2 and (load_measured or esc_fresh):
            self._learn_rows += 1
            self._b_rows += 1
            self._b_learn1 += self._b_emf_prev
            self._b_learn2 += self._b_emf_prev * self._b_emf_prev
        est = self._make_estimate(t, tuple(used), reasons, xl, Pr, self._convergence(prior_only, Pr[0]), notes)
        self._last = est
        return est

    def _systematic_var(self, duty: tuple[float, ...] | None, i_m: float, v: float) -> float:
        """Variance of the motor model's systematic load error the data cannot reveal [A^2].

        Without a measured load, the motor model (Eq. 8-15) alone places I_L and,
        through the battery current (Eq. 16, z_b = I_L - I_PV + b), I_PV: both
        are off by the model's systematic error, which no amount of data
        averages away.  Its one-sigma is, before the scale and offset were ever
        learned, the vehicle's declared ``[uncertainty]`` propagated through
        the model at the current duties (:func:`model_error_tables`, summed over
        motors, quadrature over parameters, plus the avionics-power tolerance);
        after they were learned (the load measured for ``converge_min_time_s``, or a
        calibrated vehicle file), the running mean squared model residual seen then
        plus what a learned constant scale cannot absorb at this operating point:
        the tolerance error's spread over operating points (s I_m), or, where larger,
        the tolerance error at the current duties less the part a scale error on the
        net motor current explains.  The second term matters where the net I_m is
        small but the per-motor currents are not (rotors working against each
        other, a rotor near its back-EMF balance): there the model's error comes
        from the back-EMF and resistance tolerances and no scale on I_m removes it
        (pv-sensor-absent no-esc, calibrated plant 17: NEES in band 0.74 with the
        spread term alone, the load 5 A low with a reported one-sigma of 1.2 A).
        """
        if self._learned_s >= self.params.converge_min_time_s:
            if self._kemf_open and duty is not None and self._err_tab_learned:
                # (s, a, k) learned: the tolerance error none of them absorbs at these duties,
                # the demonstrated residual, and the slope in B known only as well as the residual
                # over B's spread while learning allows (at most the K_e tolerance): the filter's
                # own covariance of k counts every row as independent, but the residual is
                # model-form error, not white noise (mismatched sphere plants learned at B 45-75 A:
                # 0.9-4 A off at 200-260 A where the learned covariance said 0.07-0.3 A)
                b_mean, b_sd = self._b_learned()
                sd_k = self._kemf_std_tol
                r2 = self._model_y2
                if b_sd > 0.0 and r2 < (sd_k * b_sd) ** 2:
                    sd_k = math.sqrt(r2) / b_sd
                db = self._b_emf_prev - b_mean
                var = r2 + (sd_k * db) ** 2 + self._tolerance_var(duty, v, self._err_tab_learned)
                if self._calibrated and self._measured_s < self.params.converge_min_time_s:
                    # learned on another flight, not yet confirmed on this one: that flight may not
                    # have flown this regime (calibrated on clear-sky legs, flown with one rotor
                    # working against the other: 2-6 A off where the learned terms said 0.5 A, NEES
                    # in band 0.53-0.71 in 3 of 20 plants), so the declared tolerances at these duties
                    # less what the learned scale explains stay the floor
                    var_t = r2 + self._tolerance_var(duty, v) - (self.model_scale_std * i_m) ** 2
                    if var_t > var:
                        var = var_t
                return var
            var_l = (self.model_spread_rel * i_m) ** 2
            if duty is not None and self._err_tab:
                var_t = self._tolerance_var(duty, v) - (self.model_scale_std * i_m) ** 2
                if var_t > var_l:
                    var_l = var_t
            return self._model_y2 + var_l
        if duty is not None and self._err_tab:
            return self._av_tol_w2 / (v * v) + self._tolerance_var(duty, v)
        return (self.model_scale_std * i_m) ** 2 + self._av_tol_w2 / (v * v)

    def _tolerance_var(self, duty: tuple[float, ...], v: float, table=None) -> float:
        """Motor-model load-error variance the declared tolerances give at these duties [A^2].

        :func:`model_error_tables` summed over the motors at their |duty| (one
        parameter errs alike on every motor), in quadrature over parameters,
        scaled to the bus voltage ``v``.
        """
        sc = v / self._v_nom
        var_f = 0.0
        n = _ERR_GRID_N
        for row in (self._err_tab if table is None else table):
            e = 0.0
            for d_ in duty:
                x = (d_ if d_ >= 0.0 else -d_) * n
                j = int(x)
                e += row[n] if j >= n else row[j] + (x - j) * (row[j + 1] - row[j])
            var_f += e * e * sc * sc
        return var_f

    @staticmethod
    def _with_systematic(Pl: list[float], var_f: float, battery: bool) -> list[float]:
        """The reported covariance: the filter's P plus the systematic load error (rank one, PSD).

        Added along I_L + I_PV when the battery current is measured (it leaves the
        measured I_L - I_PV untouched), along I_L otherwise.  Only the reported
        covariance carries it: in the filter's own P it acted as fresh process
        noise every sample, and I_PV then followed the model's white noise (same-model
        stream: I_PV RMSE 0.166 A against 0.085 A).
        """
        Pr = list(Pl)
        Pr[7] += var_f  # (I_L, I_L)
        if battery:
            Pr[0] += var_f
            Pr[1] += var_f
            Pr[6] += var_f
        return Pr

    # ----------------------------------------------------------------- gating
    def _row_innovation(self, row: tuple, xl: list[float], Pl: list[float]) -> tuple[float, float]:
        """(y, H P H') of one measurement row, closed form for its few nonzeros (hot path)."""
        zk, h, nzi = row[1], row[2], row[4]
        if nzi is _NZ_BAT:  # h = (-1, 1, 1) on (I_PV, I_L, b)
            return (zk + xl[0] - xl[1] - xl[2],
                    Pl[0] + Pl[7] + Pl[14] + 2.0 * (Pl[8] - Pl[1] - Pl[2]))
        if nzi is _NZ_MOTOR:  # h = (1, -I_m, -1, -A) on (I_L, s, a, k)
            h3, h5 = h[3], h[5]
            return (zk - xl[1] - h3 * xl[3] + xl[4] - h5 * xl[5],
                    Pl[7] + h3 * h3 * Pl[21] + Pl[28] + h5 * h5 * Pl[35]
                    + 2.0 * (h3 * Pl[9] - Pl[10] + h5 * Pl[11] - h3 * Pl[22] + h3 * h5 * Pl[23] - h5 * Pl[29]))
        if nzi is _NZ_ESC:  # h = (1, -1) on (I_L, a)
            return zk - xl[1] + xl[4], Pl[7] + Pl[28] - 2.0 * Pl[10]
        i = nzi[0]
        return zk - xl[i], Pl[7 * i]

    def _open_along(self, row: tuple, Pl: list[float], y: float, hph: float, held: tuple[int, ...] = ()
                    ) -> list[float]:
        """P + c u u' with u = P h without the held (consider) states' components and c such that the
        row's S matches y^2 (rank one, PSD).

        The held states are the ones the data do not move (the battery-current bias always): opened
        along the full P h, a battery-current or motor-model row that disagrees with the state grew
        the bias's variance, and a held state's variance is never reduced again (it is put back after
        every update), so each opening stayed: on ArduCopter HIL demo-clouds six openings took the
        bias's variance from 0.0025 to 2935 A^2 and P_c's one-sigma from 5.5 W to 830-1270 W for the
        rest of the flight.  Without a non-held component (h only on held states) the full P h."""
        alpha = max(0.0, (y * y - row[3]) / hph - 1.0)
        P = np.array(Pl).reshape(NX, NX)
        h = np.asarray(row[2])
        u = P @ h
        if held:
            u_free = u.copy()
            u_free[list(held)] = 0.0
            hu = float(h @ u_free)
            if hu * hu > 1e-12 * hph * hph:
                return (P + (alpha * hph / (hu * hu)) * np.outer(u_free, u_free)).ravel().tolist()
        return (P + (alpha / hph) * np.outer(u, u)).ravel().tolist()

    def _measured_consistent(self, row: tuple, rows: list[tuple], xl: list[float], Pl: list[float],
                             i_m: float | None, y: float, hph: float) -> str:
        """Why a gated-out measured row is a model bias and not a sensor glitch ("" = no reason).

        Four tests, each against the measurement's own kind of evidence rather
        than the (model-driven) state: (0) for a load channel, its innovation is
        within the motor model's demonstrated error (the running mean squared
        model-row innovation while the load was measured: a model that has been
        off by that much moves the predicted load by as much) or, for the battery
        current, the load it implies agrees with the motor model's own level, (1) it agrees with another measured
        channel (battery current vs the ESC currents: z_b - z_esc = a - I_PV + b),
        (2) for a load channel, it continues the trend of the channel's last two
        readings (accepted or not), up to the sensor noise and the curvature the
        model predicts, or (3) it is continuous with the same channel's previous
        reading (the last accepted one, or the rejected one just before: a glitch
        does not repeat itself), up to the modelled load change s dI_m and the
        random-walk growth: a sensor glitch jumps, a biased model drifts away
        from a smooth measurement.
        """
        p = self.params
        gate = p.gate_chi2
        name = row[0]
        if i_m is None and name in ("battery_current_a", "esc_current_a") and not any(
                r[6] & 5 for r in rows if r is not row):
            # no motor input and no other load channel: only the random walk
            # disagrees (e.g. a 1 Hz log of a manoeuvring vehicle), not evidence
            return f"{name} is the only load information (no motor input)"
        if name not in self._last_acc and name in ("battery_current_a", "esc_current_a"):
            return f"first reading of {name}: only the model's guess contradicts it"
        if i_m is not None and self._model_y2 > 0.0 and name in ("battery_current_a", "esc_current_a") and (
                y * y <= gate * (hph + row[3] + self._model_y2)):
            # (0) the state's load followed the motor model (s dI_m) since the last reading:
            # a disagreement within the model's own demonstrated error (the mean squared
            # model-row innovation while the load was measured) is the model's, not a glitch
            # (a rotor reversing, a duty step faster than the modelled rotor)
            return f"{name} within the motor model's demonstrated error ({math.sqrt(self._model_y2):.2g} A)"
        if i_m is not None and name == "battery_current_a":
            # (0b) the load it implies (z_b + I_PV - b) agrees with the motor model's own level
            # I_av + a + s I_m (the state carried the model's last error forward; a glitch
            # disagrees with both)
            for r in rows:
                if r[6] == 2:
                    b_emf = -r[2][5]
                    d = row[1] + xl[0] - xl[2] - (r[1] + xl[4] + xl[3] * i_m + xl[5] * b_emf)
                    var = (row[3] + r[3] + self._model_y2 + Pl[0] + Pl[14] + Pl[28] + i_m * i_m * Pl[21]
                           + b_emf * b_emf * Pl[35])
                    if d * d <= gate * var:
                        return f"{name} agrees with the motor model's level (the predicted load carried its last error)"
        if name in ("battery_current_a", "esc_current_a"):
            other = "esc_current_a" if name == "battery_current_a" else "battery_current_a"
            for r in rows:
                if r[0] == other:
                    zb, rb = (row[1], row[3]) if name == "battery_current_a" else (r[1], r[3])
                    ze, re_ = (r[1], r[3]) if name == "battery_current_a" else (row[1], row[3])
                    d = zb - ze - (xl[4] - xl[0] + xl[2])
                    var = (Pl[0] + Pl[14] + Pl[28] + 2.0 * (Pl[16] - Pl[2] - Pl[4])) + rb + re_
                    if d * d <= gate * var:
                        return f"{name} agrees with {other} against the motor model"
        seen = self._last_seen.get(name)
        if seen is not None and seen[3] is not None and name in ("battery_current_a", "esc_current_a"):
            # (3) it continues the channel's own trend (its last two readings, accepted or
            # not): a load the model follows badly through a transient is smooth, a glitch
            # is a kink.  Allowance: the sensor noise of the three readings, the random walk,
            # and the curvature the model itself predicts.
            t1, z1, im1, t2, z2, im2 = seen
            dt1, dt2 = self._t - t1, t1 - t2  # type: ignore[operator]
            if 0.0 < dt1 <= p.stale_timeout_s and 0.0 < dt2 <= p.stale_timeout_s:
                r_ = dt1 / dt2
                d = row[1] - z1 - r_ * (z1 - z2)
                curv = xl[3] * (i_m - im1 - r_ * (im1 - im2)) if (
                    i_m is not None and im1 is not None and im2 is not None) else 0.0
                var = row[3] * (1.0 + (1.0 + r_) ** 2 + r_ * r_) + p.q_load_a2_s * dt1 + curv * curv
                if d * d <= gate * var:
                    return f"{name} continues its own trend: the model is off through the transient"
        # the channel's previous reading: accepted, or rejected (then two readings in a row that
        # agree with each other against the model are the model's error, not a glitch: a glitch
        # does not repeat itself)
        last = self._last_acc.get(name) if row[5].reject_run == 0 else self._last_seen.get(name)
        if last is not None:
            t_last, z_last, im_last, t_now = last[0], last[1], last[2], self._t
            dt = t_now - t_last  # type: ignore[operator]
            if 0.0 < dt <= p.stale_timeout_s:
                dim = (i_m - im_last) if (i_m is not None and im_last is not None) else 0.0
                sign = -1.0 if name == "pv_current_a" or name == "irradiance_w_m2" else 1.0
                expect = 0.0 if sign < 0 else xl[3] * dim
                d = row[1] - z_last - expect
                rel2 = self._model_rel ** 2 + (self._du_rel2 if self._learned_s < p.converge_min_time_s
                                               else self._du_rel2_learned)
                var = 2.0 * row[3] + (p.q_load_a2_s + p.q_ipv_a2_s) * dt + rel2 * dim * dim
                if d * d <= gate * var:
                    return f"{name} continuous with its last accepted value: the model drifted"
        return ""

    def _gate(self, rows: list[tuple], xl: list[float], Pl: list[float], reasons: list[str],
              held: tuple[int, ...] = ()) -> tuple[list[tuple], list[float], int, list[float]]:
        """Chi-square gate of each row; returns (accepted rows in order, their innovations, bits, P).

        Measured rows are gated first, the motor model last.  A measured row
        outside the gate is rejected as a glitch only when it is neither
        consistent with another measured channel nor continuous with its own
        last accepted value (:meth:`_measured_consistent`); otherwise the model
        (which the state followed) is what is wrong: the covariance is opened
        along the row's direction so that S matches y^2 and the row is
        accepted.  A motor-model row outside the gate is the model disagreeing
        (counted as ``model_disagrees``, never as a sensor rejection); after
        ``gate_reset_count`` in a row it is accepted with the covariance opened
        the same way (its bias states then learn the new level).  Any channel
        rejected ``gate_reset_count`` times in a row is accepted the same way
        (a real step, not an outlier).
        """
        p = self.params
        gate = p.gate_chi2
        reset_n = p.gate_reset_count
        n = len(rows)
        ok = [False] * n
        ys = [0.0] * n
        i_m = None
        order = []
        for k, row in enumerate(rows):
            if row[6] == 2:
                i_m = -row[2][3]
                motor_k = k
            else:
                order.append(k)
        if i_m is not None:
            order.append(motor_k)
        mask = 0
        got = 0  # bits of the measured rows accepted so far
        for k in order:
            row = rows[k]
            name, c, bit = row[0], row[5], row[6]
            yk, hph = self._row_innovation(row, xl, Pl)
            if bit == 2:
                # the load is measured this sample: ESC currents, or the battery
                # current with I_PV measured or known to be 0 (no PV)
                ref = bool(got & 4) or bool(got & 1) and (bool(got & 8) or not self._has_pv)
                # Covariance matching of the model row: its variance is at least
                # the mean squared innovation seen while the load was measured
                # (a model off by more than its stated error is trusted less,
                # so the measurements pin the load), learned only then.
                y2 = yk * yk
                if ref:
                    a_ = p.model_match_gain
                    self._model_y2 = (1.0 - a_) * self._model_y2 + a_ * min(y2, gate * (hph + row[3]) * 4.0)
                # measured beats modelled: while the load is measured the model row only
                # teaches its own parameters (see update)
                self._model_consider = ref
                r_eff = self._model_y2 - hph
                if r_eff > row[3]:
                    row = rows[k] = row[:3] + (r_eff,) + row[4:]
            ys[k] = yk
            if yk * yk <= gate * (hph + row[3]):
                c.reject_run = 0
                ok[k] = True
                got |= bit
                continue
            if bit != 2:
                why = self._measured_consistent(row, rows, xl, Pl, i_m, yk, hph)
                if why and hph > 0.0:
                    Pl = self._open_along(row, Pl, yk, hph, held)
                    c.reject_run = 0
                    ok[k] = True
                    self._counts["measured_agree"] += 1
                    got |= bit
                    reasons.append(f"measured beats modelled: {why}")
                    continue
            c.reject_run += 1
            if c.reject_run >= reset_n and hph > 0.0:
                # Persistent "outlier" = a real step (or a model off for good): open the
                # covariance along this row's direction so that S matches y^2, accept it.
                Pl = self._open_along(row, Pl, yk, hph, held)
                c.reject_run = 0
                ok[k] = True
                reasons.append(f"step accepted on {name}")
            elif bit == 2:
                self._counts["model_disagrees"] += 1
                if not ref:  # while measured rows carry the load, a disagreeing model costs nothing
                    reasons.append("motor model disagrees with the measurements: not used")
            else:
                c.n_rejected += 1
                reasons.append(f"outlier rejected: {name}")
        acc = []
        yacc = []
        t = self._t
        for k in range(n):
            if rows[k][6] != 2:
                nm = rows[k][0]
                prev = self._last_seen.get(nm)
                self._last_seen[nm] = (t, rows[k][1], i_m) + (prev[:3] if prev is not None else (None, None, None))
            if ok[k]:
                row = rows[k]
                acc.append(row)
                yacc.append(ys[k])
                mask |= row[6]
                if row[6] != 2:
                    self._last_acc[row[0]] = (t, row[1], i_m)
        return acc, yacc, mask, Pl

    def _convergence(self, prior_only: bool, var_ipv: float) -> str:
        """Why the estimate is not converged yet ("" = converged; EstimatorParams.converge_*)."""
        p = self.params
        if prior_only:
            if not self._has_pv:
                return "prior only: no battery current yet (no PV: I_PV = 0, P_c from the motor model only)"
            return "prior only: no battery current, PV current or irradiance yet"
        why = []
        sd_max = p.converge_ipv_std_frac_isc * self._isc
        if self._has_pv and not var_ipv < sd_max * sd_max:
            why.append(f"I_PV 1-sigma {math.sqrt(max(var_ipv, 0.0)):.3g} A >= {sd_max:.3g} A "
                       f"({p.converge_ipv_std_frac_isc:g} I_SC)")
        if self._ipv_updates < p.converge_min_updates:
            what = "I_PV" if self._has_pv else "battery-current"
            why.append(f"{self._ipv_updates} of {int(p.converge_min_updates)} {what} measurement updates")
        if self._informed_time_s < p.converge_min_time_s:
            why.append(f"{self._informed_time_s:.2f} s of {p.converge_min_time_s:g} s vehicle time")
        return "not converged: " + ", ".join(why) if why else ""

    # -------------------------------------------------------------- helpers
    def _scalar(self, c: Channel, sample: Sample, limit: float, t: float, reasons: list[str]) -> float | None:
        """The sample's value of input ``c`` as a checked float, or None (reason noted)."""
        raw = getattr(sample, c.name, None)
        if raw is None:
            return self._missing(c, t, reasons)
        # fast path: a plain float in range (false for NaN, inf is out of range)
        val = raw if type(raw) is float and -limit <= raw <= limit else finite_scalar(raw, limit)
        return self._checked(c, val, t, reasons)

    def _tuple(self, c: Channel, sample: Sample, lo: float, hi: float, t: float,
               reasons: list[str]) -> tuple[float, ...] | None:
        """The sample's per-motor tuple of input ``c``, checked, or None (reason noted)."""
        raw = getattr(sample, c.name, None)
        if raw is None or self._n == 0:
            return self._missing(c, t, reasons)
        return self._checked(c, finite_tuple(raw, self._n, lo, hi), t, reasons)

    @staticmethod
    def _missing(c: Channel, t: float, reasons: list[str]) -> None:
        """An input this sample does not carry: say so once it has gone stale."""
        if c.seen and t - c.last_good_t > c.stale_timeout_s:
            reasons.append(f"{c.name} stale")
        return None

    @staticmethod
    def _checked(c: Channel, val, t: float, reasons: list[str]):
        """``val`` (None = unusable) through the channel's bad / stuck tracking."""
        if val is None:
            c.bad()
            reasons.append(f"{c.name} bad")
            return None
        if c.observe(val, t) == STUCK:
            reasons.append(f"{c.name} stuck")
            return None
        return val

    def _stale_estimate(self, why: str) -> Estimate:
        if self._last is not None:
            last = self._last
            reason = f"{last.degraded_reason}; {why}" if last.degraded_reason else why
            return _replace_estimate(last, degraded=True, degraded_reason=reason, inputs_used=())
        if self._x is None:
            self._init_state(self._v)
        return self._make_estimate(0.0 if self._t is None else self._t, (), [why], None, None,
                                   "no sample accepted yet")

    def _make_estimate(self, t: float, used: tuple[str, ...], reasons: list[str],
                       xl: list[float] | None = None, Pl: list[float] | None = None,
                       not_converged: str = "", notes: list[str] | None = None) -> Estimate:
        # Hot path (every sample): conditional expressions instead of min/max
        # calls, one Estimate construction.
        p = self.params
        if xl is None or Pl is None:
            assert self._x is not None and self._P is not None
            xl, Pl = self._x, self._P
        ipv = xl[IPV]
        load = xl[LOAD]
        var_i = Pl[0]
        var_l = Pl[7]
        if var_i < 0.0:
            var_i = 0.0
        if var_l < 0.0:
            var_l = 0.0
        cov_il = Pl[1]
        v = self._v
        vv = self._v_var
        sd_i = math.sqrt(var_i)
        pg = v * ipv
        sd_pg = math.sqrt(v * v * var_i + ipv * ipv * vv)
        pc = v * load
        sd_pc = math.sqrt(v * v * var_l + load * load * vv)
        ip = ipv if ipv > self._ip_floor else self._ip_floor
        pnon = load / ip
        r_ = load / ip
        var_pn = (var_l + r_ * r_ * var_i - 2.0 * r_ * cov_il) / (ip * ip)
        sd_pn = math.sqrt(var_pn) if var_pn > 0.0 else 0.0
        pmax = p.pnon_max
        if not pnon <= pmax:
            pnon = pmax
        if not sd_pn <= pmax:
            sd_pn = pmax
        k = p.bounds_k_sigma
        ipv_max = self._pv_pmax_w / v
        if ipv_max < self._isc:
            ipv_max = self._isc
        lo = ipv - k * sd_i
        hi = ipv + k * sd_i
        lo = lo if lo > 0.0 else 0.0
        hi = hi if hi < ipv_max else ipv_max
        ipv_b = (lo, hi) if lo <= hi else (ipv_max, ipv_max)
        pg_max = ipv_max * v
        lo = pg - k * sd_pg
        hi = pg + k * sd_pg
        lo = lo if lo > 0.0 else 0.0
        hi = hi if hi < pg_max else pg_max
        pg_b = (lo, hi) if lo <= hi else (pg_max, pg_max)
        pc_max = self._load_max * v
        lo = pc - k * sd_pc
        hi = pc + k * sd_pc
        pc_b = (lo if lo > -pc_max else -pc_max, hi if hi < pc_max else pc_max)
        if sd_i > p.converge_ipv_std_frac_isc * self._isc:
            reasons.append(f"I_PV uncertain (1-sigma {sd_i:.2f} A)")
        degraded = bool(reasons)
        if notes:
            reasons = reasons + notes
        if reasons:
            reason = "; ".join(dict.fromkeys(reasons)) if len(reasons) > 1 else reasons[0]
        else:
            reason = ""
        Pt = tuple(Pl)  # slices of a tuple are tuples: the 6x6 rows without copies of lists
        return Estimate(
            t, ipv, sd_i, pg, sd_pg, pc, sd_pc, pnon, sd_pn, v, ipv_b, pg_b, pc_b, used, degraded,
            reason, (Pt[0:6], Pt[6:12], Pt[12:18], Pt[18:24], Pt[24:30], Pt[30:36]), STATE_NAMES, not not_converged,
            not_converged,
        )


_SQRT3 = math.sqrt(3.0)


#: duty grid of :func:`model_error_tables` (|duty| 0, 0.05, ..., 1)
_ERR_GRID_N = 20


def _tolerance_errors(vehicle: Vehicle, model: MotorLoadModel, duties, regressors: list | None = None
                      ) -> list[tuple[str, list[float], list[float]]]:
    """Per ``[uncertainty]`` parameter: (name, model - plant bus current of one motor [A], plant's [A]) per duty.

    ``regressors``: when a list, it receives per parameter the model's (I_m, B) per duty [A]
    (B the back-EMF current, :attr:`MotorLoadModel.last_backemf_a`).

    A plant with that parameter at the edge of its tolerance (file value times
    1 + tolerance) runs at steady state (Eq. 8 + 12 at equilibrium) at each
    duty at the nominal bus voltage; the estimator's model is fed the plant's
    duty and rotor speed along the route the estimator takes (the
    filtered-speed one, Eq. 12, while the rotor remembers its speed between
    samples at a 10 Hz telemetry period; else the combined routes).  Pure.
    """
    from dataclasses import replace

    m = vehicle.motor
    u = vehicle.uncertainty
    v_bus = vehicle.battery_nominal_v
    one = MotorLoadModel(m, 1)
    lam0 = (model.kt * model.ke / model.r + model.b) / model.j if model.j > 0 else math.inf
    slow_rotor = 0.1 * lam0 <= 2.0
    out = []
    for key in ("kt_nm_a", "ke_v_s_rad", "resistance_ohm", "esc_efficiency", "prop_damping_nm_s_rad",
                "prop_drag_nm_s2_rad2"):
        tol = getattr(u, key)
        if tol <= 0.0 or getattr(m, key) <= 0.0:
            continue
        val = getattr(m, key) * (1.0 + tol)
        if key == "esc_efficiency":
            val = min(val, 1.0)
        plant = MotorLoadModel(replace(m, **{key: val}), 1)
        errs, trues, regs = [], [], []
        for d in duties:
            w = plant.steady_speed_rad_s(d * v_bus)
            true = plant.current_a((d,), None, v_bus, 0.0, duty_std=0.0, omega_std=1.0, rel_std=0.0)
            if slow_rotor:
                est = one.electrical_current_a([d * v_bus], [w], [25.0], v_bus, 0.0, 0.0005, 0.0)
            else:
                est = one.current_a((d,), (w,), v_bus, 0.0, duty_std=0.0005, omega_std=5.0, rel_std=0.0,
                                    omega_rate=(0.0,), omega_rate_std=1.0)
            if true is None or est is None:
                errs.append(0.0)
                trues.append(0.0)
                regs.append((0.0, 0.0))
                continue
            errs.append(est[0] - true[0])
            trues.append(true[0])
            regs.append((est[0], one.last_backemf_a))
        out.append((key, errs, trues))
        if regressors is not None:
            regressors.append(regs)
    return out


def model_error_tables(vehicle: Vehicle, model: MotorLoadModel
                       ) -> tuple[tuple[tuple[float, ...], ...], tuple[tuple[float, ...], ...]]:
    """(raw, after fit): one-sigma model error per ``[uncertainty]`` parameter over |duty| = k / 20, k = 0..20
    [A per motor].

    The systematic error of the motor-load model (Eq. 8-15) that a plant
    within the vehicle's declared tolerances has: for each parameter the
    error of :func:`_tolerance_errors` divided by sqrt 3 (a uniform draw
    within +-tolerance), at the nominal bus voltage.  The estimator sums the
    rows over the motors at their duties (one parameter errs alike on every
    motor) and in quadrature over parameters: the unobservable-subspace
    systematic error added to the reported covariance (see ``PowerEstimator._systematic_var``).

    After fit: what is left of each row after the least-squares fit of
    e(d) = c_s I_m(d) + c_k B(d) + c_a over the grid (the errors a learned scale s,
    back-EMF gain k and offset a absorb; B the back-EMF current).  Both from one pass
    over the grid.  Pure arithmetic.
    """
    if model.n == 0:
        return (), ()
    duties = [k / _ERR_GRID_N for k in range(_ERR_GRID_N + 1)]
    regs: list = []
    rows = _tolerance_errors(vehicle, model, duties, regs)
    raw = tuple(tuple(e / _SQRT3 for e in errs) for _, errs, _ in rows)
    out = []
    for (_, errs, _), reg in zip(rows, regs):
        X = np.array([[im, b, 1.0] for im, b in reg])
        e = np.array(errs)
        coef, *_ = np.linalg.lstsq(X, e, rcond=None)
        out.append(tuple(float(r) / _SQRT3 for r in e - X @ coef))
    return raw, tuple(out)


def model_scale_tolerance(vehicle: Vehicle, model: MotorLoadModel) -> tuple[float, float]:
    """(one-sigma of the motor-model scale s, spread of its error over operating points) [-].

    The vehicle's ``[uncertainty]`` half-widths (uniform: one-sigma = width / sqrt 3)
    propagated through the load model of Eq. (8)-(15): for each parameter, a
    plant with that parameter at the edge of its tolerance is run at steady state
    at several duties (:func:`_tolerance_errors`, the estimator's route); the
    estimator's model, fed the plant's duty and rotor speed, is off by a relative
    error e_k(d).  The scale's one-sigma is the root sum of the mean e_k over
    duties, the spread the RMS departure of e_k(d) from its mean (a part no
    constant scale can absorb; it is added to the model's white relative error).
    Pure arithmetic.
    """
    if model.n == 0:
        return 0.0, 0.0
    var_s = 0.0
    var_spread = 0.0
    for _, errs, trues in _tolerance_errors(vehicle, model, (0.3, 0.5, 0.7, 0.9)):
        rel = [e / t for e, t in zip(errs, trues) if abs(t) >= 1e-9]
        if not rel:
            continue
        mean = sum(rel) / len(rel)
        var_s += mean * mean / 3.0
        var_spread += sum((e - mean) ** 2 for e in rel) / len(rel) / 3.0
    return math.sqrt(var_s), math.sqrt(var_spread)


def kalman_update(xl: list[float], Pl: list[float], rows: list[tuple]) -> tuple[list[float], list[float], float]:
    """Kalman measurement update of the 6-state filter with ``rows``, in plain floats.

    ``xl`` the state, ``Pl`` its covariance (flat, row-major 6 x 6, symmetric),
    ``rows`` measurement rows ``(name, z, h, r, ...)`` with ``h`` the 6-element
    row of H and ``r`` its variance.  R is diagonal, so the batch update
    K = P H' (H P H' + R)^-1 equals the scalar updates one row after the other
    (each with the state and covariance the previous one left): per row
    S = h P h' + r, x += P h' (z - h x) / S, P -= (P h')(P h')' / S, the upper
    triangle computed and mirrored (P stays exactly symmetric).  The same
    result as filterpy's ``KalmanFilter.update`` to rounding (test), at about a
    third of its cost at this size (numpy calls on 6 x 6 arrays cost more than
    the arithmetic).  Returns (x+, P+, NIS) as new lists and a float; the inputs are
    not changed.  NIS = y' S^-1 y of the batch update = the sum of the scalar
    updates' y_k^2 / S_k.  Raises ZeroDivisionError when some S is 0 (not with
    r > 0 and P PSD).
    """
    nis = 0.0
    x0, x1, x2, x3, x4, x5 = xl
    (p00, p01, p02, p03, p04, p05, _, p11, p12, p13, p14, p15, _, _, p22, p23, p24, p25, _, _, _, p33, p34, p35, _, _, _, _, p44, p45, _, _, _, _, _, p55) = Pl
    for row in rows:
        z, h, r = row[1], row[2], row[3]
        h0, h1, h2, h3, h4, h5 = h
        a0 = h0 * p00 + h1 * p01 + h2 * p02 + h3 * p03 + h4 * p04 + h5 * p05  # (P h')_i
        a1 = h0 * p01 + h1 * p11 + h2 * p12 + h3 * p13 + h4 * p14 + h5 * p15
        a2 = h0 * p02 + h1 * p12 + h2 * p22 + h3 * p23 + h4 * p24 + h5 * p25
        a3 = h0 * p03 + h1 * p13 + h2 * p23 + h3 * p33 + h4 * p34 + h5 * p35
        a4 = h0 * p04 + h1 * p14 + h2 * p24 + h3 * p34 + h4 * p44 + h5 * p45
        a5 = h0 * p05 + h1 * p15 + h2 * p25 + h3 * p35 + h4 * p45 + h5 * p55
        si = 1.0 / (h0 * a0 + h1 * a1 + h2 * a2 + h3 * a3 + h4 * a4 + h5 * a5 + r)
        y = z - h0 * x0 - h1 * x1 - h2 * x2 - h3 * x3 - h4 * x4 - h5 * x5
        g = y * si
        nis += y * g
        x0 += a0 * g
        x1 += a1 * g
        x2 += a2 * g
        x3 += a3 * g
        x4 += a4 * g
        x5 += a5 * g
        b0, b1, b2, b3, b4, b5 = a0 * si, a1 * si, a2 * si, a3 * si, a4 * si, a5 * si
        p00 -= a0 * b0
        p01 -= a0 * b1
        p02 -= a0 * b2
        p03 -= a0 * b3
        p04 -= a0 * b4
        p05 -= a0 * b5
        p11 -= a1 * b1
        p12 -= a1 * b2
        p13 -= a1 * b3
        p14 -= a1 * b4
        p15 -= a1 * b5
        p22 -= a2 * b2
        p23 -= a2 * b3
        p24 -= a2 * b4
        p25 -= a2 * b5
        p33 -= a3 * b3
        p34 -= a3 * b4
        p35 -= a3 * b5
        p44 -= a4 * b4
        p45 -= a4 * b5
        p55 -= a5 * b5
    return [x0, x1, x2, x3, x4, x5], [p00, p01, p02, p03, p04, p05, p01, p11, p12, p13, p14, p15, p02, p12, p22, p23, p24, p25, p03, p13, p23, p33, p34, p35, p04, p14, p24, p34, p44, p45, p05, p15, p25, p35, p45, p55], nis


def _cap_variance(P: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """Scale rows/columns so no variance exceeds its physical cap (keeps P PSD)."""
    d = P.diagonal()
    f = np.where(d > cap, np.sqrt(cap / np.where(d > 0, d, 1.0)), 1.0)
    return P * np.outer(f, f)


def _replace_estimate(e: Estimate, **changes: object) -> Estimate:
    import dataclasses

    return dataclasses.replace(e, **changes)
