"""Real-time factor of the HIL bridges (issue 15), with the bare plant step rate of the same run.

Figures (section7-sphere HIL profile, clear-sky scenario, noisy sensors, hover outputs):

- ``plant_<fw>_realtime_factor``: baseline, ``HilWorld.step()`` alone at the bridge's plant step
  (ArduPilot: the profile's SIM_RATE_HZ, 200 Hz for the sphere; PX4 250 Hz), sim seconds per wall second;
- ``ardupilot_bridge_realtime_factor``: the ArduPilot JSON bridge on a loopback UDP socket (its
  server thread) answering a scripted peer that sends the next servo packet as soon as the JSON
  state of the previous one arrives;
- ``px4_bridge_realtime_factor``: the PX4 simulator bridge on loopback TCP answering a scripted
  PX4-like peer (pymavlink) that sends HIL_ACTUATOR_CONTROLS in lockstep for each HIL_SENSOR;
- ``<fw>_bridge_overhead_frac``: 1 - bridge / plant;
- ``<fw>_firmware_realtime_factor`` (only when FLIGHTSW_ARDUPILOT_SITL / FLIGHTSW_PX4_SITL name the
  binary): the bridge in lockstep with the firmware's SITL, disarmed on the ground, over
  ``--firmware-seconds`` of wall time after it started stepping;
- ``<fw>_flight_realtime_factor`` (the same binaries, unless ``--no-flight``): in lockstep with the
  firmware IN FLIGHT: the ground station arms it, takes off to 10 m, holds and flies a leg
  (:func:`sim_hil.hil.ground.fly_plan`) and lands it; the factor is simulated over wall time from the
  plant's first airborne step to its last one (touch-down), every plant step watched.

Run the firmware ones only inside a private network namespace (``unshare -n``: SITL binds ports on
all interfaces), one firmware at a time (the figures run one after the other).

The bridge figures are the best of ``--repeat`` runs (other processes only ever slow a run down).

``python bench/hil_speed.py [--json] [--sim-seconds 5] [--repeat 3] [--firmware-seconds 20] [--no-flight]``
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sim_hil.hil import sitl  # noqa: E402
from sim_hil.hil.ardupilot_json import encode_servo_packet  # noqa: E402
from sim_hil.hil.flight import PX4_DT_S, start_bridge, start_firmware  # noqa: E402
from sim_hil.hil.ground import Ground, TruthWatch, fly_plan  # noqa: E402
from sim_hil.hil.profile import load_profile  # noqa: E402
from sim_hil.hil.px4_simulator import LOCKSTEP_FLAG  # noqa: E402
from sim_hil.hil.world import HilWorld  # noqa: E402

VEHICLE, SCENARIO = "section7-sphere", "clear-sky"
HOVER = 0.27    # the sphere's HIL profile (buoyancy 0.9, duty ESCs): the duty that carries its net weight
AP_RATE_HZ = load_profile(VEHICLE).firmware_params("ardupilot").get("SIM_RATE_HZ", 400.0)


def plant_rtf(dt_s: float, sim_s: float) -> float:
    w = HilWorld(load_profile(VEHICLE), SCENARIO, seed=0, dt_s=dt_s)
    n = int(round(sim_s / dt_s))
    out = [HOVER] * 4
    t0 = time.perf_counter()
    for _ in range(n):
        w.step(out, "px4")
        w.imu(True)
    return w.t_s / (time.perf_counter() - t0)


def ardupilot_bridge_rtf(sim_s: float) -> float:
    b = start_bridge("ardupilot", VEHICLE, SCENARIO, seed=0)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.settimeout(2.0)
    addr = b.address
    pwm = [int(1000 + 1000 * HOVER)] * 4
    try:
        n = int(round(sim_s * AP_RATE_HZ))
        t0 = time.perf_counter()
        for k in range(n):
            peer.sendto(encode_servo_packet(1200, k, pwm), addr)
            peer.recvfrom(4096)
        wall = time.perf_counter() - t0
        return b.world.t_s / wall
    finally:
        peer.close()
        b.stop()


def px4_bridge_rtf(sim_s: float) -> float:
    b = start_bridge("px4", VEHICLE, SCENARIO, seed=0, boot_speed=1000.0)
    s = socket.create_connection(b.address[:2], timeout=2.0)
    out = bytearray()

    class W:
        def write(self, data):
            out.extend(data)

    tx = mavlink.MAVLink(W(), srcSystem=1, srcComponent=1)
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    controls = [HOVER] * 4 + [0.0] * 12
    try:
        last = None
        while last is None:  # booting: the bridge steps on its own until the first actuator message
            for m in rx.parse_buffer(s.recv(65536)) or []:
                if m.get_type() == "HIL_SENSOR":
                    last = m.time_usec
        t_start, steps0 = b.world.t_s, b.backend.stats.free_steps
        n = int(round(sim_s / PX4_DT_S))
        t0 = time.perf_counter()
        for _ in range(n):
            out.clear()
            tx.hil_actuator_controls_send(last, controls, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, LOCKSTEP_FLAG)
            s.sendall(out)
            got = None
            while got is None:
                for m in rx.parse_buffer(s.recv(65536)) or []:
                    if m.get_type() == "HIL_SENSOR" and m.time_usec > last:
                        got = m.time_usec
            last = got
        wall = time.perf_counter() - t0
        del steps0
        return (b.world.t_s - t_start) / wall
    finally:
        s.close()
        b.stop()


def firmware_rtf(firmware: str, seconds: float) -> dict | None:
    binary = sitl.binary_from_env(firmware)
    if binary is None:
        return None
    b = start_bridge(firmware, VEHICLE, SCENARIO, seed=0,
                     address=f"tcp:127.0.0.1:{sitl.PX4_SIM_PORT}" if firmware == "px4" else None)
    tmp = Path(tempfile.mkdtemp(prefix=f"hil-speed-{firmware}-"))
    fw = start_firmware(firmware, binary, b, tmp, speedup=1000.0)
    try:
        deadline = time.monotonic() + 60.0
        while b.world.steps == 0 and time.monotonic() < deadline:
            time.sleep(0.1)
        if b.world.steps == 0:
            return {"error": "firmware never stepped the bridge: " + fw.log_tail(300)}
        time.sleep(2.0)  # past the start-up
        t0, s0 = time.monotonic(), b.world.t_s
        time.sleep(seconds)
        wall, sim = time.monotonic() - t0, b.world.t_s - s0
        return {"realtime_factor": sim / wall, "sim_s": sim, "wall_s": wall, "binary": str(binary)}
    finally:
        fw.stop()
        b.stop()


class AirborneClock:
    """Bridge step hook: wall and simulated time of the first and the latest airborne step."""

    def __init__(self) -> None:
        self.first: tuple[float, float] | None = None
        self.last: tuple[float, float] | None = None
        self.frozen = False

    def __call__(self, world) -> None:
        if self.frozen or world.sim.plant.on_ground:
            return
        now = (time.perf_counter(), world.t_s)
        if self.first is None:
            self.first = now
        self.last = now

    def figures(self) -> dict:
        if self.first is None or self.last is None or self.last[0] <= self.first[0]:
            return {"error": "never airborne"}
        wall, sim = self.last[0] - self.first[0], self.last[1] - self.first[1]
        return {"realtime_factor": sim / wall, "sim_s": sim, "wall_s": wall}


def flight_rtf(firmware: str, hold_s: float = 30.0, leg_m: float = 100.0) -> dict | None:
    """Real-time factor in lockstep with the firmware while it flies (take-off, hold, leg)."""
    binary = sitl.binary_from_env(firmware)
    if binary is None:
        return None
    watch, clock = TruthWatch(), AirborneClock()
    b = start_bridge(firmware, VEHICLE, SCENARIO, seed=0, on_step=watch,
                     address=f"tcp:127.0.0.1:{sitl.PX4_SIM_PORT}" if firmware == "px4" else None)
    b.hooks.append(clock)
    gcs_port = sitl.free_udp_port() if firmware == "ardupilot" else 14550
    gcs = Ground(gcs_port)
    tmp = Path(tempfile.mkdtemp(prefix=f"hil-flight-{firmware}-"))
    fw = start_firmware(firmware, binary, b, tmp, gcs_port=gcs_port, speedup=1000.0)
    try:
        rep = fly_plan(firmware, gcs, watch, VEHICLE, hold_s=hold_s, leg_m=leg_m, wall_scale=0.5,
                       during=None)
        out = clock.figures()
        out.update(flight=rep.summary(), bridge_stats=dict(vars(b.backend.stats)))
        return out
    finally:
        clock.frozen = True
        fw.stop()
        gcs.close()
        b.stop()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--sim-seconds", type=float, default=5.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--firmware-seconds", type=float, default=20.0)
    p.add_argument("--no-flight", action="store_true", help="skip the in-flight firmware figure")
    a = p.parse_args(argv)
    res = {"plant_ardupilot_realtime_factor": 0.0, "plant_px4_realtime_factor": 0.0,
           "ardupilot_bridge_realtime_factor": 0.0, "px4_bridge_realtime_factor": 0.0}
    for _ in range(max(1, a.repeat)):  # interleaved, best of each
        res["plant_ardupilot_realtime_factor"] = max(res["plant_ardupilot_realtime_factor"],
                                                     plant_rtf(1 / AP_RATE_HZ, a.sim_seconds))
        res["ardupilot_bridge_realtime_factor"] = max(res["ardupilot_bridge_realtime_factor"],
                                                      ardupilot_bridge_rtf(a.sim_seconds))
        res["plant_px4_realtime_factor"] = max(res["plant_px4_realtime_factor"], plant_rtf(PX4_DT_S, a.sim_seconds))
        res["px4_bridge_realtime_factor"] = max(res["px4_bridge_realtime_factor"], px4_bridge_rtf(a.sim_seconds))
    for fw in ("ardupilot", "px4"):
        res[f"{fw}_bridge_overhead_frac"] = 1.0 - res[f"{fw}_bridge_realtime_factor"] / res[f"plant_{fw}_realtime_factor"]
        f = firmware_rtf(fw, a.firmware_seconds)
        if f is None:
            res[f"{fw}_firmware"] = f"not measured: {sitl.ENV[fw]} does not name the binary"
        else:
            res[f"{fw}_firmware"] = f
            if "realtime_factor" in f:
                res[f"{fw}_firmware_realtime_factor"] = f["realtime_factor"]
        if not a.no_flight:
            f = flight_rtf(fw)
            if f is not None:
                res[f"{fw}_flight"] = f
                if "realtime_factor" in f:
                    res[f"{fw}_flight_realtime_factor"] = f["realtime_factor"]
    res.update(vehicle=VEHICLE, scenario=SCENARIO, sim_seconds=a.sim_seconds, repeat=a.repeat)
    if a.json:
        print(json.dumps(res, sort_keys=True))
    else:
        for k in sorted(res):
            v = res[k]
            print(f"{k:40s} {v:.3f}" if isinstance(v, float) else f"{k:40s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
