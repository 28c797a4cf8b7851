"""``flightsw restore``: put the saved original parameters back on the vehicle."""
from __future__ import annotations

import asyncio
import math
import sqlite3
import sys

HELP = "restore the original autopilot parameters saved in the journal"


def add_arguments(p) -> None:
    p.add_argument("--connect", metavar="URL", help="MAVSDK URL (default: the config's connection.url)")
    p.add_argument("--config", metavar="FILE", help="service config")
    p.add_argument("--journal", metavar="FILE", help="journal file (default: the config's journal.path)")


def saved_originals(path) -> dict[str, float]:
    """The journal's saved, not yet restored originals, read before anything is connected or written.

    A missing, special or damaged file raises JournalError saying what could be read of it (the
    originals table's readable and unreadable rows), so nothing is restored from a guess.
    """
    from flightsw.adapters.journal import JournalError, JournalReader
    with JournalReader(path) as r:  # JournalError: missing, not a file, not a SQLite / flightsw journal
        try:
            held = r.originals()
        except (sqlite3.DatabaseError, ValueError) as exc:
            info = r.salvage()["originals"]
            got = (f"unreadable ({info['error']})" if info["error"] else
                   f"{info['rows']} rows readable, {info['bad_rows']} unreadable"
                   + (f", missing columns {', '.join(info['missing_columns'])}" if info["missing_columns"] else ""))
            raise JournalError(f"{path}: the originals table cannot be read ({type(exc).__name__}: {exc}); "
                               f"originals: {got}; nothing restored") from None
    bad = sorted(n for n, v in held.items() if not (isinstance(v, (int, float)) and math.isfinite(v)))
    if bad:
        raise JournalError(f"{path}: saved originals that are not finite numbers: {', '.join(bad)}; nothing restored")
    return held


async def restore(settings, url: str | None = None, out=sys.stdout) -> int:
    from flightsw.adapters.journal import Journal
    from flightsw.adapters.mavsdk_link import LinkError, MavsdkLink
    from flightsw.adapters.param_writer import ParamWriter
    from flightsw.service import effective_bounds, firmware_clamps, restore_live_speed
    c = settings.connection
    if not saved_originals(settings.journal.path):
        print("no saved originals: nothing to restore", file=out)
        return 0
    journal = Journal(settings.journal.path, synchronous=settings.journal.synchronous)
    try:
        originals = journal.originals()
        if not originals:
            print("no saved originals: nothing to restore", file=out)
            return 0
        link = MavsdkLink(url or c.url, autopilot=c.autopilot, system_wait_s=c.system_wait_s,
                          param_timeout_s=c.param_timeout_s, command_timeout_s=c.command_timeout_s,
                          max_concurrent_calls=c.max_concurrent_calls, executor_workers=c.executor_workers,
                          heartbeat_timeout_s=c.heartbeat_timeout_s)
        try:
            await link.connect()
        except LinkError as exc:
            print(f"restore: {exc}", file=sys.stderr)
            return 1
        try:
            w = ParamWriter(link, journal, effective_bounds(settings, link.autopilot), settings.write,
                            say=lambda t, s: print(f"[{s}] {t}", file=out),
                            dependents=firmware_clamps(link.autopilot))
            commanded = journal.speed_commanded()
            res = await w.restore()
            speed_note = (await restore_live_speed(link, journal, dict(res.applied), link.autopilot,
                                                   c.command_timeout_s) if res.ok and commanded else "")
        finally:
            await link.close()
        for n, v in res.applied.items():
            print(f"  {n} = {v:g}", file=out)
        print(f"restore: {res.reason}", file=out)
        if speed_note:
            print(speed_note, file=out)
        return 0 if res.ok else 1
    finally:
        journal.close()


def run(args) -> int:
    from flightsw.adapters.config import ConfigError, load_settings
    try:
        s = load_settings(args.config, check_core=False)
        if args.journal:
            s = s.with_overrides(journal={"path": args.journal})
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(restore(s, args.connect))
