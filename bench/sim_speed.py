"""How fast sim_hil runs as a MAVLink vehicle, against the bare plant in the same run.

Figures (all with the section7-sphere vehicle, clear-sky scenario, 6-DOF, armed
and hovering after a takeoff so the autopilot cascade is active):

- ``plant_realtime_factor``: baseline, ``Simulation.step()`` alone in lockstep
  (sim seconds per wall second);
- ``realtime_factor``: :class:`sim_hil.mavlink_vehicle.MavlinkVehicle` in lockstep
  with full telemetry encoding at PX4's default rates, sent over real UDP to a
  bound socket, input polled every step;
- ``endpoint_overhead_frac``: 1 - realtime_factor / plant_realtime_factor;
- ``paced_cpu_share``: process CPU time / wall time while paced at real time
  (speed 1) with full telemetry, i.e. the fraction of one core it needs;
- ``messages_per_sim_s``: MAVLink messages sent per simulated second.

``python bench/sim_speed.py [--json] [--sim-seconds 10] [--paced-seconds 5]``
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightsw.vehicle import load_vehicle  # noqa: E402
from sim_hil.mavlink_vehicle import MavlinkVehicle  # noqa: E402
from sim_hil.scenario import load_scenario  # noqa: E402
from sim_hil.simulation import Simulation  # noqa: E402


def _hovering_sim(vehicle: str, scenario: str) -> Simulation:
    sim = Simulation(load_vehicle(vehicle), load_scenario(scenario), seed=0, model="6dof")
    sim.arm()
    sim.takeoff(3.0)
    sim.run_until(2.0)  # climbing: controller, plant and PV all busy
    return sim


def plant_only(vehicle: str, scenario: str, sim_s: float) -> float:
    sim = _hovering_sim(vehicle, scenario)
    t0, w0 = sim.t_s, time.perf_counter()
    sim.run_until(t0 + sim_s)
    return (sim.t_s - t0) / (time.perf_counter() - w0)


def _sink() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def lockstep_endpoint(vehicle: str, scenario: str, sim_s: float) -> tuple[float, float]:
    sink = _sink()
    sim = _hovering_sim(vehicle, scenario)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{sink.getsockname()[1]}", lockstep=True)
    try:
        t0, w0 = sim.t_s, time.perf_counter()
        mv.run(duration_s=sim_s)
        wall = time.perf_counter() - w0
        return (sim.t_s - t0) / wall, mv.stats["tx_messages"] / (sim.t_s - t0)
    finally:
        mv.close()
        sink.close()


def paced_cpu(vehicle: str, scenario: str, wall_s: float) -> float:
    sink = _sink()
    sim = _hovering_sim(vehicle, scenario)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{sink.getsockname()[1]}", speed=1.0)
    try:
        c0, w0 = time.process_time(), time.perf_counter()
        mv.run(duration_s=wall_s)  # speed 1: sim seconds == wall seconds
        return (time.process_time() - c0) / (time.perf_counter() - w0)
    finally:
        mv.close()
        sink.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--sim-seconds", type=float, default=10.0, help="lockstep run length [sim s] (default 10)")
    p.add_argument("--paced-seconds", type=float, default=5.0, help="paced run length [wall s] (default 5)")
    p.add_argument("--vehicle", default="section7-sphere")
    p.add_argument("--scenario", default="clear-sky")
    a = p.parse_args(argv)
    base = plant_only(a.vehicle, a.scenario, a.sim_seconds)
    rtf, mps = lockstep_endpoint(a.vehicle, a.scenario, a.sim_seconds)
    cpu = paced_cpu(a.vehicle, a.scenario, a.paced_seconds)
    out = {
        "realtime_factor": rtf,
        "paced_cpu_share": cpu,
        "plant_realtime_factor": base,
        "endpoint_overhead_frac": 1.0 - rtf / base,
        "messages_per_sim_s": mps,
        "vehicle": a.vehicle, "scenario": a.scenario, "model": "6dof",
        "sim_seconds": a.sim_seconds, "paced_seconds": a.paced_seconds,
    }
    if a.json:
        print(json.dumps(out, sort_keys=True))
    else:
        print(f"plant only (baseline):      {base:7.2f} x real time")
        print(f"MAVLink endpoint, lockstep: {rtf:7.2f} x real time ({100 * out['endpoint_overhead_frac']:.1f} % "
              f"overhead, {mps:.0f} messages per sim s)")
        print(f"paced at 1x, CPU share:     {cpu:7.3f} of one core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
