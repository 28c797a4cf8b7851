"""Small flight logs for the replay tests, made by a real sim_hil run.

:func:`sim_flight_logs` flies sim_hil's ``demo-clouds`` mission behind helper M's
MAVLink endpoint (lockstep, a real UDP socket on loopback) with ``tlog_path``
set, so the .tlog is what the endpoint really sent, and writes the truth log
of the same run with ``sim_hil.truth_log.TruthLogWriter``.
"""
from __future__ import annotations

import socket
from pathlib import Path

SIM_RATES_HZ = {"BATTERY_STATUS": 5.0, "SYS_STATUS": 5.0, "ATTITUDE": 10.0, "LOCAL_POSITION_NED": 10.0,
                "ESC_STATUS": 5.0, "SERVO_OUTPUT_RAW": 5.0}


def sim_flight_logs(folder: Path, *, duration_s: float = 30.0, scenario: str = "demo-clouds",
                    vehicle: str = "section7-sphere", seed: int = 1) -> tuple[Path, Path]:
    """(tlog, truth CSV) of ``duration_s`` of simulated flight."""
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation
    from sim_hil.truth_log import TruthLogWriter

    folder.mkdir(parents=True, exist_ok=True)
    tlog = folder / f"{scenario}.tlog"
    truth = folder / f"{scenario}-truth.csv"
    sim = Simulation(vehicle, scenario, seed=seed)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the endpoint's peer; nobody answers
    sink.bind(("127.0.0.1", 0))
    port = sink.getsockname()[1]
    with TruthLogWriter(truth, meta=f"vehicle={vehicle} scenario={scenario} seed={seed}") as tw:
        sim.add_listener(lambda s: tw.write(s.truth()))
        mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", lockstep=True, tlog_path=tlog,
                            tlog_epoch_s=1_700_000_000.0, rates_hz=SIM_RATES_HZ)
        try:
            mv.run(duration_s=duration_s)
        finally:
            mv.close()
            sink.close()
    return tlog, truth
