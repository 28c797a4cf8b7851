"""Optimal bounds U(A), L(A) on P[P_non > threshold] (Section V, Eq. 21-23).

Method (Owhadi, Scovel, Sullivan, McKerns, Ortiz, "Optimal Uncertainty
Quantification", SIAM Review 55(2), 2013): with independent inputs and n_j
generalized-moment constraints on mu_j, the extremum over the admissible set
is attained by product measures whose factor mu_j is a mixture of at most
n_j + 1 Dirac masses.  Here n_j is 0 (bounds only: one Dirac) or 1 (a mean
constraint: two Diracs), so each input is a pair of support points and a
weight, the weight fixed by the mean.

Optimisation.  With the other inputs' Dirac mixtures fixed, the failure
probability is ``E_{mu_j}[g_j(X_j)]`` with ``g_j`` a step function (the
weighted indicator over the other inputs' support combinations), and the
optimum over mu_j with E[X_j] = m_j is the concave (for U) or convex (for L)
envelope of ``g_j`` at ``m_j``, whose vertices are the jump points of ``g_j``
and the ends of the interval.  The jumps are the threshold crossings
``P_non(x_j, others) = threshold``: closed-form from the response when it can
(``Response.solve_for``), else bracketed numerically (monotone inputs: one
crossing in [a_j, b_j]; other inputs: sign changes on a grid, then bisection).
So every per-input step is exact, and block-coordinate ascent over the inputs
is run from several starts (plus the warm start).

Certification.  For a response monotone in every input the failure set is an
upper/lower set and each bound has a rigorous bracket:
``U <= min_j sup_{mu_j} mu_j[P_non(X_j, worst corner of the others) > t]`` and
``L >= max_j inf_{mu_j} mu_j[P_non(X_j, best corner of the others) > t]``,
each solved exactly.  ``certified`` means the scenario found meets that
bracket (always the case with a single mean-constrained input, where it is the
closed form, e.g. sup P[eta <= t] = (b - m) / (b - t) for a <= t < m), or the
bound is 0 or 1 and attained.  Otherwise the result is the best numerical
optimum found, reported with ``tolerance`` = the width of the rigorous bracket
(1.0 when there is none, for a non-monotone response).

U is a supremum of P[P_non > t] over an open failure set: the extremal
scenario puts support points exactly on the threshold, and the value is
approached by moving them an arbitrarily small distance into failure.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from flightsw.ouq.problems import Input, InverseSpec, OUQProblem

_REL_F_TOL = 1e-11    # relative tolerance on the threshold (closure for U, open set for L)
_IMPROVE_TOL = 1e-13  # coordinate ascent: smallest accepted improvement
_NUDGE = 1e-12        # relative nudge of a closed-form root toward the failing side


@dataclass(frozen=True)
class Scenario:
    """An extremal scenario: per input, support points and weights (a product of Dirac mixtures)."""

    points: Mapping[str, tuple[float, ...]]
    weights: Mapping[str, tuple[float, ...]]
    probability: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "probability": self.probability,
            "inputs": {k: {"points": list(self.points[k]), "weights": list(self.weights[k])}
                       for k in self.points},
        }

    def mean(self, name: str) -> float:
        return float(np.dot(self.points[name], self.weights[name]))


@dataclass(frozen=True)
class OUQResult:
    """Bounds L(A) <= P[P_non > threshold] <= U(A) with their extremal scenarios (Eq. 23)."""

    upper_bound: float
    lower_bound: float
    upper_scenario: Scenario
    lower_scenario: Scenario
    certified_upper: bool
    certified_lower: bool
    upper_bound_max: float     # rigorous: the true U is in [upper_bound, upper_bound_max]
    lower_bound_min: float     # rigorous: the true L is in [lower_bound_min, lower_bound]
    pnon_sup: float            # epsilon = 0 case: sup of P_non over the box
    pnon_sup_at: Mapping[str, float]
    pnon_sup_certified: bool
    threshold: float
    evaluations: int = 0
    notes: tuple[str, ...] = ()

    @property
    def certified(self) -> bool:
        return self.certified_upper and self.certified_lower

    @property
    def tolerance(self) -> float:
        """Width of the rigorous bracket on the worse of the two bounds (0 when certified)."""
        return max(self.upper_bound_max - self.upper_bound, self.lower_bound - self.lower_bound_min, 0.0)

    @property
    def extremal_scenario(self) -> Scenario:
        return self.upper_scenario

    def to_dict(self) -> dict[str, Any]:
        return {
            "upper_bound": self.upper_bound,
            "lower_bound": self.lower_bound,
            "certified": self.certified,
            "certified_upper": self.certified_upper,
            "certified_lower": self.certified_lower,
            "tolerance": self.tolerance,
            "upper_bound_max": self.upper_bound_max,
            "lower_bound_min": self.lower_bound_min,
            "extremal_scenario": self.upper_scenario.to_dict(),
            "lower_scenario": self.lower_scenario.to_dict(),
            "pnon_sup": self.pnon_sup,
            "pnon_sup_at": dict(self.pnon_sup_at),
            "pnon_sup_certified": self.pnon_sup_certified,
            "threshold": self.threshold,
            "evaluations": self.evaluations,
            "notes": list(self.notes),
        }


@dataclass(frozen=True)
class BoundResult:
    """One bound (U or L) with its scenario and rigorous bracket."""

    value: float
    scenario: Scenario
    rigorous: float        # U: an upper limit of the true sup; L: a lower limit of the true inf
    certified: bool
    evaluations: int
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class InverseResult:
    """The inverse question's answer: the extremal ``variable`` value with U(A) <= epsilon."""

    variable: str
    value: float | None        # None: no value in the bracket satisfies U <= epsilon
    upper_bound_at_value: float
    epsilon: float
    bracket: tuple[float, float]
    capped: bool               # True: the whole bracket satisfies U <= epsilon (value = bracket end)
    solves: int
    certified: bool
    scenario: Scenario | None = None
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"variable": self.variable, "value": self.value, "upper_bound_at_value": self.upper_bound_at_value,
                "epsilon": self.epsilon, "bracket": list(self.bracket), "capped": self.capped,
                "solves": self.solves, "certified": self.certified, "note": self.note}


# --- the per-bound solver ------------------------------------------------------

@dataclass
class _Var:
    inp: Input
    sign: int
    free: bool                      # optimized (else fixed at pts)
    pts: np.ndarray = field(default_factory=lambda: np.zeros(1))
    wts: np.ndarray = field(default_factory=lambda: np.ones(1))


class _BoundSolver:
    """Block-coordinate ascent for sup (sense=+1) or inf (sense=-1) of mu[P_non > t]."""

    def __init__(self, problem: OUQProblem, sense: int, *, grid_points: int = 65,
                 signs: Mapping[str, int] | None = None):
        self.p = problem
        self.sense = sense
        self.t = float(problem.threshold)
        self.tol = _REL_F_TOL * max(1.0, abs(self.t))
        self.grid_points = max(5, int(grid_points))
        self.signs = dict(signs) if signs is not None else problem.monotone_signs()
        self.evals = 0
        self.vars: list[_Var] = []
        for inp in problem.inputs:
            s = self.signs.get(inp.name, 0)
            v = _Var(inp, s, True)
            lo, hi = inp.lower, inp.upper
            fixed_at = None
            if hi - lo <= 0:
                fixed_at = lo
            elif inp.mean is not None and inp.relation == "==" and (inp.mean <= lo or inp.mean >= hi):
                fixed_at = inp.mean                       # mean at an end: the only measure is a Dirac there
            elif inp.mean is not None and inp.relation == "<=" and inp.mean <= lo:
                fixed_at = lo
            elif inp.mean is not None and inp.relation == ">=" and inp.mean >= hi:
                fixed_at = hi
            elif inp.mean is None and s != 0:
                fixed_at = self._corner(inp, s, worst=True)   # exact for a monotone input
            if fixed_at is not None:
                v.free = False
                v.pts = np.array([float(fixed_at)])
                v.wts = np.array([1.0])
            self.vars.append(v)

    # -- basics
    def _corner(self, inp: Input, s: int, worst: bool) -> float:
        """Corner where P_non is largest (worst) / smallest for a monotone input under this sense."""
        high = (s > 0) == worst
        if self.sense < 0:
            high = not high
        return inp.upper if high else inp.lower

    def fail(self, kw: Mapping[str, Any]) -> np.ndarray:
        args = dict(self.p.constants)
        args.update(kw)
        y = self.p.response(args)
        self.evals += int(np.size(y))
        # written with negations so that an undefined P_non (NaN: no power) counts as failure
        if self.sense > 0:
            return ~(y < self.t - self.tol)
        return ~(y <= self.t + self.tol)

    def _combos(self, skip: int | None) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Every support combination of the inputs other than ``skip``: values (C,) and weights (C,)."""
        idx = [i for i in range(len(self.vars)) if i != skip]
        if not idx:
            return {}, np.ones(1)
        rows = list(itertools.product(*[zip(self.vars[i].pts.tolist(), self.vars[i].wts.tolist()) for i in idx]))
        arr = np.array(rows, dtype=float)          # (C, n_other, 2)
        kw = {self.vars[i].inp.name: arr[:, n, 0] for n, i in enumerate(idx)}
        return kw, np.prod(arr[:, :, 1], axis=1)

    def objective(self) -> float:
        kw, w = self._combos(None)
        return float(np.dot(w, self.fail(kw)))

    def scenario(self, value: float | None = None) -> Scenario:
        pts, wts = {}, {}
        for v in self.vars:
            keep = v.wts > 0
            if not keep.any():
                keep[:] = True
            pts[v.inp.name] = tuple(float(x) for x in v.pts[keep])
            wts[v.inp.name] = tuple(float(x) for x in v.wts[keep])
        return Scenario(pts, wts, self.objective() if value is None else float(value))

    # -- initial measures
    def _two_point(self, v: _Var, lo: float, hi: float) -> None:
        inp = v.inp
        m = self._target_mean(inp)
        if m is None:
            v.pts, v.wts = np.array([0.5 * (lo + hi)]), np.array([1.0])
            return
        lo, hi = min(lo, m), max(hi, m)
        if hi - lo <= 0:
            v.pts, v.wts = np.array([m, m]), np.array([1.0, 0.0])
            return
        w_hi = (m - lo) / (hi - lo)
        v.pts, v.wts = np.array([lo, hi]), np.array([1.0 - w_hi, w_hi])

    @staticmethod
    def _target_mean(inp: Input) -> float | None:
        if inp.mean is None:
            return None
        return float(min(max(inp.mean, inp.lower), inp.upper))

    def start_means(self) -> None:
        for v in self.vars:
            if v.free:
                m = self._target_mean(v.inp)
                if m is None:
                    v.pts, v.wts = np.array([0.5 * (v.inp.lower + v.inp.upper)]), np.array([1.0])
                else:
                    v.pts, v.wts = np.array([m, m]), np.array([1.0, 0.0])

    def start_extremes(self) -> None:
        for v in self.vars:
            if v.free:
                if v.inp.mean is None:
                    v.pts, v.wts = np.array([self._corner(v.inp, v.sign or 1, True)]), np.array([1.0])
                else:
                    self._two_point(v, v.inp.lower, v.inp.upper)

    def start_radial(self, u: float) -> None:
        """Every monotone input moved a fraction ``u`` from its mean toward failure (U) / safety (L),
        the balancing mass at the far end: reaches joint shifts that single-input moves cannot."""
        self.start_means()
        for v in self.vars:
            m = self._target_mean(v.inp)
            if not v.free or m is None or v.sign == 0:
                continue
            toward_high = (v.sign > 0) == (self.sense > 0)
            if toward_high:
                self._two_point(v, v.inp.lower, m + u * (v.inp.upper - m))
            else:
                self._two_point(v, m - u * (m - v.inp.lower), v.inp.upper)

    def start_random(self, rng: np.random.Generator) -> None:
        for v in self.vars:
            if v.free:
                a, b = v.inp.lower, v.inp.upper
                m = self._target_mean(v.inp)
                if m is None:
                    v.pts, v.wts = np.array([rng.uniform(a, b)]), np.array([1.0])
                else:
                    self._two_point(v, rng.uniform(a, m), rng.uniform(m, b))

    def start_from(self, scen: Scenario | Mapping[str, Any]) -> bool:
        """Warm start from a previous scenario (clipped to the new bounds, mean re-imposed)."""
        pts = scen.points if isinstance(scen, Scenario) else {k: v[0] for k, v in scen.items()}
        ok = False
        for v in self.vars:
            if not v.free or v.inp.name not in pts:
                continue
            p = np.clip(np.asarray(pts[v.inp.name], dtype=float), v.inp.lower, v.inp.upper)
            if v.inp.mean is None:
                v.pts, v.wts = p[:1].copy(), np.array([1.0])
            else:
                self._two_point(v, float(p.min()), float(p.max()))
            ok = True
        return ok

    # -- the exact per-input step
    def _candidates(self, j: int, kw: dict[str, np.ndarray]) -> np.ndarray:
        v = self.vars[j]
        a, b = v.inp.lower, v.inp.upper
        name = v.inp.name
        base = [a, b, *v.pts.tolist()]
        m = self._target_mean(v.inp)
        if m is not None:
            base.append(m)
        cands = [np.asarray(base, dtype=float)]
        n_c = len(next(iter(kw.values()))) if kw else 1
        if v.sign != 0:
            args = dict(self.p.constants)
            args.update(kw)
            roots = self.p.response.solve_for(name, self.t, args)
            if roots is not None:
                r = np.broadcast_to(np.asarray(roots, dtype=float), (n_c,)).copy()
                r = r[np.isfinite(r) & (r > a) & (r < b)]
                d = _NUDGE * max(b - a, abs(a), abs(b))
                cands += [r, np.clip(r + d, a, b), np.clip(r - d, a, b)]
            else:
                cands.append(self._bisect(j, kw, np.array([a]), np.array([b]), n_c))
        else:
            grid = np.linspace(a, b, self.grid_points)
            cands.append(grid)
            cands.append(self._bisect(j, kw, grid[:-1], grid[1:], n_c))
        return np.unique(np.concatenate(cands))

    def _bisect(self, j: int, kw: dict[str, np.ndarray], lo: np.ndarray, hi: np.ndarray, n_c: int) -> np.ndarray:
        """Both ends of every bracket [lo_i, hi_i] where the failure indicator changes, shrunk to ~1e-15."""
        name = self.vars[j].inp.name
        nodes = np.concatenate([lo, hi[-1:]])
        kw_g = {k: x[:, None] for k, x in kw.items()}
        kw_g[name] = nodes[None, :]
        fg = np.broadcast_to(self.fail(kw_g), (n_c, len(nodes)))
        ci, gi = np.nonzero(fg[:, :-1] != fg[:, 1:])
        if ci.size == 0:
            return np.empty(0)
        l, h = nodes[gi].astype(float), nodes[gi + 1].astype(float)
        fl = fg[ci, gi]
        sub = {k: x[ci] for k, x in kw.items()}
        for _ in range(52):
            if np.all(h - l <= 1e-15 * np.maximum(1.0, np.abs(h))):
                break
            mid = 0.5 * (l + h)
            sub[name] = mid
            fm = np.broadcast_to(self.fail(sub), mid.shape)
            same = fm == fl
            l = np.where(same, mid, l)
            h = np.where(same, h, mid)
        return np.concatenate([l, h])

    def step(self, j: int) -> float:
        """Replace mu_j by its exact optimum with the others fixed; returns the new objective."""
        v = self.vars[j]
        kw, w = self._combos(j)
        xs = self._candidates(j, kw)
        n_c = w.size
        kw_g = {k: x[:, None] for k, x in kw.items()}
        kw_g[v.inp.name] = xs[None, :]
        fmat = np.broadcast_to(self.fail(kw_g), (n_c, xs.size))
        g = w @ fmat                                   # failure probability with X_j = x (Dirac)
        best = max if self.sense > 0 else min
        sgn = 1.0 if self.sense > 0 else -1.0
        m = self._target_mean(v.inp)
        rel = v.inp.relation
        choice: tuple[float, tuple[float, ...], tuple[float, ...]] | None = None
        if m is None or rel in ("<=", ">="):
            mask = np.ones(xs.size, bool) if m is None else (xs <= m if rel == "<=" else xs >= m)
            idx = np.nonzero(mask)[0]
            k = idx[np.argmax(sgn * g[idx])]
            choice = (float(g[k]), (float(xs[k]),), (1.0,))
        if m is not None:
            li = np.nonzero(xs <= m)[0]
            ri = np.nonzero(xs >= m)[0]
            xl, xr = xs[li][:, None], xs[ri][None, :]
            gl, gr = g[li][:, None], g[ri][None, :]
            den = xr - xl
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = np.where(den > 0, (m - xl) / den, 0.0)
            val = gl + (gr - gl) * lam
            flat = int(np.argmax(sgn * val))
            a_i, b_i = np.unravel_index(flat, val.shape)
            lv = float(lam[a_i, b_i])
            cand = (float(val[a_i, b_i]), (float(xl[a_i, 0]), float(xr[0, b_i])), (1.0 - lv, lv))
            choice = cand if choice is None else best(choice, cand, key=lambda c: c[0])
        assert choice is not None
        value, pts, wts = choice
        if len(pts) == 1 and m is not None:
            pts, wts = (pts[0], pts[0]), (1.0, 0.0)
        v.pts, v.wts = np.asarray(pts, float), np.asarray(wts, float)
        return value

    def ascend(self, max_sweeps: int = 20) -> float:
        free = [j for j, v in enumerate(self.vars) if v.free]
        cur = self.objective()
        if not free:
            return cur
        sgn = 1.0 if self.sense > 0 else -1.0
        for _ in range(max_sweeps):
            start = cur
            for j in free:
                old = (self.vars[j].pts.copy(), self.vars[j].wts.copy())
                new = self.step(j)
                if sgn * (new - cur) > _IMPROVE_TOL:
                    cur = new
                else:
                    self.vars[j].pts, self.vars[j].wts = old
            if sgn * (cur - start) <= _IMPROVE_TOL:
                break
        return cur

    def snapshot(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(v.pts.copy(), v.wts.copy()) for v in self.vars]

    def restore(self, snap: list[tuple[np.ndarray, np.ndarray]]) -> None:
        for v, (p, w) in zip(self.vars, snap):
            v.pts, v.wts = p.copy(), w.copy()


def _rigorous(problem: OUQProblem, sense: int, signs: Mapping[str, int], grid_points: int) -> tuple[float, int]:
    """Monotone relaxation: U <= min_j (one free input, others at the worst corner); L >= max_j (best corner).

    Returns (bound, evaluations); bound is 1 (U) / 0 (L) when the response is not monotone in every input.
    """
    if any(signs.get(i.name, 0) == 0 for i in problem.inputs):
        return (1.0 if sense > 0 else 0.0), 0
    solver = _BoundSolver(problem, sense, grid_points=grid_points, signs=signs)
    free = [j for j, v in enumerate(solver.vars) if v.free]
    for v in solver.vars:   # every input at its worst (U) / best (L) corner: the others' corner
        if v.free:
            c = solver._corner(v.inp, v.sign, worst=True)
            v.pts, v.wts = np.array([c]), np.array([1.0])
    corner = solver.objective()
    if not free:
        return corner, solver.evals
    best = corner  # indicator at the corner bounds P for sup (>=) and inf (<=) trivially
    snap = solver.snapshot()
    for j in free:
        solver.restore(snap)
        val = solver.step(j)
        best = min(best, val) if sense > 0 else max(best, val)
    return best, solver.evals


def _optimize(problem: OUQProblem, sense: int, *, warm_start: Scenario | Mapping[str, Any] | None,
              grid_points: int, n_random: int, seed: int, signs: Mapping[str, int],
              thorough: bool, rotate: int | None = None) -> BoundResult:
    solver = _BoundSolver(problem, sense, grid_points=grid_points, signs=signs)
    sgn = 1.0 if sense > 0 else -1.0
    rig, rig_evals = _rigorous(problem, sense, signs, grid_points)
    best_val, best_snap = None, None
    starts: list[Any] = []
    if warm_start is not None:
        starts.append(("warm", warm_start))
    free = [j for j, v in enumerate(solver.vars) if v.free and v.inp.mean is not None]
    # {a, b} for every input first: it charges the worst corner, which coordinate moves from the
    # means cannot reach when the failure set is a small corner of the box
    basic: list[Any] = [("extremes", None), ("means", None)]
    structured: list[Any] = []
    if len(free) <= 6:
        structured += [("subset", s) for r in range(1, len(free)) for s in itertools.combinations(free, r)]
    structured += [("radial", u) for u in (1e-9, 0.03, 0.1, 0.3)]
    if thorough:
        starts += basic + structured + [("random", i) for i in range(n_random)]
    elif warm_start is not None and rotate is not None:
        cycle = basic + structured            # anytime: the warm start plus one start per call
        starts.append(cycle[rotate % len(cycle)])
    else:
        starts += basic
    rng = np.random.default_rng(seed)
    tried = 0
    for kind, arg in starts:
        if kind == "warm":
            solver.start_means()
            if not solver.start_from(arg):
                continue
        elif kind == "means":
            solver.start_means()
        elif kind == "extremes":
            solver.start_extremes()
        elif kind == "radial":
            solver.start_radial(arg)
        elif kind == "subset":
            solver.start_means()
            for j in arg:
                solver._two_point(solver.vars[j], solver.vars[j].inp.lower, solver.vars[j].inp.upper)
        else:
            solver.start_random(rng)
        val = solver.ascend()
        tried += 1
        if best_val is None or sgn * (val - best_val) > _IMPROVE_TOL:
            best_val, best_snap = val, solver.snapshot()
        # stop early once the rigorous bracket is met (or the trivial 0/1 end is reached)
        if abs(best_val - rig) <= 1e-9 or (sense > 0 and best_val >= 1.0) or (sense < 0 and best_val <= 0.0):
            break
    assert best_snap is not None and best_val is not None
    if thorough and not (abs(best_val - rig) <= 1e-9):
        # iterated local search: re-spread or collapse one input of the best scenario, re-ascend
        improved = True
        while improved:
            improved = False
            for j in free:
                for kick in ("spread", "collapse"):
                    solver.restore(best_snap)
                    vj = solver.vars[j]
                    if kick == "spread":
                        solver._two_point(vj, vj.inp.lower, vj.inp.upper)
                    else:
                        m = solver._target_mean(vj.inp)
                        vj.pts, vj.wts = np.array([m, m]), np.array([1.0, 0.0])
                    val = solver.ascend()
                    if sgn * (val - best_val) > _IMPROVE_TOL:
                        best_val, best_snap, improved = val, solver.snapshot(), True
    solver.restore(best_snap)
    value = solver.objective()
    trivial = (sense > 0 and value >= 1.0 - 1e-12) or (sense < 0 and value <= 1e-12)
    certified = trivial or abs(value - rig) <= 1e-9
    rig = value if certified else rig
    notes = () if certified else (f"numerical optimum from {tried} starts; rigorous bracket "
                                  f"{'[%.6g, %.6g]' % ((value, rig) if sense > 0 else (rig, value))}",)
    return BoundResult(float(value), solver.scenario(value), float(rig), bool(certified),
                       solver.evals + rig_evals, notes)


def upper_bound(problem: OUQProblem, *, warm_start: Scenario | Mapping[str, Any] | None = None,
                grid_points: int = 65, n_random: int = 4, seed: int = 0, thorough: bool = False,
                rotate: int | None = None) -> BoundResult:
    """U(A) = sup over the admissible product measures of mu[P_non > threshold].

    thorough=False (the onboard loop): the warm start, {a, b} and the means, plus structured start
    number ``rotate`` (cycle it call by call: an anytime search).  thorough=True: all starts and an
    iterated local search.
    """
    return _optimize(problem, +1, warm_start=warm_start, grid_points=grid_points, n_random=n_random,
                     seed=seed, signs=problem.monotone_signs(), thorough=thorough, rotate=rotate)


def lower_bound(problem: OUQProblem, *, warm_start: Scenario | Mapping[str, Any] | None = None,
                grid_points: int = 65, n_random: int = 4, seed: int = 0, thorough: bool = False,
                rotate: int | None = None) -> BoundResult:
    """L(A) = inf over the admissible product measures of mu[P_non > threshold]."""
    return _optimize(problem, -1, warm_start=warm_start, grid_points=grid_points, n_random=n_random,
                     seed=seed, signs=problem.monotone_signs(), thorough=thorough, rotate=rotate)


# --- epsilon = 0: the deterministic sup over the box ------------------------------

def pnon_sup(problem: OUQProblem, *, grid_points: int = 9, max_points: int = 20000) -> tuple[float, dict[str, float], bool]:
    """sup of P_non over the input box (the epsilon = 0 case of Sections VI-VIII) and where it is reached.

    An input whose mean constraint pins it to an end of its interval is fixed there.
    Monotone in every input: the worst corner (exact, certified).  Otherwise a grid
    search refined by L-BFGS-B (not certified).
    """
    signs = problem.monotone_signs()
    box: list[tuple[str, float, float]] = []
    for i in problem.inputs:
        lo, hi = i.lower, i.upper
        if i.mean is not None and ((i.relation == "==" and (i.mean <= lo or i.mean >= hi))):
            lo = hi = i.mean
        elif i.mean is not None and i.relation == "<=" and i.mean <= lo:
            hi = lo
        elif i.mean is not None and i.relation == ">=" and i.mean >= hi:
            lo = hi
        box.append((i.name, lo, hi))

    def f(vals: Mapping[str, Any]) -> np.ndarray:
        return np.nan_to_num(problem.evaluate(**vals), nan=np.inf, posinf=np.inf)

    if all(signs.get(n, 0) != 0 for n, _, _ in box):
        at = {n: (hi if signs[n] > 0 else lo) for n, lo, hi in box}
        return float(f(at)), at, True
    k = max(1, len(box))
    n = max(2, min(grid_points, int(max_points ** (1.0 / k))))
    axes = [np.linspace(lo, hi, n) if hi > lo else np.array([lo]) for _, lo, hi in box]
    mesh = np.meshgrid(*axes, indexing="ij")
    vals = {name: m.ravel() for (name, _, _), m in zip(box, mesh)}
    y = f(vals)
    if not np.any(np.isfinite(y)):
        at = {name: float(vals[name][0]) for name, _, _ in box}
        return float("inf"), at, False
    order = np.argsort(-y)[:3]
    best_y, best_x = float(y[order[0]]), np.array([vals[nm][order[0]] for nm, _, _ in box])
    try:
        from scipy.optimize import minimize
        bnds = [(lo, hi) for _, lo, hi in box]
        for o in order:
            x0 = np.array([vals[nm][o] for nm, _, _ in box])
            res = minimize(lambda x: -float(f({nm: x[i] for i, (nm, _, _) in enumerate(box)})), x0,
                           method="L-BFGS-B", bounds=bnds)
            if np.isfinite(res.fun) and -res.fun > best_y:
                best_y, best_x = float(-res.fun), np.asarray(res.x)
    except Exception:  # noqa: BLE001 - the grid answer stands
        pass
    return best_y, {nm: float(best_x[i]) for i, (nm, _, _) in enumerate(box)}, False


# --- both bounds --------------------------------------------------------------

def solve(problem: OUQProblem, *, warm_start: OUQResult | Scenario | None = None, grid_points: int = 65,
          thorough: bool = True, n_random: int = 4, seed: int = 0) -> OUQResult:
    """U(A), L(A), their extremal scenarios, certification and the epsilon = 0 sup (Eq. 21-23)."""
    wu = wl = None
    if isinstance(warm_start, OUQResult):
        wu, wl = warm_start.upper_scenario, warm_start.lower_scenario
    elif warm_start is not None:
        wu = wl = warm_start
    u = upper_bound(problem, warm_start=wu, grid_points=grid_points, n_random=n_random, seed=seed,
                    thorough=thorough)
    low = lower_bound(problem, warm_start=wl, grid_points=grid_points, n_random=n_random, seed=seed,
                      thorough=thorough)
    sup, at, sup_cert = pnon_sup(problem)
    return OUQResult(
        upper_bound=u.value, lower_bound=low.value, upper_scenario=u.scenario, lower_scenario=low.scenario,
        certified_upper=u.certified, certified_lower=low.certified, upper_bound_max=u.rigorous,
        lower_bound_min=low.rigorous, pnon_sup=sup, pnon_sup_at=at, pnon_sup_certified=sup_cert,
        threshold=problem.threshold, evaluations=u.evaluations + low.evaluations,
        notes=tuple(u.notes) + tuple(low.notes))


# --- inverse questions ----------------------------------------------------------

def _with_value(problem: OUQProblem, variable: str, value: float) -> OUQProblem:
    if variable in problem.constants:
        return problem.with_constant(variable, value)
    inp = problem.input(variable)
    m = float(min(max(value, inp.lower), inp.upper))
    return problem.with_input(dataclasses.replace(inp, mean=m, relation=inp.relation if inp.mean is not None else "=="))


def inverse_solve(problem: OUQProblem, *, epsilon: float | None = None, spec: InverseSpec | None = None,
                  warm_start: Scenario | None = None, grid_points: int = 65, thorough: bool = False) -> InverseResult:
    """Largest (direction "max") / smallest ("min") value of a constant, or of an input's mean,
    with U(A) <= epsilon, by bisection on U, which is monotone in that variable for a monotone
    response (e.g. nondecreasing in speed, nonincreasing in the mean PV efficiency).
    """
    spec = spec or problem.inverse or InverseSpec()
    eps = problem.epsilon if epsilon is None else float(epsilon)
    lo, hi = spec.bracket
    var = spec.variable
    if var not in problem.constants:
        inp = problem.input(var)
        lo, hi = max(lo, inp.lower), min(hi, inp.upper)
    solves = 0
    scen = warm_start

    def u_at(x: float) -> tuple[float, BoundResult]:
        nonlocal solves, scen
        solves += 1
        r = upper_bound(_with_value(problem, var, x), warm_start=scen, grid_points=grid_points, thorough=thorough)
        scen = r.scenario
        return r.value, r

    good_end, bad_end = (lo, hi) if spec.direction == "max" else (hi, lo)
    u_good, r_good = u_at(good_end)
    if u_good > eps:
        return InverseResult(var, None, u_good, eps, (lo, hi), False, solves, r_good.certified, r_good.scenario,
                             f"U = {u_good:.4g} > epsilon already at {var} = {good_end:g}")
    u_bad, r_bad = u_at(bad_end)
    if u_bad <= eps:
        return InverseResult(var, bad_end, u_bad, eps, (lo, hi), True, solves, r_bad.rigorous <= eps, r_bad.scenario,
                             f"U <= epsilon on the whole bracket; capped at {bad_end:g}")
    g, b = good_end, bad_end
    tol = max(spec.tol, 1e-12 * max(abs(lo), abs(hi), 1.0))
    while abs(b - g) > tol:
        mid = 0.5 * (g + b)
        u_mid, r_mid = u_at(mid)
        if u_mid <= eps:
            g, u_good, r_good = mid, u_mid, r_mid
        else:
            b = mid
    # a value is certified when the rigorous upper limit of U there is within epsilon; the bad end is
    # always truly bad, since the U found there is attained by an admissible scenario
    return InverseResult(var, g, u_good, eps, (lo, hi), False, solves, r_good.rigorous <= eps, r_good.scenario,
                         f"bisection to {tol:g}")


def certified_speed_m_s(problem: OUQProblem, *, epsilon: float | None = None, variable: str = "v_m_s",
                        bracket: tuple[float, float] | None = None, tol: float = 1e-3,
                        warm_start: Scenario | None = None, grid_points: int = 65) -> InverseResult:
    """The OUQ-certified solar-powered speed: the largest v with U(A) <= epsilon (Section VI)."""
    base = problem.inverse if (problem.inverse and problem.inverse.variable == variable) else None
    br = bracket or (base.bracket if base else (0.0, 30.0))
    spec = InverseSpec(variable=variable, direction="max", bracket=br, tol=tol)
    return inverse_solve(problem, epsilon=epsilon, spec=spec, warm_start=warm_start, grid_points=grid_points)
