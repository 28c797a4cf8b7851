"""The companion-computer service (``flightsw run``): the asyncio edge around the pure pipeline.

* :mod:`~flightsw.service.service`: :class:`Service`, its wiring, pipeline inputs, run and shutdown;
* :mod:`~flightsw.service.loops`: the sample, ground-report and housekeeping loops;
* :mod:`~flightsw.service.actuation`: decisions to the vehicle (parameter transaction, commanded
  speed, re-timed mission) and :func:`restore_live_speed`;
* :mod:`~flightsw.service.wiring`: what is built from the settings (the writer's bounds, firmware
  side effects, the parameters read);
* :mod:`~flightsw.service.summary`: :class:`ServiceSummary` and the status line;
* :mod:`~flightsw.service.systemd`: sd_notify.
"""
from flightsw.service.actuation import restore_live_speed
from flightsw.service.service import Service
from flightsw.service.summary import SUMMARY_KEEP, ServiceSummary, format_status
from flightsw.service.systemd import SdNotify
from flightsw.service.wiring import effective_bounds, firmware_clamps, relevant_params

__all__ = ["Service", "ServiceSummary", "SUMMARY_KEEP", "SdNotify", "effective_bounds", "firmware_clamps",
           "format_status", "relevant_params", "restore_live_speed"]
