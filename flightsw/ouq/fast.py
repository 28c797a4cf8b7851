"""Exact closed form of the onboard monitor's two-input OUQ problem (Eq. 21-23), pure floats.

The monitor's problem (``power_balance``, P_g from the estimate) has two independent inputs,
X = P_other in [a1, b1] with E[X] = m1 and Y = P_g in [a2, b2] with E[Y] = m2, and fails when
P_non = (X + D) / Y >= t, D = 1/2 rho Cd A v^3 + m a v.  With a1, a2 >= 0 and D >= 0 that is
the half-plane {X - t Y >= -D} (Y = 0 is included: P_non = inf there).  By the reduction theorem
(one mean constraint each) the extremal mu_X, mu_Y are two-point measures x1 <= m1 <= x2,
y1 <= m2 <= y2, and the failure set is an up-set in X and a down-set in Y, so on the 2 x 2
support grid only five failure patterns are possible (c = -D, Y scaled by t):

1. every cell fails: needs m1 - m2 >= c (both Diracs at the means): U = 1.
2. X = x2 fails for every y:          p(x2), y = m2 (Dirac)           ) both are the ends of 4
3. Y = y1 fails for every x:          q(y1), x = m1 (Dirac)           )
4. only (x2, y1) fails:               p(x2) q(y1), x1 = a1, y2 = b2, x2 = max(m1, c + y1)
5. all but (x1, y2) fail:             1 - p1 q2 with x1 - y1 = c and x2 - y2 = c (both binding)

with p(x2) = (m1 - a1)/(x2 - a1), q(y1) = (b2 - m2)/(b2 - y1), p1 = (x2 - m1)/(x2 - x1),
q2 = (m2 - y1)/(y2 - y1).  Along a binding curve every pattern value has the form
s / ((A + s)(B + s)) (or its reciprocal) with A, B >= 0, which has no interior minimum (its
derivative has the sign of AB - s^2: one interior maximum), so the optimum over each pair is
at an end of its feasible segment:

* pattern 4: y1 in {a2, m2, m1 - c, b1 - c} clipped to [a2, m2];
* pattern 5: (x2, y2) in {(c + m2, m2), (b1, b1 - c), (c + b2, b2)} and
  (x1, y1) in {(max(a1, c + a2), a2), (a1, a1 - c), (m1, m1 - c)}; the two pairs are
  independent, so the 3 x 3 combinations hold the optimum.

So ``sup_p_diff_ge`` is exact (no grid, no iteration): U = sup P[X - tY >= -D] and, by the
complement, L = inf P[X + D > tY] = 1 - sup P[tY - X >= D].  The general solver
(:mod:`flightsw.ouq.bounds`) agrees with it to its tolerance (tests/test_ouq_monitor.py, hypothesis).
"""
from __future__ import annotations

import math

# the general solver's relative closure tolerance on the threshold (bounds._REL_F_TOL): U counts
# P_non >= t (1 - tol) as failure, L counts P_non > t (1 + tol); the fast path scales Y the same way
_REL_F_TOL = 1e-11


def sup_p_diff_ge(a1: float, m1: float, b1: float, a2: float, m2: float, b2: float, c: float) -> float:
    """sup over independent X in [a1, b1], E[X] = m1 and Y in [a2, b2], E[Y] = m2 of P[X - Y >= c].

    Requires a1 <= m1 <= b1 and a2 <= m2 <= b2 (closed failure set: the sup is attained).
    """
    if m1 - m2 >= c:
        return 1.0
    best = 0.0
    dy = b2 - m2
    # pattern 4 (and its ends 2, 3): the single cell (x2, y1) fails, x2 = max(m1, c + y1); the
    # candidates carry their x2 explicitly, so that no point is recomputed (c + (b1 - c) may exceed b1)
    cands = [(a2, max(m1, c + a2)), (m2, max(m1, c + m2))]
    y1 = m1 - c
    if a2 <= y1 <= m2:
        cands.append((y1, m1))
    y1 = b1 - c
    if a2 <= y1 <= m2:
        cands.append((y1, max(m1, b1)))
    for y1, x2 in cands:
        if x2 > b1:
            continue
        p = 1.0 if x2 <= m1 else (m1 - a1) / (x2 - a1)
        q = 1.0 if y1 >= m2 else dy / (b2 - y1)
        v = p * q
        if v > best:
            best = v
    # pattern 5: (x1, y1) and (x2, y2) fail on the curve x - y = c; here c + m2 > m1
    pairs_hi = []
    x2 = c + m2
    if m1 < x2 <= b1:
        pairs_hi.append((x2, m2))
    y2 = b1 - c
    if m2 <= y2 <= b2 and b1 > m1:
        pairs_hi.append((b1, y2))
    x2 = c + b2
    if m1 < x2 <= b1:
        pairs_hi.append((x2, b2))
    if not pairs_hi:
        return best
    pairs_lo = []
    x1 = max(a1, c + a2)
    if x1 <= m1:
        pairs_lo.append((x1, a2))
    y1 = a1 - c
    if a2 <= y1 < m2:
        pairs_lo.append((a1, y1))
    y1 = m1 - c
    if a2 <= y1 < m2:
        pairs_lo.append((m1, y1))
    for x2, y2 in pairs_hi:
        for x1, y1 in pairs_lo:
            if y1 >= m2:          # would need x1 = c + m2 > m1: infeasible
                continue
            v = 1.0 - (x2 - m1) / (x2 - x1) * (m2 - y1) / (y2 - y1)
            if v > best:
                best = v
    return best


def balance_bounds(a1: float, m1: float, b1: float, a2: float, m2: float, b2: float, d_w: float,
                   t: float = 1.0) -> tuple[float, float]:
    """(U, L) of P[(X + d_w) / Y > t] for X = P_other [W], Y = P_g [W] (``power_balance``).

    Preconditions (the caller checks): 0 <= a1 <= m1 <= b1, 0 <= a2 <= m2 <= b2, d_w >= 0, t > 0.
    U: closure P_non >= t (Y = 0 counts as failure); L: open set P_non > t, the infimum over the
    admissible measures (a mass near Y = 0 with X + d_w = 0 is safe in the limit Y -> 0+).
    E[Y] = 0 pins Y at 0: P_non = inf almost surely, U = L = 1.
    """
    if m2 <= 0.0:
        return 1.0, 1.0
    tu = t * (1.0 - _REL_F_TOL)
    u = sup_p_diff_ge(a1, m1, b1, tu * a2, tu * m2, tu * b2, -d_w)
    tl = t * (1.0 + _REL_F_TOL)
    low = 1.0 - sup_p_diff_ge(tl * a2, tl * m2, tl * b2, a1, m1, b1, d_w)
    return u, max(low, 0.0)


def balance_upper(a1: float, m1: float, b1: float, a2: float, m2: float, b2: float, d_w: float,
                  t: float = 1.0) -> float:
    """U alone (see :func:`balance_bounds`), for the certified-speed search."""
    tu = t * (1.0 - _REL_F_TOL)
    return sup_p_diff_ge(a1, m1, b1, tu * a2, tu * m2, tu * b2, -d_w)


def balance_pnon_sup(a1: float, m1: float, b1: float, a2: float, m2: float, b2: float, d_w: float) -> float:
    """sup of P_non over the box: the worst corner (b1 + d_w) / a2, inf when a2 <= 0 (no power).

    As in :func:`flightsw.ouq.bounds.pnon_sup`, an input whose mean is at an end of its interval
    is a Dirac there (the only admissible measure), so its box collapses to the mean.
    """
    if m1 <= a1 or m1 >= b1:
        b1 = m1
    if m2 <= a2 or m2 >= b2:
        a2 = m2
    return (b1 + d_w) / a2 if a2 > 0 else math.inf
