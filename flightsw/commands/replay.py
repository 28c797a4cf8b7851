"""``flightsw replay LOG... --vehicle VEHICLE``: the live pipeline over flight logs.

One log file: its outputs go into ``--out`` itself.  Several logs or a
directory: one sub-folder per log plus ``fleet_summary.json`` / ``.md`` and
``fleet.csv``, replayed by ``--jobs`` processes or on a Dask cluster
(``--scheduler tcp://host:port``).  Exit status 1 only when nothing was
readable (2 for bad arguments).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = "replay flight logs (.tlog, .bin, .ulg, truth/plain CSV) through the live pipeline"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="*", metavar="LOG", help="log files or directories of logs")
    p.add_argument("--vehicle", default=None,
                   help="shipped vehicle name or vehicle TOML path (default: a non-solar generic multirotor "
                        "built from what each log says: rotor count, battery cells)")
    p.add_argument("--manifest", default=None, metavar="FILE",
                   help="fleet manifest (TOML [[log]] path/glob, vehicle, config; or CSV path,vehicle,config)")
    p.add_argument("--out", default="replay-out", help="output directory (default: replay-out)")
    p.add_argument("--jobs", type=int, default=1, help="parallel worker processes for many logs (default 1)")
    p.add_argument("--scheduler", default=None, metavar="URL",
                   help="Dask scheduler address (tcp://host:port): replay the logs on that cluster")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="service config TOML; its [estimator]/[monitor]/[policy] tables configure the pipeline")
    p.add_argument("--format", dest="fmt", default=None,
                   choices=["tlog", "dataflash", "dataflash-text", "ulog", "truth", "csv"],
                   help="log format (default: detect from the file)")
    p.add_argument("--autopilot", default="auto", choices=["auto", "px4", "ardupilot"],
                   help="parameter naming for the policy (default: from the log)")
    p.add_argument("--pv-battery-id", type=int, default=1, help="BATTERY_STATUS id of the PV/MPPT channel in tlogs")
    p.add_argument("--stale-after", type=float, default=2.0, metavar="S",
                   help="drop a carried value older than this many log seconds (default 2)")
    p.add_argument("--no-plots", action="store_true", help="skip report.html (and the PNGs)")
    p.add_argument("--png", action="store_true",
                   help="also write the static PNG figures (for papers; about 0.8 s per log, so off by default)")
    p.add_argument("--monitor-only", action="store_true",
                   help="do not assume the policy's parameter writes took effect (default: assume, as in active mode)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--against", metavar="JOURNAL", default=None,
                   help="audit: replay a recording made with `flightsw run/demo --record DIR` and compare it step by "
                        "step with that run's journal (exit 1 at the first difference)")
    p.add_argument("--audit-tolerance", type=float, default=1e-9, metavar="REL",
                   help="numbers in the audit agree to this relative (or absolute, below 1) tolerance (default 1e-9)")


def run(args: argparse.Namespace) -> int:
    from flightsw.replay import ReplayOptions, replay_many, replay_to_dir
    from flightsw.vehicle import VehicleError, load_vehicle

    if args.jobs < 1:
        print("flightsw replay: --jobs must be >= 1", file=sys.stderr)
        return 2
    if args.against is not None:
        return _audit(args)
    try:
        if args.vehicle is not None:
            load_vehicle(args.vehicle)  # fail early with the vehicle's own error message
    except (VehicleError, OSError, ValueError) as exc:
        print(f"flightsw replay: --vehicle {args.vehicle}: {exc}", file=sys.stderr)
        return 2
    vehicles = configs = None
    if args.manifest is not None:
        from flightsw.replay.fleet_table import ManifestError, load_manifest

        try:
            entries = load_manifest(args.manifest)
            for e in entries:
                if e.vehicle is not None:
                    load_vehicle(e.vehicle)
        except (ManifestError, VehicleError, OSError, ValueError) as exc:
            print(f"flightsw replay: error: --manifest: {exc}", file=sys.stderr)
            return 2
        args.logs = list(args.logs) + [str(e.path) for e in entries]
        vehicles = [args.vehicle] * (len(args.logs) - len(entries)) + [e.vehicle or args.vehicle for e in entries]
        configs = [args.config] * (len(args.logs) - len(entries)) + [e.config or args.config for e in entries]
    if not args.logs:
        print("flightsw replay: error: no LOG given (and no --manifest)", file=sys.stderr)
        return 2
    if args.config is not None:
        from flightsw.adapters.config import ConfigError, load_settings

        try:
            load_settings(args.config)
        except ConfigError as exc:
            print(f"flightsw replay: error: --config: {exc}", file=sys.stderr)
            return 2
    missing = [x for x in args.logs if not Path(x).exists()]
    if missing:
        print(f"flightsw replay: no such file or directory: {', '.join(missing)}", file=sys.stderr)
        return 2
    from flightsw.replay.fleet_table import scan_inputs

    if vehicles is not None:
        logs, skipped = [Path(x) for x in args.logs], []
    else:
        logs, skipped = scan_inputs(args.logs)  # every file in a folder: replayed, or listed with the reason
    special = [str(x) for x in logs if not Path(x).is_file()]  # a FIFO or device would block the reader forever
    if special:
        print(f"flightsw replay: error: not a regular file (a FIFO, socket or device): {', '.join(special)}",
              file=sys.stderr)
        return 2
    if args.scheduler:
        why = scheduler_unreachable(args.scheduler)
        if why:
            print(f"flightsw replay: error: --scheduler {args.scheduler}: {why}", file=sys.stderr)
            return 2
    if not logs:
        print(f"flightsw replay: no log files (.tlog .bin .log .ulg .csv) in {', '.join(args.logs)}", file=sys.stderr)
        for f, why in skipped:
            print(f"  not a log: {f}: {why}", file=sys.stderr)
        return 1
    opts = ReplayOptions(fmt=args.fmt, autopilot=args.autopilot, pv_battery_id=args.pv_battery_id,
                         stale_after_s=args.stale_after, plots=not args.no_plots, png=args.png,
                         apply_writes=not args.monitor_only)
    single = (len(logs) == 1 and Path(args.logs[0]).is_file() and len(args.logs) == 1 and not args.scheduler
              and vehicles is None)
    if single:
        s = replay_to_dir(str(logs[0]), args.vehicle, args.out, args.config, opts)
        if "error" in s:
            print(f"flightsw replay: {logs[0]}: {s['error']}", file=sys.stderr)
            return 1
        _print_one(s)
        return 0 if s.get("readable") else 1
    fleet = replay_many(logs, args.vehicle, args.out, jobs=args.jobs, scheduler=args.scheduler,
                        config_path=args.config, options=opts, progress=not args.quiet,
                        vehicles=vehicles, configs=configs, skipped=skipped)
    files = fleet["logs"] + len(skipped)
    print(f"replayed {fleet['readable_logs']} of {files} files ({fleet['logs']} logs, {len(skipped)} not logs; "
          f"{fleet['duration_s'] or 0:.1f} log s in {fleet['wall_s']:.1f} s); measured battery energy "
          f"{_wh(fleet.get('measured_energy_wh'))}; fleet summary: {Path(args.out) / 'fleet_summary.md'}, "
          f"index: {Path(args.out) / 'index.html'}")
    for r in fleet["per_log"]:
        if r["readable"]:
            print(f"  {Path(str(r['log'])).name}: measured {_wh(r['measured_energy_wh'])}, "
                  f"{_num(r['measured_charge_mah'], 'mAh', '.0f')}, flight {_num(r['measured_flight_time_s'], 's', '.0f')}, "
                  f"min cell {_num(r['measured_min_cell_v'], 'V', '.3f')}; estimated consumed "
                  f"{_wh(r['estimated_energy_consumed_wh'])}")
    for r in fleet["per_log"]:
        if not r["readable"]:
            print(f"  could not read: {r['log']}: {r['stop_reason']}", file=sys.stderr)
    for f, why in skipped:
        print(f"  not a log: {f}: {why}", file=sys.stderr)
    return 0 if fleet["readable_logs"] > 0 else 1


def scheduler_unreachable(url: str, timeout_s: float = 3.0) -> str | None:
    """Why the Dask scheduler at ``url`` (tcp://host:port, tls://...) cannot be reached, or None.

    A plain TCP connect first, so a closed port or a wrong host is reported in at most ``timeout_s``
    instead of after the Dask client's own 20 s retry loop.  Other schemes are left to Dask.
    """
    import socket
    from urllib.parse import urlsplit

    try:
        u = urlsplit(url if "://" in url else f"tcp://{url}")
        host, port = u.hostname, u.port
    except ValueError as exc:
        return f"not a scheduler address ({exc}); expected tcp://HOST:PORT"
    if u.scheme not in ("tcp", "tls"):
        return None
    if not host or port is None:
        return "not a scheduler address; expected tcp://HOST:PORT"
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return f"cannot connect ({exc.strerror or exc})"


def _num(x, unit: str, fmt: str = ".2f") -> str:
    return "n/a" if x is None else f"{x:{fmt}} {unit}"


def _wh(x) -> str:
    return _num(x, "Wh")


def _print_one(s: dict) -> None:
    from flightsw.replay.analysis import headline

    print(f"{s['log']}: {s['format']}, {s['samples']} samples, {s['duration_s']:.3f} s; "
          f"{'complete' if s['complete'] else 'INCOMPLETE: ' + s['stop_reason']}")
    for line in headline(s):  # measured first, then estimated, each labelled (issue 18)
        print("  " + line if not line.startswith("  ") else line)
    if (s.get("vehicle") or {}).get("generic"):
        print(f"  vehicle: {s['vehicle']['why']}")
    print(f"  decisions: {json.dumps(s['decisions']['counts'])}")
    if s["fields_missing"]:
        print(f"  missing: {', '.join(s['fields_missing'])}")
    for x in s["could_not_estimate"]:
        print(f"  could not estimate: {x}")
    report = Path(s["out_dir"]) / "report.html"
    print(f"  outputs in {s['out_dir']}" + (f"; interactive report (no network needed): {report}"
                                            if report.is_file() else ""))


def _audit(args: argparse.Namespace) -> int:
    """``flightsw replay TLOG --config C --against JOURNAL``: the recorded flight, step by step."""
    from flightsw.adapters.config import ConfigError, load_settings
    from flightsw.adapters.journal import JournalError
    from flightsw.replay.audit import AuditError, audit_flight
    from flightsw.vehicle import VehicleError, load_vehicle

    if len(args.logs) != 1:
        print("flightsw replay: --against takes exactly one recorded .tlog", file=sys.stderr)
        return 2
    if not 0.0 <= args.audit_tolerance < 1.0:
        print(f"flightsw replay: --audit-tolerance must be in [0, 1), got {args.audit_tolerance}", file=sys.stderr)
        return 2
    try:
        settings = load_settings(args.config) if args.config is not None else load_settings()
        vehicle = load_vehicle(args.vehicle or settings.service.vehicle)
        rep = audit_flight(args.logs[0], args.against, settings, vehicle, tol=args.audit_tolerance)
    except (ConfigError, VehicleError, AuditError, JournalError, OSError, ValueError) as exc:
        print(f"flightsw replay: {exc}", file=sys.stderr)
        return 2
    for note in rep.notes:
        print(f"note: {note}")
    if rep.ok:
        print(f"audit: {rep.steps_compared} steps identical to the journal (samples, estimates, margins, decisions; "
              f"{rep.inputs_applied} pipeline inputs applied)")
        return 0
    print(f"audit: {rep.steps_compared} of {rep.steps_live} steps identical; first difference: "
          f"{rep.first_difference}")
    return 1
