"""sample -> estimate -> margin -> decision: the one object live and replay share.

The live service (:mod:`flightsw.service`) and the log replay
(:mod:`flightsw.replay`) both build a :class:`Pipeline` and call
:meth:`Pipeline.step` on each :class:`~flightsw.records.Sample`, so a replay
shows exactly what the vehicle would have estimated and decided.  No I/O,
no clock: time is the sample's ``t_s``.

Stages (each a small class with its own frozen params dataclass):

1. :class:`~flightsw.estimation.PowerEstimator` - Kalman filter for I_PV, P_g,
   P_c, P_non (Eq. 12-20).
2. :class:`~flightsw.ouq.MarginMonitor` - OUQ bounds U(A), L(A) on
   P[P_non > 1] (Eq. 21-23) and the certified solar-powered speed (Sec. VI).
3. :class:`~flightsw.control.policy.RetunePolicy` - NONE / RETUNE_GAINS /
   LIMIT_SPEED / RESTORE with hysteresis and dwell, writes within bounds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

from flightsw.control.autopilot_params import param_map
from flightsw.control.policy import PolicyParams, RetunePolicy
from flightsw.estimation import EstimatorParams, PowerEstimator
from flightsw.ouq import MarginMonitor, MonitorParams
from flightsw.records import Estimate, Margin, Sample, Step, is_finite
from flightsw.vehicle import Vehicle

__all__ = ["Pipeline", "PipelineConfig"]

AUTOPILOTS = ("px4", "ardupilot")


@dataclass(frozen=True)
class PipelineConfig:
    """Parameters of every stage.

    margin_period_s: evaluate the OUQ margin at most this often [s] (0 = every
        sample); between evaluations the last margin is carried forward, so the
        policy still sees one margin per sample.
    autopilot: parameter naming, "px4" or "ardupilot".
    assume_writes_applied: treat each decision's writes as confirmed at once
        (replay and advise mode, where nothing reads the values back); the live
        active service leaves it False and calls :meth:`Pipeline.note_params`
        with read-back values only.
    """

    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    monitor: MonitorParams = field(default_factory=MonitorParams)
    policy: PolicyParams = field(default_factory=PolicyParams)
    autopilot: str = "px4"
    margin_period_s: float = 0.0
    assume_writes_applied: bool = False

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot: must be one of {AUTOPILOTS}, got {self.autopilot!r}")
        if not (math.isfinite(self.margin_period_s) and self.margin_period_s >= 0):
            raise ValueError(f"margin_period_s: must be a finite number >= 0, got {self.margin_period_s!r}")


def _speed_m_s(sample: Sample) -> float | None:
    """Air-relative speed if measured, else horizontal ground speed [m/s]."""
    if is_finite(sample.airspeed_m_s):
        return abs(float(sample.airspeed_m_s))
    return sample.ground_speed_m_s


class Pipeline:
    """One telemetry sample in, one :class:`~flightsw.records.Step` out."""

    def __init__(self, vehicle: Vehicle, config: PipelineConfig | None = None,
                 *, originals: Mapping[str, float] | None = None):
        self.vehicle = vehicle
        self.config = config or PipelineConfig()
        self.param_map = param_map(self.config.autopilot)
        self.estimator = PowerEstimator(vehicle, self.config.estimator)
        self.monitor = MarginMonitor(vehicle, self.config.monitor)
        self.policy = RetunePolicy(self.config.policy, self.param_map, vehicle.mass_kg,
                                   originals=originals)
        self._params: dict[str, float] = {}
        self._margin: Margin | None = None
        self._margin_t_s = -math.inf
        self.steps = 0

    @property
    def params(self) -> dict[str, float]:
        """The autopilot parameter values the pipeline believes are set."""
        return dict(self._params)

    def note_params(self, values: Mapping[str, float]) -> None:
        """Tell the pipeline the autopilot's confirmed parameter values (autopilot names)."""
        for name, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self._params[str(name)] = float(value)

    def set_originals(self, values: Mapping[str, float]) -> None:
        """The values RESTORE returns to (saved by the service before its first write)."""
        self.policy.set_originals(values)

    def _margin_for(self, estimate: Estimate, sample: Sample) -> Margin:
        period = self.config.margin_period_s
        t = estimate.t_s
        fresh = (self._margin is None or period <= 0 or not math.isfinite(t)
                 or t - self._margin_t_s >= period or t < self._margin_t_s)
        if fresh:
            self._margin = self.monitor.evaluate(estimate, speed_m_s=_speed_m_s(sample))
            self._margin_t_s = t
            return self._margin
        m = self._margin
        assert m is not None
        return Margin(t_s=t, upper_bound=m.upper_bound, lower_bound=m.lower_bound, epsilon=m.epsilon,
                      pnon_sup=m.pnon_sup, ok=m.ok, certified_speed_m_s=m.certified_speed_m_s,
                      certified=m.certified, solve_ms=0.0, note="carried forward")

    def step(self, sample: Sample) -> Step:
        """Run estimator, OUQ monitor and policy on one sample."""
        estimate = self.estimator.update(sample)
        margin = self._margin_for(estimate, sample)
        decision = self.policy.decide(margin, estimate, sample, self._params)
        if self.config.assume_writes_applied and decision.writes:
            self.note_params({w.name: w.value for w in decision.writes})
        self.steps += 1
        return Step(sample=sample, estimate=estimate, margin=margin, decision=decision)

    def reset(self) -> None:
        """Forget all filter, monitor and policy state (a new flight)."""
        self.estimator.reset()
        self.monitor.reset()
        self.policy.reset()
        self._margin = None
        self._margin_t_s = -math.inf
        self.steps = 0
