"""``flightsw`` command line: one sub-command per module in ``flightsw/commands``.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``.  Modules are imported only when their command runs, so a
missing optional dependency of one command never breaks the others.
"""
from __future__ import annotations

import argparse
import importlib
import sys

#: command name -> module under flightsw.commands
COMMANDS: dict[str, str] = {
    "envelope": "envelope",   # solar-powered speed and acceleration bound (Section VI)
    "ouq": "ouq",             # OUQ bounds on P[P_non > 1] for a problem file (Section V)
    "gains": "gains",         # gain maps (Figs. 23-26), selection, Table 1 check
    "sim": "sim",             # run sim_hil as a MAVLink vehicle
    "run": "run",             # the companion-computer service
    "demo": "demo",           # sim_hil + service on loopback, cloud scenario
    "restore": "restore",     # put saved original parameters back on the vehicle
    "journal": "journal",     # read the decision journal
    "config": "config",       # print / check the service config
    "replay": "replay",       # the pipeline over flight logs
    "retime": "retime",       # re-time the vehicle's mission under the solar power budget
    "endurance": "endurance", # day/night margins and the perpetual-flight OUQ certificate (issue 17)
    "calibrate": "calibrate", # learn motor-model scale / avionics load from real logs (issue 12)
    "hil": "hil",             # sim_hil's plant flown by real PX4 / ArduPilot firmware (issue 15)
}


#: Error types that mean "the input the user gave is wrong" (module, class): main turns them into
#: ``error: ...`` lines on stderr and exit status 2, never a traceback.  Looked up in sys.modules
#: only, so nothing is imported for this (an exception of a class never imported cannot occur).
INPUT_ERRORS: tuple[tuple[str, str], ...] = (
    ("flightsw.adapters.config", "ConfigError"),
    ("flightsw.ouq.problems", "ProblemError"),
    ("flightsw.vehicle", "VehicleError"),
    ("flightsw.adapters.journal", "JournalError"),
    ("flightsw.userfiles", "UserFileError"),
    ("sim_hil.scenario", "ScenarioError"),
)


def input_error_lines(exc: BaseException) -> list[str] | None:
    """The message lines of a known input error, or None for any other exception."""
    for mod_name, cls_name in INPUT_ERRORS:
        cls = getattr(sys.modules.get(mod_name), cls_name, None)
        if cls is not None and isinstance(exc, cls):
            return str(exc).splitlines() or [type(exc).__name__]
    return None


def _load(name: str):
    return importlib.import_module(f"flightsw.commands.{COMMANDS[name]}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flightsw",
        description="Energy-aware flight software for solar-powered buoyancy-assisted multirotor UAVs.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        mod = _load(name)   # a listed command whose module is missing is a packaging error: say so
        p = sub.add_parser(name, help=getattr(mod, "HELP", ""), description=getattr(mod, "HELP", ""))
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # Output piped into `head` and friends: stop quietly, as Unix tools do.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:  # noqa: BLE001 - only the known input errors are reported, the rest re-raised
        lines = input_error_lines(exc)
        if lines is None:
            raise
        for line in lines:
            print(f"flightsw {args.command}: error: {line}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
