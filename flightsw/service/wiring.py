"""Pieces of the service built from the settings: the writer's bounds, the firmware's side effects, the parameters read."""
from __future__ import annotations

from typing import Any

from flightsw.adapters.config import Settings


# ---------------------------------------------------------------------------
# pieces built from the settings


def effective_bounds(settings: Settings, autopilot: str) -> dict[str, Any]:
    """The writer's bounds: the one parameter table narrowed by the config's ``[bounds]``, exactly
    the specs the policy decides in (:meth:`ParamMap.with_limits`), as write-plan
    :class:`~flightsw.control.write_plan.Limits` (resolution and safe direction included).

    Never falls back to the un-narrowed bounds: a failure here is an error, not a wider envelope.
    The other autopilot's names keep their configured bound (they are never written here)."""
    from flightsw.control.autopilot_params import ParamMap
    from flightsw.control.write_plan import limits_of
    pm = ParamMap(autopilot if autopilot in ("px4", "ardupilot") else "px4").with_limits(settings.bounds)
    return {n: pm.spec(n).limits if n in pm.names else limits_of(b) for n, b in settings.bounds.items()}


def firmware_clamps(autopilot: str) -> dict[str, tuple[str, ...]]:
    """{cap: parameters the autopilot lowers to it by itself} from the one parameter table."""
    from flightsw.control.autopilot_params import ParamMap
    return ParamMap(autopilot if autopilot in ("px4", "ardupilot") else "px4").firmware_clamps()


def relevant_params(settings: Settings, autopilot: str) -> list[str]:
    """Parameter names the policy reads (the autopilot's map, else the configured bounds)."""
    try:
        from flightsw.control.autopilot_params import ParamMap
        names = list(ParamMap(autopilot if autopilot in ("px4", "ardupilot") else "px4").names)
    except Exception:
        px4 = autopilot != "ardupilot"
        names = [n for n in settings.bounds if n.startswith("MPC_") == px4]
    return names
