"""The infinite-endurance certificate in the OUQ framework of Eq. (21)-(23) (issue 17).

U = sup P[min SoC < reserve] and L = inf P[...] over the admissible product measures of the
uncertain inputs (clearness with bounds and a mean; consumption factor, eta and battery energy with
bounds and optionally a mean), computed by flightsw.ouq.bounds on the registered response
``endurance_soc_deficit`` (threshold 0).  The response is monotone in every input (battery.py), so a
bound meets the reduction solver's rigorous bracket whenever a single input carries a mean
constraint (the closed form sup P[X < t] for one mean-constrained input; inputs with bounds only
sit at their worst corner, which is exact for a monotone response): then the bracket's width is 0.
With several mean-constrained inputs flightsw.ouq.bounds' own bracket can be trivial (<= 1), so the
certificate runs the branch and bound of bracket.py (each mean-constrained input two Diracs, the
reduction theorem) from the solver's optimum as incumbent, until the rigorous bracket on U and on
L is no wider than ``BRACKET_WIDTH``; the result's ``upper_bound`` is attained by its scenario and
``upper_bound_max`` is the rigorous upper end (``tolerance`` says how wide; ``notes`` say when the
box budget ran out first).

The certificate is the model's at its time step.  The full-battery cap is applied at step ends, so
a long step is optimistic where a step holds both a surplus and a deficit (sunset: the fine loop
curtails the surplus and then discharges): against sim_hil/days.py's 60 s loop the minimum SoC over
three days at Brunel came out up to 0.05 (June) and 0.08 (December) high at 3600 s, within 1e-3 at
the command's default 600 s.  Certify at 600 s or finer.

Inverse questions: the largest airspeed (station-keeping wind or cruise speed) with U <= epsilon,
by flightsw.ouq.bounds.inverse_solve on the constant ``airspeed_m_s`` (its answer re-certified by
the bracket when several inputs carry a mean); the window of days of the year at a latitude with
U <= epsilon (earliest and latest start date), by a scan over the year refined to the day; and the
latitude x day-of-year map (:func:`perpetual_map`).
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
from dataclasses import dataclass
from typing import Any, Mapping

from flightsw.endurance.bracket import lower_bracket, upper_bracket
from flightsw.endurance.model import EnduranceError, EnduranceSpec, range_problem
from flightsw.endurance.response import GEOMETRY_CODES, _SPEC_NUMERIC
from flightsw.ouq.bounds import OUQResult, inverse_solve, solve
from flightsw.ouq.problems import Input, InverseSpec, OUQProblem, ProblemError

UNCERTAIN_KEYS = ("clearness", "consumption_factor", "eta", "battery_wh")
#: the width the certificate's bracket on U and on L is refined to (issue 17: no wider than 1e-3)
BRACKET_WIDTH = 5e-4
#: box budget of the branch and bound per bound (a problem it cannot close reports the bracket reached
#: in ``notes``): two or three mean-constrained inputs take 35-700 boxes (<= 0.35 s) on the Brunel
#: cases; all four at 600-3600 s steps 27,000-32,000 boxes to 5e-4 (the sphere at 51.5 N, 2.0-2.1 m/s:
#: 5.6-11.7 s of CPU), since the split rule weighs each side by the box's gap (bracket.py)
BRACKET_MAX_BOXES = 50_000
#: the coarsest step the certificate is trusted at [s]; coarser ones say how optimistic they were measured
COARSEST_TRUSTED_STEP_S = 600.0
COARSE_STEP_NOTE = ("step {step:g} s > 600 s: the model is optimistic at coarse steps (minimum SoC up to 0.05 "
                    "(June) and 0.08 (December) high at 3600 s against sim_hil/days.py's 60 s loop at Brunel): "
                    "certify at 600 s or finer")


@dataclass(frozen=True)
class Uncertainty:
    """An uncertain input: bounds and an optional mean (same units as the spec field)."""

    lower: float
    upper: float
    mean: float | None = None


def constants_of(spec: EnduranceSpec) -> dict[str, float]:
    d = spec.date
    c = {"year": float(d.year), "month": float(d.month), "day": float(d.day),
         "pv_geometry_code": float(GEOMETRY_CODES.index(spec.pv_geometry))}
    c.update({k: float(getattr(spec, k)) for k in _SPEC_NUMERIC})
    return c


def build_problem(spec: EnduranceSpec, uncertain: Mapping[str, Uncertainty], *, epsilon: float = 0.0,
                  name: str = "") -> OUQProblem:
    """The OUQProblem of the certificate; errors name ``uncertain.<input>``."""
    from flightsw.ouq.responses import RESPONSES
    spec.validated()
    inputs = []
    for k, u in uncertain.items():
        if k not in UNCERTAIN_KEYS:
            raise EnduranceError(f"uncertain.{k}: not an uncertain input (known: {', '.join(UNCERTAIN_KEYS)})")
        for label, v in (("lower", u.lower), ("upper", u.upper)) + ((("mean", u.mean),) if u.mean is not None else ()):
            why = range_problem(k, v)
            if why:
                raise EnduranceError(f"uncertain.{k}.{label}: {why}")
        try:
            inputs.append(Input(k, float(u.lower), float(u.upper), None if u.mean is None else float(u.mean)))
        except ProblemError as exc:
            raise EnduranceError(f"uncertain.{exc}") from None
    if not inputs:
        raise EnduranceError("uncertain: at least one uncertain input is needed")
    c = constants_of(spec)
    for k in list(c):
        if k in uncertain:
            del c[k]
    for k in UNCERTAIN_KEYS:
        if k not in uncertain:
            c[k] = float(getattr(spec, k))
    return OUQProblem(tuple(inputs), RESPONSES["endurance_soc_deficit"], c, threshold=0.0, epsilon=epsilon,
                      name=name or "endurance")


@dataclass(frozen=True)
class Certificate:
    result: OUQResult
    epsilon: float

    @property
    def upper(self) -> float:
        return self.result.upper_bound

    @property
    def holds(self) -> bool:
        """Perpetual flight certified: the rigorous upper limit of U is within epsilon."""
        return self.result.upper_bound_max <= self.epsilon

    def to_dict(self) -> dict[str, Any]:
        d = self.result.to_dict()
        d.update({"epsilon": self.epsilon, "certified_perpetual": self.holds,
                  "bracket_upper": [self.result.upper_bound, self.result.upper_bound_max],
                  "bracket_lower": [self.result.lower_bound_min, self.result.lower_bound],
                  "bracket_width": self.result.tolerance})
        return d


def certify(spec: EnduranceSpec, uncertain: Mapping[str, Uncertainty], *, epsilon: float = 0.0,
            thorough: bool = True) -> Certificate:
    """U, L, the extremal scenario and the rigorous bracket: flightsw.ouq.bounds.solve (the onboard
    search first; its thorough multi-start only when that is not certified), then the branch and
    bound of :func:`bracketed` on a bound that is still not certified (several mean constraints)."""
    p = build_problem(spec, uncertain, epsilon=epsilon)
    r = solve(p, thorough=False)          # exact per-input steps: certified with one mean constraint
    if thorough and not r.certified and sum(i.mean is not None for i in p.inputs) <= 1:
        r = solve(p, warm_start=r, thorough=True)
    r = bracketed(p, r)
    if spec.step_s > COARSEST_TRUSTED_STEP_S:
        r = dataclasses.replace(r, notes=tuple(r.notes) + (COARSE_STEP_NOTE.format(step=spec.step_s),))
    return Certificate(r, epsilon)


def bracketed(problem: OUQProblem, result: OUQResult, *, width: float = BRACKET_WIDTH,
              max_boxes: int = BRACKET_MAX_BOXES) -> OUQResult:
    """``result`` with the rigorous branch-and-bound bracket (bracket.py) on each bound that the
    solver could not certify (several mean-constrained inputs); the solver's optimum is the incumbent."""
    changes: dict[str, Any] = {}
    notes = [n for n in result.notes if not n.startswith("numerical optimum")]
    for label, done, search, value, scen, fields in (
            ("U", result.certified_upper, upper_bracket, result.upper_bound, result.upper_scenario,
             ("upper_bound", "upper_scenario", "upper_bound_max", "certified_upper")),
            ("L", result.certified_lower, lower_bracket, result.lower_bound, result.lower_scenario,
             ("lower_bound", "lower_scenario", "lower_bound_min", "certified_lower"))):
        if done:
            continue
        b = search(problem, incumbent=value, incumbent_scenario=scen, width=width, max_boxes=max_boxes)
        attained, rigorous = (b.lower, b.upper) if label == "U" else (b.upper, b.lower)
        changes.update(zip(fields, (attained, b.scenario, rigorous, b.converged and b.width <= width)))
        notes.append(f"{label}: branch and bound, {b.boxes} boxes, rigorous bracket [{b.lower:.6g}, {b.upper:.6g}]"
                     + ("" if b.converged else " (box budget reached)"))
    if not changes:
        return result
    return dataclasses.replace(result, notes=tuple(notes), **changes)


def largest_airspeed(spec: EnduranceSpec, uncertain: Mapping[str, Uncertainty], *, epsilon: float = 0.0,
                     bracket: tuple[float, float] = (0.0, 15.0), tol: float = 0.01):
    """Largest airspeed [m/s] (station-keeping wind, or cruise speed) with U <= epsilon.

    Bisection on U in the airspeed (the consumption grows with it; the airspeed also cools the cells,
    a smaller effect, so U is assumed nondecreasing in it); ``certified`` in the answer means the
    rigorous bracket at that speed is within epsilon.
    """
    s = spec.replace(night_airspeed_m_s=-1.0)
    p = build_problem(s, uncertain, epsilon=epsilon)
    r = inverse_solve(p, epsilon=epsilon, spec=InverseSpec("airspeed_m_s", "max", bracket, tol))
    if r.value is not None and not r.certified:
        # several mean constraints: the solver's own bracket is trivial; the certificate's is not
        c = certify(s.replace(airspeed_m_s=r.value), uncertain, epsilon=epsilon, thorough=False)
        r = dataclasses.replace(r, certified=c.holds, note=f"{r.note}; at the answer the branch-and-bound "
                                f"bracket gives U <= {c.result.upper_bound_max:.4g}")
    return r


def date_window(spec: EnduranceSpec, uncertain: Mapping[str, Uncertainty], *, epsilon: float = 0.0,
                step_days: int = 7) -> dict[str, Any]:
    """Days of the year (spec.date's year) with U <= epsilon at spec's latitude: earliest and latest
    day of the window around the local summer solstice, refined to the day at both ends."""
    year = spec.date.year

    def ok(doy: int) -> bool:
        d = _dt.date(year, 1, 1) + _dt.timedelta(days=doy - 1)
        c = certify(spec.replace(date=d), uncertain, epsilon=epsilon, thorough=False)
        return c.holds

    solstice = 172 if spec.lat_deg >= 0 else 355
    n_days = 366 if _dt.date(year, 12, 31).timetuple().tm_yday == 366 else 365
    if not ok(solstice):
        return {"solstice_ok": False, "earliest": None, "latest": None, "all_year": False, "days": 0}

    def walk(direction: int) -> int | None:
        last_ok, k = solstice, solstice
        for _ in range(n_days // step_days + 1):
            k2 = k + direction * step_days
            if abs(k2 - solstice) >= n_days // 2:
                return None
            if not ok((k2 - 1) % n_days + 1):
                lo, hi = k, k2
                while abs(hi - lo) > 1:
                    mid = (lo + hi) // 2
                    if ok((mid - 1) % n_days + 1):
                        lo = mid
                    else:
                        hi = mid
                return lo
            last_ok, k = k2, k2
        return last_ok

    late, early = walk(+1), walk(-1)
    if late is None or early is None:
        return {"solstice_ok": True, "earliest": None, "latest": None, "all_year": True, "days": n_days}

    def as_date(k: int) -> str:
        return (_dt.date(year, 1, 1) + _dt.timedelta(days=(k - 1) % n_days)).isoformat()
    return {"solstice_ok": True, "earliest": as_date(early), "latest": as_date(late), "all_year": False,
            "days": late - early + 1}


def perpetual_map(spec: EnduranceSpec, uncertain: Mapping[str, Uncertainty], *, lats_deg, days_of_year,
                  epsilon: float = 0.0) -> dict[str, Any]:
    """The latitude x day-of-year map of the certificate: at every (latitude, day of spec.date's
    year) the spec's horizon and profile from that day, U's attained value and rigorous upper end,
    and whether perpetual flight is certified (rigorous U <= epsilon).  Pure: lists, no files."""
    year = spec.date.year
    lats, doys = [float(x) for x in lats_deg], [int(d) for d in days_of_year]
    u, u_max, holds = [], [], []
    for lat in lats:
        row_u, row_max, row_ok = [], [], []
        for doy in doys:
            d = _dt.date(year, 1, 1) + _dt.timedelta(days=doy - 1)
            c = certify(spec.replace(lat_deg=lat, date=d), uncertain, epsilon=epsilon, thorough=False)
            row_u.append(c.result.upper_bound)
            row_max.append(c.result.upper_bound_max)
            row_ok.append(c.holds)
        u.append(row_u)
        u_max.append(row_max)
        holds.append(row_ok)
    return {"lat_deg": lats, "day_of_year": doys, "year": year, "epsilon": epsilon, "upper_bound": u,
            "upper_bound_max": u_max, "certified_perpetual": holds}
