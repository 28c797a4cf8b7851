"""``flightsw demo``: sim_hil and the service together on loopback, passing clouds.

Starts the simulated vehicle (sim_hil's MAVLink endpoint, PX4 identity) on a
free UDP port with the ``demo-clouds`` scenario and its PV/MPPT on a python-can
virtual bus, then the service in active mode against it over MAVSDK.  The
simulator is paced faster than real time (``--speed``) so the default run
finishes within a minute; the summary shows the margin fall as the clouds
come, the service act, and the margin recover.
"""
from __future__ import annotations

import asyncio
import math
import os
import socket
import sys
import tempfile
import time

HELP = "run sim_hil and the service together on loopback on a passing-clouds scenario"


def add_arguments(p) -> None:
    p.add_argument("--speed", type=float, default=None,
                   help="sim seconds per wall second (default: fit the scenario into ~40 s)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds to run (default: the scenario's duration)")
    p.add_argument("--scenario", default="demo-clouds", help="sim_hil scenario (default demo-clouds)")
    p.add_argument("--vehicle", default=None, help="vehicle (default: the scenario's)")
    p.add_argument("--mode", choices=("monitor", "advise", "active"), default="active")
    p.add_argument("--journal", default=None, help="journal file (default: a temporary file)")
    p.add_argument("--config", default=None, help="service config overriding the demo defaults")
    p.add_argument("--no-can", action="store_true", help="PV over MAVLink only (no virtual CAN bus)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record the MAVLink the service receives as DIR/flight-<session>.tlog (audit it with "
                        "`flightsw replay TLOG --config C --against JOURNAL`; with --no-can every input is in it)")
    p.add_argument("--quiet", action="store_true", help="no live status line")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_settings(args, port: int, can_channel: str | None, journal: str):
    from flightsw.adapters.config import load_settings
    s = load_settings(args.config)
    return s.with_overrides(
        connection={"url": f"udpin://127.0.0.1:{port}", "system_wait_s": 15.0, "pv_battery_id": 1,
                    "pv_current_sign": -1.0, "heartbeat_timeout_s": 3.0, "param_timeout_s": 3.0},
        can={"channel": can_channel or ""},
        service={"mode": args.mode, "restore_on_exit": True, "status_interval_s": 2.0,
                 "status_line": not args.quiet, "min_write_interval_s": 0.5},
        journal={"path": journal, "synchronous": "NORMAL", "flush_interval_s": 0.5},
    )


def _timeline(steps, n: int = 12) -> list[str]:
    if not steps:
        return []
    k = max(1, len(steps) // n)
    acted = [i for i, x in enumerate(steps) if x[4]][:8]   # the retunes themselves
    rows = []
    for i in sorted(set(range(0, len(steps), k)) | set(acted) | {len(steps) - 1}):
        t, u, pnon, action, executed = steps[i]
        bar = "#" * int(round(min(max(u, 0.0), 1.0) * 30))
        rows.append(f"  t={t:6.1f}s  U={u:5.3f} {bar:<30} P_non={pnon:5.2f} {action}{' *' if executed else ''}")
    return rows


def run(args) -> int:
    from flightsw.adapters.config import ConfigError
    from flightsw.service import Service
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation
    try:
        sim = Simulation(args.vehicle, args.scenario, seed=args.seed)
    except Exception as exc:
        print(f"demo: cannot build the simulation: {exc}", file=sys.stderr)
        return 2
    duration = float(args.duration or sim.scenario.duration_s)
    speed = float(args.speed or max(1.0, duration / 40.0))
    port = _free_udp_port()
    can_channel = None if args.no_can else f"virtual:flightsw-demo-{os.getpid()}"
    tmp = None
    journal = args.journal
    if journal is None:
        tmp = tempfile.mkdtemp(prefix="flightsw-demo-")
        journal = os.path.join(tmp, "journal.sqlite")
    try:
        settings = demo_settings(args, port, can_channel, journal)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    feed = None
    if can_channel:
        from sim_hil.can_feed import CanFeed
        feed = CanFeed(can_channel, rate_hz=5.0)
    vehicle = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=speed, can_feed=feed)
    print(f"demo: {sim.scenario.name} ({sim.scenario.description}) with {sim.vehicle.name}, "
          f"{duration:.0f} s simulated at {speed:g}x; service in {args.mode} mode on udpin://127.0.0.1:{port}"
          f"{', PV over CAN ' + can_channel if can_channel else ''}")
    t0 = time.monotonic()
    vehicle.start()
    try:
        svc = Service(settings, sim.vehicle, out=sys.stdout, record_dir=args.record)
        # the service stops itself when the scenario's time is up
        wall = duration / speed * 1.5 + 20.0   # a backstop; normally the vehicle clock ends it
        summary = asyncio.run(svc.run(duration_s=wall, until_t_s=duration))
    finally:
        vehicle.close()
        if feed is not None:
            feed.close()
    elapsed = time.monotonic() - t0
    if summary.steps == 0:
        print(f"demo: the service produced no steps ({summary.error or 'no telemetry'})", file=sys.stderr)
        return 1
    steps = summary.steps_log
    u = [x[1] for x in steps]
    i_max = max(range(len(u)), key=lambda i: u[i])
    lat = summary.latency_ms
    print()
    print("margin timeline (U = OUQ upper bound on P[P_non > 1]; * = retune executed):")
    for row in _timeline(steps):
        print(row)
    print(f"summary: {summary.steps} steps over {steps[-1][0] - steps[0][0]:.0f} s simulated in {elapsed:.1f} s wall")
    print(f"  margin: U start {u[0]:.3f}, worst {u[i_max]:.3f} at t={steps[i_max][0]:.0f} s, end {u[-1]:.3f} "
          f"(epsilon {svc.pipeline.config.monitor.epsilon if svc.pipeline else float('nan'):g})")
    print(f"  actions: {summary.decisions_acting} acting decisions, {summary.transactions_ok}/{summary.transactions} "
          f"retune transactions verified, {summary.rollbacks} rollbacks")
    for w in summary.writes:
        print("    wrote " + " ".join(f"{k}={v:g}" for k, v in w.items()))
    if summary.restored is not None:
        print(f"  originals restored at exit: {'yes' if summary.restored else 'NO'}")
    if lat:
        print(f"  latency telemetry->decision: p50 {lat.quantile(0.5):.2f} ms, p99 {lat.quantile(0.99):.2f} ms")
    print(f"  journal: {journal}  (flightsw journal {journal})")
    return summary.exit_code
