"""A certified bracket on U and L with several mean-constrained inputs: branch and bound (issue 17).

Setting (Eq. 21-23): independent inputs X_j in [a_j, b_j], some with E[X_j] = m_j, a response
monotone in every input, failure ``P_non > t``.  The reduction theorem (Owhadi et al., SIAM Review
55(2), 2013; one moment constraint -> at most two Dirac masses) says U = sup mu[F] is a sup over
product measures whose factor mu_j is a Dirac (no mean: at its worst corner, exact for a monotone
response) or two Diracs: a point p_j = m_j + o_j alpha_j on the failing side and q_j = m_j - o_j beta_j
on the other (o_j = +-1, the direction in which X_j fails), with the weight w_j = beta_j / (alpha_j +
beta_j) on p_j that the mean fixes.  So U is a sup over the box theta = (alpha, beta) of

    Phi(theta) = sum_{s in {p, q}^k} prod_j w_j(s_j) 1_F(z(s)).

Bound on a sub-box [alpha_lo, alpha_hi] x [beta_lo, beta_hi]: every z(s) is at most as failing as
its value at (alpha_hi, beta_lo) (monotone F), so 1_F(z(s)) <= 1_F(z_hi(s)); the pattern
{s : z_hi(s) in F} is a down-set in s (p fails whenever q does), so the multilinear sum is
nondecreasing in every w_j, and w_j is at most beta_hi / (alpha_lo + beta_hi) on the sub-box.  Hence

    upper(box) = sum_s prod_j w_j^max(s_j) 1_F(z_hi(s))   >=  sup_box Phi,
    lower(box) = Phi(alpha_hi, beta_lo)                     (an admissible measure: attained).

One mean-constrained input (the widest relative range) is eliminated exactly in every box: given
the others' support combination, its failure set is a half-line u >= u* (bisection keeps both ends,
the lower for the bound and the upper for the attained value), and the sup over its two-point
measures is the concave envelope of a step function at the mean, whose optimum puts alpha at 0 or
a jump and beta at beta_max or a jump (enumerated).

Best-first refinement until max upper - best lower <= ``width``.  The side split is the one whose
collapse to the attained corner (alpha to alpha_hi, or beta to beta_lo) lowers the box's bound most,
plus the box's own gap (upper - attained) times the side's relative width: the collapse alone is
myopic where the gap comes from the points, not the weights (a box whose alpha_j starts at 0 bounds
input j by a Dirac at its failing end, and collapsing one side of it gains nothing), and it left
those inputs unsplit: with all four endurance inputs mean-constrained at a 600 s step, the bracket
stalled at 0.041 wide after 5,000 boxes and 0.040 after 20,000 (its attained end 0.0140 low); with
the width term 0.0005 in 27,000 boxes, and two or three mean constraints no slower (issue 17);
the child that keeps its parent's corner keeps its thresholds, the other recomputes only the
combinations that use the moved point.  The bracket's upper end is rigorous, its lower end
attained by the returned scenario.  L = inf mu[F] = 1 - sup mu[F^c] is the same search on the safe
set (an up-set: the orientation flips).

Pure: numpy over the problem's vectorized response; no state beyond the arguments.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from flightsw.ouq.bounds import Scenario
from flightsw.ouq.problems import OUQProblem

_REL_F_TOL = 1e-11    # the same closure of the threshold as flightsw.ouq.bounds
_BISECTIONS = 24      # threshold of the eliminated input to 2^-24 of its range (both ends kept: rigorous)
#: the split rule's weight on the box's gap x a side's relative width, next to the side's measured gain
#: (module docstring; 0.1-0.3 left the hardest case measured, 4 means at 2.1 m/s and 600 s, wider)
_WIDTH_WEIGHT = 1.0


@dataclass(frozen=True)
class Bracket:
    """A bound's rigorous bracket: the true value is in [lower, upper]; ``scenario`` attains the end
    of the bracket that is a feasible value (lower for U, upper for L)."""

    lower: float
    upper: float
    scenario: Scenario
    boxes: int
    evaluations: int
    converged: bool

    @property
    def width(self) -> float:
        return max(self.upper - self.lower, 0.0)


class _Search:
    def __init__(self, problem: OUQProblem, target: str):
        self.p = problem
        self.target = target             # "fail" (U) or "safe" (1 - L)
        self.t = float(problem.threshold)
        self.tol = _REL_F_TOL * max(1.0, abs(self.t))
        signs = problem.monotone_signs()
        self.fixed: dict[str, float] = {}
        self.free: list[tuple[str, float, int, float, float]] = []   # name, mean, o, alpha_max, beta_max
        for inp in problem.inputs:
            s = signs.get(inp.name, 0)
            if s == 0:
                raise ValueError(f"{inp.name}: the response is not declared monotone in it")
            o = s if target == "fail" else -s           # direction in which X_j moves into the target set
            a, b, m = inp.lower, inp.upper, inp.mean
            if m is None:
                self.fixed[inp.name] = b if o > 0 else a
                continue
            if inp.relation != "==":
                raise ValueError(f"{inp.name}: only E[X] = m constraints are handled here")
            if b - a <= 0 or m <= a or m >= b:
                self.fixed[inp.name] = float(min(max(m, a), b))
                continue
            self.free.append((inp.name, float(m), int(o), (b - m) if o > 0 else (m - a), (m - a) if o > 0 else (b - m)))
        # the input eliminated exactly in every box: the widest relative range (clearness, typically)
        self.e = None
        if self.free:
            self.e = max(range(len(self.free)),
                         key=lambda j: (self.free[j][3] + self.free[j][4]) / max(abs(self.free[j][1]), 1e-300))
        self.others = [f for j, f in enumerate(self.free) if j != self.e]
        k = len(self.others)
        self.k = k
        self.bits = ((np.arange(2 ** k)[:, None] >> np.arange(k)[None, :]) & 1).astype(bool)  # True: q_j
        self.evals = 0
        self.scale = np.array([max(f[3], 1e-300) for f in self.others] + [max(f[4], 1e-300) for f in self.others])

    def in_target(self, kw) -> np.ndarray:
        args = dict(self.p.constants)
        args.update(kw)
        y = np.asarray(self.p.response(args), dtype=float)
        self.evals += int(y.size)
        if self.target == "fail":
            return ~(y < self.t - self.tol)             # NaN (undefined) counts as failure
        return y <= self.t + self.tol

    def _thresholds(self, kw: dict[str, np.ndarray], rows: int) -> tuple[np.ndarray, np.ndarray]:
        """Per row, the eliminated input's threshold in u = o (x - m): the row is in the target set
        for u >= u*, u* in (lo, hi] (bisection); (-beta_max, -beta_max] when always, +inf when never."""
        name, m, o, amax, bmax = self.free[self.e]

        def hit(u):
            kk = dict(kw)
            kk[name] = np.broadcast_to(m + o * u, (rows,)).astype(float)
            return np.broadcast_to(self.in_target(kk), (rows,))
        top, bottom = hit(np.full(rows, amax)), hit(np.full(rows, -bmax))
        lo, hi = np.full(rows, -bmax), np.full(rows, amax)
        todo = top & ~bottom
        if todo.any():
            sub = {k2: v[todo] for k2, v in kw.items()}
            l, h = lo[todo], hi[todo]
            for _ in range(_BISECTIONS):
                mid = 0.5 * (l + h)
                kk = dict(sub)
                kk[name] = m + o * mid
                f = np.broadcast_to(self.in_target(kk), mid.shape)
                h = np.where(f, mid, h)
                l = np.where(f, l, mid)
            lo[todo], hi[todo] = l, h
        lo = np.where(bottom, -bmax, np.where(top, lo, np.inf))
        hi = np.where(bottom, -bmax, np.where(top, hi, np.inf))
        return lo, hi

    def _envelope(self, w: np.ndarray, ustar: np.ndarray):
        """sup over two-point measures of the eliminated input (mean m: u = alpha >= 0 with weight
        beta / (alpha + beta), u = -beta <= 0) of E[G(u)], G(u) = sum_c w_c [u >= u*_c]: the optimum
        has alpha at 0 or a jump, beta at beta_max or a jump (G is a nondecreasing step function).
        Returns (value, alpha, beta) per row."""
        _, _, _, amax, bmax = self.free[self.e]
        n = ustar.shape[0]
        ca = np.concatenate([np.where((ustar >= 0) & (ustar <= amax), ustar, np.nan), np.zeros((n, 1))], axis=1)
        cb = np.concatenate([np.where((ustar <= 0) & (ustar >= -bmax), -ustar, np.nan),
                             np.full((n, 1), bmax)], axis=1)

        def g(u):   # (n, J) -> (n, J)
            return np.einsum("nc,njc->nj", w, (u[:, :, None] >= ustar[:, None, :]).astype(float))
        ga, gb = g(ca), g(-cb)
        a, b = ca[:, :, None], cb[:, None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            den = a + b
            val = np.where(den > 0, (b * ga[:, :, None] + a * gb[:, None, :]) / den, ga[:, :, None])
        val = np.where(np.isnan(a) | np.isnan(b), -np.inf, val)
        flat = np.argmax(val.reshape(n, -1), axis=1)
        i, j = np.unravel_index(flat, val.shape[1:])
        r = np.arange(n)
        return val.reshape(n, -1)[r, flat], ca[r, i], cb[r, j]

    def evaluate(self, lo: np.ndarray, hi: np.ndarray, known: tuple[np.ndarray, np.ndarray] | None = None,
                 need: np.ndarray | None = None):
        """(upper bound, attained value, side to split, alpha_e, beta_e of the attained measure, the
        thresholds (u_lo, u_hi) per box and combination) for boxes (N, 2k) over the other free inputs:
        columns alpha_1..k then beta_1..k.  ``known`` thresholds are reused where ``need`` (N, 2^k) is
        False (a child box whose corner equals its parent's for that combination)."""
        k = self.k
        n = lo.shape[0]
        c = self.bits.shape[0]
        a_lo, a_hi, b_lo, b_hi = lo[:, :k], hi[:, :k], lo[:, k:], hi[:, k:]
        m = np.array([f[1] for f in self.others])
        o = np.array([f[2] for f in self.others], dtype=float)
        p = m + o * a_hi
        q = m - o * b_lo
        kw = {name: np.full(n * c, v) for name, v in self.fixed.items()}
        for j, f in enumerate(self.others):
            kw[f[0]] = np.where(self.bits[None, :, j], q[:, j:j + 1], p[:, j:j + 1]).reshape(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            den_f = a_hi + b_lo
            w_f = np.where(den_f > 0, b_lo / den_f, 1.0)      # both at m: a Dirac at the mean
            den_u = a_lo + b_hi
            w_u = np.where(den_u > 0, b_hi / den_u, 1.0)
            w_u = np.where(a_lo <= 0, 1.0, w_u)

        def combo_weights(w):
            return np.prod(np.where(self.bits[None, :, :], 1.0 - w[:, None, :], w[:, None, :]), axis=-1)
        if self.e is None:            # nothing free: the value at the fixed corner
            hit = self.in_target(kw) if kw else np.ones(n, bool)
            v = np.broadcast_to(hit, (n,)).astype(float)
            z = np.zeros(n)
            return v, v, np.zeros(n, int), z, z, (np.zeros((n, c)), np.zeros((n, c)))
        if known is None or need is None:
            u_lo, u_hi = self._thresholds(kw, n * c)
            u_lo, u_hi = u_lo.reshape(n, c), u_hi.reshape(n, c)
        else:
            u_lo, u_hi = known[0].copy(), known[1].copy()
            flat = need.reshape(-1)
            if flat.any():
                a, b = self._thresholds({k2: v[flat] for k2, v in kw.items()}, int(flat.sum()))
                u_lo.reshape(-1)[flat], u_hi.reshape(-1)[flat] = a, b
        ub, _, _ = self._envelope(combo_weights(w_u), u_lo)          # conservative jumps: an upper bound
        feas, ae, be = self._envelope(combo_weights(w_f), u_hi)       # jumps inside the target: attained
        if k == 0:
            return np.maximum(ub, feas), feas, np.zeros(n, int), ae, be, (u_lo, u_hi)
        # where the gap comes from: ub minus ub with one side of input j's box collapsed to the
        # attained corner (alpha to alpha_hi, or beta to beta_lo): the split that tightens most
        with np.errstate(divide="ignore", invalid="ignore"):
            w_alpha = np.where(a_hi + b_hi > 0, b_hi / (a_hi + b_hi), 1.0)
            w_beta = np.where(a_lo + b_lo > 0, b_lo / (a_lo + b_lo), 1.0)
            w_beta = np.where(a_lo <= 0, 1.0, w_beta)
        gain = np.empty((n, 2 * k))
        for j in range(k):
            for side, wj in ((j, w_alpha), (k + j, w_beta)):
                w = w_u.copy()
                w[:, j] = wj[:, j]
                gain[:, side] = ub - self._envelope(combo_weights(w), u_lo)[0]
        rel = (hi - lo) / self.scale
        score = gain + _WIDTH_WEIGHT * np.maximum(ub - feas, 0.0)[:, None] * rel
        return np.maximum(ub, feas), feas, np.argmax(score, axis=1), ae, be, (u_lo, u_hi)

    def scenario(self, lo_row: np.ndarray, hi_row: np.ndarray, ae: float, be: float, value: float) -> Scenario:
        pts, wts = {}, {}
        for name, v in self.fixed.items():
            pts[name], wts[name] = (float(v),), (1.0,)
        k = self.k
        rows = [(f, float(hi_row[j]), float(lo_row[k + j])) for j, f in enumerate(self.others)]
        if self.e is not None:
            rows.append((self.free[self.e], float(ae), float(be)))
        for (name, m, o, _, _), a, b in rows:
            w = b / (a + b) if a + b > 0 else 1.0
            pts[name] = (m + o * a, m - o * b)
            wts[name] = (w, 1.0 - w)
        order = [i.name for i in self.p.inputs]
        return Scenario({n: pts[n] for n in order}, {n: wts[n] for n in order}, float(value))


def _sup(problem: OUQProblem, target: str, *, incumbent: float, width: float, max_boxes: int,
         batch: int) -> tuple[float, float, Scenario | None, int, int, bool]:
    s = _Search(problem, target)
    k = s.k
    root_hi = np.array([f[3] for f in s.others] + [f[4] for f in s.others], dtype=float)
    lo, hi = np.zeros((1, 2 * k)), root_hi[None, :].copy()
    ub, feas, split, ae, be, (tlo, thi) = s.evaluate(lo, hi)
    best, best_scen = float(feas[0]), s.scenario(lo[0], hi[0], ae[0], be[0], float(feas[0]))
    if incumbent > best:
        best, best_scen = incumbent, None
    boxes = 1
    converged = True
    while True:
        need = np.nonzero(ub > best + width)[0]
        if need.size == 0 or k == 0:
            break
        if boxes >= max_boxes:
            converged = False
            break
        take = need[np.argsort(-ub[need])[:batch]]
        plo, phi, pub = lo[take], hi[take], ub[take]
        d = split[take]
        mid = 0.5 * (plo[np.arange(take.size), d] + phi[np.arange(take.size), d])
        c_lo = np.concatenate([plo, plo])
        c_hi = np.concatenate([phi, phi])
        r = np.arange(take.size)
        c_hi[r, d] = mid
        c_lo[take.size + r, d] = mid
        # the child keeping the parent's corner (alpha_hi, beta_lo) keeps its thresholds; the other
        # changes one point of one input, so only the combinations using that point are recomputed
        is_a = d < k
        j = np.where(is_a, d, d - k)
        bit = s.bits[:, j].T                                    # (take, c): True where combo uses q_j
        need = np.concatenate([np.where(is_a[:, None], ~bit, False), np.where(is_a[:, None], False, bit)])
        known = (np.concatenate([tlo[take], tlo[take]]), np.concatenate([thi[take], thi[take]]))
        c_ub, c_feas, c_split, c_ae, c_be, (c_tlo, c_thi) = s.evaluate(c_lo, c_hi, known, need)
        c_ub = np.minimum(c_ub, np.concatenate([pub, pub]))
        boxes += 2 * take.size
        i = int(np.argmax(c_feas))
        if c_feas[i] > best:
            best, best_scen = float(c_feas[i]), s.scenario(c_lo[i], c_hi[i], c_ae[i], c_be[i], float(c_feas[i]))
        keep = np.ones(lo.shape[0], bool)
        keep[take] = False
        alive = c_ub > best
        lo = np.concatenate([lo[keep], c_lo[alive]])
        hi = np.concatenate([hi[keep], c_hi[alive]])
        ub = np.concatenate([ub[keep], c_ub[alive]])
        split = np.concatenate([split[keep], c_split[alive]])
        tlo = np.concatenate([tlo[keep], c_tlo[alive]])
        thi = np.concatenate([thi[keep], c_thi[alive]])
    upper = max(best, float(ub.max()) if ub.size else best)
    return best, min(upper, 1.0), best_scen, boxes, s.evals, converged


def upper_bracket(problem: OUQProblem, *, incumbent: float = 0.0, incumbent_scenario: Scenario | None = None,
                  width: float = 2e-4, max_boxes: int = 400_000, batch: int = 512) -> Bracket:
    """Rigorous bracket on U = sup mu[P_non > t] (see the module docstring); ``incumbent`` is the value
    of an admissible measure found elsewhere (its scenario ``incumbent_scenario``) to prune with."""
    lo, up, scen, boxes, ev, conv = _sup(problem, "fail", incumbent=incumbent, width=width,
                                         max_boxes=max_boxes, batch=batch)
    if scen is None:
        scen = incumbent_scenario
    assert scen is not None
    return Bracket(lo, up, scen, boxes, ev, conv)


def lower_bracket(problem: OUQProblem, *, incumbent: float = 1.0, incumbent_scenario: Scenario | None = None,
                  width: float = 2e-4, max_boxes: int = 400_000, batch: int = 512) -> Bracket:
    """Rigorous bracket on L = inf mu[P_non > t] = 1 - sup mu[P_non <= t]; ``incumbent`` an attained L."""
    lo, up, scen, boxes, ev, conv = _sup(problem, "safe", incumbent=1.0 - incumbent, width=width,
                                         max_boxes=max_boxes, batch=batch)
    if scen is None:
        scen = incumbent_scenario
    else:
        scen = dataclasses.replace(scen, probability=1.0 - scen.probability)   # the failure probability
    assert scen is not None
    return Bracket(max(1.0 - up, 0.0), 1.0 - lo, scen, boxes, ev, conv)
