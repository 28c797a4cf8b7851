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
        summary.latency_ms.add(1.0 + i % 10)
    assert len(summary.steps_log) == SUMMARY_KEEP and len(summary.latency_ms) == SUMMARY_KEEP + 10
    assert summary.steps_log[0][0] == 10.0      # the newest are kept
    assert summary.latency_ms.buckets == 10     # ten distinct values: ten counters, whatever the count


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


SERVICE_STEPS = int(os.environ.get("FLIGHTSW_SERVICE_STEPS",
                                   1_000_000 if os.environ.get("FLIGHTSW_FAULT_FULL") else 30_000))


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="RSS is read from /proc/self/statm (Linux)")
@pytest.mark.timeout(max(300, SERVICE_STEPS // 1000))
def test_service_wiring_keeps_rss_flat(tmp_path):
    """SERVICE_STEPS pipeline steps through the service's own per-step wiring (pipeline, the bounded
    summary, the journal's batch committed by its writer thread): resident memory after the warm-up
    (the first quarter: SQLite's page cache warm) stays flat.  Flat is judged by the Theil-Sen slope
    of RSS over 12 checkpoints (the median of the pairwise slopes): below 512 B a step, which the
    summary's timeline ring filling (20,000 steps, about 3.5 MiB, 180 B a step) passes and a leak of
    1 kB a step does not; a one-off jump of the allocator's arenas (the writer thread's; 10-11 MiB
    in 1 of 3-4 runs, old and new code alike) moves a minority of the pairs and not the median, where
    an end-minus-warm difference failed on it.  The whole growth also stays within 24 MiB.  CI:
    30,000 steps (50 min of telemetry at 10 Hz); ``FLIGHTSW_FAULT_FULL=1``: 10^6 steps (28 h; the
    slope then sees 100 B a step)."""
    import dataclasses
    import io

    from flightsw.adapters.config import load_settings
    from flightsw.pipeline_factory import pipeline_from_settings
    from flightsw.service import Service
    from sim_hil.samples import state_to_sample
    from sim_hil.scenario import load_scenario
    from sim_hil.simulation import Simulation

    sc = load_scenario("passing-clouds")
    vehicle = load_vehicle(sc.vehicle)
    sim = Simulation(vehicle, sc, seed=3, model=sc.model)
    n = max(1, round(0.1 / sim.dt_s))
    lap = []                                   # one lap of measured telemetry at 10 Hz, flown again and again
    while sim.t_s < min(sc.duration_s, 120.0):
        for _ in range(n):
            sim.step()
        lap.append(state_to_sample(sim.measure(), source="sim"))
    period = lap[-1].t_s - lap[0].t_s + 0.1
    settings = load_settings().with_overrides(
        service={"mode": "monitor", "status_line": False},
        journal={"path": str(tmp_path / "months.sqlite"), "synchronous": "NORMAL", "flush_interval_s": 0.5})
    svc = Service(settings, vehicle, out=io.StringIO(), install_signal_handlers=False)
    svc.pipeline = pipeline_from_settings(settings, vehicle, "px4")
    svc.journal = Journal(settings.journal.path, synchronous="NORMAL")
    svc.journal.start_writer(settings.journal.flush_interval_s)
    warm_at = SERVICE_STEPS // 4
    marks = {warm_at + (SERVICE_STEPS - warm_at) * q // 11 for q in range(12)}  # 12 checkpoints, the last at the end
    rss: list[tuple[int, int]] = []
    try:
        for i in range(SERVICE_STEPS):
            k, j = divmod(i, len(lap))
            sample = dataclasses.replace(lap[j], t_s=lap[j].t_s + k * period)
            step = svc.pipeline.step(sample)
            svc.account_step(step, False, 0.5 + (i % 97) * 0.01)
            if i + 1 in marks:
                svc.journal.flush()
                gc.collect()
                rss.append((i + 1, _rss_bytes()))
    finally:
        svc.journal.close()
    from flightsw.adapters.journal import JournalReader
    with JournalReader(settings.journal.path) as r:
        assert r.counts()["samples"] == SERVICE_STEPS          # every step committed, none lost
    sm = svc.summary
    assert sm.steps == SERVICE_STEPS and len(sm.latency_ms) == SERVICE_STEPS
    assert len(sm.steps_log) == min(SUMMARY_KEEP, SERVICE_STEPS) and sm.latency_ms.buckets < 500
    assert abs(sm.latency_ms.quantile(0.5) - 0.98) < 0.02     # 0.5 .. 1.46 ms uniform: median 0.98
    assert len(rss) == 12
    slopes = sorted((r2 - r1) / (s2 - s1) for a, (s1, r1) in enumerate(rss) for (s2, r2) in rss[a + 1:])
    slope = slopes[len(slopes) // 2]                                   # Theil-Sen [B per step]
    grown = rss[-1][1] - rss[0][1]
    assert slope < 512.0, (f"RSS grows {slope:.0f} B a step from step {warm_at} to {SERVICE_STEPS} "
                           f"({grown / 2**20:.1f} MiB; allowance 512 B a step)")
    assert grown < 24 * 2**20, f"RSS grew {grown / 2**20:.1f} MiB from step {warm_at} to {SERVICE_STEPS}"
