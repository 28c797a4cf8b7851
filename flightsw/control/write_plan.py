"""The write plan: the value a requested parameter change becomes before it leaves (pure).

One function, :func:`plan_value`, for the three places that must agree on it:
the policy (what it decides, :mod:`flightsw.control.policy`), the live
:class:`~flightsw.adapters.param_writer.ParamWriter` (what it sends) and replay
(what it feeds back to the pipeline, :func:`expected_after`).  In order:

1. clamp into the effective bounds [min, max] (the parameter table narrowed by
   the config's ``[bounds]``, :meth:`ParamMap.with_limits`);
2. limit the change from the present value to ``max_step``; a parameter whose
   safe direction is down (a speed cap) may go down by any amount, so lowering
   a speed is never slowed by the step limit;
3. limit the change relative to the saved original to ``max_frac``;
4. clamp again (a present value outside the bounds is pulled back inside, even
   if that takes a larger step);
5. round to the parameter's resolution (1 for an integer parameter), toward the
   present value when rounding would exceed the step limit, never outside the
   bounds; a value that reaches the saved original exactly is kept verbatim
   (a restore writes the original, not its rounding).

The plan is idempotent: planning a planned value again against the same present
value gives the same value, so the writer re-applying it to the policy's output
changes nothing when the vehicle holds what the pipeline believed.  Whether a
change is worth a write at all (deadband, budget) is the policy's decision
(:meth:`RetunePolicy._writes`), made before both the live writer and replay.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["Limits", "limits_of", "plan_value", "expected_after"]


@dataclass(frozen=True)
class Limits:
    """Effective limits of one parameter, in the autopilot's unit.

    min, max: bounds; max_step: largest change per write; max_frac: largest
    change relative to the saved original, |v / original - 1|; resolution:
    smallest meaningful change (0: none); is_int: integer parameter;
    lower_is_safe: lowering is the safe direction (the step limit applies to
    raises only).
    """

    min: float
    max: float
    max_step: float = math.inf
    max_frac: float = math.inf
    resolution: float = 0.0
    is_int: bool = False
    lower_is_safe: bool = False

    def contains(self, value: float) -> bool:
        return self.min <= value <= self.max


def limits_of(b: Any) -> Limits:
    """:class:`Limits` from a Limits, a table :class:`~flightsw.control.autopilot_params.ParamSpec`
    (``.limits``) or a config ``Bound`` (min, max, max_step, max_frac, step_limits_raise_only)."""
    if isinstance(b, Limits):
        return b
    lim = getattr(b, "limits", None)
    if isinstance(lim, Limits):
        return lim
    return Limits(float(b.min), float(b.max), float(getattr(b, "max_step", math.inf)),
                  float(getattr(b, "max_frac", math.inf)), lower_is_safe=bool(getattr(b, "step_limits_raise_only",
                                                                                      False)))


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def plan_value(lim: Limits, target: float, present: float | None = None,
               original: float | None = None) -> float:
    """The value to write for ``target`` (see the module docstring); raises ValueError on a
    non-finite target."""
    if not _finite(target):
        raise ValueError(f"target must be a finite number, got {target!r}")
    lo, hi = lim.min, lim.max
    v = min(max(float(target), lo), hi)
    has_present = _finite(present)
    limited = False
    if has_present and math.isfinite(lim.max_step):
        p = float(present)  # type: ignore[arg-type]
        down_free = lim.lower_is_safe and v < p
        if not down_free:
            v = min(max(v, p - lim.max_step), p + lim.max_step)
            limited = True
    if _finite(original) and original != 0.0 and math.isfinite(lim.max_frac):
        a, b = sorted((original * (1 - lim.max_frac), original * (1 + lim.max_frac)))  # type: ignore[operator]
        v = min(max(v, a), b)
    v = min(max(v, lo), hi)
    if _finite(original) and v == original:
        return float(v)  # the original itself, verbatim (a float32 read-back is off the grid)
    res = max(lim.resolution, 1.0) if lim.is_int else lim.resolution
    if res > 0:
        q = round(round(v / res) * res, 12)
        if limited:
            p = float(present)  # type: ignore[arg-type]
            tol = lim.max_step + 1e-6 * max(1.0, abs(p))
            if abs(q - p) > tol:  # rounding would exceed the step limit: round toward the present value
                q = round((math.floor(v / res) if q > p else math.ceil(v / res)) * res, 12)
            if abs(q - p) > tol:  # a step limit below one resolution step from an off-grid value
                q = v
        if q < lo:
            q = round(math.ceil(lo / res - 1e-9) * res, 12)
        if q > hi:
            q = round(math.floor(hi / res + 1e-9) * res, 12)
        v = q if lo <= q <= hi else min(max(v, lo), hi)  # an interval narrower than one step: the bound
    return 0.0 if v == 0 else float(v)  # no -0.0


def expected_after(values: Mapping[str, float], present: Mapping[str, float],
                   clamps: Mapping[str, tuple[str, ...]]) -> dict[str, float]:
    """What the vehicle holds after ``values`` are written over ``present``: the values themselves
    and the firmware's own side effects (``clamps``: cap -> parameters the firmware lowers to it,
    e.g. PX4's MPC_XY_CRUISE and MPC_VEL_MANUAL <= MPC_XY_VEL_MAX).  Returns the changed names."""
    after = {n: float(v) for n, v in present.items() if _finite(v)}
    after.update({n: float(v) for n, v in values.items()})
    out = {n: float(v) for n, v in values.items()}
    for cap, deps in clamps.items():
        if cap not in after:
            continue
        for d in deps:
            if d in after and after[d] > after[cap]:
                after[d] = out[d] = after[cap]
    return out
