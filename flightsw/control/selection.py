"""Gain selection in the admissible set of Section VIII (Eq. 31 plus performance bounds).

Admissible: P_non <= 1 (the self-powered set A of Eq. 31 with eps = 0) at the
*worst* available power (the low end of a P_g interval, e.g. from OUQ), and the
performance bounds of Section VIII: overshoot (unit step: max x <= 1.6 m, i.e.
overshoot <= 0.6 m), speed lower bound (e.g. >= 1 m/s "to avoid large time
delays"), optional peak, rise and settling time bounds.

Recommendation (``prefer``):
* "margin":   the admissible pair with the smallest P_non (most power margin),
               ties broken by faster settling;
* "fast":     the admissible pair with the shortest settling time;
* "balanced": the fastest-settling pair whose P_non <= pnon_budget (default
               0.5, i.e. it stays self-powered at half the P_g) and whose grid
               neighbours are all admissible (robust to a one-step gain error);
               falls back to "fast" on the interior, then on the whole set.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightsw.control.closed_loop import (
    PlantParams, Reference, SimConfig, reference_by_name, simulate_batch, step,
)
from flightsw.control.gain_map import GainMap

__all__ = ["PerformanceBounds", "Selection", "admissible_mask", "select_gains", "PointCheck",
           "check_gains", "TABLE1", "check_table1"]


@dataclass(frozen=True)
class PerformanceBounds:
    """Section VIII bounds; None disables a bound.

    A response without overshoot has no peak; it meets max_peak_time_s when it
    settles within that time.
    """

    max_pnon: float = 1.0
    max_overshoot_m: float | None = 0.6
    min_speed_m_s: float | None = 1.0
    max_speed_m_s: float | None = None
    max_peak_time_s: float | None = None
    max_rise_time_s: float | None = None
    max_settling_time_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("max_pnon", "max_overshoot_m", "min_speed_m_s", "max_speed_m_s",
                     "max_peak_time_s", "max_rise_time_s", "max_settling_time_s"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PerformanceBounds.{name} must be a finite number >= 0 or None, got {v!r}")


def _criteria(m: dict[str, np.ndarray], pnon: np.ndarray, b: PerformanceBounds) -> dict[str, np.ndarray]:
    ok = {"self_powered": pnon <= b.max_pnon}
    if b.max_overshoot_m is not None:
        ov = np.nan_to_num(m["overshoot_m"], nan=0.0)
        ok["overshoot"] = ov <= b.max_overshoot_m
    if b.min_speed_m_s is not None:
        ok["min_speed"] = m["max_speed_m_s"] >= b.min_speed_m_s
    if b.max_speed_m_s is not None:
        ok["max_speed"] = m["max_speed_m_s"] <= b.max_speed_m_s
    if b.max_peak_time_s is not None:
        pk = m["peak_time_s"]
        ok["peak_time"] = np.where(np.isfinite(pk), pk <= b.max_peak_time_s,
                                   m["settling_time_s"] <= b.max_peak_time_s)
    if b.max_rise_time_s is not None:
        ok["rise_time"] = m["rise_time_s"] <= b.max_rise_time_s
    if b.max_settling_time_s is not None:
        ok["settling_time"] = m["settling_time_s"] <= b.max_settling_time_s
    return ok


def _worst_pg(pg_w: float | None, pg_interval: tuple[float, float] | None, default: float) -> tuple[float, float]:
    """(worst, best) P_g [W]: the interval's ends, or the point value twice."""
    if pg_w is not None and pg_interval is not None:
        raise ValueError("give either pg_w or pg_interval, not both")
    if pg_interval is not None:
        lo, hi = (float(pg_interval[0]), float(pg_interval[1]))
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"pg_interval must satisfy 0 < lo <= hi, got {pg_interval!r}")
        return lo, hi
    p = float(default if pg_w is None else pg_w)
    if not (math.isfinite(p) and p > 0):
        raise ValueError(f"pg_w must be finite and > 0, got {pg_w!r}")
    return p, p


def admissible_mask(gmap: GainMap, bounds: PerformanceBounds | None = None, *, pg_w: float | None = None,
                    pg_interval: tuple[float, float] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(admissible mask, per-criterion masks) over the grid, at the worst P_g."""
    bounds = bounds or PerformanceBounds()
    worst, _ = _worst_pg(pg_w, pg_interval, gmap.plant.pg_w)
    m = {k: np.asarray(getattr(gmap.metrics, k)) for k in gmap.metrics.ARRAYS}
    crit = _criteria(m, gmap.pnon(worst), bounds)
    mask = np.logical_and.reduce(list(crit.values()))
    return mask, crit


@dataclass
class Selection:
    """Result of :func:`select_gains`."""

    count: int
    total: int
    admissible_kp_kd: np.ndarray  # (count, 2)
    recommended: dict[str, float] | None
    reason: str
    prefer: str
    pg_worst_w: float
    pg_best_w: float
    failing: dict[str, int] = field(default_factory=dict)

    def as_dict(self, max_points: int = 0) -> dict:
        d = {"count": self.count, "total": self.total, "recommended": self.recommended,
             "reason": self.reason, "prefer": self.prefer, "pg_worst_w": self.pg_worst_w,
             "pg_best_w": self.pg_best_w, "failing": self.failing}
        if max_points:
            d["admissible_kp_kd"] = self.admissible_kp_kd[:max_points].tolist()
        return d


def _interior(mask: np.ndarray) -> np.ndarray:
    inner = mask.copy()
    inner[1:, :] &= mask[:-1, :]
    inner[:-1, :] &= mask[1:, :]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    return inner


def select_gains(gmap: GainMap, bounds: PerformanceBounds | None = None, *, pg_w: float | None = None,
                 pg_interval: tuple[float, float] | None = None, prefer: str = "balanced",
                 pnon_budget: float = 0.5) -> Selection:
    """Admissible gains and a recommended point with the reason for the choice."""
    if prefer not in ("balanced", "margin", "fast"):
        raise ValueError(f"prefer must be 'balanced', 'margin' or 'fast', got {prefer!r}")
    bounds = bounds or PerformanceBounds()
    worst, best = _worst_pg(pg_w, pg_interval, gmap.plant.pg_w)
    mask, crit = admissible_mask(gmap, bounds, pg_interval=(worst, best))
    failing = {k: int((~v).sum()) for k, v in crit.items()}
    rows, cols = np.nonzero(mask)
    pts = np.column_stack([gmap.kp_f[cols], gmap.kd_f[rows]]) if rows.size else np.zeros((0, 2))
    total = mask.size
    pnon = gmap.pnon(worst)
    settle = np.asarray(gmap.metrics.settling_time_s)
    if rows.size == 0:
        binding = max(failing, key=failing.get) if failing else "?"
        return Selection(0, total, pts, None, f"no admissible gains on the grid; most binding: {binding} "
                         f"(fails at {failing.get(binding, 0)} of {total} points)", prefer, worst, best, failing)

    def pick(candidates: np.ndarray, key: str) -> tuple[int, int] | None:
        if not candidates.any():
            return None
        if key == "margin":
            primary = np.where(candidates, pnon, np.inf)
            secondary = np.where(candidates, settle, np.inf)
        else:
            primary = np.where(candidates, settle, np.inf)
            secondary = np.where(candidates, pnon, np.inf)
        flat = np.lexsort((secondary.ravel(), primary.ravel()))[0]
        return np.unravel_index(flat, mask.shape)  # type: ignore[return-value]

    inner = _interior(mask)
    if prefer == "margin":
        rc, why = pick(mask, "margin"), "most power margin (smallest P_non), then fastest settling"
    elif prefer == "fast":
        rc, why = pick(mask, "fast"), "fastest response (shortest settling time), then smallest P_non"
    else:
        budget = inner & (pnon <= pnon_budget)
        rc = pick(budget, "fast")
        why = (f"fastest settling with P_non <= {pnon_budget:g} (self-powered down to "
               f"{pnon_budget * 100:.0f} % of P_g) and all grid neighbours admissible")
        if rc is None:
            rc = pick(inner, "fast")
            why = "fastest settling among interior admissible points (none within the P_non budget)"
        if rc is None:
            rc = pick(mask, "fast")
            why = "fastest settling (the admissible set has no interior point)"
    r, c = rc
    rec = gmap.point(int(r), int(c), worst)
    rec["max_pnon_best"] = float(gmap.pnon(best)[r, c])
    rec["power_margin"] = 1.0 - rec["max_pnon"]
    rec["interior"] = bool(inner[r, c])
    reason = (f"{why}: k_P,F = {rec['kp_f']:.1f} N/m, k_D,F = {rec['kd_f']:.1f} N s/m gives max P_non "
              f"{rec['max_pnon']:.3f} at P_g = {worst:.1f} W, overshoot {rec['overshoot_m']:.3f} m, max speed "
              f"{rec['max_speed_m_s']:.2f} m/s, settling {rec['settling_time_s']:.2f} s "
              f"({rows.size} of {total} grid points admissible)")
    return Selection(int(rows.size), total, pts, rec, reason, prefer, worst, best, failing)


# --- direct checks of given gains ------------------------------------------


@dataclass
class PointCheck:
    label: str
    kp_f: float
    ki_f: float
    kd_f: float
    reference: str
    metrics: dict[str, float]
    criteria: dict[str, bool]
    paper: dict[str, float] = field(default_factory=dict)

    @property
    def self_powered(self) -> bool:
        return self.criteria["self_powered"]

    @property
    def admissible(self) -> bool:
        """P_non <= 1 and the displacement (overshoot) bound: Eq. (31) with X_2."""
        return self.criteria["self_powered"] and self.criteria.get("overshoot", True)

    @property
    def meets_all(self) -> bool:
        return all(self.criteria.values())

    def as_dict(self) -> dict:
        return {"label": self.label, "kp_f": self.kp_f, "ki_f": self.ki_f, "kd_f": self.kd_f,
                "reference": self.reference, "metrics": self.metrics, "criteria": self.criteria,
                "admissible": self.admissible, "meets_all": self.meets_all, "paper": self.paper}


def check_gains(points: list[tuple[str, float, float, float, str]], bounds: PerformanceBounds | None = None, *,
                plant: PlantParams | None = None, config: SimConfig | None = None,
                pg_w: float | None = None) -> list[PointCheck]:
    """Simulate (label, kp, ki, kd, reference) points and test them against the bounds.

    Points sharing a reference are simulated in one batch.
    """
    bounds = bounds or PerformanceBounds()
    plant = plant or PlantParams()
    pg = plant.pg_w if pg_w is None else float(pg_w)
    out: list[PointCheck | None] = [None] * len(points)
    by_ref: dict[str, list[int]] = {}
    for i, p in enumerate(points):
        by_ref.setdefault(p[4], []).append(i)
    for ref_name, idx in by_ref.items():
        ref: Reference = reference_by_name(ref_name) if ref_name else step()
        kp = np.array([points[i][1] for i in idx])
        ki = np.array([points[i][2] for i in idx])
        kd = np.array([points[i][3] for i in idx])
        m = simulate_batch(kp, kd, ki, reference=ref, plant=plant, config=config)
        arrays = {k: np.asarray(getattr(m, k)) for k in m.ARRAYS}
        crit = _criteria(arrays, m.pnon_at(pg), bounds)
        for j, i in enumerate(idx):
            label, a, b, c, _ = points[i]
            metrics = {k: float(v[j]) for k, v in arrays.items()}
            metrics["max_pnon"] = float(m.pnon_at(pg)[j])
            out[i] = PointCheck(label, a, b, c, ref_name, metrics, {k: bool(v[j]) for k, v in crit.items()})
    return [o for o in out if o is not None]


#: Table 1 force-loop gains (P, I, D) and the paper's reported step metrics, plus Section VIII's point.
TABLE1: tuple[tuple[str, float, float, float, str, dict[str, float]], ...] = (
    ("Table 1 step (F)", 122.8, 10.8, 150.8, "step",
     {"rise_time_s": 0.108, "settling_time_s": 1.53, "overshoot_frac": 0.20}),
    ("Table 1 ramp (F)", 122.8, 10.8, 150.8, "ramp1",
     {"rise_time_s": 0.108, "settling_time_s": 1.53, "overshoot_frac": 0.20}),
    ("Sec. VIII k_P = k_D = 100", 100.0, 0.0, 100.0, "step", {"overshoot_frac": 0.0}),
    ("Table 1 Z2 (F)", 12.3, 0.34, 47.7, "Z2", {"rise_time_s": 0.34, "settling_time_s": 4.85, "overshoot_frac": 0.20}),
    ("Table 1 Z3 (F)", 12.3, 0.34, 47.7, "Z3", {"rise_time_s": 0.34, "settling_time_s": 4.85, "overshoot_frac": 0.20}),
    ("Table 1 Z4 (F)", 12.3, 0.34, 47.7, "Z4", {"rise_time_s": 0.34, "settling_time_s": 4.85, "overshoot_frac": 0.20}),
    ("Table 1 Z5 (F)", 5.36, 0.1, 31.5, "Z5", {"rise_time_s": 0.51, "settling_time_s": 7.3, "overshoot_frac": 0.20}),
)


def check_table1(bounds: PerformanceBounds | None = None, *, plant: PlantParams | None = None,
                 config: SimConfig | None = None, pg_w: float | None = None) -> list[PointCheck]:
    """Table 1's force gains (and k_P = k_D = 100) simulated in this model against the bounds."""
    checks = check_gains([(lab, kp, ki, kd, ref) for lab, kp, ki, kd, ref, _ in TABLE1], bounds,
                         plant=plant, config=config, pg_w=pg_w)
    for chk, row in zip(checks, TABLE1):
        chk.paper = dict(row[5])
    return checks
