"""``python -m sim_hil``: run the simulated vehicle as a PX4-like MAVLink endpoint.

    python -m sim_hil --udp udpout:127.0.0.1:14540 [--scenario clear-sky] [--vehicle section7-sphere]
                      [--speed 1] [--duration 600] [--lockstep] [--truth-log truth.csv]
                      [--tlog flight.tlog] [--can virtual:0] [--seed 0] [--model 6dof]
    python -m sim_hil --ardupilot-json 127.0.0.1:9002   # ArduPilot SITL --model JSON flies the plant
    python -m sim_hil --px4-hil tcp:127.0.0.1:4560       # PX4 SITL (or serial:/dev/ttyACM0:921600, HITL)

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
    p.add_argument("--udp", default=None, metavar="ADDR",
                   help="MAVLink address, pymavlink style: udpout:HOST:PORT (MAVSDK listens on "
                        "udpin://HOST:PORT), udpin:HOST:PORT, tcpin:HOST:PORT, tcp:HOST:PORT")
    p.add_argument("--ardupilot-json", default=None, metavar="HOST:PORT",
                   help="hardware in the loop: be ArduPilot SITL's --model JSON physics backend on this UDP "
                        "address (e.g. 127.0.0.1:9002); ArduPilot flies the plant")
    p.add_argument("--px4-hil", default=None, metavar="ADDR",
                   help="hardware in the loop: serve PX4's simulator MAVLink API on tcp:HOST:PORT (PX4 SITL "
                        "connects, e.g. tcp:127.0.0.1:4560) or serial:DEVICE:BAUD (PX4 HITL on a board)")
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
    from sim_hil.mavlink import MavlinkVehicle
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


def run_hil(args) -> int:
    """The plant behind a HIL bridge (:mod:`sim_hil.hil`) until interrupted or --duration."""
    from sim_hil.hil.flight import start_bridge

    firmware = "ardupilot" if args.ardupilot_json else "px4"
    closers = []
    hook = None
    try:
        if args.truth_log:
            from sim_hil.truth_log import TruthLogWriter
            writer = TruthLogWriter(args.truth_log)
            closers.append(writer.close)
            hook = lambda world: writer(world.sim)
        if args.can:
            from sim_hil.can_feed import CanFeed
            feed = CanFeed(args.can)
            closers.append(feed.close)
            nxt = [0.0]
            log_hook = hook

            def hook(world):
                if log_hook is not None:
                    log_hook(world)
                if world.t_s + 1e-9 >= nxt[0]:
                    nxt[0] = world.t_s + feed.period_s
                    feed.send(world.power_reading())   # the period mean, as a power module reports it
        bridge = start_bridge(firmware, args.vehicle, args.scenario, seed=args.seed, on_step=hook,
                              address=args.ardupilot_json or args.px4_hil, allow_remote=args.allow_remote)
    except (ValueError, OSError, KeyError) as exc:
        for c in reversed(closers):
            c()
        print(f"sim_hil: {exc}", file=sys.stderr)
        return 2
    stop = bridge.stop_event
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"sim_hil: {firmware} HIL bridge on {bridge.address} (scenario {args.scenario}, vehicle {args.vehicle}); "
          f"waiting for the firmware", file=sys.stderr, flush=True)
    wall0 = time.monotonic()
    try:
        while bridge.thread.is_alive() and not stop.is_set():
            if args.duration is not None and bridge.world.t_s >= args.duration:
                break
            bridge.thread.join(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        bridge.stop()
        for c in reversed(closers):
            try:
                c()
            except Exception as exc:
                print(f"sim_hil: close: {exc}", file=sys.stderr)
    wall = time.monotonic() - wall0
    summary = {"firmware": firmware, "sim_s": bridge.world.t_s, "wall_s": wall,
               "realtime_factor": bridge.world.t_s / wall if wall > 0 else None,
               "plant_resets": bridge.world.resets, "stats": dict(vars(bridge.backend.stats))}
    if args.json:
        print(json.dumps(summary, sort_keys=True, default=str))
    else:
        print(f"sim_hil: {summary['sim_s']:.1f} sim s in {wall:.1f} wall s; {summary['stats']}", file=sys.stderr)
    return 0


def run(args) -> int:
    given = [a for a in ("udp", "ardupilot_json", "px4_hil") if getattr(args, a, None)]
    if len(given) != 1:
        print("sim_hil: give exactly one of --udp, --ardupilot-json, --px4-hil", file=sys.stderr)
        return 2
    if given[0] != "udp":
        logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
        return run_hil(args)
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
