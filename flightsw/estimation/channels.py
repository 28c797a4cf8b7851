"""Health of one estimator input: bad values, stuck sensors, stale (dropped) sensors.

An input is a scalar or a per-motor tuple.  Each sample it is either absent
(None), bad (non-finite, implausible, wrong length), stuck (bit-identical to
the previous value for ``stuck_window_s`` and ``stuck_min_samples``), or
usable.  ``stale(t)`` is true once an input that has been seen has not been
usable for longer than its timeout.  Pure Python for speed: this runs for
every input of every sample.
"""
from __future__ import annotations

import math

import numpy as np

_REAL = (float, int, np.floating, np.integer)

OK = 0
ABSENT = 1
BAD = 2
STUCK = 3


class Channel:
    """Bookkeeping for one input (see module docstring)."""

    __slots__ = ("name", "stale_timeout_s", "stuck_window_s", "stuck_min_samples",
                 "last_value", "same_since_t", "same_count", "stuck", "seen",
                 "last_good_t", "n_ok", "n_bad", "n_stuck", "n_rejected", "reject_run")

    def __init__(self, name: str, stale_timeout_s: float, stuck_window_s: float,
                 stuck_min_samples: int) -> None:
        self.name = name
        self.stale_timeout_s = stale_timeout_s
        self.stuck_window_s = stuck_window_s
        self.stuck_min_samples = stuck_min_samples
        self.reset()

    def reset(self) -> None:
        self.last_value: object = None
        self.same_since_t = 0.0
        self.same_count = 0
        self.stuck = False
        self.seen = False
        self.last_good_t = -math.inf
        self.n_ok = 0
        self.n_bad = 0
        self.n_stuck = 0
        self.n_rejected = 0
        self.reject_run = 0

    def observe(self, value: object, t_s: float) -> int:
        """Classify ``value`` (already validated; None = absent, BAD passed as status)."""
        if value is None:
            return ABSENT
        if value == self.last_value:
            self.same_count += 1
            if (not self.stuck and self.same_count >= self.stuck_min_samples
                    and t_s - self.same_since_t >= self.stuck_window_s):
                self.stuck = True
        else:
            self.last_value = value
            self.same_since_t = t_s
            self.same_count = 1
            self.stuck = False
        if self.stuck:
            self.n_stuck += 1
            return STUCK
        self.seen = True
        self.last_good_t = t_s
        self.n_ok += 1
        return OK

    def bad(self) -> int:
        self.n_bad += 1
        return BAD

    def stale(self, t_s: float) -> bool:
        """True when this input was seen once but is now older than its timeout."""
        return self.seen and t_s - self.last_good_t > self.stale_timeout_s


def finite_scalar(x: object, limit: float) -> float | None:
    """``x`` as a float when it is a real finite number with ``|x| <= limit``, else None."""
    if isinstance(x, _REAL) and not isinstance(x, bool):
        if -limit <= x <= limit:  # false for NaN
            return float(x)
    return None


def finite_tuple(x: object, n: int, lo: float, hi: float) -> tuple[float, ...] | None:
    """``x`` as a tuple of ``n`` floats each within [lo, hi], else None."""
    if type(x) is tuple and len(x) == n:
        # Fast path for the usual tuple of in-range floats (the finite range
        # check is false for NaN and inf); anything else takes the general path.
        for v in x:
            if type(v) is not float or not lo <= v <= hi:
                break
        else:
            return x
    if not isinstance(x, (tuple, list, np.ndarray)):
        return None
    if isinstance(x, np.ndarray) and x.ndim != 1:
        return None
    if len(x) != n:  # type: ignore[arg-type]
        return None
    out = []
    for v in x:  # type: ignore[union-attr]
        if isinstance(v, _REAL) and not isinstance(v, bool) and lo <= v <= hi:
            out.append(float(v))
        else:
            return None
    return tuple(out)
