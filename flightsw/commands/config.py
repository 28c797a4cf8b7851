"""``flightsw config --print-default | --check FILE``."""
from __future__ import annotations

import sys

HELP = "print the default service config or check a config file"


def add_arguments(p) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--print-default", action="store_true", help="print the default TOML config")
    g.add_argument("--check", metavar="FILE", help="validate FILE; errors name the bad key")


def run(args) -> int:
    from flightsw.adapters.config import ConfigError, default_text, load_settings
    if args.print_default:
        sys.stdout.write(default_text())
        return 0
    try:
        s = load_settings(args.check)
    except ConfigError as exc:
        for key, problem in exc.problems:  # every problem of the file, one line each
            print(f"config error: {key}: {problem}", file=sys.stderr)
        if len(exc.problems) > 1:
            print(f"config error: {args.check}: {len(exc.problems)} problems", file=sys.stderr)
        return 2
    print(f"{args.check}: ok (mode={s.service.mode}, url={s.connection.url}, "
          f"{len(s.bounds)} parameter bounds, journal={s.journal.path})")
    return 0
