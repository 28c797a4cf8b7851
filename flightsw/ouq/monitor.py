"""Onboard self-power margin: OUQ bounds on P[P_non > 1] from the live power estimate (Eq. 21-23).

Each :meth:`MarginMonitor.evaluate` call turns an :class:`~flightsw.records.Estimate` into an
OUQ problem and returns a :class:`~flightsw.records.Margin`:

* inputs (independent, bounded, with a mean): the speed-independent consumption
  P_other = P_c - 1/2 rho Cd A v^3 - m a v (from ``pc_bounds_w`` / ``pc_w`` at the present
  speed) and the generated power P_g (``pg_bounds_w`` / ``pg_w``), or with
  ``pg_source="model"`` the PV efficiency eta and irradiance G of P_g = eta G A_PV;
* response: P_non(v) = (P_other + 1/2 rho Cd A v^3 + m a v) / P_g (Section VI), where the
  electrical cost of the drag power is calibrated from the estimate while cruising: the paper's
  1/2 rho Cd A v^3 is mechanical power, and the motors and propellers turn electrical P_c into
  it at an efficiency well below 1, so with only the mechanical drag the certified speed would
  be optimistic.  Above ``calibration_speed_m_s`` the coefficient is (P_c - avionics) / v^3,
  clamped to [1/2 rho Cd A, 1/2 rho Cd A / min_drag_efficiency] (so speed is never predicted
  cheaper than the paper's drag, nor dearer than at the efficiency floor);
* U, L of P[P_non > 1], epsilon from the params, pnon_sup (the epsilon = 0 sup over the box),
  and the certified speed: the largest v with U <= epsilon.

Fast path (the default ``pg_source="estimate"`` with accel >= 0, i.e. every pipeline call):
U, L and pnon_sup come from the exact closed form of :mod:`flightsw.ouq.fast` (two inputs with
a mean each, a half-plane failure set; about 5 us per U), and the certified speed is searched
outward from the previous answer with that U to FAST_SPEED_TOL_M_S (1e-3 m/s; or
``speed_tol_m_s`` when finer), about 10 U evaluations per call.  Other problems (``pg_source=
"model"``, accel < 0) use the general solver of :mod:`flightsw.ouq.bounds`, warm-started from
the previous call's extremal scenarios, and the speed search to ``speed_tol_m_s``.
pnon_sup is ``math.inf`` (never float max) when the P_g interval reaches 0.  The monitor never raises: a degenerate
or unusable estimate (NaN, P_g ~ 0, inverted bounds) gives U = 1 with a note.
The core never reads a clock: the service measures each step's latency around it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightsw.ouq.bounds import BoundResult, Scenario, lower_bound, pnon_sup, upper_bound
from flightsw.ouq.fast import balance_bounds, balance_pnon_sup, balance_upper
from flightsw.ouq.problems import Input, OUQProblem
from flightsw.ouq.responses import RESPONSES, drag_power_w
from flightsw.records import Estimate, Margin
from flightsw.vehicle import Vehicle

#: The margin of a vehicle without PV (``pv.area_m2 = 0``): P_g = 0, so P_non = P_c / P_g > 1 whenever
#: anything is consumed and U = L = 1 exactly; it says "not self-powered", not "retune".
NO_PV_NOTE = ("no solar power: the vehicle has no PV (P_g = 0), so P[P_non > 1] = 1 by definition; "
              "the margin is not a retune signal (P_c is the battery drain)")

# resolution of the certified speed on the fast path (each U there costs a few microseconds)
FAST_SPEED_TOL_M_S = 1e-3


@dataclass(frozen=True)
class MonitorParams:
    """Tuning of the onboard margin monitor.

    epsilon: admissible failure probability of Eq. (21).
    sigma_multiple: input bounds = mean +- k sigma when the estimate's bounds are missing or invalid.
    pg_source: "estimate" (P_g from the estimate) or "model" (eta and irradiance uncertain, P_g = eta G A_PV).
    eta_rel_uncertainty: +- fraction of the vehicle's eta for the "model" source.
    irradiance_bounds_w_m2, irradiance_mean_w_m2: irradiance support and mean for the "model" source.
    speed_bracket_m_s: search interval of the certified speed; speed_tol_m_s its resolution.
    compute_certified_speed: False skips the speed search (U and L only).
    min_pg_w: P_g upper bound below this counts as "no solar power": U = L = 1.
    min_drag_efficiency: floor of the drive efficiency (drag power / electrical power) used when
        calibrating the drag coefficient from the measured P_c; 1 turns calibration off.
    calibration_speed_m_s: calibrate only above this speed [m/s] (below it P_c is not drag).
    """

    epsilon: float = 0.05
    sigma_multiple: float = 3.0
    pg_source: str = "estimate"
    eta_rel_uncertainty: float = 0.25
    irradiance_bounds_w_m2: tuple[float, float] = (600.0, 1000.0)
    irradiance_mean_w_m2: float = 850.0
    speed_bracket_m_s: tuple[float, float] = (0.0, 25.0)
    speed_tol_m_s: float = 0.05
    compute_certified_speed: bool = True
    min_pg_w: float = 1e-3
    min_drag_efficiency: float = 0.15
    calibration_speed_m_s: float = 1.0

    def __post_init__(self) -> None:
        problems = _monitor_params_problems(self)
        if problems:
            raise ValueError("; ".join(f"MonitorParams.{k} {why}" for k, why in problems))


#: Largest irradiance accepted in the monitor's model support [W/m^2] (the solar constant is 1361).
MAX_IRRADIANCE_W_M2 = 2000.0
#: Largest speed the certified-speed search may look at [m/s].
MAX_SPEED_M_S = 200.0


def _monitor_params_problems(p: "MonitorParams") -> list[tuple[str, str]]:
    """(field, why) for every MonitorParams value out of its range."""
    out: list[tuple[str, str]] = []

    def num(name: str, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> None:
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi):
            out.append((name, f"must be a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}"
                              f"{')' if hi_open else ']'}, got {v!r}"))

    def interval(name: str, lo: float, hi: float, *, strict: bool) -> tuple[float, float] | None:
        v = getattr(p, name)
        if not (isinstance(v, (tuple, list)) and len(v) == 2 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
            out.append((name, f"must be two finite numbers (low, high), got {v!r}"))
            return None
        a, b = v
        if not (lo <= a <= hi and lo <= b <= hi):
            out.append((name, f"must lie in [{lo:g}, {hi:g}], got {v!r}"))
            return None
        if a > b or (strict and a == b):
            out.append((name, f"must be ordered low {'<' if strict else '<='} high, got {v!r}"))
            return None
        return float(a), float(b)

    # epsilon = 0 is the strictest (and meaningful: pnon_sup <= 1); 1 or more would switch the margin off
    num("epsilon", 0.0, 1.0, hi_open=True)
    num("sigma_multiple", 0.0, 100.0, lo_open=True)
    if p.pg_source not in ("estimate", "model"):
        out.append(("pg_source", f"must be 'estimate' or 'model', got {p.pg_source!r}"))
    num("eta_rel_uncertainty", 0.0, 1.0, hi_open=True)
    irr = interval("irradiance_bounds_w_m2", 0.0, MAX_IRRADIANCE_W_M2, strict=False)
    num("irradiance_mean_w_m2", 0.0, MAX_IRRADIANCE_W_M2)
    if irr is not None and isinstance(p.irradiance_mean_w_m2, (int, float)) \
            and not irr[0] <= p.irradiance_mean_w_m2 <= irr[1]:
        out.append(("irradiance_mean_w_m2", f"must lie in irradiance_bounds_w_m2 {irr}, "
                                            f"got {p.irradiance_mean_w_m2!r}"))
    br = interval("speed_bracket_m_s", 0.0, MAX_SPEED_M_S, strict=True)
    num("speed_tol_m_s", 0.0, MAX_SPEED_M_S, lo_open=True)
    if br is not None and isinstance(p.speed_tol_m_s, (int, float)) and p.speed_tol_m_s >= br[1] - br[0]:
        out.append(("speed_tol_m_s", f"must be below the speed_bracket_m_s width {br[1] - br[0]:g}, "
                                     f"got {p.speed_tol_m_s!r}"))
    if not isinstance(p.compute_certified_speed, bool):
        out.append(("compute_certified_speed", f"must be true or false, got {p.compute_certified_speed!r}"))
    num("min_pg_w", 0.0, 1e6)
    num("min_drag_efficiency", 0.0, 1.0, lo_open=True)
    num("calibration_speed_m_s", 0.0, MAX_SPEED_M_S, lo_open=True)
    return out


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


def _interval(mean: float, std: float, bounds: tuple[float, float], k: float, floor: float = 0.0
              ) -> tuple[float, float, float] | None:
    """(lower, upper, mean) from the estimate's bounds, else mean +- k std; None when unusable."""
    lo = hi = None
    if bounds is not None and len(bounds) == 2 and _finite(*bounds) and bounds[0] <= bounds[1]:
        lo, hi = float(bounds[0]), float(bounds[1])
    elif _finite(mean, std):
        lo, hi = mean - k * abs(std), mean + k * abs(std)
    if lo is None or hi is None:
        return None
    lo, hi = max(lo, floor), max(hi, floor)
    m = float(mean) if _finite(mean) else 0.5 * (lo + hi)
    return lo, hi, min(max(m, lo), hi)


class MarginMonitor:
    """OUQ margin of the self-power condition, evaluated every time the estimate updates."""

    def __init__(self, vehicle: Vehicle, params: MonitorParams | None = None):
        self.vehicle = vehicle
        self.params = params or MonitorParams()
        self._warm_u: Scenario | None = None
        self._warm_l: Scenario | None = None
        self._last_speed: float | None = None
        self._warm_speed: Scenario | None = None

    def reset(self) -> None:
        self._warm_u = self._warm_l = self._warm_speed = None
        self._last_speed = None

    # -- problem construction
    def _constants(self, v_m_s: float, accel_m_s2: float) -> dict[str, float]:
        veh = self.vehicle
        return {"v_m_s": float(v_m_s), "rho_kg_m3": veh.air_density_kg_m3, "cd": veh.hull.drag_coefficient,
                "area_m2": veh.hull.frontal_area_m2, "mass_kg": veh.mass_kg, "accel_m_s2": float(accel_m_s2)}

    def _speed_accel(self, speed_m_s: float | None, accel_m_s2: float) -> tuple[float, float]:
        v_now = float(speed_m_s) if speed_m_s is not None and _finite(speed_m_s) else 0.0
        accel = float(accel_m_s2) if _finite(accel_m_s2) else 0.0
        return max(v_now, 0.0), accel

    def _drag_k(self, estimate: Estimate, v_now: float) -> float:
        """Electrical drag-power coefficient k [W s^3/m^3]: P_drag(v) = k v^3 (see module doc)."""
        veh, p = self.vehicle, self.params
        k_mech = 0.5 * veh.air_density_kg_m3 * veh.hull.drag_coefficient * veh.hull.frontal_area_m2
        pc = getattr(estimate, "pc_w", None)
        if v_now < p.calibration_speed_m_s or not _finite(pc) or p.min_drag_efficiency >= 1.0:
            return k_mech
        k_meas = (float(pc) - veh.avionics_power_w) / v_now ** 3
        return min(max(k_mech, k_meas), k_mech / p.min_drag_efficiency)

    def _pc_other(self, estimate: Estimate, moving_w: float) -> tuple[float, float, float] | None:
        """(lower, upper, mean) of P_other = P_c - moving_w [W], moving_w = 1/2 rho Cd A v^3 + m a v at
        the present speed: the speed-dependent part of P_c, so that P_non(v) can be predicted."""
        pc = _interval(estimate.pc_w, estimate.pc_std_w, estimate.pc_bounds_w, self.params.sigma_multiple)
        if pc is None:
            return None
        lo, hi, m = pc
        lo, hi, m = max(lo - moving_w, 0.0), max(hi - moving_w, 0.0), max(m - moving_w, 0.0)
        return lo, hi, min(max(m, lo), hi)

    def problem(self, estimate: Estimate, *, speed_m_s: float | None = None, accel_m_s2: float = 0.0
                ) -> tuple[OUQProblem | None, str]:
        """The OUQ problem for this estimate, or (None, reason) when it is unusable."""
        p = self.params
        v_now, accel = self._speed_accel(speed_m_s, accel_m_s2)
        c = self._constants(v_now, accel)
        veh = self.vehicle
        c["cd"] = self._drag_k(estimate, v_now) / (0.5 * veh.air_density_kg_m3 * veh.hull.frontal_area_m2)
        moving = float(drag_power_w(v_now, rho_kg_m3=c["rho_kg_m3"], cd=c["cd"], area_m2=c["area_m2"])) \
            + c["mass_kg"] * accel * v_now
        pco = self._pc_other(estimate, moving)
        if pco is None:
            return None, "consumed power estimate unusable"
        other = Input("pc_other_w", *pco)
        if p.pg_source == "model":
            veh = self.vehicle
            eta = veh.pv.efficiency
            d = abs(p.eta_rel_uncertainty) * eta
            glo, ghi = p.irradiance_bounds_w_m2
            if ghi * (eta + d) * veh.pv.area_m2 < p.min_pg_w:
                return None, "no solar power (model)"
            inputs = (Input("avionics_w", other.lower, other.upper, other.mean),
                      Input("eta", max(eta - d, 0.0), eta + d, eta),
                      Input("irradiance_w_m2", max(glo, 0.0), ghi, min(max(p.irradiance_mean_w_m2, glo), ghi)))
            consts = dict(c, pv_area_m2=veh.pv.area_m2)
            return OUQProblem(inputs=inputs, response=RESPONSES["steady_flight"], constants=consts,
                              threshold=1.0, epsilon=p.epsilon), ""
        pg = self._pg(estimate)
        if isinstance(pg, str):
            return None, pg
        inputs = (other, Input("pg_w", pg[0], pg[1], pg[2]))
        return OUQProblem(inputs=inputs, response=RESPONSES["power_balance"], constants=c,
                          threshold=1.0, epsilon=p.epsilon), ""

    def _pg(self, estimate: Estimate) -> tuple[float, float, float] | str:
        """(lower, upper, mean) of P_g from the estimate [W], or the reason it is unusable."""
        p = self.params
        pg = _interval(estimate.pg_w, estimate.pg_std_w, estimate.pg_bounds_w, p.sigma_multiple)
        if pg is None:
            return "generated power estimate unusable"
        if pg[1] < p.min_pg_w:
            return f"no solar power (P_g <= {pg[1]:.3g} W)"
        return pg

    # -- evaluation
    def evaluate(self, estimate: Estimate, *, speed_m_s: float | None = None, accel_m_s2: float = 0.0) -> Margin:
        """U, L of P[P_non > 1], pnon_sup and the certified speed at this estimate (never raises).

        pnon_sup is ``math.inf`` when the sup is unbounded (the P_g interval reaches 0).
        """
        t_s = getattr(estimate, "t_s", float("nan"))
        eps = self.params.epsilon
        if not self.vehicle.has_pv:
            return Margin(t_s=t_s, upper_bound=1.0, lower_bound=1.0, epsilon=eps, pnon_sup=math.inf, ok=False,
                          certified_speed_m_s=None, certified=True, note=NO_PV_NOTE)
        try:
            fast = self._evaluate_fast(estimate, speed_m_s, accel_m_s2)
            if fast is not None:
                return fast
            prob, why = self.problem(estimate, speed_m_s=speed_m_s, accel_m_s2=accel_m_s2)
            if prob is None:
                return self._unusable(t_s, why)
            u = upper_bound(prob, warm_start=self._warm_u)
            low = lower_bound(prob, warm_start=self._warm_l)
            self._warm_u, self._warm_l = u.scenario, low.scenario
            sup, _, _ = pnon_sup(prob)
            speed = self._certified_speed(prob) if self.params.compute_certified_speed else None
            notes = []
            if estimate.degraded:
                notes.append(f"estimate degraded: {estimate.degraded_reason}")
            if not u.certified:
                notes.append(f"U numerical, rigorous <= {u.rigorous:.4g}")
            return Margin(t_s=t_s, upper_bound=u.value, lower_bound=low.value, epsilon=eps,
                          pnon_sup=_sup_value(sup), ok=u.value <= eps, certified_speed_m_s=speed,
                          certified=u.certified and low.certified, note="; ".join(notes))
        except Exception as exc:  # noqa: BLE001 - the onboard loop must keep running
            self.reset()
            return Margin(t_s=t_s, upper_bound=1.0, lower_bound=0.0, epsilon=eps, pnon_sup=math.inf,
                          ok=False, certified_speed_m_s=None, certified=False,
                          note=f"OUQ failed: {type(exc).__name__}: {exc}")

    def _unusable(self, t_s: float, why: str) -> Margin:
        nosun = why.startswith("no solar")
        return Margin(t_s=t_s, upper_bound=1.0, lower_bound=1.0 if nosun else 0.0, epsilon=self.params.epsilon,
                      pnon_sup=math.inf, ok=False, certified_speed_m_s=None, certified=nosun, note=why)

    # -- the exact fast path (flightsw.ouq.fast): P_g from the estimate, accel >= 0
    def fast_path_applies(self, speed_m_s: float | None = None, accel_m_s2: float = 0.0) -> bool:
        """True when :meth:`evaluate` uses the closed form of :mod:`flightsw.ouq.fast` for these arguments."""
        p = self.params
        _, accel = self._speed_accel(speed_m_s, accel_m_s2)
        veh = self.vehicle
        return (p.pg_source == "estimate" and accel >= 0.0 and p.speed_bracket_m_s[0] >= 0.0
                and veh.mass_kg >= 0.0 and veh.air_density_kg_m3 * veh.hull.drag_coefficient
                * veh.hull.frontal_area_m2 >= 0.0)

    def _evaluate_fast(self, estimate: Estimate, speed_m_s: float | None, accel_m_s2: float) -> Margin | None:
        """The same Margin as the general solver, from the exact two-input closed form; None: not applicable.

        Applies to pg_source "estimate" with accel >= 0 (then D(v) = 1/2 rho Cd A v^3 + m a v >= 0
        and the failure set is the half-plane of :mod:`flightsw.ouq.fast`).
        """
        if not self.fast_path_applies(speed_m_s, accel_m_s2):
            return None
        t_s = getattr(estimate, "t_s", float("nan"))
        p = self.params
        v_now, accel = self._speed_accel(speed_m_s, accel_m_s2)
        veh = self.vehicle
        k = self._drag_k(estimate, v_now)
        ma = veh.mass_kg * accel
        d_now = k * v_now ** 3 + ma * v_now
        pco = self._pc_other(estimate, d_now)
        if pco is None:
            return self._unusable(t_s, "consumed power estimate unusable")
        pg = self._pg(estimate)
        if isinstance(pg, str):
            return self._unusable(t_s, pg)
        a1, b1, m1 = pco
        a2, b2, m2 = pg
        u, low = balance_bounds(a1, m1, b1, a2, m2, b2, d_now)
        speed = None
        if p.compute_certified_speed:
            eps = p.epsilon

            def good(v: float) -> bool:
                return balance_upper(a1, m1, b1, a2, m2, b2, k * v ** 3 + ma * v) <= eps

            speed = self._search_speed(good, min(max(p.speed_tol_m_s, 1e-6), FAST_SPEED_TOL_M_S))
        note = f"estimate degraded: {estimate.degraded_reason}" if estimate.degraded else ""
        sup = balance_pnon_sup(a1, m1, b1, a2, m2, b2, d_now)
        return Margin(t_s=t_s, upper_bound=u, lower_bound=low, epsilon=p.epsilon, pnon_sup=sup,
                      ok=u <= p.epsilon, certified_speed_m_s=speed, certified=True, note=note)

    # -- the general path
    def _u(self, prob: OUQProblem, v: float) -> BoundResult:
        r = upper_bound(prob.with_constant("v_m_s", v), warm_start=self._warm_speed)
        self._warm_speed = r.scenario
        return r

    def _certified_speed(self, prob: OUQProblem) -> float | None:
        """Largest cruise speed with U <= epsilon (general solver), searched outward from the previous answer."""
        eps = self.params.epsilon
        self._warm_speed = self._warm_u

        def good(v: float) -> bool:
            return self._u(prob, v).value <= eps

        return self._search_speed(good, max(self.params.speed_tol_m_s, 1e-6))

    def _search_speed(self, good, tol: float) -> float | None:
        """Largest v in the speed bracket with good(v) (U nondecreasing in v), to ``tol``.

        Starts from the previous answer: steps of tol, 2 tol, 4 tol, ... outward until the
        answer is bracketed, then bisects; a cold start bisects the whole bracket.
        """
        lo, hi = self.params.speed_bracket_m_s
        start = self._last_speed
        if start is None or not (lo <= start <= hi):
            if not good(lo):
                self._last_speed = None
                return None
            if good(hi):
                self._last_speed = hi
                return hi
            g, b = lo, hi
        else:
            step = tol
            if good(start):
                g, b = start, None
                while b is None:
                    x = min(g + step, hi)
                    if good(x):
                        g = x
                        if x >= hi:
                            self._last_speed = hi
                            return hi
                        step *= 2
                    else:
                        b = x
            else:
                b, g = start, None
                while g is None:
                    x = max(b - step, lo)
                    if good(x):
                        g = x
                    else:
                        b = x
                        if x <= lo:
                            self._last_speed = None
                            return None
                        step *= 2
        while b - g > tol:
            mid = 0.5 * (g + b)
            if good(mid):
                g = mid
            else:
                b = mid
        self._last_speed = g
        return g


def _sup_value(sup: float) -> float:
    """P_non,sup as a float; an unbounded sup (no P_g at the box corner) is math.inf, never float max."""
    s = float(sup)
    return math.inf if (math.isnan(s) or s >= 1.7976931348623157e308) else s
