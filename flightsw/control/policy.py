"""Retune policy: from the OUQ margin over time and the battery, decide what to change.

Actions (:class:`flightsw.records.Action`):

* LIMIT_SPEED  lower the horizontal speed caps toward speed_margin x the
  OUQ-certified speed (or, without one, scale by (1/P_non,sup)^(1/3): drag
  power grows as v^3, Section VI; with neither, to min_speed_m_s);
* RETUNE_GAINS scale the force-PID k_P,F (and k_I,F) down, keeping k_D,F
  (Fig. 23: P_non falls with smaller k_P and larger k_D), or move toward
  configured low-power gains, through the force-PID <-> cascade mapping;
* LIMIT_SPEED  also, when ``night_speed_limit`` is on and the night certificate
  fails (U_night > epsilon, :mod:`flightsw.endurance.live`), lower the speed caps
  to the largest speed that certificate allows (rounded down to the parameter's
  resolution, then through the same write plan: never outside the bounds, never
  a raise; the slowest allowed speed when the certificate allows none); while it
  fails, a RESTORE never raises the caps above that speed;
* RESTORE      step back toward the saved original values;
* NONE         otherwise, with the reason (band, confirming, dwell, ...).

Hysteresis: the vehicle is *failing* when U > epsilon_fail for fail_confirm_s,
*recovered* when U < epsilon_recover continuously for recover_dwell_s; in
between nothing accumulates.  Both windows count vehicle time AND samples
(at least confirm_min_samples margins), and restart after a backward step or a
forward jump of t_s longer than max_sample_gap_s, so a clock jump cannot
confirm a window.  Two actions are at least min_action_interval_s
apart.  Low state of charge (SoC < low_soc_frac) makes the policy act sooner
(lower epsilon_fail, no confirmation delay, shorter interval) and restore
later.  Time is ``margin.t_s``; no clock is read.  The policy has no envelope
of its own: it decides inside the :class:`ParamMap` it is given (the parameter
table narrowed by the config's ``[bounds]``), and every value goes through the
write plan (:meth:`ParamMap.plan`: bounds, step limit, change limit around the
original, resolution), the same plan the live writer applies before sending.
The policy is deterministic: the same input sequence gives the same decisions.

Act only on information: no action (NONE, with the reason; the margin is still
computed and reported in ``numbers``) without an estimate, before the
estimator's convergence criterion holds (``Estimate.converged``; the windows
above only open on converged estimates), on a degraded estimate (unless
act_on_degraded), and while the sample says disarmed or landed (unless
act_when_disarmed; ``None`` = not reported never blocks).

Write discipline (issue 14): every value is rounded to the parameter's
resolution (:meth:`ParamMap.plan`: no 1.49e-09, a value below the
resolution becomes 0 or the bound); a write whose change from the present
value is below the resolution or the deadband is dropped; the same value is
never written twice in a row; each parameter gets at most max_writes_per_param
writes and the flight max_writes_per_flight (counted from :meth:`reset`; see
:attr:`RetunePolicy.write_counts`), and a degrading write is made only if the
budget left still covers the RESTORE: the change-limited steps back to the
original for a gain, one step for a speed cap (once spent, the policy holds
with the reason; the service puts the originals back at exit).  With the
deadband a gain retune ends in a bounded number of steps: each step moves by
at least the deadband inside a bounded range, and it stops when the remaining
change is within the deadband.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from flightsw.control.autopilot_params import ParamError, ParamMap
from flightsw.records import Action, Decision, Estimate, Margin, ParamWrite, Sample, is_finite

__all__ = ["NightLimit", "PolicyParams", "RetunePolicy"]


@dataclass(frozen=True)
class NightLimit:
    """The night certificate the pipeline asked about (policy ``night_speed_limit``).

    upper_bound: U = sup P[min SoC < reserve] through the night at the present speed; epsilon its
    admissible value; speed_m_s: the largest speed [m/s] with U <= epsilon (None: no speed allows it).
    """

    t_s: float
    upper_bound: float
    epsilon: float
    speed_m_s: float | None

    @property
    def fails(self) -> bool:
        return is_finite(self.upper_bound) and self.upper_bound > self.epsilon


@dataclass(frozen=True)
class PolicyParams:
    """Thresholds, timing, targets and limits of :class:`RetunePolicy` (SI, seconds)."""

    epsilon_fail: float = 0.05
    epsilon_recover: float = 0.01
    fail_confirm_s: float = 2.0
    recover_dwell_s: float = 30.0
    min_action_interval_s: float = 10.0
    low_soc_frac: float = 0.3
    low_soc_epsilon_scale: float = 0.5
    low_soc_interval_scale: float = 0.5
    low_soc_recover_scale: float = 2.0
    speed_margin: float = 0.9
    min_restore_step_frac: float = 0.05  # skip RESTORE raises smaller than this fraction (no write churn)
    min_speed_m_s: float = 1.0
    retune_kp_scale: float = 0.7
    low_power_gains: tuple[float, float, float] | None = None  # (k_P,F, k_I,F, k_D,F)
    axis: str = "xy"
    # --- write discipline and acting on information (issue 14) ---
    #: a write must change its parameter by at least this fraction of the parameter's
    #: configured range [hi - lo], but never needs more than this fraction of the value itself
    #: (so a gain of 0.4 in a 0..60 range still moves); at least one resolution step [-]
    deadband_frac: float = 0.03
    #: writes per parameter per flight (from reset()); then that parameter holds [-]
    max_writes_per_param: int = 5
    #: writes of all parameters per flight; then the policy holds [-]
    max_writes_per_flight: int = 20
    #: a confirmation / dwell window needs at least this many margin samples as well as its time [-]
    confirm_min_samples: int = 3
    #: a forward step of t_s longer than this restarts the windows (clock jump, dropout) [s]
    max_sample_gap_s: float = 5.0
    #: act while Sample.armed is False or Sample.landed is True (None never blocks)
    act_when_disarmed: bool = False
    #: act on an estimate flagged degraded (Estimate.degraded)
    act_on_degraded: bool = False
    #: issue 17: when the night certificate fails, lower the speed caps to the largest speed it allows
    night_speed_limit: bool = False

    def __post_init__(self) -> None:
        self._check_discipline()

        from flightsw.records import finite_number as number  # never raises, even on a 400-digit int

        # Every value finite and inside its range (seconds, m/s; fractions and scales [-]).
        for name, lo, hi in (("epsilon_fail", 0.0, 1.0), ("epsilon_recover", 0.0, 1.0),
                             ("fail_confirm_s", 0.0, 3600.0), ("recover_dwell_s", 0.0, 86400.0),
                             ("min_action_interval_s", 0.0, 3600.0), ("low_soc_frac", 0.0, 1.0),
                             ("min_restore_step_frac", 0.0, 1.0), ("min_speed_m_s", 0.0, 100.0),
                             ("low_soc_recover_scale", 1.0, 100.0)):
            v = getattr(self, name)
            if not (number(v) and lo <= v <= hi):
                raise ValueError(f"PolicyParams.{name} must be a finite number in [{lo:g}, {hi:g}], got {v!r}")
        if not self.epsilon_fail < 1:
            raise ValueError(f"PolicyParams.epsilon_fail must be < 1 (at 1 the margin never fails), "
                             f"got {self.epsilon_fail!r}")
        if not self.epsilon_recover < self.epsilon_fail:
            raise ValueError(f"PolicyParams: need epsilon_recover < epsilon_fail for hysteresis, got "
                             f"{self.epsilon_recover} and {self.epsilon_fail}")
        for name in ("low_soc_epsilon_scale", "low_soc_interval_scale", "speed_margin", "retune_kp_scale"):
            v = getattr(self, name)
            if not (number(v) and 0 < v <= 1):
                raise ValueError(f"PolicyParams.{name} must be in (0, 1], got {v!r}")
        if self.axis not in ("xy", "z"):
            raise ValueError(f"PolicyParams.axis must be 'xy' or 'z', got {self.axis!r}")
        if self.low_power_gains is not None:
            g = self.low_power_gains
            if not (isinstance(g, (tuple, list)) and len(g) == 3 and all(number(x) and 0 <= x <= 1e6 for x in g)
                    and g[2] > 0):
                raise ValueError(f"PolicyParams.low_power_gains must be (kp >= 0, ki >= 0, kd > 0), "
                                 f"each at most 1e6, got {g!r}")

    def _check_discipline(self) -> None:
        """Validate the write-discipline and information fields (names the field)."""
        v = self.deadband_frac
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1):
            raise ValueError(f"PolicyParams.deadband_frac must be in [0, 1), got {v!r}")
        for name in ("max_writes_per_param", "max_writes_per_flight", "confirm_min_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < 1:
                raise ValueError(f"PolicyParams.{name} must be an integer >= 1, got {v!r}")
        v = self.max_sample_gap_s
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and not math.isnan(v)):
            raise ValueError(f"PolicyParams.max_sample_gap_s must be > 0 (inf = never), got {v!r}")
        for name in ("act_when_disarmed", "act_on_degraded", "night_speed_limit"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PolicyParams.{name} must be true or false, got {getattr(self, name)!r}")


class RetunePolicy:
    """Decides NONE / RETUNE_GAINS / LIMIT_SPEED / RESTORE from margins over time.

    ``param_map``: the effective parameter table (published ranges narrowed by the
    config's ``[bounds]``, :meth:`ParamMap.with_limits`); the policy decides inside it.
    ``originals``: the autopilot values to RESTORE to (by autopilot name); when
    not given, the present values of the touched parameters are saved at the
    first degrading action (and forgotten once fully restored).
    """

    def __init__(self, params: PolicyParams, param_map: ParamMap, mass_kg: float, *,
                 originals: Mapping[str, float] | None = None):
        if not (isinstance(mass_kg, (int, float)) and math.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"mass_kg must be a finite number > 0, got {mass_kg!r}")
        self.params = params
        self.map = param_map
        self.mass_kg = float(mass_kg)
        self._given_originals = dict(originals) if originals else None
        self.reset()

    # --- state --------------------------------------------------------------

    def reset(self) -> None:
        self._originals: dict[str, float] | None = (dict(self._given_originals)
                                                   if self._given_originals else None)
        self._fail_since: float | None = None
        self._recover_since: float | None = None
        self._fail_n = 0  # margin samples in the open fail / recover window
        self._recover_n = 0
        self._last_action_t: float | None = None
        self._last_t: float | None = None
        self.degraded = False
        # write budget of this flight and the last value written per parameter
        self._write_counts: dict[str, int] = {}
        self._writes_total = 0
        self._last_written: dict[str, float] = {}
        self._night: NightLimit | None = None

    def set_originals(self, values: Mapping[str, float]) -> None:
        """The values RESTORE returns to (autopilot names and units).

        Only the parameters this policy writes are kept: the journal also holds
        the originals of parameters the firmware changes by itself (PX4's
        ``MPC_VEL_MANUAL``), which the parameter writer restores with their cap;
        raising one above its cap would be clamped straight back."""
        touched = set(self.touched_names())
        for name, v in values.items():
            self.map.spec(name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ParamError(f"{name}: original value must be finite, got {v!r}")
        kept = {n: v for n, v in values.items() if n in touched}
        self._given_originals = dict(kept)
        self._originals = dict(kept)

    @property
    def originals(self) -> dict[str, float] | None:
        return dict(self._originals) if self._originals else None

    @property
    def write_counts(self) -> dict[str, int]:
        """Writes this flight (since :meth:`reset`) per parameter (autopilot names)."""
        return dict(self._write_counts)

    @property
    def writes_this_flight(self) -> int:
        """Writes of all parameters this flight (since :meth:`reset`)."""
        return self._writes_total

    def touched_names(self) -> tuple[str, ...]:
        names = list(self.map.speed_names()) + list(self.map.gain_names(self.params.axis))
        return tuple(dict.fromkeys(names))

    # --- decision -------------------------------------------------------------

    def decide(self, margin: Margin, estimate: Estimate | None, sample: Sample | None,
               current: Mapping[str, float], *, night: NightLimit | None = None) -> Decision:
        """The decision on this margin; ``night``: the night certificate (acted on only when
        ``night_speed_limit`` is on)."""
        if not self.params.night_speed_limit:
            night = None
        self._night = night if night is not None and night.fails else None
        t = margin.t_s if margin is not None else math.nan
        if not is_finite(t):
            return Decision(t_s=float("nan") if t is None else t, action=Action.NONE,
                            reason="margin has no finite time t_s; holding")
        u = margin.upper_bound
        if not is_finite(u):
            return Decision(t, Action.NONE, f"margin upper bound U = {u!r} is not usable; holding")
        p = self.params
        if self._last_t is not None and t < self._last_t:
            # a restarted source: timers from the old time base are meaningless
            self._fail_since = self._recover_since = self._last_action_t = None
        elif self._last_t is not None and t - self._last_t > p.max_sample_gap_s:
            # a clock jump or a dropout: no window may span it
            self._fail_since = self._recover_since = None
        new_sample = self._last_t is None or t > self._last_t
        self._last_t = t
        soc = sample.battery_remaining_frac if sample is not None else None
        soc = soc if is_finite(soc) else None
        low = soc is not None and soc < p.low_soc_frac
        eps_fail = p.epsilon_fail * (p.low_soc_epsilon_scale if low else 1.0)
        eps_rec = p.epsilon_recover * (p.low_soc_epsilon_scale if low else 1.0)
        confirm = 0.0 if low else p.fail_confirm_s
        dwell = p.recover_dwell_s * (p.low_soc_recover_scale if low else 1.0)
        interval = p.min_action_interval_s * (p.low_soc_interval_scale if low else 1.0)

        converged = estimate is not None and bool(getattr(estimate, "converged", False))
        if not converged:
            # a window opened on an unconverged estimate would confirm what the prior said
            self._fail_since = self._recover_since = None
        elif u > eps_fail:
            if self._fail_since is None:
                self._fail_since, self._fail_n = t, 1
            elif new_sample:
                self._fail_n += 1
            self._recover_since = None
        elif u < eps_rec:
            if self._recover_since is None:
                self._recover_since, self._recover_n = t, 1
            elif new_sample:
                self._recover_n += 1
            self._fail_since = None
        else:
            self._fail_since = self._recover_since = None

        numbers = self._numbers(margin, estimate, sample, current, soc, low, eps_fail, eps_rec)
        n_min = int(p.confirm_min_samples)
        failing = (self._fail_since is not None and t - self._fail_since >= confirm
                   and self._fail_n >= (n_min if confirm > 0 else 1))
        recovered = (self._recover_since is not None and t - self._recover_since >= dwell
                     and self._recover_n >= (n_min if dwell > 0 else 1))
        next_ok = None if self._last_action_t is None else self._last_action_t + interval
        can_act = next_ok is None or t >= next_ok
        hold = self._hold_reason(estimate, sample)
        if hold is not None and (failing or (recovered and self.degraded)):
            return Decision(t, Action.NONE, f"{hold}; U = {u:.4f} (epsilon_fail {eps_fail:.4f}) computed, "
                            f"no action", (), numbers)

        if failing and not can_act:
            return Decision(t, Action.NONE, f"U = {u:.4f} > {eps_fail:.4f} but the last action was at "
                            f"t = {self._last_action_t:.1f} s; next allowed at t = {next_ok:.1f} s", (), numbers)
        if failing:
            return self._degrade(t, margin, sample, current, numbers, u, eps_fail, low)
        if self._night is not None:
            numbers["night_U"] = float(self._night.upper_bound)
            if self._night.speed_m_s is not None:
                numbers["night_speed_m_s"] = float(self._night.speed_m_s)
            d = self._night_limit(t, current, numbers, hold, can_act, next_ok)
            if d is not None:
                return d
        if recovered and self.degraded:
            if not can_act:
                return Decision(t, Action.NONE, f"recovered (U = {u:.4f} < {eps_rec:.4f}) but waiting for the "
                                f"action interval until t = {next_ok:.1f} s", (), numbers)
            return self._restore(t, margin, current, numbers, u, eps_rec, dwell)
        if hold is not None and not converged:
            return Decision(t, Action.NONE, f"{hold}; U = {u:.4f} computed, no action", (), numbers)
        if self._fail_since is not None:
            return Decision(t, Action.NONE, f"U = {u:.4f} > {eps_fail:.4f} for {t - self._fail_since:.1f} s "
                            f"({self._fail_n} samples); confirming ({confirm:.1f} s and {n_min} samples needed)",
                            (), numbers)
        if self._recover_since is not None and self.degraded:
            return Decision(t, Action.NONE, f"U = {u:.4f} < {eps_rec:.4f} for {t - self._recover_since:.1f} s "
                            f"({self._recover_n} samples) of {dwell:.1f} s before RESTORE", (), numbers)
        if eps_rec <= u <= eps_fail:
            return Decision(t, Action.NONE, f"U = {u:.4f} inside the hysteresis band [{eps_rec:.4f}, "
                            f"{eps_fail:.4f}]; no change", (), numbers)
        return Decision(t, Action.NONE, f"self-powered margin ok (U = {u:.4f} <= {eps_fail:.4f})", (), numbers)

    # --- helpers --------------------------------------------------------------

    def _hold_reason(self, estimate: Estimate | None, sample: Sample | None) -> str | None:
        """Why the policy must not act on this sample (act only on information), or None."""
        p = self.params
        if estimate is None:
            return "no power estimate"
        if not getattr(estimate, "converged", False):
            why = getattr(estimate, "convergence_reason", "") or "no convergence criterion met"
            return f"estimator not converged ({why})"
        if estimate.degraded and not p.act_on_degraded:
            return f"estimate degraded ({estimate.degraded_reason or 'no reason given'})"
        if sample is not None and not p.act_when_disarmed:
            if getattr(sample, "armed", None) is False:
                return "vehicle disarmed (act_when_disarmed = false)"
            if getattr(sample, "landed", None) is True:
                return "vehicle landed (act_when_disarmed = false)"
        return None

    def _budget_numbers(self, n: dict[str, float]) -> None:
        p = self.params
        n["writes_flight"] = float(self._writes_total)
        n["writes_flight_max"] = float(p.max_writes_per_flight)
        n["writes_param_max"] = float(p.max_writes_per_param)
        for name, k in self._write_counts.items():
            n[f"writes.{name}"] = float(k)

    def _numbers(self, margin, estimate, sample, current, soc, low, eps_fail, eps_rec) -> dict[str, float]:
        n: dict[str, float] = {"U": float(margin.upper_bound), "L": float(margin.lower_bound),
                               "epsilon": float(margin.epsilon), "epsilon_fail": eps_fail,
                               "epsilon_recover": eps_rec, "low_soc": 1.0 if low else 0.0}
        if is_finite(margin.pnon_sup):
            n["pnon_sup"] = float(margin.pnon_sup)
        if is_finite(margin.certified_speed_m_s):
            n["certified_speed_m_s"] = float(margin.certified_speed_m_s)
        if estimate is not None:
            for key in ("pnon", "pnon_std", "pg_w", "pc_w"):
                v = getattr(estimate, key, None)
                if is_finite(v):
                    n[key] = float(v)
            n["converged"] = 1.0 if getattr(estimate, "converged", False) else 0.0
        for key in ("armed", "landed"):
            v = getattr(sample, key, None) if sample is not None else None
            if v is not None:
                n[key] = 1.0 if v else 0.0
        self._budget_numbers(n)
        if soc is not None:
            n["soc_frac"] = float(soc)
        gs = sample.ground_speed_m_s if sample is not None else None
        if gs is not None:
            n["ground_speed_m_s"] = float(gs)
        lim = self._speed_limit(current)
        if lim is not None:
            n["speed_limit_m_s"] = lim
        gains = self._current_gains(current)
        if gains is not None:
            n["kp_f"], n["ki_f"], n["kd_f"] = gains
        return n

    def _speed_limit(self, current) -> float | None:
        vals = [self.map.to_si(nm, current[nm]) for nm in self.map.speed_names()
                if nm in current and is_finite(current[nm])]
        return min(vals) if vals else None

    def _current_gains(self, current) -> tuple[float, float, float] | None:
        try:
            vals = {k: float(current[k]) for k in self.map.gain_names(self.params.axis)[:3]}
            if not all(math.isfinite(v) for v in vals.values()):
                return None
            return self.map.params_to_gains(vals, self.mass_kg, self.params.axis)
        except (KeyError, ParamError, TypeError, ValueError):
            return None

    def _deadband(self, name: str, prev: float, value: float) -> float:
        """Smallest change worth a write of ``name`` (autopilot unit); see PolicyParams.deadband_frac."""
        s = self.map.spec(name)
        scale = min(s.hi - s.lo, max(abs(prev), abs(value)))
        return max(s.resolution, self.params.deadband_frac * scale)

    def _writes(self, targets: Mapping[str, float], current: Mapping[str, float], *,
                lower_only: bool = False, exact: Mapping[str, float] | None = None,
                skipped: list[str] | None = None) -> tuple[ParamWrite, ...]:
        """Bounded, change-limited, rounded writes toward ``targets``, with the write discipline.

        lower_only: drop a write that would raise its parameter (a present
        value below the configured minimum, clamped up by the plan, must never
        turn "limit the speed" into a speed-up).  Lowering a speed cap is the
        safe direction (safe_direction "down" in the table), so speed caps step
        down to their target at once; their step limit applies to raises only.

        Values go through the write plan (:meth:`ParamMap.plan`), so they are
        rounded to the parameter's resolution, except a write that reaches its
        value in ``exact`` (a saved original, written verbatim; it is also
        exempt from the deadband, so a restore can finish).  Dropped:
        a change below the resolution, or below the deadband; the value last
        written to that parameter; a parameter whose budget is spent; writes
        beyond the flight budget.  Why each was dropped goes to ``skipped``.
        """
        p = self.params
        exact = exact or {}
        out = []
        note = skipped.append if skipped is not None else (lambda _msg: None)
        saved = self._originals or {}
        for name, target in targets.items():
            prev = current.get(name)
            prev = float(prev) if is_finite(prev) else None
            # the original the change limit max_frac is taken around: the saved one, else the present
            # value (it becomes the saved original at this first degrading action), as the writer does
            orig = exact.get(name, saved.get(name, prev))
            s = self.map.spec(name)
            value = self.map.plan(name, target, prev, orig)
            reaches = name in exact and abs(value - self.map.clamp(name, exact[name])) < 0.5 * s.resolution
            w = ParamWrite(name=name, value=value, previous=prev, unit=s.unit, is_int=s.is_int)
            if lower_only and prev is not None and w.value > prev:
                continue
            res = self.map.resolution(name)
            if prev is not None:
                change = abs(w.value - prev)
                if change < 0.5 * res or change <= 1e-9 * max(1.0, abs(prev)):
                    continue  # already there
                db = self._deadband(name, prev, w.value)
                if change < db and not reaches:
                    note(f"{name} {prev:g} -> {w.value:g} is within the deadband {db:.3g}")
                    continue
            last = self._last_written.get(name)
            if last is not None and abs(w.value - last) < 0.5 * res:
                note(f"{name} = {w.value:g} was the last value written")
                continue
            k = self._write_counts.get(name, 0)
            if k >= p.max_writes_per_param:
                note(f"{name} write budget spent ({k}/{int(p.max_writes_per_param)} this flight)")
                continue
            out.append(w)
        room = int(p.max_writes_per_flight) - self._writes_total
        if len(out) > room:
            note(f"flight write budget spent ({self._writes_total}/{int(p.max_writes_per_flight)})")
            out = out[:max(room, 0)]
        return tuple(out)

    def _away(self, name: str, original: float | None, value: float) -> int:
        """RESTORE writes owed for ``name`` at ``value``: the change-limited steps back to ``original``
        for a gain, at most one for a speed cap (limiting speed is the safe direction and stays
        possible; a cap still low at the end is put back by the service at exit)."""
        if original is None or not is_finite(original):
            return 0
        gap = abs(float(original) - value)
        if gap < 0.5 * self.map.resolution(name):
            return 0
        if name in self.map.speed_names():
            return 1
        return max(1, math.ceil(gap / self.map.spec(name).max_step - 1e-9))

    def _affordable(self, writes: tuple[ParamWrite, ...], current: Mapping[str, float],
                    skipped: list[str]) -> tuple[ParamWrite, ...]:
        """The degrading writes after which the budget still covers the RESTORE writes owed (:meth:`_away`)."""
        p = self.params
        orig = self._originals if self._originals is not None else {
            n: float(v) for n, v in current.items() if is_finite(v)}
        out = []
        for w in writes:
            owed = self._away(w.name, orig.get(w.name), w.value)
            if self._write_counts.get(w.name, 0) + 1 + owed > p.max_writes_per_param:
                skipped.append(f"{w.name}: its write budget must keep {owed} writes for a RESTORE")
                continue
            out.append(w)
        while out:
            after = {n: float(v) for n, v in current.items() if is_finite(v)}
            after.update({w.name: w.value for w in out})
            back = sum(self._away(n, orig.get(n), after[n]) for n in self.touched_names() if n in after)
            if self._writes_total + len(out) + back <= p.max_writes_per_flight:
                break
            skipped.append(f"{out[-1].name}: the flight write budget keeps {back} writes for a RESTORE")
            out.pop()
        return tuple(out)

    def _commit(self, writes: tuple[ParamWrite, ...], numbers: dict[str, float]) -> None:
        """Count the writes of an acting decision against the budget."""
        for w in writes:
            self._write_counts[w.name] = self._write_counts.get(w.name, 0) + 1
            self._last_written[w.name] = w.value
        self._writes_total += len(writes)
        self._budget_numbers(numbers)

    def _save_originals(self, current) -> None:
        if self._originals is None:
            self._originals = {n: float(current[n]) for n in self.touched_names()
                               if n in current and is_finite(current[n])}

    def _acted(self, t: float) -> None:
        self._last_action_t = t

    def _degrade(self, t, margin, sample, current, numbers, u, eps_fail, low) -> Decision:
        p = self.params
        why_fail = f"U = {u:.4f} > epsilon_fail {eps_fail:.4f}" + (" (low SoC: acting sooner)" if low else "")
        skipped: list[str] = []  # writes the discipline dropped, for the reason
        # 1) speed: the cruise power 1/2 rho Cd A v^3 is what P_g must carry (Section VI)
        v_lim = self._speed_limit(current)
        v_t = None
        basis = ""
        if is_finite(margin.certified_speed_m_s):
            v_t = p.speed_margin * float(margin.certified_speed_m_s)
            basis = f"{p.speed_margin:g} x certified speed {margin.certified_speed_m_s:.2f} m/s"
        elif is_finite(margin.pnon_sup) and margin.pnon_sup > 1:
            gs = sample.ground_speed_m_s if sample is not None else None
            v_ref = gs if gs is not None and gs > 0.5 else v_lim
            if v_ref is not None and v_lim is not None:
                v_ref = min(v_ref, v_lim)
            if v_ref is not None:
                v_t = p.speed_margin * v_ref * (1.0 / float(margin.pnon_sup)) ** (1.0 / 3.0)
                basis = f"{v_ref:.2f} m/s x (1/P_non,sup = 1/{margin.pnon_sup:.3g})^(1/3) x {p.speed_margin:g}"
        elif not is_finite(margin.pnon_sup):
            # No speed is certified and P_non has no finite sup (P_g may be ~0): the
            # only speed known to cost least is the slowest allowed one.
            v_t = p.min_speed_m_s
            basis = "no certified speed and P_non,sup unbounded (P_g may be ~0): slowest allowed speed"
        if self._night is not None and self._night.speed_m_s is not None and (v_t is None or v_t > self._night.speed_m_s):
            v_t = float(self._night.speed_m_s)   # not above what the night certificate allows
            basis = f"the night certificate's largest speed {v_t:.2f} m/s"
        if v_t is not None:
            v_t = max(v_t, p.min_speed_m_s)
            numbers["target_speed_m_s"] = v_t
        if v_t is not None and v_lim is not None and v_lim > v_t * 1.001:
            targets = {nm: self.map.to_autopilot_units(nm, v_t) for nm in self.map.speed_names()
                       if nm in current}
            writes = self._affordable(self._writes(targets, current, lower_only=True, skipped=skipped),
                                      current, skipped)
            if writes:
                self._save_originals(current)
                self.degraded = True
                self._acted(t)
                self._commit(writes, numbers)
                return Decision(t, Action.LIMIT_SPEED,
                                f"{why_fail}: speed cap {v_lim:.2f} -> {v_t:.2f} m/s ({basis}); "
                                f"change-limited writes {', '.join(f'{w.name}={w.value:g}' for w in writes)}",
                                writes, numbers)
        # 2) gains: lower k_P,F (and k_I,F), keep k_D,F (Fig. 23)
        gains = self._current_gains(current)
        if gains is None:
            return Decision(t, Action.NONE, f"{why_fail}, but the speed cap cannot go lower and the present "
                            f"gains {self.map.gain_names(p.axis)[:3]} are not all known; holding", (), numbers)
        kp, ki, kd = gains
        if p.low_power_gains is not None:
            kp_t, ki_t, kd_t = p.low_power_gains
            how = f"toward the configured low-power gains {p.low_power_gains}"
        else:
            kp_t, ki_t, kd_t = kp * p.retune_kp_scale, ki * p.retune_kp_scale, kd
            how = f"k_P,F and k_I,F x {p.retune_kp_scale:g}, k_D,F kept"
            # A PX4 cascade realizes the force PID only while k_P^2 >= 4 k_D k_I
            # (autopilot_params); the integral term costs least power, so cap it.
            ki_cap = kp_t * kp_t / (4.0 * max(kd_t, 1e-9))
            if ki_t > ki_cap:
                ki_t = ki_cap
                how += f", k_I,F capped at k_P,F^2/(4 k_D,F) = {ki_cap:.3g} N/(m s)"
        try:
            targets = self.map.gains_to_params(kp_t, ki_t, max(kd_t, 1e-9), self.mass_kg, p.axis)
        except ParamError as exc:
            return Decision(t, Action.NONE, f"{why_fail}, but the retune target is unusable: {exc}", (), numbers)
        writes = self._affordable(self._writes(targets, current, lower_only=True, skipped=skipped),
                                  current, skipped)
        numbers.update({"target_kp_f": kp_t, "target_ki_f": ki_t, "target_kd_f": kd_t})
        if not writes:
            held = f" ({'; '.join(dict.fromkeys(skipped))})" if skipped else ""
            return Decision(t, Action.NONE, f"{why_fail}, but speed and gains are already at their bounds or "
                            f"within the deadband of their targets, or their write budget is spent; nothing left "
                            f"to reduce{held}", (), numbers)
        after = dict(current)
        after.update({w.name: w.value for w in writes})
        got = self._current_gains(after)
        if got is not None:
            numbers.update({"new_kp_f": got[0], "new_ki_f": got[1], "new_kd_f": got[2]})
        self._save_originals(current)
        self.degraded = True
        self._acted(t)
        self._commit(writes, numbers)
        return Decision(t, Action.RETUNE_GAINS,
                        f"{why_fail}: retune {how}; k_P,F {kp:.1f} -> {numbers.get('new_kp_f', kp_t):.1f} N/m "
                        f"(change-limited, within bounds)", writes, numbers)

    def _night_target(self, current) -> dict[str, float]:
        """Speed-cap targets (autopilot units) at the night certificate's speed, rounded down."""
        ng = self._night
        assert ng is not None
        v = ng.speed_m_s if ng.speed_m_s is not None else self.params.min_speed_m_s
        out = {}
        for nm in self.map.speed_names():
            if nm in current:
                x = self.map.to_autopilot_units(nm, float(v))
                res = self.map.resolution(nm)
                if res > 0:  # never above the certified speed by the rounding
                    x = math.floor(x / res + 1e-9) * res
                out[nm] = x
        return out

    def _night_limit(self, t, current, numbers, hold, can_act, next_ok) -> Decision | None:
        """LIMIT_SPEED to the night certificate's speed (None: nothing to do, the usual logic goes on)."""
        ng = self._night
        assert ng is not None
        v_lim = self._speed_limit(current)
        v = ng.speed_m_s
        why = (f"night certificate U = {ng.upper_bound:.4f} > epsilon {ng.epsilon:.4f}: "
               + (f"largest certified speed {v:.2f} m/s" if v is not None else
                  "no speed is certified: slowest allowed speed"))
        if v_lim is None or (v is not None and v_lim <= v + 1e-9):
            return None
        if hold is not None:
            return Decision(t, Action.NONE, f"{why}; {hold}: no action", (), numbers)
        if not can_act:
            return Decision(t, Action.NONE, f"{why}; the last action was at t = {self._last_action_t:.1f} s, "
                            f"next allowed at t = {next_ok:.1f} s", (), numbers)
        skipped: list[str] = []
        writes = self._affordable(self._writes(self._night_target(current), current, lower_only=True,
                                               skipped=skipped), current, skipped)
        if not writes:
            return None
        self._save_originals(current)
        self.degraded = True
        self._acted(t)
        self._commit(writes, numbers)
        return Decision(t, Action.LIMIT_SPEED, f"{why}; speed cap {v_lim:.2f} m/s lowered: "
                        f"{', '.join(f'{w.name}={w.value:g}' for w in writes)} (within bounds)", writes, numbers)

    def _restore(self, t, margin, current, numbers, u, eps_rec, dwell) -> Decision:
        orig = self._originals or {}
        if not orig:
            self.degraded = False
            return Decision(t, Action.NONE, "recovered, but no original values were saved; nothing to restore",
                            (), numbers)
        # The margin was measured at the reduced speed: go back up only as far as
        # the OUQ-certified speed at the present estimate allows (else a restore
        # under a lasting cloud re-fails at once and the policy oscillates).
        targets = dict(orig)
        cap_note = ""
        if is_finite(margin.certified_speed_m_s):
            v_ok = self.params.speed_margin * float(margin.certified_speed_m_s)
            numbers["restore_speed_cap_m_s"] = v_ok
            for nm in self.map.speed_names():
                if nm in targets and self.map.to_si(nm, targets[nm]) > v_ok:
                    targets[nm] = self.map.to_autopilot_units(nm, v_ok)
                    cap_note = f"; speed held at {v_ok:.2f} m/s ({self.params.speed_margin:g} x certified speed)"
        if self._night is not None:  # the night certificate still fails: not above its speed
            for nm, x in self._night_target(current).items():
                if nm in targets and targets[nm] > x:
                    targets[nm] = x
                    cap_note = f"; speed held at the night certificate's {self._night.speed_m_s} m/s"
        skipped: list[str] = []
        writes = self._writes(targets, current, exact=orig, skipped=skipped)

        def churn(w: ParamWrite) -> bool:
            # a small raise toward a certified-speed cap (not the original itself) is not worth a write
            small = w.value - w.previous < self.params.min_restore_step_frac * abs(w.previous)
            return small and targets[w.name] != orig.get(w.name)

        writes = tuple(w for w in writes if not (w.name in self.map.speed_names() and w.previous is not None
                                                 and (w.value < w.previous or churn(w))))
        after = dict(current)
        after.update({w.name: w.value for w in writes})
        done = all(abs(after.get(n, math.inf) - self.map.clamp(n, v)) <= 1e-9 * max(1.0, abs(v))
                   or abs(after.get(n, math.inf) - self.map.clamp(n, v)) < 0.5 * self.map.resolution(n)
                   for n, v in orig.items())
        numbers["restore_complete"] = 1.0 if done else 0.0
        if done:
            self.degraded = False
            if not self._given_originals:
                self._originals = None
        if not writes:
            held = f" ({'; '.join(dict.fromkeys(skipped))})" if skipped and not done else ""
            return Decision(t, Action.NONE, "recovered; " + ("already at the original values" if done else
                            f"holding below the original values{cap_note}{held}"), (), numbers)
        self._acted(t)
        self._commit(writes, numbers)
        return Decision(t, Action.RESTORE,
                        f"recovered: U = {u:.4f} < epsilon_recover {eps_rec:.4f} for >= {dwell:.1f} s; "
                        f"{'restored' if done else 'stepping back toward'} the saved original values "
                        f"({', '.join(f'{w.name}={w.value:g}' for w in writes)}){cap_note}", writes, numbers)
