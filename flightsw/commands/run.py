"""``flightsw run``: the companion-computer service."""
from __future__ import annotations

import asyncio
import logging
import sys

HELP = "run the energy-aware service against an autopilot (MAVSDK) and CAN power sensors"


def add_arguments(p) -> None:
    p.add_argument("--connect", metavar="URL", help="MAVSDK URL, e.g. udpin://127.0.0.1:14540 or "
                                                    "serial:///dev/ttyAMA0:921600 (default: config)")
    p.add_argument("--can", metavar="CHANNEL", help="CAN channel, e.g. virtual:0 or socketcan:can0")
    p.add_argument("--vehicle", metavar="VEHICLE", help="shipped vehicle name or TOML file (default: config)")
    p.add_argument("--config", metavar="FILE", help="service config TOML (see `flightsw config --print-default`)")
    p.add_argument("--mode", choices=("monitor", "advise", "active"), help="override service.mode")
    p.add_argument("--journal", metavar="FILE", help="override journal.path")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--no-restore", action="store_true", help="keep the retuned parameters at exit")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record the MAVLink the link receives as DIR/flight-<session>.tlog, for "
                        "`flightsw replay TLOG --config C --against JOURNAL`")
    p.add_argument("-v", "--verbose", action="store_true")


def settings_from_args(args):
    from flightsw.adapters.config import load_settings
    s = load_settings(args.config)
    over: dict = {}
    if args.connect:
        over.setdefault("connection", {})["url"] = args.connect
    if args.can:
        over.setdefault("can", {})["channel"] = args.can
    if args.mode:
        over.setdefault("service", {})["mode"] = args.mode
    if args.vehicle:
        over.setdefault("service", {})["vehicle"] = args.vehicle
    if args.no_restore:
        over.setdefault("service", {})["restore_on_exit"] = False
    if args.journal:
        over.setdefault("journal", {})["path"] = args.journal
    return s.with_overrides(**over) if over else s


def run(args) -> int:
    from flightsw.adapters.config import ConfigError
    from flightsw.service import Service
    from flightsw.vehicle import VehicleError, load_vehicle
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        s = settings_from_args(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    try:
        vehicle = load_vehicle(s.service.vehicle)
    except (VehicleError, OSError) as exc:
        print(f"vehicle error: {exc}", file=sys.stderr)
        return 2
    summary = asyncio.run(Service(s, vehicle, record_dir=args.record).run(duration_s=args.duration))
    if not summary.link_up:
        print(f"flightsw run: {summary.error or 'the autopilot link never came up'}", file=sys.stderr)
        return summary.exit_code
    p50 = summary.latency_ms.quantile(0.5)
    print(f"flightsw run: {summary.steps} steps, {summary.transactions_ok}/{summary.transactions} retunes applied, "
          f"{summary.rollbacks} rollbacks, max U {summary.max_upper_bound:.3f}, latency p50 {p50:.2f} ms")
    if summary.write_counts:
        print("flightsw run: writes per parameter this flight: "
              + ", ".join(f"{n} {k}" for n, k in sorted(summary.write_counts.items())))
    if summary.originals_left:
        kept = not s.service.restore_on_exit
        print(f"flightsw run: {summary.originals_left} saved original parameter(s) not restored"
              f"{' (--no-restore / service.restore_on_exit = false)' if kept else ''}; "
              "`flightsw restore` puts them back", file=sys.stderr)
        if kept:
            return 0  # the operator asked to keep the retuned values
    return summary.exit_code
