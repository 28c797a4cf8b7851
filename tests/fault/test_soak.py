"""Soak: 10x the telemetry rate through the live path's objects, memory flat.

sim_hil's sphere flies the passing-clouds scenario; its measured telemetry at
100 Hz (10x the service's default 10 Hz) goes through the same Pipeline and
SQLite Journal the service uses, with a journal flush every simulated second
as the service does.  Python's allocations (tracemalloc) are compared between
the end of the warm-up (20 % of the run) and the end: a per-sample leak of
even 100 bytes shows (CI: 40 simulated seconds, 4,000 samples, 200 kB
allowance; ``FLIGHTSW_FAULT_FULL=1``: one simulated hour, 360,000 samples; ``FLIGHTSW_SOAK_S`` sets
another length).
The service's in-memory summary is bounded separately (its deques).
"""
from __future__ import annotations

import gc
import os
import tracemalloc

import pytest

from flightsw.adapters.journal import Journal
from flightsw.pipeline import Pipeline, PipelineConfig
from flightsw.service import SUMMARY_KEEP, ServiceSummary
from flightsw.vehicle import load_vehicle

CAMPAIGN = ('tracebacks',)  # checked invariants: tests/fault/conftest.py

DURATION_S = float(os.environ.get("FLIGHTSW_SOAK_S", 3600.0 if os.environ.get("FLIGHTSW_FAULT_FULL") else 40.0))
RATE_HZ = 100.0
#: the plant and the tracer are not under test
NOT_OURS = (tracemalloc.Filter(False, "*/sim_hil/*"), tracemalloc.Filter(False, tracemalloc.__file__))


def _snapshot(journal):
    """Allocations now, with an empty journal batch and CPython's free lists emptied
    (a full collection clears them; freelisted tuples and floats would look like a leak)."""
    journal.flush()
    gc.collect()
    return tracemalloc.take_snapshot().filter_traces(NOT_OURS)


@pytest.mark.timeout(max(300, int(3 * DURATION_S)))   # about 90 samples per second of wall time here
def test_memory_is_flat_at_ten_times_the_telemetry_rate(tmp_path):
    from sim_hil.samples import state_to_sample
    from sim_hil.scenario import load_scenario
    from sim_hil.simulation import Simulation

    sc = load_scenario("passing-clouds")
    vehicle = load_vehicle(sc.vehicle)
    sim = Simulation(vehicle, sc, seed=5, model=sc.model)
    n = max(1, round(1.0 / RATE_HZ / sim.dt_s))
    pipe = Pipeline(vehicle, PipelineConfig(margin_period_s=1.0, assume_writes_applied=True))
    pipe.note_params({"MPC_XY_VEL_MAX": 12.0, "MPC_XY_CRUISE": 5.0})
    journal = Journal(tmp_path / "soak.sqlite", synchronous="NORMAL")
    steps = 0
    next_flush = 1.0
    warm_at = 0.2 * DURATION_S
    base = None
    tracemalloc.start()
    try:
        while sim.t_s < DURATION_S:
            if sim.t_s >= sc.duration_s:      # a scenario shorter than the soak: fly it again
                sim = Simulation(vehicle, sc, seed=5 + steps, model=sc.model)
                pipe.reset()
            for _ in range(n):
                sim.step()
            st = pipe.step(state_to_sample(sim.measure(), source="sim"))
            journal.record_step(st, mode="monitor")
            steps += 1
            if sim.t_s >= next_flush:
                journal.flush()
                next_flush = sim.t_s + 1.0
            if base is None and sim.t_s >= warm_at:
                base = _snapshot(journal)
        end = _snapshot(journal)
    finally:
        tracemalloc.stop()
        journal.close()
    grown = sum(s.size_diff for s in end.compare_to(base, "filename"))
    allowance = 200_000
    assert steps >= DURATION_S * RATE_HZ * 0.99
    assert grown < allowance, f"{grown / 1e3:.0f} kB grown over {steps} steps (allowance {allowance / 1e3:.0f} kB)"


def test_service_summary_is_bounded():
    summary = ServiceSummary()
    for i in range(SUMMARY_KEEP + 10):
        summary.steps_log.append((float(i), 0.0, 0.0, "NONE", False))
        summary.latencies_ms.append(1.0)
    assert len(summary.steps_log) == len(summary.latencies_ms) == SUMMARY_KEEP
    assert summary.steps_log[0][0] == 10.0      # the newest are kept
