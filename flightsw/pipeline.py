"""sample -> estimate -> margin -> decision: the one object live and replay share.

The live service (:mod:`flightsw.service`) and the log replay
(:mod:`flightsw.replay`) both build a :class:`Pipeline` and call
:meth:`Pipeline.step` on each :class:`~flightsw.records.Sample`, so a replay
shows exactly what the vehicle would have estimated and decided.  No I/O,
no clock: time is the sample's ``t_s``.

Stages (each a small class with its own frozen params dataclass):

0. guards: :class:`~flightsw.estimation.clock_guard.ClockGuard` holds a
   timestamp off the present time base until confirmed (one hostile
   ``time_boot_ms`` cannot blind the filter; a confirmed new base, e.g. a
   reboot, resets every stage with a note), and
   :func:`~flightsw.estimation.plausibility.screen_sample` turns readings
   impossible for the vehicle into bad data.  A held sample or an estimate
   older than ``stale_estimate_s`` never gives an "ok" margin and never
   reaches the policy.
1. :class:`~flightsw.estimation.PowerEstimator` - Kalman filter for I_PV, P_g,
   P_c, P_non (Eq. 12-20).
2. :class:`~flightsw.ouq.MarginMonitor` - OUQ bounds U(A), L(A) on
   P[P_non > 1] (Eq. 21-23) and the certified solar-powered speed (Sec. VI).
3. :class:`~flightsw.control.policy.RetunePolicy` - NONE / RETUNE_GAINS /
   LIMIT_SPEED / RESTORE with hysteresis and dwell, deciding inside the
   parameter table narrowed by ``PipelineConfig.bounds`` (the config's
   ``[bounds]``), every value through the write plan the live writer applies.
4. :class:`~flightsw.endurance.live.LiveEndurance` (issue 17) - the AtlantikSolar
   excess time and charge margin and the night certificate U from the present
   estimate (its P_c is the consumption: see that module for why) and state of
   charge, at most once per ``endurance.period_s`` of *sample* time (it costs
   milliseconds, a step tens of microseconds), carried between evaluations into
   :attr:`Step.excess_time_s`, :attr:`Step.charge_margin_s`,
   :attr:`Step.night_certificate_u`; the date and place from the sample's GPS
   time and fix when present, else the config's.  With ``policy.night_speed_limit``
   a failing night certificate also asks for the largest speed it allows, which
   the policy may set (LIMIT_SPEED).

Build it from the validated settings with
:func:`flightsw.pipeline_factory.pipeline_from_settings` (the service, replay,
the demo, the benches and the tests do), so live and replay compute the same.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from flightsw.control.autopilot_params import ParamMap
from flightsw.control.policy import NightLimit, PolicyParams, RetunePolicy
from flightsw.endurance.live import LiveEndurance, LiveEnduranceParams, NightReport
from flightsw.estimation import EstimatorParams, PowerEstimator
from flightsw.estimation.clock_guard import ClockGuard, ClockVerdict
from flightsw.estimation.plausibility import PlausibilityLimits, screen_sample
from flightsw.ouq import MarginMonitor, MonitorParams
from flightsw.records import Action, Decision, Estimate, Margin, Sample, Step, is_finite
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
    bounds: the config's ``[bounds]`` (name -> object with min, max and
        optionally max_step, max_frac; or (lo, hi)), narrowing the published
        parameter table the policy decides in (:meth:`ParamMap.with_limits`).
    assume_writes_applied: after each decision, believe the vehicle holds what
        the live writer would leave on it: the decision's planned values and the
        firmware's own side effects (:meth:`ParamMap.expected_after`).  Replay of
        a log flightsw did not fly sets it; the live active service leaves it
        False and calls :meth:`Pipeline.note_params` with read-back values.
    max_forward_jump_s, clock_confirm_samples: the :class:`ClockGuard` (a
        forward step longer than this [s], or any step back, is believed only
        after this many samples agree with it).
    stale_estimate_s: an estimate this much older than the sample [s] is
        stale: margin not ok, no decision.
    plausibility_current_margin: factor on the vehicle's own current limits
        (:class:`PlausibilityLimits`); 0 switches the screen off.
    endurance: the live margins and night certificate (the config's ``[endurance]``).
    """

    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    monitor: MonitorParams = field(default_factory=MonitorParams)
    policy: PolicyParams = field(default_factory=PolicyParams)
    autopilot: str = "px4"
    bounds: Mapping[str, Any] = field(default_factory=dict)
    margin_period_s: float = 0.0
    assume_writes_applied: bool = False
    max_forward_jump_s: float = 5.0
    clock_confirm_samples: int = 3
    stale_estimate_s: float = 2.0
    plausibility_current_margin: float = 3.0
    endurance: LiveEnduranceParams = field(default_factory=LiveEnduranceParams)

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot: must be one of {AUTOPILOTS}, got {self.autopilot!r}")
        ParamMap(self.autopilot).with_limits(self.bounds)  # an unknown or disjoint bound: ParamError naming it
        if not (math.isfinite(self.margin_period_s) and 0 <= self.margin_period_s <= 3600):
            raise ValueError(f"margin_period_s: must be a finite number in [0, 3600], got {self.margin_period_s!r}")
        for name, lo, hi in (("max_forward_jump_s", 0.01, 3600.0), ("stale_estimate_s", 0.01, 3600.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name}: must be a number in [{lo:g}, {hi:g}], got {v!r}")
        if not (isinstance(self.clock_confirm_samples, int) and 1 <= self.clock_confirm_samples <= 100):
            raise ValueError(f"clock_confirm_samples: must be an integer in 1..100, got {self.clock_confirm_samples!r}")
        m = self.plausibility_current_margin
        if not (isinstance(m, (int, float)) and math.isfinite(m) and (m == 0 or 1 <= m <= 100)):
            raise ValueError(f"plausibility_current_margin: must be 0 (off) or in [1, 100], got {m!r}")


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
        # the one parameter table, narrowed by the config's [bounds]: the policy decides inside it
        self.param_map = ParamMap(self.config.autopilot).with_limits(self.config.bounds)
        self.estimator = PowerEstimator(vehicle, self.config.estimator)
        self.monitor = MarginMonitor(vehicle, self.config.monitor)
        self.policy = RetunePolicy(self.config.policy, self.param_map, vehicle.mass_kg,
                                   originals=originals)
        self.clock = ClockGuard(max_forward_jump_s=self.config.max_forward_jump_s,
                                confirm_samples=self.config.clock_confirm_samples)
        m = self.config.plausibility_current_margin
        self.limits = PlausibilityLimits.from_vehicle(vehicle, current_margin=m) if m else None
        self._params: dict[str, float] = {}
        self._margin: Margin | None = None
        self._margin_t_s = -math.inf
        self._last: Step | None = None
        self.steps = 0
        self.notes: list[str] = []          # time-base changes and other pipeline events, in order
        self._no_pv_noted = False
        e = self.config.endurance
        self.endurance = LiveEndurance(vehicle, e) if (e.enabled and vehicle.has_pv) else None
        self._night: NightReport | None = None
        self._night_t_s = -math.inf
        self._soc: float | None = None
        self.counts = {"clock_held": 0, "clock_new_base": 0, "implausible": 0, "stale": 0}

    @property
    def night_report(self) -> NightReport | None:
        """The last endurance report (margins, night certificate, min SoC, and where date and place came from)."""
        return self._night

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
                      certified=m.certified, note="carried forward")

    def _night_for(self, estimate: Estimate, sample: Sample) -> NightReport | None:
        """The endurance report: a fresh one once per ``endurance.period_s`` of sample time, else the last."""
        le = self.endurance
        if le is None:
            return None
        le.advance()
        le.note_sample(sample)
        soc = sample.battery_remaining_frac
        if soc is not None:
            self._soc = float(soc) if is_finite(soc) else self._soc
        t = estimate.t_s
        if not is_finite(t):
            return self._night
        last = self._night
        # a report that could not even start (no SoC or P_c yet, or its sky is still being computed:
        # cheap) is retried at the next sample
        retry = last is not None and not is_finite(last.night_u) and last.note.startswith(("no ", "sky:"))
        if last is None or retry or t - self._night_t_s >= le.params.period_s or t < self._night_t_s:
            self._night = le.evaluate(estimate, sample, soc=self._soc, speed_m_s=_speed_m_s(sample),
                                      ask_speed=self.config.policy.night_speed_limit)
            self._night_t_s = t
        return self._night

    def _hold(self, sample: Sample, why: str) -> Step | None:
        """A step that uses nothing of ``sample``: the last estimate (stale), margin not ok, no action."""
        last = self._last
        if last is None:
            return None
        e = last.estimate
        reason = f"{e.degraded_reason}; {why}" if e.degraded_reason and why not in e.degraded_reason else why
        est = dataclasses.replace(e, degraded=True, degraded_reason=reason, inputs_used=())
        m = last.margin
        margin = Margin(t_s=m.t_s, upper_bound=m.upper_bound, lower_bound=m.lower_bound, epsilon=m.epsilon,
                        pnon_sup=m.pnon_sup, ok=False, certified_speed_m_s=m.certified_speed_m_s,
                        certified=False, note=f"not ok: {why}")
        t = sample.t_s if is_finite(sample.t_s) else m.t_s
        return Step(sample=sample, estimate=est, margin=margin,
                    decision=Decision(t, Action.NONE, f"holding: {why}"),
                    excess_time_s=last.excess_time_s, charge_margin_s=last.charge_margin_s,
                    night_certificate_u=last.night_certificate_u)

    def step(self, sample: Sample) -> Step:
        """Run the guards, estimator, OUQ monitor and policy on one sample."""
        chk = self.clock.check(sample.t_s) if is_finite(sample.t_s) else None
        if chk is not None and chk.verdict is ClockVerdict.HOLD:
            self.counts["clock_held"] += 1
            held = self._hold(sample, "timestamp off the time base (held until confirmed)")
            if held is not None:
                self.steps += 1
                return held
        elif chk is not None and chk.verdict is ClockVerdict.NEW_BASE:
            self.counts["clock_new_base"] += 1
            self.notes.append(f"t = {sample.t_s:.3f} s: {chk.note}; estimator, margin and policy reset")
            self._reset_stages()
        if self.limits is not None:
            sample, why = screen_sample(sample, self.limits)
            if why:
                self.counts["implausible"] += 1
        estimate = self.estimator.update(sample)
        if is_finite(sample.t_s) and not (is_finite(estimate.t_s)
                                          and sample.t_s - estimate.t_s <= self.config.stale_estimate_s):
            self.counts["stale"] += 1
            held = self._hold(sample, f"estimate is stale (last update t = {estimate.t_s:.3f} s)")
            if held is not None:
                self.steps += 1
                return held
        margin = self._margin_for(estimate, sample)
        night = self._night_for(estimate, sample)
        if self.vehicle.has_pv:
            limit = None
            if night is not None and night.asked_speed:
                limit = NightLimit(t_s=night.t_s, upper_bound=night.night_u, epsilon=night.epsilon,
                                   speed_m_s=night.allowed_speed_m_s)
            decision = self.policy.decide(margin, estimate, sample, self._params, night=limit)
        else:  # no PV: speed or gains cannot make it self-powered; said once in the notes
            if not self._no_pv_noted:
                self._no_pv_noted = True
                self.notes.append(f"t = {estimate.t_s:.3f} s: {margin.note}; no retune")
            decision = Decision(estimate.t_s, Action.NONE, "no PV on this vehicle: nothing to retune for lack of sun")
        if self.config.assume_writes_applied and decision.writes:
            self.note_params(self.param_map.expected_after({w.name: w.value for w in decision.writes},
                                                           self._params))
        self.steps += 1
        if night is None:
            step = Step(sample, estimate, margin, decision)
        else:
            step = Step(sample, estimate, margin, decision, night.excess_time_s, night.charge_margin_s, night.night_u)
        self._last = step
        return step

    def _reset_stages(self) -> None:
        self.estimator.reset()
        self.monitor.reset()
        self.policy.reset()
        self._margin = None
        self._margin_t_s = -math.inf
        self._last = None
        self._night = None
        self._night_t_s = -math.inf
        self._soc = None
        if self.endurance is not None:
            self.endurance.reset()

    def note_reset(self, why: str, t_s: float | None = None) -> None:
        """Reset every stage because the source says so (e.g. the link saw the autopilot reboot)."""
        self.notes.append(f"{'' if t_s is None else f't = {t_s:.3f} s: '}{why}; estimator, margin and policy reset")
        self._reset_stages()
        self.clock.reset()

    def reset(self) -> None:
        """Forget all filter, monitor and policy state (a new flight)."""
        self._reset_stages()
        self.clock.reset()
        self.steps = 0
