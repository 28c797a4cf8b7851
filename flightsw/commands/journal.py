"""``flightsw journal [FILE] [--tail N] [--json]``: read the decision journal."""
from __future__ import annotations

import json
import sqlite3
import sys

HELP = "show the decision journal (steps, parameter writes, originals, events)"


def add_arguments(p) -> None:
    p.add_argument("file", nargs="?", help="journal file (default: the config's journal.path)")
    p.add_argument("--config", help="config file whose journal.path to read")
    p.add_argument("--tail", type=int, default=20, metavar="N", help="last N steps (default 20; 0 = all)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")


def report_damage(reader, exc: BaseException, *, out=sys.stderr) -> int:
    """Print what a damaged journal still holds (tables, readable rows) and return exit status 2."""
    print(f"journal error: {reader.path}: damaged ({type(exc).__name__}: {exc}); what could be recovered:",
          file=out)
    for table, info in reader.salvage().items():
        if info["error"]:
            line = f"unreadable ({info['error']})"
        else:
            line = f"{info['rows']} rows readable" + (f", {info['bad_rows']} unreadable" if info["bad_rows"] else "")
            if info["missing_columns"]:
                line += f"; missing columns {', '.join(info['missing_columns'])}"
        print(f"  {table}: {line}", file=out)
    return 2


def _f(x, fmt="{:.3f}"):
    return "-" if x is None else fmt.format(x)


def run(args) -> int:
    from flightsw.adapters.journal import JournalError, JournalReader
    path = args.file
    if path is None:
        from flightsw.adapters.config import ConfigError, load_settings
        try:
            path = load_settings(args.config, check_core=False).journal.path
        except ConfigError as exc:
            print(f"config error: {exc}", file=sys.stderr)
            return 2
    if args.tail < 0:
        print(f"journal error: --tail: must be >= 0, got {args.tail}", file=sys.stderr)
        return 2
    try:
        r = JournalReader(path)
    except JournalError as exc:
        print(f"journal error: {exc}", file=sys.stderr)
        return 2
    with r:
        tail = None if args.tail == 0 else args.tail
        try:
            steps = r.steps(tail=tail)
            data = {"file": str(path), "integrity": r.integrity_check(), "counts": r.counts(), "steps": steps,
                    "param_writes": r.param_writes(), "originals": r.originals(),
                    "events": r.events()[-(tail or 10**9):]}
        except (sqlite3.DatabaseError, ValueError) as exc:  # damaged: say what is still there
            return report_damage(r, exc)
    if args.json:
        json.dump(data, sys.stdout, default=str)
        sys.stdout.write("\n")
        return 0
    c = data["counts"]
    print(f"{path}: integrity {data['integrity']}; {c['samples']} steps, {c['param_writes']} parameter writes, "
          f"{c['events']} events")
    print(f"{'step':>6} {'t_s':>8} {'V':>6} {'I_A':>7} {'Ipv_A':>6} {'Pnon':>6} {'U':>6} {'eps':>5} action")
    for s in steps:
        print(f"{s['step_id']:>6} {s['t_s']:8.1f} {_f(s['battery_voltage_v'], '{:.2f}'):>6} "
              f"{_f(s['battery_current_a'], '{:+.2f}'):>7} {_f(s['ipv_a'], '{:.2f}'):>6} {_f(s['pnon'], '{:.2f}'):>6} "
              f"{_f(s['upper_bound']):>6} {_f(s['epsilon'], '{:g}'):>5} {s['action']}"
              f"{' (executed)' if s['executed'] else ''}")
    if data["param_writes"]:
        print("parameter writes:")
        for p in data["param_writes"][-(tail or 10**9):]:
            print(f"  [{p['kind']}] {p['name']}: {_f(p['before'], '{:g}')} -> {_f(p['requested'], '{:g}')} "
                  f"read back {_f(p['after'], '{:g}')} {'OK' if p['ok'] else 'FAILED'} ({p['result']})")
    if data["originals"]:
        print("saved originals (not restored): " + " ".join(f"{k}={v:g}" for k, v in data["originals"].items()))
    for e in data["events"]:
        print(f"  event {e['kind']}: {e['text']}")
    return 0
