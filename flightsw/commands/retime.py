"""``flightsw retime``: re-time the vehicle's mission under the solar power budget.

The plan is :mod:`flightsw.control.mission_plan` (pure); the vehicle side is
:mod:`flightsw.adapters.mission`.
"""
from __future__ import annotations

import asyncio
import json
import math
import sys

from flightsw.adapters.mission import RetimeResult, retime_vehicle_mission

HELP = "re-time the vehicle's mission: cap leg speeds at the solar / certified speed (DO_CHANGE_SPEED)"

# ---------------------------------------------------------------------------
# command line


def add_arguments(p) -> None:
    p.add_argument("--connect", metavar="URL", help="MAVSDK URL (default: the config's connection.url)")
    p.add_argument("--vehicle", metavar="V", help="shipped vehicle name or TOML path (default: the config's)")
    p.add_argument("--config", metavar="FILE", help="service config (connection settings)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed-m-s", type=float, metavar="X",
                   help="certified speed [m/s] to cap at (also capped at speed_margin x the solar speed)")
    g.add_argument("--pg-w", type=float, metavar="W", help="solar power P_g [W] for the solar speed "
                                                           "(default: the vehicle's eta G A_PV)")
    p.add_argument("--speed-margin", type=float, default=0.9,
                   help="fraction of the solar-powered speed used for cruise (default 0.9)")
    p.add_argument("--dry-run", action="store_true", help="plan and print, do not upload")
    p.add_argument("--no-live-speed", action="store_true",
                   help="after upload do not command the resumed leg's speed (MAV_CMD_DO_CHANGE_SPEED)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def _print_plan(res: RetimeResult, out) -> None:
    plan = res.plan
    if plan is not None:
        print(f"speed cap {plan.speed_cap_m_s:.2f} m/s (solar speed {plan.solar_speed_m_s:.2f} m/s); "
              f"Fig. 11 acceleration bound {plan.accel_limit_m_s2:.2f} m/s^2 (MPC_ACC_HOR / WPNAV_ACCEL, "
              f"not written)", file=out)
        if plan.retimed is not None:
            print(f"{'to item':>7} {'dist m':>8} {'req m/s':>8} {'new m/s':>8} {'acc m/s2':>8} {'time s':>8}  why",
                  file=out)
            for leg, tgt in zip(plan.retimed.legs, plan.leg_targets):
                req = f"{leg.requested_speed_m_s:8.2f}" if leg.requested_speed_m_s < 1e3 else "   dflt?"
                print(f"{tgt:7d} {leg.distance_m:8.1f} {req} {leg.speed_m_s:8.2f} {leg.accel_m_s2:8.2f} "
                      f"{leg.duration_s:8.1f}  {leg.limited_by}", file=out)
        for c in plan.rewritten:
            print(f"  DO_CHANGE_SPEED seq {c.seq}: {c.old_m_s:g} -> {c.new_m_s:g} m/s", file=out)
        for k in plan.inserted:
            print(f"  inserted DO_CHANGE_SPEED {plan.items[k].param2:g} m/s at item {k}", file=out)
        if plan.changed:
            print(f"  resume at item {plan.resume_index} (vehicle was at {plan.current_seq})", file=out)
    for w in res.warnings:
        print(f"warning: {w}", file=out)
    print(f"retime: {res.reason}", file=out)


async def retime_command(settings, vehicle, *, url: str | None, speed_m_s: float | None, pg_w: float | None,
                         speed_margin: float = 0.9, dry_run: bool = False, live_speed: bool = True,
                         as_json: bool = False, out=None) -> int:
    out = out if out is not None else sys.stdout
    from flightsw.adapters.mavsdk_link import LinkError, MavsdkLink
    from flightsw.control.retiming import limits_for_vehicle
    try:
        limits = limits_for_vehicle(vehicle, pg_w=pg_w, certified_speed_m_s=speed_m_s, speed_margin=speed_margin)
    except ValueError as exc:
        print(f"retime: {exc}", file=sys.stderr)
        return 2
    c = settings.connection
    link = MavsdkLink(url or c.url, autopilot=c.autopilot, system_wait_s=c.system_wait_s,
                      param_timeout_s=c.param_timeout_s, command_timeout_s=c.command_timeout_s,
                      max_concurrent_calls=c.max_concurrent_calls, executor_workers=c.executor_workers,
                      heartbeat_timeout_s=c.heartbeat_timeout_s, mission_timeout_s=c.mission_timeout_s,
                      telemetry_rate_hz=1.0)
    try:
        await link.connect()
    except LinkError as exc:
        print(f"retime: {exc}", file=sys.stderr)
        return 1
    try:
        res = await retime_vehicle_mission(link, limits, dry_run=dry_run, command_live_speed=live_speed,
                                           verify_wait_s=max(5.0, 2 * c.heartbeat_timeout_s))
    finally:
        await link.close()
    if as_json:
        print(json.dumps(res.to_dict(), allow_nan=False, default=str), file=out)
    else:
        _print_plan(res, out)
    return 0 if res.ok else 1


def run(args) -> int:
    from flightsw.adapters.config import ConfigError, load_settings
    from flightsw.vehicle import load_vehicle
    try:
        s = load_settings(args.config, check_core=False)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    for name in ("speed_m_s", "pg_w"):
        v = getattr(args, name, None)
        if v is not None and not (math.isfinite(v) and v > 0):
            print(f"retime: --{name.replace('_', '-')} must be a finite number > 0, got {v!r}", file=sys.stderr)
            return 2
    if not 0 < args.speed_margin <= 1:
        print(f"retime: --speed-margin must be in (0, 1], got {args.speed_margin!r}", file=sys.stderr)
        return 2
    try:
        vehicle = load_vehicle(args.vehicle or s.service.vehicle)
    except (OSError, ValueError, KeyError) as exc:
        print(f"retime: vehicle {args.vehicle or s.service.vehicle!r}: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(retime_command(s, vehicle, url=args.connect, speed_m_s=args.speed_m_s, pg_w=args.pg_w,
                                      speed_margin=args.speed_margin, dry_run=args.dry_run,
                                      live_speed=not args.no_live_speed, as_json=args.json))
