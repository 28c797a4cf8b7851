"""The one pipeline factory: validated settings -> :class:`~flightsw.pipeline.Pipeline`.

The live service (``flightsw run`` / ``demo``), replay (``flightsw replay``, the
audit), the benches and the tests build their pipeline here, so a replay with
the flight's config computes what the vehicle computed: the same
``[estimator]`` / ``[monitor]`` / ``[policy]`` tables, the same
``service.margin_period_s``, the same ``[endurance]`` and the same ``[bounds]`` narrowing the parameter
table the policy decides in.  What differs between them is said by the caller
in one place: ``assume_writes_applied`` (replay of a log flightsw did not fly).
"""
from __future__ import annotations

from typing import Mapping

from flightsw.adapters.config import Settings, core_params
from flightsw.pipeline import AUTOPILOTS, Pipeline, PipelineConfig
from flightsw.telemetry.assembler import TelemetryPolicy
from flightsw.vehicle import Vehicle

__all__ = ["pipeline_config", "pipeline_from_settings", "telemetry_policy"]


def telemetry_policy(settings: Settings, vehicle: Vehicle) -> TelemetryPolicy:
    """The live link's MAVLink/CAN -> Sample policy from ``[connection]`` and ``[can]`` (the audit replays it)."""
    c = settings.connection
    n_motors = c.n_motors or int(getattr(getattr(vehicle, "rotors", None), "count", 4) or 4)
    return TelemetryPolicy.from_connection(c, n_motors=max(int(n_motors), 1), can_stale_s=settings.can.stale_s,
                                           can_battery=settings.can.use_battery_info)


def pipeline_config(settings: Settings, autopilot: str = "px4", *,
                    assume_writes_applied: bool = False) -> PipelineConfig:
    """The :class:`PipelineConfig` the settings describe for ``autopilot`` ("px4" or "ardupilot")."""
    if autopilot not in AUTOPILOTS:
        raise ValueError(f"autopilot: must be one of {AUTOPILOTS}, got {autopilot!r}")
    return PipelineConfig(estimator=core_params(settings, "estimator"), monitor=core_params(settings, "monitor"),
                          policy=core_params(settings, "policy"), endurance=core_params(settings, "endurance"),
                          autopilot=autopilot,
                          bounds=dict(settings.bounds), margin_period_s=settings.service.margin_period_s,
                          assume_writes_applied=assume_writes_applied)


def pipeline_from_settings(settings: Settings, vehicle: Vehicle, autopilot: str = "px4", *,
                           assume_writes_applied: bool = False,
                           originals: Mapping[str, float] | None = None) -> Pipeline:
    """The pipeline for ``vehicle`` under ``settings`` (see the module docstring)."""
    return Pipeline(vehicle, pipeline_config(settings, autopilot, assume_writes_applied=assume_writes_applied),
                    originals=originals)
