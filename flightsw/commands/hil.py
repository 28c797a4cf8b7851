"""``flightsw hil``: sim_hil's plant flown by real PX4 / ArduPilot firmware, with the service beside it.

    flightsw hil --firmware ardupilot --scenario demo-clouds [--vehicle section7-sphere]
    flightsw hil --firmware px4 --external --url udpin://127.0.0.1:14540

The bridge (ArduPilot ``--model JSON`` backend, or PX4's simulator MAVLink API) serves the plant; the
plant's PV/MPPT and battery go out on a virtual DroneCAN bus as a real power module and MPPT would;
the service (``flightsw run`` in active mode) runs on the firmware's MAVLink link (for PX4 SITL through
:mod:`sim_hil.hil.relay`, which drops the ESC telemetry PX4 SITL makes up from its outputs, also for a
PX4 the user started with ``--external`` when ``--url`` is a UDP port the service listens on; ArduPilot's
is off in the vehicles' parameter files, SIM_ESC_TELEM 0).  The CAN feed sends the plant's battery and
MPPT currents as the period's means (:meth:`sim_hil.hil.world.HilWorld.power_reading`), as a power
module reports them.  The firmware is
either started here from the binary named by ``--binary`` or FLIGHTSW_ARDUPILOT_SITL /
FLIGHTSW_PX4_SITL (then a small ground station flies take-off, legs and landing), or, with
``--external``, one the user started against the bridge's address (the user flies it).
Exit status: the service's (0 only when the originals are restored); 2 when no firmware is there.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

HELP = "fly sim_hil's plant with real PX4/ArduPilot firmware (SITL or HITL) and run the service beside it"

DEFAULT_BRIDGE = {"ardupilot": "127.0.0.1:9002", "px4": "tcp:127.0.0.1:4560"}
DEFAULT_URL = {"ardupilot": "udpin://127.0.0.1:14550", "px4": "udpin://127.0.0.1:14540"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--firmware", choices=("px4", "ardupilot"), required=True)
    p.add_argument("--scenario", default="demo-clouds", help="sim_hil scenario (default demo-clouds)")
    p.add_argument("--vehicle", default="section7-sphere", help="vehicle with a HIL profile (default section7-sphere)")
    p.add_argument("--binary", default=None, help="firmware SITL binary (default: $FLIGHTSW_ARDUPILOT_SITL / "
                                                  "$FLIGHTSW_PX4_SITL)")
    p.add_argument("--external", action="store_true",
                   help="the firmware is started by the user against --bridge; the service connects to --url")
    p.add_argument("--bridge", default=None, metavar="ADDR",
                   help="bridge address for --external (default 127.0.0.1:9002 / tcp:127.0.0.1:4560)")
    p.add_argument("--url", default=None, help="the firmware's MAVLink for the service with --external "
                                               "(default udpin://127.0.0.1:14550 / udpin://127.0.0.1:14540)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's duration)")
    p.add_argument("--speedup", type=float, default=100.0, help="ArduPilot SITL --speedup (lockstep: an upper bound)")
    p.add_argument("--mode", choices=("monitor", "advise", "active"), default="active")
    p.add_argument("--config", default=None, help="service config overriding the HIL defaults")
    p.add_argument("--journal", default=None, help="journal file (default: a temporary file)")
    p.add_argument("--wait", type=float, default=60.0, metavar="S", help="wall seconds to wait for the firmware")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--quiet", action="store_true", help="no live status line")


def missing_firmware(firmware: str, binary: str | None) -> str | None:
    """Why no firmware can be started here (None: the binary is there)."""
    from sim_hil.hil.sitl import ENV
    env = ENV[firmware]
    path = binary or os.environ.get(env, "")
    if not path:
        what = {"ardupilot": "ArduCopter SITL (build/sitl/bin/arducopter)",
                "px4": "PX4 SITL (build/px4_sitl_default/bin/px4)"}[firmware]
        return (f"no {firmware} firmware: set {env} to the {what} binary or pass --binary, or start the firmware "
                f"yourself against the bridge and add --external (see `flightsw hil --help`)")
    p = Path(path)
    if not p.is_file() or not os.access(p, os.X_OK):
        return f"{firmware} firmware {path!r} (from {'--binary' if binary else env}) is not an executable file"
    return None


def _fly_loop(firmware: str, gcs, watch, vehicle: str, stop: threading.Event, out: list) -> None:
    from sim_hil.hil.ground import fly_plan
    try:
        out.append(fly_plan(firmware, gcs, watch, vehicle, hold_s=20.0, leg_m=400.0, wall_scale=0.5))
    except Exception as exc:  # the flight is the demo's backdrop: report, do not kill the service
        out.append(exc)


def px4_relay(url: str):
    """(relay or None, the service's URL, why not relayed or ""): for a PX4 SITL the user started, the
    relay binds the UDP port of ``url`` (where the firmware's onboard link arrives) and forwards it,
    without the ESC telemetry SITL makes up (sim_hil.hil.relay), to the service on a free loopback
    port.  Only a UDP port the service listens on can be relayed; HITL over serial has no
    SimulatorMavlink, so no made-up ESC telemetry, to drop."""
    from sim_hil.hil import sitl
    from sim_hil.hil.relay import Relay, relay_url
    where = relay_url(url)
    if where is None:
        return None, url, (f"the service's link {url} is not a UDP port it listens on: not relayed (PX4 SITL's "
                           f"made-up ESC_STATUS reaches the service; use udpin://HOST:PORT to have it removed)")
    service_port = sitl.free_udp_port()
    try:
        relay = Relay(where[1], service_port, host=where[0])
    except OSError as exc:
        return None, url, f"relay on {where[0]}:{where[1]}: {exc}: not relayed"
    return relay, f"udpin://127.0.0.1:{service_port}", ""


def run(args) -> int:
    fw = args.firmware
    if not args.external:
        why = missing_firmware(fw, args.binary)
        if why:
            print(f"hil: {why}", file=sys.stderr)
            return 2
    from flightsw.adapters.config import ConfigError
    from flightsw.commands.demo import demo_settings
    from flightsw.service import Service
    from sim_hil.hil import sitl
    from sim_hil.hil.flight import start_bridge, start_firmware
    from sim_hil.hil.ground import Ground, TruthWatch
    from sim_hil.hil.relay import Relay

    try:
        from sim_hil.can_feed import CanFeed
        from sim_hil.hil.profile import load_profile
        from sim_hil.scenario import load_scenario
        profile = load_profile(args.vehicle)
        scenario = load_scenario(args.scenario)
    except (ValueError, OSError) as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    duration = float(args.duration or scenario.duration_s)
    can_channel = f"virtual:flightsw-hil-{os.getpid()}"
    feed = CanFeed(can_channel, rate_hz=5.0)
    next_can = [0.0]

    def publish(world):
        if world.t_s + 1e-9 >= next_can[0]:
            next_can[0] = world.t_s + feed.period_s
            feed.send(world.power_reading())  # the period's mean current, as a power module reports

    watch = TruthWatch()
    tmp = tempfile.mkdtemp(prefix="flightsw-hil-")
    journal = args.journal or os.path.join(tmp, "journal.sqlite")
    # PX4 SITL always connects to 4560 (+ instance); ArduPilot is told the port: any free one
    address = (args.bridge or DEFAULT_BRIDGE[fw]) if args.external or fw == "px4" else None
    try:
        bridge = start_bridge(fw, args.vehicle, scenario, address=address, seed=args.seed, on_step=publish)
    except (ValueError, OSError) as exc:
        feed.close()
        print(f"hil: bridge: {exc}", file=sys.stderr)
        return 2
    bridge.hooks.append(watch)
    proc = gcs = relay = None
    flight: list = []
    stop = threading.Event()
    try:
        if args.external:
            url = args.url or DEFAULT_URL[fw]
            from sim_hil.hil.relay import relay_url
            if relay_url(url) is None:
                # the service is started here on udpin://127.0.0.1:PORT (demo_settings): another link
                # kind would have been taken for its port number only
                print(f"hil: --url {url}: with --external the service listens on a UDP port "
                      f"(udpin://HOST:PORT, where the firmware sends its MAVLink)", file=sys.stderr)
                return 2
            if fw == "px4":
                # the user's PX4 SITL makes up ESC telemetry as ours does: the relay takes the port it
                # sends to and passes its link on to the service on a free one (sim_hil.hil.relay)
                relay, url, why = px4_relay(url)
                if why:
                    print(f"hil: {why}", file=sys.stderr)
        else:
            gcs_port = sitl.free_udp_port() if fw == "ardupilot" else 14550
            service_port = sitl.free_udp_port()
            binary = Path(args.binary or os.environ[sitl.ENV[fw]])
            gcs = Ground(gcs_port)
            proc = start_firmware(fw, binary, bridge, Path(tmp) / fw, gcs_port=gcs_port, service_port=service_port,
                                  speedup=args.speedup)
            url = f"udpin://127.0.0.1:{service_port}"
            if fw == "px4":
                # PX4 sends its onboard link to 14540; the relay passes it on to the service without the
                # ESC telemetry PX4 SITL makes up from its outputs (sim_hil.hil.relay)
                relay = Relay(int(proc.mavlink_url.rsplit(":", 1)[1]), service_port)
        port = int(url.rsplit(":", 1)[1])
        print(f"hil: {fw} firmware {'(yours)' if args.external else f'pid {proc.proc.pid}'} flying "
              f"{profile.vehicle.name} ({profile.notes}) through the bridge on {bridge.address}; scenario "
              f"{scenario.name}, {duration:.0f} s; PV/battery on DroneCAN {can_channel}; service on {url}"
              + (f" (the firmware's link relayed from port {relay.sock.getsockname()[1]})" if relay else ""))
        deadline = time.monotonic() + args.wait
        while bridge.world.steps == 0 and time.monotonic() < deadline:
            time.sleep(0.2)
        if bridge.world.steps == 0:
            print(f"hil: no actuator packets from the firmware on {bridge.address} within {args.wait:g} s "
                  f"({'is it running against this address?' if args.external else proc.log_tail(400)})",
                  file=sys.stderr)
            return 2
        if gcs is not None:
            threading.Thread(target=_fly_loop, args=(fw, gcs, watch, args.vehicle, stop, flight), daemon=True,
                             name="hil-flight").start()
        try:
            # the firmware's SITL battery is off (parameter files): the plant's battery is on CAN only
            settings = demo_settings(args, port, can_channel, journal).with_overrides(
                can={"use_battery_info": True})
        except ConfigError as exc:
            print(f"config error: {exc}", file=sys.stderr)
            return 2
        svc = Service(settings, profile.vehicle, out=sys.stdout)
        summary = asyncio.run(svc.run(duration_s=duration / 2.0 + 120.0, until_t_s=duration))
    finally:
        stop.set()
        if proc is not None:
            proc.stop()
        if gcs is not None:
            gcs.close()
        if relay is not None:
            relay.close()
        bridge.stop()
        feed.close()
    _report(summary, bridge, flight, journal, watch, relay)
    return summary.exit_code


def _report(summary, bridge, flight: list, journal: str, watch, relay=None) -> None:
    from flightsw.commands.demo import _timeline
    steps = summary.steps_log
    print()
    if steps:
        print("margin timeline (U = OUQ upper bound on P[P_non > 1]; * = retune executed):")
        for row in _timeline(steps):
            print(row)
        u = [x[1] for x in steps]
        i = max(range(len(u)), key=lambda k: u[k])
        print(f"  margin: U start {u[0]:.3f}, worst {u[i]:.3f} at t={steps[i][0]:.0f} s, end {u[-1]:.3f}")
    story = [("acting decisions", summary.decisions_acting),
             ("retune transactions (verified/all)", f"{summary.transactions_ok}/{summary.transactions}"),
             ("rollbacks", summary.rollbacks),
             ("writes", "; ".join(" ".join(f"{k}={v:g}" for k, v in w.items()) for w in summary.writes) or "none"),
             ("originals restored at exit", {True: "yes", False: "NO", None: "-"}[summary.restored])]
    for what, value in story:
        print(f"  {what}: {value}")
    st = bridge.backend.stats
    print(f"  bridge: {bridge.world.t_s:.1f} s simulated, {bridge.world.steps} plant steps, stats {vars(st)}")
    if relay is not None:
        print(f"  relay: {relay.stats.to_service} datagrams to the service, SITL-made frames dropped "
              f"(message id: count) {relay.stats.dropped}")
    for f in flight:
        print(f"  flight: {f.summary() if hasattr(f, 'summary') else f}")
    if not flight:
        t, pos, vel, on_ground = watch.snapshot()
        print(f"  flight (plant truth at the end, t={t:.0f} s): {pos[0]:.1f} m north, {pos[1]:.1f} m east, "
              f"{-pos[2]:.1f} m up, {'on the ground' if on_ground else 'airborne'}; max tilt {watch.max_tilt_deg:.1f} deg")
    print(f"  journal: {journal}  (flightsw journal {journal})")
