"""Perpetual-flight margins of a day/night energy trajectory, as the AtlantikSolar work defines them.

After Oettershagen et al., "A solar-powered hand-launchable UAV for low-altitude multi-day continuous
flight", IEEE ICRA 2015, and "Design of small hand-launched solar-powered UAVs: From concept study to a
multi-day world endurance record flight", J. Field Robotics 34(7):1352-1377, 2017 (AtlantikSolar's
81-hour flight: 39 % minimum state of charge, 6.8 h excess time, 6.2 h charge margin):

* excess time t_exc: the time the vehicle could still keep flying on the battery energy left at the
  end of the night, i.e. at the morning instant when the solar power has risen to the power
  consumption (P_g = P_c), t_exc = E_bat(t_morning) / P_c(t_morning);
* charge margin t_cm: the time the battery stays fully charged during the day, from the instant it
  reaches full charge to the evening instant when the solar power falls below the consumption
  (P_g = P_c) and the discharge starts; 0 when the battery never fills that day;
* the minimum state of charge over the horizon and when it occurs;
* the 24 h energy balance: the vehicle ends each 24 h with at least the charge it started it with.

Times in seconds from the start of the horizon (the report converts to hours); energies in J.
The crossings P_g = P_c are interpolated linearly between step midpoints, the energy at a crossing
linearly between step ends.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_FULL_REL = 1e-9


@dataclass(frozen=True)
class Night:
    """One night: evening and morning crossings [s] (None: outside the horizon), excess time [s]."""

    evening_s: float | None
    morning_s: float | None
    energy_at_morning_j: float | None
    excess_time_s: float | None


@dataclass(frozen=True)
class Day:
    """One day: morning and evening crossings [s] (None: outside the horizon), charge margin [s]."""

    morning_s: float | None
    evening_s: float | None
    full_at_s: float | None
    charge_margin_s: float


@dataclass(frozen=True)
class Margins:
    min_soc: float
    min_soc_at_s: float
    nights: tuple[Night, ...]
    days: tuple[Day, ...]
    balance_24h: tuple[tuple[float, float], ...]     # (SoC at the start, SoC 24 h later) per 24 h window
    notes: tuple[str, ...] = field(default=())

    @property
    def excess_time_s(self) -> float | None:
        """The smallest excess time over the nights whose morning is inside the horizon."""
        v = [n.excess_time_s for n in self.nights if n.excess_time_s is not None]
        return min(v) if v else None

    @property
    def charge_margin_s(self) -> float | None:
        """The smallest charge margin over the days whose evening is inside the horizon."""
        v = [d.charge_margin_s for d in self.days if d.evening_s is not None]
        return min(v) if v else None

    @property
    def balance_closes(self) -> bool | None:
        if not self.balance_24h:
            return None
        return all(end >= start - 1e-9 for start, end in self.balance_24h)


def _crossings(t_mid_s: np.ndarray, surplus_w: np.ndarray) -> tuple[list[float], list[float]]:
    """Times where the surplus P_g - P_c goes from < 0 to >= 0 (mornings) and from >= 0 to < 0 (evenings)."""
    neg = surplus_w < 0.0
    mornings, evenings = [], []
    for k in np.nonzero(neg[:-1] != neg[1:])[0]:
        a, b = surplus_w[k], surplus_w[k + 1]
        frac = 0.0 if b == a else (-a) / (b - a)
        tc = float(t_mid_s[k] + frac * (t_mid_s[k + 1] - t_mid_s[k]))
        (mornings if neg[k] else evenings).append(tc)
    return mornings, evenings


def compute_margins(*, t_mid_s: np.ndarray, step_s: float, energy_j: np.ndarray, capacity_j: float,
                    pg_w: np.ndarray, pc_w: np.ndarray) -> Margins:
    """The margins of one trajectory (energy_j at the n+1 step ends, powers at the n step midpoints)."""
    t_end = np.arange(len(energy_j)) * step_s
    soc = energy_j / capacity_j
    k = int(np.argmin(soc))
    surplus = pg_w - pc_w
    mornings, evenings = _crossings(t_mid_s, surplus)
    notes = []
    if not mornings and not evenings:
        notes.append("no sunrise or sunset crossing P_g = P_c in the horizon ("
                     + ("the surplus never ends: no night" if surplus.min() >= 0 else "the sun never covers the consumption")
                     + ")")

    def e_at(ts: float) -> float:
        return float(np.interp(ts, t_end, energy_j))

    def pc_at(ts: float) -> float:
        return float(np.interp(ts, t_mid_s, pc_w))

    nights = []
    for ev in [None] + evenings:
        later = [m for m in mornings if ev is None or m > ev]
        mo = later[0] if later else None
        if ev is None and (mo is None or (evenings and evenings[0] < mo)):
            continue                      # the horizon does not start in a night
        if mo is None:
            nights.append(Night(ev, None, None, None))
            continue
        e = e_at(mo)
        nights.append(Night(ev, mo, e, e / pc_at(mo) if pc_at(mo) > 0 else float("inf")))
    days = []
    full = energy_j >= capacity_j * (1.0 - _FULL_REL)
    for mo in [None] + mornings:
        later = [e for e in evenings if mo is None or e > mo]
        ev = later[0] if later else None
        if mo is None and (ev is None or (mornings and mornings[0] < ev)):
            continue                      # the horizon does not start in a day
        lo = 0.0 if mo is None else mo
        hi = t_end[-1] if ev is None else ev
        idx = np.nonzero(full & (t_end >= lo) & (t_end <= hi))[0]
        t_full = float(t_end[idx[0]]) if idx.size else None
        margin = (hi - t_full) if (t_full is not None and ev is not None) else 0.0
        days.append(Day(mo, ev, t_full, float(margin)))
    per_day = int(round(86400.0 / step_s))
    balance = tuple((float(soc[i]), float(soc[i + per_day])) for i in range(0, len(soc) - per_day, per_day))
    return Margins(float(soc[k]), float(t_end[k]), tuple(nights), tuple(days), balance, tuple(notes))
