"""One HIL flight against a firmware binary: the bridge, the firmware's SITL, the ground station and
the flight plan (:func:`sim_hil.hil.ground.fly_plan`), wired together and torn down.

Used by tests/test_hil_firmware.py, ``flightsw hil`` and bench/hil_speed.py.  Nothing here builds or
ships firmware: the binary is the user's (or named by FLIGHTSW_ARDUPILOT_SITL / FLIGHTSW_PX4_SITL).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from sim_hil.hil import sitl
from sim_hil.hil.ardupilot_json import ArduPilotJsonBackend, ArduPilotJsonServer
from sim_hil.hil.ground import FlightReport, Ground, TruthWatch, fly_plan
from sim_hil.hil.profile import load_profile
from sim_hil.hil.px4_simulator import Px4SimulatorBackend, Px4SimulatorServer
from sim_hil.hil.world import HilWorld

PX4_DT_S = 0.004  # 250 Hz, the plant step PX4 SITL's Gazebo models use


@dataclass
class Bridge:
    """A bridge serving in its own thread."""

    firmware: str
    world: HilWorld
    backend: object
    server: object
    thread: threading.Thread
    stop_event: threading.Event
    watch: TruthWatch | None = None
    hooks: list[Callable] = field(default_factory=list)

    @property
    def address(self):
        return self.server.address

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(5.0)
        self.server.close()


def start_bridge(firmware: str, vehicle: str, scenario: str | None = None, *, address: str | None = None,
                 seed: int | None = None, noisy: bool = True, allow_remote: bool = False,
                 on_step: Callable | None = None, boot_speed: float = 1.0) -> Bridge:
    """The bridge of ``firmware`` ("ardupilot" | "px4") on ``address`` (default: a free loopback port)."""
    profile = load_profile(vehicle)
    hooks: list[Callable] = [on_step] if on_step else []

    def step_hook(world):
        for h in hooks:
            h(world)

    if firmware == "ardupilot":
        world = HilWorld(profile, scenario, seed=seed)
        rate = profile.firmware_params("ardupilot").get("SIM_RATE_HZ", 400.0)
        backend = ArduPilotJsonBackend(world, noisy=noisy, on_step=step_hook, rate_hz=rate)
        server = ArduPilotJsonServer(backend, address or f"127.0.0.1:{sitl.free_udp_port()}",
                                     allow_remote=allow_remote)
    elif firmware == "px4":
        world = HilWorld(profile, scenario, seed=seed, dt_s=PX4_DT_S)
        backend = Px4SimulatorBackend(world, noisy=noisy, on_step=step_hook)
        server = Px4SimulatorServer(backend, address or f"tcp:127.0.0.1:{sitl.free_tcp_port()}",
                                    allow_remote=allow_remote, boot_speed=boot_speed)
    else:
        raise ValueError(f"firmware must be ardupilot or px4, got {firmware!r}")
    stop = threading.Event()
    th = threading.Thread(target=server.serve, kwargs={"stop_event": stop}, daemon=True, name=f"hil-{firmware}")
    th.start()
    return Bridge(firmware, world, backend, server, th, stop, hooks=hooks)


def start_firmware(firmware: str, binary: Path, bridge: Bridge, workdir: Path, *, gcs_port: int | None = None,
                   service_port: int | None = None, speedup: float = 100.0) -> sitl.Sitl:
    profile = bridge.world.profile
    if firmware == "ardupilot":
        rate = int(profile.firmware_params("ardupilot").get("SIM_RATE_HZ", 400))
        return sitl.start_ardupilot(binary, workdir, bridge.address[1], profile.param_path("ardupilot"),
                                    service_port=service_port, gcs_port=gcs_port, speedup=speedup, rate_hz=rate)
    return sitl.start_px4(binary, workdir, bridge.address[1], params=profile.firmware_params("px4"))


def fly(firmware: str, binary: Path, vehicle: str, workdir: Path, *, scenario: str | None = None,
        seed: int = 0, speedup: float = 100.0, wall_scale: float = 0.5, log: Callable[[str], None] = print,
        hold_s: float = 30.0, leg_m: float = 200.0) -> tuple[FlightReport, dict]:
    """Take off, hold, a leg, land with the firmware at ``binary`` flying ``vehicle``'s plant.

    Returns the report (truth-measured) and the run's figures (sim s, wall s, bridge stats).
    """
    watch = TruthWatch()
    bridge = start_bridge(firmware, vehicle, scenario, seed=seed, on_step=watch,
                          address=f"tcp:127.0.0.1:{sitl.PX4_SIM_PORT}" if firmware == "px4" else None)
    gcs_port = sitl.free_udp_port() if firmware == "ardupilot" else 14550
    gcs = Ground(gcs_port)
    fw = None
    wall0 = time.monotonic()
    try:
        fw = start_firmware(firmware, binary, bridge, workdir, gcs_port=gcs_port, speedup=speedup)
        log(f"{firmware} SITL pid {fw.proc.pid}, bridge on {bridge.address}, ground on {gcs_port}")
        rep = fly_plan(firmware, gcs, watch, vehicle, hold_s=hold_s, leg_m=leg_m, wall_scale=wall_scale)
        if fw.proc.poll() is not None:
            rep.notes.append(f"firmware exited with {fw.proc.returncode}: {fw.log_tail(800)}")
    finally:
        wall = time.monotonic() - wall0
        if fw is not None:
            fw.stop()
        gcs.close()
        bridge.stop()
    st = bridge.backend.stats
    figures = {"sim_s": bridge.world.t_s, "wall_s": wall,
               "realtime_factor": bridge.world.t_s / wall if wall > 0 else None,
               "stats": dict(vars(st)), "statustext": gcs.statustext[-20:]}
    return rep, figures
