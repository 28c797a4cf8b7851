"""Batch closed-loop simulation of the 1-D force-PID loop of Sections VII-VIII.

Plant (Eq. 1 in one dimension, neutral buoyancy B = m g so gravity cancels):

    m dv/dt = F - 1/2 rho C_d A v|v|,      dx/dt = v

Controller (Figure 7, the paper's force PID on the position error e = r - x):

    F = k_P,F e + k_I,F integral(e) + k_D,F (dr/dt - v)

The derivative acts on the error rate with the *smooth* part of dr/dt only: a
step reference has no Dirac kick (as in PX4's cascade, where the D path sees
velocity), a ramp feeds its slope forward.  Optional force saturation
``|F| <= force_limit_n``.

Power (Eq. 6, no moment in 1-D): P_c = F v, P_non = P_c / P_g with
P_g = eta G A_PV (Section VI).  ``power_mode="signed"`` keeps Eq. (6) as
written (braking power is negative, i.e. not consumed); ``"abs"`` charges
|F v| for rotors that cannot regenerate.

Everything is vectorized over the gain pairs: the state is three arrays of
shape (n_gains,), advanced together with fixed-step RK4 on one time grid, and
the response metrics are accumulated while stepping (no trajectory storage),
so a 101 x 101 map costs one time loop.

Figure 12 (the reference altitudes Z1..Z5) is not reproduced in the paper's
text.  Z1 is the unit step (the paper says so); Z2..Z5 here are plausible
shapes we defined ourselves (ramp-and-hold, staircase, up-and-back, smooth
S-curve with a ripple), see :func:`figure12`.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "PlantParams", "SimConfig", "Reference", "PiecewiseLinear", "Ramp", "SmoothRipple",
    "step", "ramp", "figure12", "REFERENCE_NAMES", "reference_by_name",
    "LoopMetrics", "simulate_batch", "simulate_pair_scipy", "time_grid",
    "metrics_from_trajectory", "pair_derivative", "integrate_pair_scipy",
]


# --- plant and configuration ------------------------------------------------


@dataclass(frozen=True)
class PlantParams:
    """1-D plant of Section VIII: mass, drag and available solar power (SI).

    pg_w is P_g = eta G A_PV [W]; force_limit_n saturates |F| (None = none).
    """

    mass_kg: float = 11.3
    rho_kg_m3: float = 1.2
    cd: float = 1.0
    area_m2: float = math.pi * 1.25**2
    pg_w: float = 0.1 * 1000.0 * math.pi * 1.25**2
    force_limit_n: float | None = None

    def __post_init__(self) -> None:
        for name in ("mass_kg", "pg_w"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"PlantParams.{name} must be a finite number > 0, got {v!r}")
        for name in ("rho_kg_m3", "cd", "area_m2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PlantParams.{name} must be a finite number >= 0, got {v!r}")
        if self.force_limit_n is not None and not (self.force_limit_n > 0):
            raise ValueError(f"PlantParams.force_limit_n must be > 0 or None, got {self.force_limit_n!r}")

    @property
    def drag_k(self) -> float:
        """1/2 rho C_d A [kg/m], the drag force is drag_k v|v| [N]."""
        return 0.5 * self.rho_kg_m3 * self.cd * self.area_m2

    @classmethod
    def from_vehicle(cls, vehicle, *, pg_w: float | None = None,
                     force_limit_n: float | None = None) -> "PlantParams":
        """Plant of a :class:`flightsw.vehicle.Vehicle` (P_g from its PV, Section VI)."""
        return cls(
            mass_kg=vehicle.mass_kg,
            rho_kg_m3=vehicle.air_density_kg_m3,
            cd=vehicle.hull.drag_coefficient,
            area_m2=vehicle.hull.frontal_area_m2,
            pg_w=float(vehicle.solar_power_w if pg_w is None else pg_w),
            force_limit_n=force_limit_n,
        )


@dataclass(frozen=True)
class SimConfig:
    """Fixed-step RK4 grid: fine steps while the fast transients live, then coarse.

    dt_initial_s for t < initial_window_s (the power peak of high-k_D pairs comes
    within a few m/k_D ~ 10 ms), dt_s afterwards, up to t_end_s.
    settle_band_frac: the settling band, a fraction of the reference amplitude.
    power_mode: "signed" (Eq. 6 as written) or "abs" (|F v|).
    """

    t_end_s: float = 20.0
    dt_s: float = 0.004
    dt_initial_s: float = 0.0005
    initial_window_s: float = 0.3
    settle_band_frac: float = 0.02
    power_mode: str = "signed"

    def __post_init__(self) -> None:
        if not (self.t_end_s > 0 and self.dt_s > 0 and self.dt_initial_s > 0):
            raise ValueError("SimConfig: t_end_s, dt_s and dt_initial_s must be > 0")
        if self.initial_window_s < 0:
            raise ValueError("SimConfig.initial_window_s must be >= 0")
        if self.power_mode not in ("signed", "abs"):
            raise ValueError(f"SimConfig.power_mode must be 'signed' or 'abs', got {self.power_mode!r}")
        if not 0 < self.settle_band_frac < 1:
            raise ValueError("SimConfig.settle_band_frac must be in (0, 1)")


def time_grid(config: SimConfig, reference: "Reference | None" = None) -> np.ndarray:
    """The simulation's time grid [s] (fine, then coarse steps; ends at t_end_s).

    The reference's breakpoints (kinks and steps) are inserted as grid points so
    no RK4 step straddles a discontinuity of r or dr/dt.
    """
    grid = _base_grid(config)
    if reference is None:
        return grid
    bps = np.array([b for b in reference.breakpoints_s() if 0.0 < b < config.t_end_s], dtype=float)
    if bps.size == 0:
        return grid
    near = np.any(np.abs(grid[:, None] - bps[None, :]) < 1e-7, axis=1)
    return np.unique(np.concatenate([grid[~near], bps]))


def _base_grid(config: SimConfig) -> np.ndarray:
    w = min(config.initial_window_s, config.t_end_s)
    n1 = int(math.ceil(w / config.dt_initial_s - 1e-9)) if w > 0 else 0
    fine = np.linspace(0.0, w, n1 + 1) if n1 > 0 else np.array([0.0])
    rest = config.t_end_s - fine[-1]
    n2 = int(math.ceil(rest / config.dt_s - 1e-9)) if rest > 1e-12 else 0
    if n2 == 0:
        return fine
    coarse = np.linspace(fine[-1], config.t_end_s, n2 + 1)[1:]
    return np.concatenate([fine, coarse])


# --- references -------------------------------------------------------------


class Reference:
    """A reference r(t) [m] with its smooth rate dr/dt [m/s] (no Dirac parts).

    t_hold_s: time after which r is constant (inf for a ramp); r_initial_m,
    r_final_m: values before the start and after t_hold_s.
    """

    t_hold_s = math.inf  # subclasses define ``name`` (a dataclass field)

    def position_m(self, t_s: float) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def rate_m_s(self, t_s: float) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def r_initial_m(self) -> float:
        return self.position_m(-1.0)

    @property
    def r_final_m(self) -> float:
        return self.position_m(self.t_hold_s) if math.isfinite(self.t_hold_s) else math.nan

    @property
    def amplitude_m(self) -> float:
        """r_final - r_initial (nan for references without a final hold)."""
        return self.r_final_m - self.r_initial_m

    def breakpoints_s(self) -> tuple[float, ...]:
        """Times where dr/dt jumps (the scipy baseline stops there)."""
        return ()


@dataclass(frozen=True)
class PiecewiseLinear(Reference):
    """Piecewise-linear r(t) through knots; two knots at one time make a step.

    r is right-continuous, r = values[0] before times[0], values[-1] after.
    """

    name: str
    times_s: tuple[float, ...]
    values_m: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.times_s) != len(self.values_m) or len(self.times_s) < 1:
            raise ValueError(f"reference {self.name!r}: times_s and values_m need equal, nonzero length")
        if any(b < a for a, b in zip(self.times_s, self.times_s[1:])):
            raise ValueError(f"reference {self.name!r}: times_s must be nondecreasing")

    @property
    def t_hold_s(self) -> float:  # type: ignore[override]
        return float(self.times_s[-1])

    def _segment(self, t: float) -> int:
        return bisect.bisect_right(self.times_s, t) - 1

    def position_m(self, t_s: float) -> float:
        i = self._segment(t_s)
        if i < 0:
            return float(self.values_m[0])
        if i >= len(self.times_s) - 1:
            return float(self.values_m[-1])
        t0, t1 = self.times_s[i], self.times_s[i + 1]
        z0, z1 = self.values_m[i], self.values_m[i + 1]
        return float(z0 + (z1 - z0) * (t_s - t0) / (t1 - t0))

    def rate_m_s(self, t_s: float) -> float:
        i = self._segment(t_s)
        if i < 0 or i >= len(self.times_s) - 1:
            return 0.0
        t0, t1 = self.times_s[i], self.times_s[i + 1]
        return float((self.values_m[i + 1] - self.values_m[i]) / (t1 - t0))

    def breakpoints_s(self) -> tuple[float, ...]:
        return tuple(sorted(set(self.times_s)))


@dataclass(frozen=True)
class Ramp(Reference):
    """r(t) = slope * t for t >= 0 (no final hold)."""

    name: str
    slope_m_s: float

    def position_m(self, t_s: float) -> float:
        return self.slope_m_s * t_s if t_s >= 0 else 0.0

    def rate_m_s(self, t_s: float) -> float:
        return self.slope_m_s if t_s >= 0 else 0.0

    @property
    def r_initial_m(self) -> float:
        return 0.0

    def breakpoints_s(self) -> tuple[float, ...]:
        return (0.0,)


@dataclass(frozen=True)
class SmoothRipple(Reference):
    """Our Z5: raised-cosine rise 0 -> h over t_rise, a sine ripple, then hold at h.

    r = h/2 (1 - cos(pi t / t_rise))          for 0 <= t < t_rise
    r = h + a sin(2 pi (t - t_rise) / period)  for t_rise <= t < t_rise + n period
    """

    name: str = "Z5"
    height_m: float = 1.0
    rise_s: float = 2.0
    ripple_m: float = 0.25
    period_s: float = 2.0
    cycles: int = 2

    @property
    def t_hold_s(self) -> float:  # type: ignore[override]
        return self.rise_s + self.cycles * self.period_s

    def position_m(self, t_s: float) -> float:
        if t_s < 0:
            return 0.0
        if t_s < self.rise_s:
            return 0.5 * self.height_m * (1.0 - math.cos(math.pi * t_s / self.rise_s))
        if t_s < self.t_hold_s:
            return self.height_m + self.ripple_m * math.sin(2 * math.pi * (t_s - self.rise_s) / self.period_s)
        return self.height_m

    def rate_m_s(self, t_s: float) -> float:
        if t_s < 0:
            return 0.0
        if t_s < self.rise_s:
            return 0.5 * self.height_m * math.pi / self.rise_s * math.sin(math.pi * t_s / self.rise_s)
        if t_s < self.t_hold_s:
            w = 2 * math.pi / self.period_s
            return self.ripple_m * w * math.cos(w * (t_s - self.rise_s))
        return 0.0

    def breakpoints_s(self) -> tuple[float, ...]:
        return (0.0, self.rise_s, self.t_hold_s)


def step(amplitude_m: float = 1.0, t0_s: float = 0.0, name: str = "step") -> PiecewiseLinear:
    """A step of amplitude_m at t0_s (Z1 for the unit step)."""
    return PiecewiseLinear(name, (t0_s, t0_s), (0.0, float(amplitude_m)))


def ramp(slope_m_s: float = 1.0, name: str | None = None) -> Ramp:
    """A ramp r = slope t (the paper's x_ref, slopes 1 and 5)."""
    return Ramp(name or f"ramp{slope_m_s:g}", float(slope_m_s))


def figure12(name: str) -> Reference:
    """Reference altitudes Z1..Z5 of Figure 12.

    Figure 12 is not in the paper's text; only Z1 = step is stated.  Our
    definitions (documented assumption):
      Z1 unit step;  Z2 ramp 0 -> 1 m in 1 s, hold;
      Z3 staircase 0 -> 1 m (1 s), hold to 5 s, 1 -> 2 m (1 s), hold;
      Z4 up-and-back 0 -> 2 m in 2 s, hold to 6 s, 2 -> 1 m in 1 s, hold;
      Z5 raised-cosine 0 -> 1 m in 2 s, +-0.25 m ripple for 4 s, hold.
    """
    key = name.upper()
    if key == "Z1":
        return step(1.0, name="Z1")
    if key == "Z2":
        return PiecewiseLinear("Z2", (0.0, 1.0), (0.0, 1.0))
    if key == "Z3":
        return PiecewiseLinear("Z3", (0.0, 1.0, 5.0, 6.0), (0.0, 1.0, 1.0, 2.0))
    if key == "Z4":
        return PiecewiseLinear("Z4", (0.0, 2.0, 6.0, 7.0), (0.0, 2.0, 2.0, 1.0))
    if key == "Z5":
        return SmoothRipple()
    raise ValueError(f"unknown Figure 12 profile {name!r} (expected Z1..Z5)")


REFERENCE_NAMES = ("step", "ramp1", "ramp5", "Z1", "Z2", "Z3", "Z4", "Z5")


def reference_by_name(name: str) -> Reference:
    """'step', 'ramp<slope>' (e.g. ramp1, ramp5) or a Figure 12 name Z1..Z5."""
    if name == "step":
        return step()
    if name.startswith("ramp"):
        try:
            return ramp(float(name[4:] or "1"), name=name)
        except ValueError:
            raise ValueError(f"bad ramp reference {name!r} (use e.g. ramp1, ramp5)") from None
    if name.upper().startswith("Z"):
        return figure12(name)
    raise ValueError(f"unknown reference {name!r}; known: {', '.join(REFERENCE_NAMES)}")


# --- metrics ----------------------------------------------------------------


@dataclass
class LoopMetrics:
    """Per-gain response metrics (arrays of the gains' broadcast shape).

    max_pc_w: max over t of P_c = F v (Eq. 6) [W];  max_pnon = max_pc_w / pg_w.
    max_position_m: the displacement upper bound of Fig. 24 (max x) [m].
    overshoot_m: max of sign(A)(x - r_final) after the reference holds (for a
        ramp: max lead x - r) [m];  overshoot_frac = overshoot_m / |A|.
    max_speed_m_s: max |v| (Fig. 25);  peak_speed_time_s: when it occurs.
    peak_time_s: time of the overshoot peak (Fig. 26); inf without overshoot.
    rise_time_s: 10 % -> 90 % of A; settling_time_s: time after t_hold until x
        stays within settle_band_frac |A| of r_final; inf if not within t_end.
    max_tracking_error_m: max |r - x|;  max_force_n: max |F|.
    """

    reference: str
    pg_w: float
    max_pc_w: np.ndarray
    max_position_m: np.ndarray
    overshoot_m: np.ndarray
    overshoot_frac: np.ndarray
    max_speed_m_s: np.ndarray
    peak_speed_time_s: np.ndarray
    peak_time_s: np.ndarray
    rise_time_s: np.ndarray
    settling_time_s: np.ndarray
    max_tracking_error_m: np.ndarray
    max_force_n: np.ndarray
    final_error_m: np.ndarray
    extras: dict = field(default_factory=dict)

    ARRAYS = ("max_pc_w", "max_position_m", "overshoot_m", "overshoot_frac", "max_speed_m_s",
              "peak_speed_time_s", "peak_time_s", "rise_time_s", "settling_time_s",
              "max_tracking_error_m", "max_force_n", "final_error_m")

    @property
    def max_pnon(self) -> np.ndarray:
        return self.max_pc_w / self.pg_w

    def pnon_at(self, pg_w: float) -> np.ndarray:
        """max P_non for another available power P_g [W] (P_c does not depend on it)."""
        if not (pg_w > 0):
            raise ValueError(f"pg_w must be > 0, got {pg_w!r}")
        return self.max_pc_w / pg_w

    def reshape(self, shape) -> "LoopMetrics":
        kw = {k: np.reshape(getattr(self, k), shape) for k in self.ARRAYS}
        return LoopMetrics(reference=self.reference, pg_w=self.pg_w, extras=self.extras, **kw)

    def at(self, index) -> dict[str, float]:
        """Scalar metrics of one gain pair as a dict (max_pnon included)."""
        out = {k: float(np.asarray(getattr(self, k))[index]) for k in self.ARRAYS}
        out["max_pnon"] = float(np.asarray(self.max_pnon)[index])
        return out


class _Accumulator:
    """Streams the metrics over the time grid for arrays of shape (n,)."""

    def __init__(self, n: int, ref: Reference, config: SimConfig):
        self.ref = ref
        self.cfg = config
        self.hold = ref.t_hold_s
        amp = ref.amplitude_m
        self.has_hold = math.isfinite(self.hold) and math.isfinite(amp) and abs(amp) > 0
        if self.has_hold:
            self.sign = 1.0 if amp > 0 else -1.0
            self.amp = abs(amp)
            self.r0 = ref.r_initial_m
            self.rf = ref.r_final_m
        else:
            rate = ref.rate_m_s(max(0.0, 1e-9))
            self.sign = 1.0 if rate >= 0 else -1.0
            self.amp = math.nan
            self.r0 = ref.r_initial_m
            self.rf = math.nan
        inf = np.full(n, np.inf)
        self.max_p = np.full(n, -np.inf)
        self.max_x = np.full(n, -np.inf)
        self.over = np.zeros(n)
        self.peak_t = np.full(n, np.inf)
        self.max_v = np.zeros(n)
        self.vmax_t = np.zeros(n)
        self.t10 = inf.copy()
        self.t90 = inf.copy()
        self.last_out = np.full(n, -np.inf)
        self.max_err = np.zeros(n)
        self.max_f = np.zeros(n)
        self.final_err = np.zeros(n)
        self.out_at_end = np.zeros(n, dtype=bool)

    def update(self, t: float, x: np.ndarray, v: np.ndarray, f: np.ndarray, r: float) -> None:
        p = f * v
        if self.cfg.power_mode == "abs":
            p = np.abs(p)
        np.maximum(self.max_p, p, out=self.max_p)
        np.maximum(self.max_x, x, out=self.max_x)
        av = np.abs(v)
        better = av > self.max_v
        self.max_v = np.where(better, av, self.max_v)
        self.vmax_t = np.where(better, t, self.vmax_t)
        err = np.abs(r - x)
        np.maximum(self.max_err, err, out=self.max_err)
        np.maximum(self.max_f, np.abs(f), out=self.max_f)
        self.final_err = r - x
        if self.has_hold:
            prog = self.sign * (x - self.r0)
            self.t10 = np.where((prog >= 0.1 * self.amp) & np.isinf(self.t10), t, self.t10)
            self.t90 = np.where((prog >= 0.9 * self.amp) & np.isinf(self.t90), t, self.t90)
            if t >= self.hold:
                lead = self.sign * (x - self.rf)
                higher = lead > self.over
                self.over = np.where(higher, lead, self.over)
                self.peak_t = np.where(higher, t, self.peak_t)
                out = np.abs(x - self.rf) > self.cfg.settle_band_frac * self.amp
                self.last_out = np.where(out, t, self.last_out)
                self.out_at_end = out
        else:
            lead = self.sign * (x - r)
            higher = lead > self.over
            self.over = np.where(higher, lead, self.over)

    def result(self, plant: PlantParams, shape) -> LoopMetrics:
        n = self.max_p.shape[0]
        if self.has_hold:
            rise = np.where(np.isfinite(self.t90), self.t90 - np.where(np.isfinite(self.t10), self.t10, 0.0), np.inf)
            settle = np.where(np.isfinite(self.last_out), self.last_out - self.hold, 0.0)
            settle = np.where(self.out_at_end, np.inf, np.maximum(settle, 0.0))
            # a peak below 0.1 % of the amplitude is numerical, not an overshoot
            peak = np.where(self.over > 1e-3 * self.amp, self.peak_t, np.inf)
            frac = self.over / self.amp
        else:
            rise = np.full(n, np.nan)
            settle = np.full(n, np.nan)
            peak = np.full(n, np.nan)
            frac = np.full(n, np.nan)
        m = LoopMetrics(
            reference=self.ref.name, pg_w=plant.pg_w, max_pc_w=self.max_p, max_position_m=self.max_x,
            overshoot_m=self.over, overshoot_frac=frac, max_speed_m_s=self.max_v,
            peak_speed_time_s=self.vmax_t, peak_time_s=peak, rise_time_s=rise,
            settling_time_s=settle, max_tracking_error_m=self.max_err, max_force_n=self.max_f,
            final_error_m=np.asarray(self.final_err, dtype=float),
        )
        return m.reshape(shape)


# --- dynamics ---------------------------------------------------------------


def _force(kp, ki, kd, x, v, ie, r, rd, limit):
    f = kp * (r - x) + ki * ie + kd * (rd - v)
    if limit is not None:
        f = np.clip(f, -limit, limit)
    return f


def _deriv(kp, ki, kd, x, v, ie, r, rd, plant: PlantParams, limit):
    f = _force(kp, ki, kd, x, v, ie, r, rd, limit)
    dv = (f - plant.drag_k * v * np.abs(v)) / plant.mass_kg
    return v, dv, r - x


def pair_derivative(t_s: float, y, kp: float, ki: float, kd: float, reference: Reference,
                    plant: PlantParams) -> list[float]:
    """d/dt [x, v, integral(e)] for one gain pair (for scipy's solve_ivp)."""
    x, v, ie = y
    r, rd = reference.position_m(t_s), reference.rate_m_s(t_s)
    f = kp * (r - x) + ki * ie + kd * (rd - v)
    if plant.force_limit_n is not None:
        f = min(max(f, -plant.force_limit_n), plant.force_limit_n)
    return [v, (f - plant.drag_k * v * abs(v)) / plant.mass_kg, r - x]


def _gains(kp_f, kd_f, ki_f):
    kp, kd, ki = np.broadcast_arrays(np.asarray(kp_f, float), np.asarray(kd_f, float), np.asarray(ki_f, float))
    for name, a in (("kp_f", kp), ("kd_f", kd), ("ki_f", ki)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: gains must be finite")
        if np.any(a < 0):
            raise ValueError(f"{name}: gains must be >= 0")
    return kp.shape, kp.ravel().copy(), kd.ravel().copy(), ki.ravel().copy()


def simulate_batch(kp_f, kd_f, ki_f=0.0, *, reference: Reference | str | None = None,
                   plant: PlantParams | None = None, config: SimConfig | None = None) -> LoopMetrics:
    """Simulate every gain triple at once and return per-gain :class:`LoopMetrics`.

    kp_f [N/m], kd_f [N s/m], ki_f [N/(m s)] broadcast together (e.g. meshgrids);
    the result arrays have the broadcast shape.  Fixed-step RK4 on
    :func:`time_grid`, states of shape (n_gains,).
    """
    plant = plant or PlantParams()
    config = config or SimConfig()
    ref = reference_by_name(reference) if isinstance(reference, str) else (reference or step())
    shape, kp, kd, ki = _gains(kp_f, kd_f, ki_f)
    n = kp.size
    x = np.zeros(n)
    v = np.zeros(n)
    ie = np.zeros(n)
    lim = plant.force_limit_n
    acc = _Accumulator(n, ref, config)
    grid = time_grid(config, ref)
    t = float(grid[0])
    r, rd = ref.position_m(t), ref.rate_m_s(t)
    acc.update(t, x, v, _force(kp, ki, kd, x, v, ie, r, rd, lim), r)
    for t_next in grid[1:]:
        t_next = float(t_next)
        h = t_next - t
        th = t + 0.5 * h
        r_m, rd_m = ref.position_m(th), ref.rate_m_s(th)
        # k4 sees the left limit at t_next: a kink on the grid belongs to the next step
        t_left = t_next - 1e-9 * max(1.0, abs(t_next))
        r_l, rd_l = ref.position_m(t_left), ref.rate_m_s(t_left)
        k1x, k1v, k1i = _deriv(kp, ki, kd, x, v, ie, r, rd, plant, lim)
        k2x, k2v, k2i = _deriv(kp, ki, kd, x + 0.5 * h * k1x, v + 0.5 * h * k1v, ie + 0.5 * h * k1i,
                               r_m, rd_m, plant, lim)
        k3x, k3v, k3i = _deriv(kp, ki, kd, x + 0.5 * h * k2x, v + 0.5 * h * k2v, ie + 0.5 * h * k2i,
                               r_m, rd_m, plant, lim)
        k4x, k4v, k4i = _deriv(kp, ki, kd, x + h * k3x, v + h * k3v, ie + h * k3i, r_l, rd_l, plant, lim)
        h6 = h / 6.0
        x = x + h6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v = v + h6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        ie = ie + h6 * (k1i + 2 * k2i + 2 * k3i + k4i)
        t = t_next
        r, rd = ref.position_m(t), ref.rate_m_s(t)
        acc.update(t, x, v, _force(kp, ki, kd, x, v, ie, r, rd, lim), r)
    return acc.result(plant, shape)


def metrics_from_trajectory(t_s: np.ndarray, x_m: np.ndarray, v_m_s: np.ndarray, ie_m_s: np.ndarray,
                            kp: float, ki: float, kd: float, *, reference: Reference,
                            plant: PlantParams, config: SimConfig) -> LoopMetrics:
    """The same metrics as :func:`simulate_batch` from one stored trajectory."""
    acc = _Accumulator(1, reference, config)
    lim = plant.force_limit_n
    for i, t in enumerate(t_s):
        t = float(t)
        r, rd = reference.position_m(t), reference.rate_m_s(t)
        x = np.array([x_m[i]])
        v = np.array([v_m_s[i]])
        f = _force(kp, ki, kd, x, v, np.array([ie_m_s[i]]), r, rd, lim)
        acc.update(t, x, v, f, r)
    return acc.result(plant, ())


def integrate_pair_scipy(kp: float, kd: float, ki: float = 0.0, *, reference: Reference,
                         plant: PlantParams, config: SimConfig, rtol: float = 1e-8,
                         atol: float = 1e-10, method: str = "RK45"):
    """One gain pair with ``scipy.integrate.solve_ivp`` on the batch's time grid.

    Returns (t_s, x_m, v_m_s, integral_e_m_s).  The integration is split at the
    reference's breakpoints so the adaptive stepper never straddles a kink.
    """
    from scipy.integrate import solve_ivp

    grid = time_grid(config, reference)
    t_end = float(grid[-1])
    cuts = [0.0] + [b for b in reference.breakpoints_s() if 0.0 < b < t_end] + [t_end]
    y0 = [0.0, 0.0, 0.0]
    parts = []
    for a, b in zip(cuts, cuts[1:]):
        if b <= a:
            continue
        mask = (grid >= a) & ((grid < b) if b < t_end else (grid <= b))
        sol = solve_ivp(pair_derivative, (a, b), y0, method=method, t_eval=grid[mask], rtol=rtol,
                        atol=atol, args=(kp, ki, kd, reference, plant), dense_output=True)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed for kp={kp}, kd={kd}: {sol.message}")
        parts.append(sol.y)
        y0 = list(sol.sol(b))
    y = np.concatenate(parts, axis=1)
    return grid, y[0], y[1], y[2]


def simulate_pair_scipy(kp: float, kd: float, ki: float = 0.0, *, reference: Reference | str | None = None,
                        plant: PlantParams | None = None, config: SimConfig | None = None,
                        rtol: float = 1e-8, atol: float = 1e-10, method: str = "RK45") -> LoopMetrics:
    """The per-pair baseline: :func:`integrate_pair_scipy` + the batch's metrics."""
    plant = plant or PlantParams()
    config = config or SimConfig()
    ref = reference_by_name(reference) if isinstance(reference, str) else (reference or step())
    t, x, v, ie = integrate_pair_scipy(kp, kd, ki, reference=ref, plant=plant, config=config,
                                       rtol=rtol, atol=atol, method=method)
    return metrics_from_trajectory(t, x, v, ie, kp, ki, kd, reference=ref, plant=plant, config=config)
