"""Gain maps of Section VIII (Figures 23-26) over a (k_P,F, k_D,F) grid.

One :func:`flightsw.control.closed_loop.simulate_batch` call computes every
pair of the grid at once.  The maps (rows = k_D,F, columns = k_P,F):

* Fig. 23  max P_non = max_t F v / P_g
* Fig. 24  displacement upper bound max x (unit step: 1 + overshoot) [m]
* Fig. 25  max speed max |v| [m/s]
* Fig. 26  peak time of the overshoot [s] (inf where the response has none)

P_c does not depend on P_g, so :meth:`GainMap.pnon` re-scales the one
simulation for any available power (a PV estimate or an OUQ interval end).
Plotting lives in ``flightsw.commands.gains`` (this module stays pure).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightsw.control.closed_loop import (
    LoopMetrics, PlantParams, Reference, SimConfig, reference_by_name, simulate_batch, step,
)

__all__ = ["GainMap", "compute_gain_map", "FIGURES", "figure_field"]


@dataclass
class GainMap:
    """Metrics over the grid; arrays have shape (len(kd_f), len(kp_f))."""

    kp_f: np.ndarray
    kd_f: np.ndarray
    ki_f: float
    reference: str
    plant: PlantParams
    config: SimConfig
    metrics: LoopMetrics

    @property
    def shape(self) -> tuple[int, int]:
        return (self.kd_f.size, self.kp_f.size)

    def pnon(self, pg_w: float | None = None) -> np.ndarray:
        """max P_non over the grid for P_g = pg_w [W] (default: the plant's)."""
        return self.metrics.max_pnon if pg_w is None else self.metrics.pnon_at(pg_w)

    def index_of(self, kp_f: float, kd_f: float) -> tuple[int, int]:
        """(row, col) of the grid point nearest to (kp_f, kd_f)."""
        return int(np.argmin(np.abs(self.kd_f - kd_f))), int(np.argmin(np.abs(self.kp_f - kp_f)))

    def point(self, row: int, col: int, pg_w: float | None = None) -> dict[str, float]:
        d = self.metrics.at((row, col))
        d["max_pnon"] = float(self.pnon(pg_w)[row, col])
        d["kp_f"] = float(self.kp_f[col])
        d["kd_f"] = float(self.kd_f[row])
        d["ki_f"] = float(self.ki_f)
        return d


def compute_gain_map(n: int = 101, kp_max: float = 1000.0, kd_max: float = 1000.0, *,
                     n_kd: int | None = None, kp_min: float = 0.0, kd_min: float = 0.0,
                     ki_f: float = 0.0, reference: Reference | str | None = None,
                     plant: PlantParams | None = None, config: SimConfig | None = None) -> GainMap:
    """Simulate the n x n_kd grid over [kp_min, kp_max] x [kd_min, kd_max] (Section VIII)."""
    n_kd = n if n_kd is None else n_kd
    if n < 2 or n_kd < 2:
        raise ValueError(f"gain map needs at least 2 points per axis, got n={n}, n_kd={n_kd}")
    for name, lo, hi in (("kp", kp_min, kp_max), ("kd", kd_min, kd_max)):
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise ValueError(f"{name} range must satisfy 0 <= {name}_min < {name}_max, got [{lo}, {hi}]")
    if not (math.isfinite(ki_f) and ki_f >= 0):
        raise ValueError(f"ki_f must be finite and >= 0, got {ki_f!r}")
    plant = plant or PlantParams()
    config = config or SimConfig()
    ref = reference_by_name(reference) if isinstance(reference, str) else (reference or step())
    kp = np.linspace(kp_min, kp_max, n)
    kd = np.linspace(kd_min, kd_max, n_kd)
    KP, KD = np.meshgrid(kp, kd)
    metrics = simulate_batch(KP, KD, ki_f, reference=ref, plant=plant, config=config)
    return GainMap(kp, kd, float(ki_f), ref.name, plant, config, metrics)


#: figure id -> (title, metric, unit)
FIGURES: dict[str, tuple[str, str, str]] = {
    "fig23_pnon": ("Fig. 23: max P_non = max F v / P_g", "max_pnon", "-"),
    "fig24_displacement": ("Fig. 24: displacement upper bound max x_I (overshoot)", "max_position_m", "m"),
    "fig25_max_speed": ("Fig. 25: upper bound of velocity max |dx_I/dt|", "max_speed_m_s", "m/s"),
    "fig26_peak_time": ("Fig. 26: peak time", "peak_time_s", "s"),
}


def figure_field(gmap: GainMap, fig_id: str, pg_w: float | None = None) -> np.ndarray:
    """The (n_kd, n_kp) array that figure ``fig_id`` shows."""
    try:
        _, metric, _ = FIGURES[fig_id]
    except KeyError:
        raise ValueError(f"unknown figure {fig_id!r}; known: {', '.join(FIGURES)}") from None
    if metric == "max_pnon":
        return gmap.pnon(pg_w)
    return np.asarray(getattr(gmap.metrics, metric))
