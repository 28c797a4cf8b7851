"""``flightsw sim``: run sim_hil's simulated vehicle as a PX4-like MAVLink endpoint.

Same options as ``python -m sim_hil`` (this module delegates to it); one of
the two front-end commands allowed to import sim_hil.
"""
from __future__ import annotations

HELP = "run the simulated solar/buoyant vehicle as a MAVLink (PX4) vehicle: --udp udpout:127.0.0.1:14540"


def add_arguments(parser) -> None:
    from sim_hil.__main__ import add_arguments as _add

    _add(parser)


def run(args) -> int:
    from sim_hil.__main__ import run as _run

    return _run(args)
