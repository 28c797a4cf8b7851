"""Simulated days (issue 17): a scenario family over 24-72 h of simulated time (sun, clouds, night)
that runs far faster than real time without the MAVLink endpoint, to check the perpetual-flight
certificate against simulated days.

A *day scenario* is an endurance spec (vehicle, place, start date, horizon, flight profile) and a
*seeded day* a draw of the certificate's uncertain inputs (clearness, i.e. the cloud attenuation
over the horizon; consumption factor; PV efficiency; battery energy) from an admissible product
measure: every input a Dirac mixture inside its bounds whose mean meets the constraint.  The day is
then flown by a step loop of its own at a fine step (60 s by default, the certificate typically
uses 600-3600 s): the sun and clear sky of pvlib and the hull's PV model on the fine grid
(flightsw.endurance.model.powers), the battery integrated step by step with charge/discharge
efficiency, the charge-power limit and the full-battery cap (not the certificate's closed-form
reflection), and the minimum state of charge recorded.

The check (tests/test_sim_days.py): on seeded days inside the admissible set the observed frequency
of falling below reserve never exceeds U (up to the binomial spread of the number of days drawn),
and for each measure the exact failure probability of the simulated days (every support
combination flown once, weighted) is at most U.

Nothing here opens a socket or reads a clock except :func:`run_family`, which times itself.
"""
from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from flightsw.endurance.certificate import Uncertainty
from flightsw.endurance.model import EnduranceSpec, powers
from flightsw.ouq.bounds import Scenario

INPUTS = ("clearness", "consumption_factor", "eta", "battery_wh")
SIM_STEP_S = 60.0   # the model's finest step (flightsw.endurance.model.RANGES)


@dataclass(frozen=True)
class DaysResult:
    """Flown days: per day, the inputs, the minimum and final SoC, and whether it fell below reserve."""

    inputs: Mapping[str, np.ndarray]
    min_soc: np.ndarray
    end_soc: np.ndarray
    below_reserve: np.ndarray
    simulated_s: float
    wall_s: float = 0.0

    @property
    def frequency(self) -> float:
        return float(np.mean(self.below_reserve)) if self.below_reserve.size else 0.0

    @property
    def realtime_factor(self) -> float:
        """Simulated time of all days over the wall time it took (inf when too quick to time)."""
        total = self.simulated_s * self.min_soc.size
        return total / self.wall_s if self.wall_s > 0 else float("inf")


def fly_days(spec: EnduranceSpec, inputs: Mapping[str, np.ndarray], *, step_s: float = SIM_STEP_S) -> DaysResult:
    """Fly every day of ``inputs`` (arrays (N,) of the four uncertain inputs) over spec's horizon at
    ``step_s``; the battery is a step loop (see the module docstring)."""
    fine = spec.replace(step_s=float(step_s)).validated()
    x = {k: np.asarray(inputs[k], dtype=float).reshape(-1) for k in INPUTS}
    pg, pc = powers(fine, eta=x["eta"], clearness=x["clearness"], consumption_factor=x["consumption_factor"])
    cap = 3600.0 * x["battery_wh"]
    e = spec.initial_soc * cap
    lowest = e.copy()
    for k in range(pg.shape[-1]):
        net = pg[:, k] - pc[:, k]
        if_charging = spec.charge_efficiency * np.minimum(net, spec.charge_power_max_w)
        e = np.minimum(cap, e + step_s * np.where(net > 0.0, if_charging, net / spec.discharge_efficiency))
        np.minimum(lowest, e, out=lowest)
    min_soc = lowest / cap
    return DaysResult(x, min_soc, e / cap, min_soc < spec.reserve_soc, fine.days * 86400.0)


def random_admissible_measure(uncertain: Mapping[str, Uncertainty], rng: np.random.Generator,
                              fixed: Mapping[str, float] | None = None) -> Scenario:
    """A random admissible product measure: an input with a mean gets two points either side of it
    (weights fixed by the mean), one without a mean a single point in its bounds (or ``fixed``'s)."""
    pts, wts = {}, {}
    for k in INPUTS:
        u = uncertain[k]
        if u.mean is None and fixed and k in fixed:
            pts[k], wts[k] = (float(fixed[k]),), (1.0,)
            continue
        if u.mean is None or u.upper <= u.lower:
            pts[k], wts[k] = (float(rng.uniform(u.lower, u.upper)),), (1.0,)
            continue
        lo, hi = float(rng.uniform(u.lower, u.mean)), float(rng.uniform(u.mean, u.upper))
        w = (hi - u.mean) / (hi - lo) if hi > lo else 1.0
        pts[k], wts[k] = (lo, hi), (w, 1.0 - w)
    return Scenario(pts, wts, float("nan"))


def draw_days(measure: Scenario, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``n`` seeded days: each input drawn independently from its Dirac mixture."""
    out = {}
    for k in INPUTS:
        p = np.asarray(measure.points[k], dtype=float)
        w = np.clip(np.asarray(measure.weights[k], dtype=float), 0.0, None)
        out[k] = p[rng.choice(p.size, size=n, p=w / w.sum())]
    return out


def support_days(measure: Scenario) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Every support combination of ``measure`` once, with its probability."""
    combos = list(itertools.product(*[range(len(measure.points[k])) for k in INPUTS]))
    x = {k: np.array([measure.points[k][c[i]] for c in combos]) for i, k in enumerate(INPUTS)}
    w = np.array([np.prod([measure.weights[k][c[i]] for i, k in enumerate(INPUTS)]) for c in combos])
    return x, w


def run_family(spec: EnduranceSpec, measure: Scenario, *, n_days: int, seed: int,
               step_s: float = SIM_STEP_S) -> DaysResult:
    """``n_days`` seeded days drawn from ``measure`` flown at ``step_s``, timed (wall clock; the sky
    of pvlib on the fine grid included the first time, memoized after)."""
    rng = np.random.default_rng(seed)
    x = draw_days(measure, n_days, rng)
    t0 = time.perf_counter()
    r = fly_days(spec, x, step_s=step_s)
    return DaysResult(r.inputs, r.min_soc, r.end_soc, r.below_reserve, r.simulated_s, time.perf_counter() - t0)
