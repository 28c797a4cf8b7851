"""``python -m sim_hil``: run the simulated vehicle as a PX4-like MAVLink endpoint.

    python -m sim_hil --udp udpout:127.0.0.1:14540 [--scenario clear-sky] [--vehicle section7-sphere]
                      [--speed 1] [--duration 600] [--lockstep] [--truth-log truth.csv]
                      [--tlog flight.tlog] [--can virtual:0] [--seed 0] [--model 6dof]

A MAVSDK client then connects with ``udpin://127.0.0.1:14540``.  ``--udp``
takes any pymavlink-style address this endpoint supports: udpout:, udpin:
(or udp:), tcpin: (MAVSDK ``tcpout://``) and tcp: (client).
``flightsw sim`` is the same command (it calls :func:`add_arguments` / :func:`run`).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time

DEFAULT_SCENARIO = "clear-sky"
DEFAULT_VEHICLE = "section7-sphere"


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a positive number")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=DEFAULT_SCENARIO,
                   help=f"scenario name or TOML file (default {DEFAULT_SCENARIO})")
    p.add_argument("--vehicle", default=DEFAULT_VEHICLE,
                   help=f"vehicle name or TOML file (default {DEFAULT_VEHICLE})")
    p.add_argument("--udp", required=True, metavar="ADDR",
                   help="MAVLink address, pymavlink style: udpout:HOST:PORT (MAVSDK listens on "
                        "udpin://HOST:PORT), udpin:HOST:PORT, tcpin:HOST:PORT, tcp:HOST:PORT")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback host in --udp (default: loopback only)")
    p.add_argument("--speed", type=_positive, default=1.0,
                   help="sim seconds per wall second when paced (default 1)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S",
                   help="stop after S seconds of simulated time (default: run until interrupted)")
    p.add_argument("--lockstep", action="store_true", help="step as fast as possible (no pacing)")
    p.add_argument("--truth-log", default=None, metavar="FILE", help="write the truth log (CSV) here")
    p.add_argument("--tlog", default=None, metavar="FILE", help="write every MAVLink message here (.tlog)")
    p.add_argument("--can", default=None, metavar="CHANNEL",
                   help="also send PV/battery DroneCAN frames, e.g. virtual:0 or socketcan:can0")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    p.add_argument("--model", choices=("6dof", "3dof"), default="6dof", help="plant model (default 6dof)")
    p.add_argument("--json", action="store_true", help="print the final statistics as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")


def build(args):
    """Construct (vehicle endpoint, closers) from parsed arguments; errors name the bad option."""
    from flightsw.vehicle import load_vehicle
    from sim_hil.mavlink_vehicle import MavlinkVehicle
    from sim_hil.scenario import load_scenario
    from sim_hil.simulation import Simulation

    vehicle = load_vehicle(args.vehicle)
    scenario = load_scenario(args.scenario)
    sim = Simulation(vehicle, scenario, seed=args.seed, model=args.model)
    closers = []
    can_feed = None
    if args.can:
        from sim_hil.can_feed import CanFeed

        can_feed = CanFeed(args.can)
        closers.append(can_feed.close)
    if args.truth_log:
        from sim_hil.truth_log import TruthLogWriter

        writer = TruthLogWriter(args.truth_log)
        closers.append(writer.close)
        sim.add_listener(writer)  # one truth row per sim step
    mv = MavlinkVehicle(sim, args.udp, speed=args.speed, lockstep=args.lockstep, tlog_path=args.tlog,
                        can_feed=can_feed, allow_remote=args.allow_remote)
    return mv, closers


def run(args) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        mv, closers = build(args)
    except (ValueError, OSError, KeyError) as exc:
        print(f"sim_hil: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    wall0 = time.monotonic()
    t0 = mv.t_s
    print(f"sim_hil: vehicle on {args.udp} (scenario {args.scenario}, vehicle {args.vehicle}, "
          f"{'lockstep' if args.lockstep else f'speed {args.speed:g}x'})", file=sys.stderr, flush=True)
    try:
        mv.run(duration_s=args.duration, stop_event=stop)
    except KeyboardInterrupt:
        pass
    finally:
        mv.close()
        for c in reversed(closers):
            try:
                c()
            except Exception as exc:  # closing a log or bus must not hide the run's result
                print(f"sim_hil: close: {exc}", file=sys.stderr)
    wall = time.monotonic() - wall0
    summary = {"sim_s": mv.t_s - t0, "wall_s": wall, "realtime_factor": (mv.t_s - t0) / wall if wall > 0 else None,
               "stats": dict(mv.stats), "rx_by_type": dict(mv.rx_by_type)}
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(f"sim_hil: {summary['sim_s']:.1f} sim s in {wall:.1f} wall s; sent {mv.stats['tx_messages']}, "
              f"received {mv.stats['rx_messages']}, bad {mv.stats['rx_bad_data']}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_hil", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
