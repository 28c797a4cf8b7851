"""How fast sim_hil runs as a MAVLink vehicle, against the bare plant in the same run.

Figures (all with the section7-sphere vehicle, clear-sky scenario, 6-DOF, armed
and hovering after a takeoff so the autopilot cascade is active):

- ``plant_realtime_factor``: baseline, ``Simulation.step()`` alone in lockstep
  (sim seconds per wall second);
- ``realtime_factor``: :class:`sim_hil.mavlink.MavlinkVehicle` in lockstep
  with full telemetry encoding at PX4's default rates, sent over real UDP to a
  bound socket, input polled every step;
- ``endpoint_overhead_frac``: 1 - realtime_factor / plant_realtime_factor
  (``*_cpu`` variants: the same per CPU second of this process, which other
  processes on a shared machine disturb far less);
- ``paced_cpu_share``: process CPU time / wall time while paced at real time
  (speed 1) with full telemetry, i.e. the fraction of one core it needs;
- ``messages_per_sim_s``: MAVLink messages sent per simulated second;
- ``paced_plant_cpu_share``: baseline for paced_cpu_share, the bare plant paced at
  1x with the same sleep pattern (a plant step costs more after a sleep than in
  a hot loop: cold caches, CPU frequency);
- ``plant_cpu_share_at_1x`` = 1 / plant_realtime_factor (the hot-loop figure).

The lockstep figures are the best of ``--repeat`` interleaved runs (other
processes on a shared machine only ever slow a run down).

``python bench/sim_speed.py [--json] [--sim-seconds 5] [--paced-seconds 3] [--repeat 3]``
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
from sim_hil.mavlink import MavlinkVehicle  # noqa: E402
from sim_hil.scenario import load_scenario  # noqa: E402
from sim_hil.simulation import Simulation  # noqa: E402


def _hovering_sim(vehicle: str, scenario: str) -> Simulation:
    sim = Simulation(load_vehicle(vehicle), load_scenario(scenario), seed=0, model="6dof")
    sim.arm()
    sim.takeoff(3.0)
    sim.run_until(2.0)  # climbing: controller, plant and PV all busy
    return sim


def plant_only(vehicle: str, scenario: str, sim_s: float) -> tuple[float, float]:
    """(sim s per wall s, sim s per CPU s) of Simulation.step() alone."""
    sim = _hovering_sim(vehicle, scenario)
    t0, w0, c0 = sim.t_s, time.perf_counter(), time.process_time()
    sim.run_until(t0 + sim_s)
    return (sim.t_s - t0) / (time.perf_counter() - w0), (sim.t_s - t0) / (time.process_time() - c0)


def _sink() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def lockstep_endpoint(vehicle: str, scenario: str, sim_s: float) -> tuple[float, float, float]:
    """(sim s per wall s, sim s per CPU s, messages per sim s) of the endpoint in lockstep."""
    sink = _sink()
    sim = _hovering_sim(vehicle, scenario)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{sink.getsockname()[1]}", lockstep=True)
    try:
        t0, w0, c0 = sim.t_s, time.perf_counter(), time.process_time()
        mv.run(duration_s=sim_s)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        return (sim.t_s - t0) / wall, (sim.t_s - t0) / cpu, mv.stats["tx_messages"] / (sim.t_s - t0)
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


def paced_plant_cpu(vehicle: str, scenario: str, wall_s: float) -> float:
    """Baseline for paced_cpu_share: the bare plant paced at 1x with the same sleep pattern."""
    sim = _hovering_sim(vehicle, scenario)
    c0, w0, t0 = time.process_time(), time.perf_counter(), sim.t_s
    last_wake = w0
    while sim.t_s - t0 < wall_s:
        while sim.t_s - t0 + 0.5 * sim.dt_s <= time.perf_counter() - w0:
            sim.step()
        next_due = w0 + (sim.t_s - t0 + sim.dt_s)
        time.sleep(max(0.0, max(next_due, last_wake + MavlinkVehicle.PACE_MIN_SLEEP_S) - time.perf_counter()))
        last_wake = time.perf_counter()
    return (time.process_time() - c0) / (time.perf_counter() - w0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--sim-seconds", type=float, default=5.0, help="lockstep run length [sim s] (default 5)")
    p.add_argument("--paced-seconds", type=float, default=3.0, help="paced run length [wall s] (default 3)")
    p.add_argument("--vehicle", default="section7-sphere")
    p.add_argument("--scenario", default="clear-sky")
    p.add_argument("--repeat", type=int, default=3,
                   help="alternate plant-only and endpoint runs this many times; best of each (default 3)")
    a = p.parse_args(argv)
    # best-of-N, interleaved: on a shared machine the slowest runs measure the neighbours
    bases, rtfs, bases_cpu, rtfs_cpu = [], [], [], []
    mps = 0.0
    for _ in range(max(1, a.repeat)):
        b_wall, b_cpu = plant_only(a.vehicle, a.scenario, a.sim_seconds)
        e_wall, e_cpu, mps = lockstep_endpoint(a.vehicle, a.scenario, a.sim_seconds)
        bases.append(b_wall)
        bases_cpu.append(b_cpu)
        rtfs.append(e_wall)
        rtfs_cpu.append(e_cpu)
    base, rtf = max(bases), max(rtfs)
    cpu = paced_cpu(a.vehicle, a.scenario, a.paced_seconds)
    cpu_plant = paced_plant_cpu(a.vehicle, a.scenario, a.paced_seconds)
    out = {
        "realtime_factor": rtf,
        "paced_cpu_share": cpu,
        "plant_realtime_factor": base,
        "plant_cpu_share_at_1x": 1.0 / base,
        "paced_plant_cpu_share": cpu_plant,
        "endpoint_overhead_frac": 1.0 - rtf / base,
        # the same per CPU second of this process: insensitive to other processes
        "realtime_factor_cpu": max(rtfs_cpu), "plant_realtime_factor_cpu": max(bases_cpu),
        "endpoint_overhead_frac_cpu": 1.0 - max(rtfs_cpu) / max(bases_cpu),
        "messages_per_sim_s": mps,
        "realtime_factor_runs": rtfs, "plant_realtime_factor_runs": bases,
        "vehicle": a.vehicle, "scenario": a.scenario, "model": "6dof",
        "sim_seconds": a.sim_seconds, "paced_seconds": a.paced_seconds,
    }
    if a.json:
        print(json.dumps(out, sort_keys=True))
    else:
        print(f"plant only (baseline):      {base:7.2f} x real time")
        print(f"MAVLink endpoint, lockstep: {rtf:7.2f} x real time ({100 * out['endpoint_overhead_frac']:.1f} % "
              f"overhead, {mps:.0f} messages per sim s)")
        print(f"per CPU second:             plant {out['plant_realtime_factor_cpu']:.2f}, endpoint "
              f"{out['realtime_factor_cpu']:.2f} ({100 * out['endpoint_overhead_frac_cpu']:.1f} % overhead)")
        print(f"paced at 1x, CPU share:     {cpu:7.3f} of one core (bare plant paced the same way: "
              f"{cpu_plant:.3f}; in lockstep it needs {1.0 / base:.3f} per sim s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
