"""One time base, held against single hostile or glitched timestamps.

A sample stream's clock can be wrong in two ways that look alike for one
sample and differ after a few: a glitch (one ATTITUDE with
``time_boot_ms = 2**32 - 1``, a flipped bit) and a real change of time base
(an autopilot reboot, an NTP step, a log segment).  Believing the glitch
blinds everything after it (every later sample is "out of order"); ignoring
the real change freezes the estimate.  So a timestamp off the present time
base is *held*, never believed at once: the new base is accepted only after
``confirm_samples`` consecutive timestamps agree with it and none with the old
one.  The jump is therefore bounded by construction: one sample cannot move
the clock, and a forward jump no longer than ``max_forward_jump_s`` is an
ordinary gap.

Two modes, one rule:

* sequence mode (``check(t_s)``: log replay, the pipeline): a timestamp is on
  the present base when ``last <= t <= last + max_forward_jump_s``;
* paced mode (``check(t_s, local_s=...)``: the live link, with the companion's
  own monotonic clock): on the base when it is within ``tol_s`` of the last
  timestamp advanced by the local time elapsed since.

Pure: no clock is read; the caller passes the times.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

__all__ = ["ClockGuard", "ClockVerdict", "ClockCheck"]


class ClockVerdict(str, enum.Enum):
    ACCEPT = "accept"        # on the present time base
    HOLD = "hold"            # off the base and not (yet) confirmed: do not use this timestamp
    NEW_BASE = "new_base"    # a confirmed change of time base: use it, reset what depends on time


@dataclass(frozen=True)
class ClockCheck:
    verdict: ClockVerdict
    note: str = ""
    backward: bool = False   # for NEW_BASE: the clock went back (reboot, restart)


class ClockGuard:
    """See the module docstring.

    max_forward_jump_s: largest forward step believed at once in sequence mode [s].
    tol_s: largest deviation from the local-clock prediction in paced mode [s].
    confirm_samples: consecutive timestamps that must agree with a new base.
    """

    def __init__(self, *, max_forward_jump_s: float = 5.0, tol_s: float = 1.0, confirm_samples: int = 3):
        if not (math.isfinite(max_forward_jump_s) and max_forward_jump_s > 0):
            raise ValueError(f"max_forward_jump_s must be finite and > 0, got {max_forward_jump_s!r}")
        if not (math.isfinite(tol_s) and tol_s > 0):
            raise ValueError(f"tol_s must be finite and > 0, got {tol_s!r}")
        if not (isinstance(confirm_samples, int) and 1 <= confirm_samples <= 100):
            raise ValueError(f"confirm_samples must be an integer in 1..100, got {confirm_samples!r}")
        self.max_forward_jump_s = float(max_forward_jump_s)
        self.tol_s = float(tol_s)
        self.confirm_samples = confirm_samples
        self.reset()

    def reset(self) -> None:
        self.last_t_s: float | None = None
        self._last_local: float | None = None
        self._cand: list[tuple[float, float | None]] = []
        self.held = 0
        self.new_bases = 0

    def _on(self, base_t: float, base_local: float | None, t: float, local: float | None) -> bool:
        if local is None or base_local is None:
            return base_t <= t <= base_t + self.max_forward_jump_s
        return abs(t - (base_t + (local - base_local))) <= self.tol_s

    def check(self, t_s: float, local_s: float | None = None) -> ClockCheck:
        """Classify one timestamp (and, in paced mode, the local monotonic time it arrived at)."""
        t = float(t_s)
        if not math.isfinite(t):
            self.held += 1
            return ClockCheck(ClockVerdict.HOLD, f"non-finite timestamp {t_s!r}")
        if self.last_t_s is None:
            self.last_t_s, self._last_local = t, local_s
            return ClockCheck(ClockVerdict.ACCEPT)
        if self._on(self.last_t_s, self._last_local, t, local_s):
            if self._cand:
                self._cand.clear()  # the off-base timestamps were a glitch
            self.last_t_s, self._last_local = max(t, self.last_t_s) if local_s is None else t, local_s
            return ClockCheck(ClockVerdict.ACCEPT)
        if self._cand and self._on(*self._cand[-1], t, local_s):
            self._cand.append((t, local_s))
        else:
            self._cand = [(t, local_s)]
        if len(self._cand) >= self.confirm_samples:
            old = self.last_t_s
            self.last_t_s, self._last_local = t, local_s
            self._cand.clear()
            self.new_bases += 1
            back = t < old
            return ClockCheck(ClockVerdict.NEW_BASE, f"time base changed from t = {old:.3f} s to t = {t:.3f} s "
                              f"({'back' if back else 'forward'}; confirmed by {self.confirm_samples} samples)",
                              backward=back)
        self.held += 1
        return ClockCheck(ClockVerdict.HOLD, f"timestamp t = {t:.3f} s is off the time base (last "
                          f"t = {self.last_t_s:.3f} s): held until confirmed")
