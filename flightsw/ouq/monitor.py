"""Onboard self-power margin: OUQ bounds on P[P_non > 1] from the live power estimate (Eq. 21-23).

Each :meth:`MarginMonitor.evaluate` call turns an :class:`~flightsw.records.Estimate` into an
OUQ problem and returns a :class:`~flightsw.records.Margin`:

* inputs (independent, bounded, with a mean): the speed-independent consumption
  P_other = P_c - 1/2 rho Cd A v^3 - m a v (from ``pc_bounds_w`` / ``pc_w`` at the present
  speed) and the generated power P_g (``pg_bounds_w`` / ``pg_w``), or with
  ``pg_source="model"`` the PV efficiency eta and irradiance G of P_g = eta G A_PV;
* response: P_non(v) = (P_other + 1/2 rho Cd A v^3 + m a v) / P_g (Section VI);
* U, L of P[P_non > 1], epsilon from the params, pnon_sup (the epsilon = 0 sup over the box),
  and the certified speed: the largest v with U <= epsilon.

Each solve is warm-started from the previous call's extremal scenarios (and the
certified speed search from the previous speed).  The monitor never raises: a degenerate
or unusable estimate (NaN, P_g ~ 0, inverted bounds) gives U = 1 with a note.
The core never reads a clock, so ``Margin.solve_ms`` is left 0 for the caller to fill.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightsw.ouq.bounds import BoundResult, Scenario, lower_bound, pnon_sup, upper_bound
from flightsw.ouq.problems import Input, OUQProblem
from flightsw.ouq.responses import RESPONSES, drag_power_w
from flightsw.records import Estimate, Margin
from flightsw.vehicle import Vehicle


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

    def problem(self, estimate: Estimate, *, speed_m_s: float | None = None, accel_m_s2: float = 0.0
                ) -> tuple[OUQProblem | None, str]:
        """The OUQ problem for this estimate, or (None, reason) when it is unusable."""
        p = self.params
        v_now = float(speed_m_s) if speed_m_s is not None and _finite(speed_m_s) else 0.0
        v_now = max(v_now, 0.0)
        accel = float(accel_m_s2) if _finite(accel_m_s2) else 0.0
        c = self._constants(v_now, accel)
        pc = _interval(estimate.pc_w, estimate.pc_std_w, estimate.pc_bounds_w, p.sigma_multiple)
        if pc is None:
            return None, "consumed power estimate unusable"
        # the speed-dependent part of P_c at the present speed, so that P_non(v) can be predicted
        moving = float(drag_power_w(v_now, rho_kg_m3=c["rho_kg_m3"], cd=c["cd"], area_m2=c["area_m2"])) \
            + c["mass_kg"] * accel * v_now
        lo, hi, m = (max(x - moving, 0.0) for x in pc)
        other = Input("pc_other_w", lo, hi, min(max(m, lo), hi))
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
        pg = _interval(estimate.pg_w, estimate.pg_std_w, estimate.pg_bounds_w, p.sigma_multiple)
        if pg is None:
            return None, "generated power estimate unusable"
        if pg[1] < p.min_pg_w:
            return None, f"no solar power (P_g <= {pg[1]:.3g} W)"
        inputs = (other, Input("pg_w", pg[0], pg[1], pg[2]))
        return OUQProblem(inputs=inputs, response=RESPONSES["power_balance"], constants=c,
                          threshold=1.0, epsilon=p.epsilon), ""

    # -- evaluation
    def evaluate(self, estimate: Estimate, *, speed_m_s: float | None = None, accel_m_s2: float = 0.0) -> Margin:
        """U, L of P[P_non > 1], pnon_sup and the certified speed at this estimate (never raises)."""
        t_s = getattr(estimate, "t_s", float("nan"))
        eps = self.params.epsilon
        try:
            prob, why = self.problem(estimate, speed_m_s=speed_m_s, accel_m_s2=accel_m_s2)
            if prob is None:
                return Margin(t_s=t_s, upper_bound=1.0, lower_bound=1.0 if why.startswith("no solar") else 0.0,
                              epsilon=eps, pnon_sup=float("inf"), ok=False, certified_speed_m_s=None,
                              certified=why.startswith("no solar"), note=why)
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
                          pnon_sup=float(sup), ok=u.value <= eps, certified_speed_m_s=speed,
                          certified=u.certified and low.certified, note="; ".join(notes))
        except Exception as exc:  # noqa: BLE001 - the onboard loop must keep running
            self.reset()
            return Margin(t_s=t_s, upper_bound=1.0, lower_bound=0.0, epsilon=eps, pnon_sup=float("inf"),
                          ok=False, certified_speed_m_s=None, certified=False,
                          note=f"OUQ failed: {type(exc).__name__}: {exc}")

    def _u(self, prob: OUQProblem, v: float) -> BoundResult:
        r = upper_bound(prob.with_constant("v_m_s", v), warm_start=self._warm_speed)
        self._warm_speed = r.scenario
        return r

    def _certified_speed(self, prob: OUQProblem) -> float | None:
        """Largest cruise speed with U <= epsilon, searched outward from the previous answer."""
        lo, hi = self.params.speed_bracket_m_s
        tol = max(self.params.speed_tol_m_s, 1e-6)
        eps = self.params.epsilon
        self._warm_speed = self._warm_u

        def good(v: float) -> bool:
            return self._u(prob, v).value <= eps

        start = self._last_speed if self._last_speed is not None else None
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
