"""Clocks and impossible readings against the pipeline, on a plant stream it did not make.

The stream is sim_hil's Section VII sphere flying the demo-clouds scenario
(measured telemetry with the scenario's noise; clouds arrive mid-run).  The
faults are the ones issue 16 measured in the field: one ATTITUDE with
``time_boot_ms = 2**32 - 1`` (3,113 of 3,506 samples were lost to it), an
autopilot reboot (the clock restarts near zero), and finite but absurd
telemetry (655 V, +-327 A) that was believed and made P_c a megawatt.  The
sphere's own motors can draw about 260 A at full speed (Eq. 12-15 with its
vehicle file), so the current fault here is +-2,000 A: impossible for it.
"""
from __future__ import annotations

import dataclasses
import math

import pytest

from flightsw.pipeline import Pipeline, PipelineConfig
from flightsw.records import Action
from flightsw.vehicle import load_vehicle

CAMPAIGN = ('tracebacks', 'nan')  # checked invariants: tests/fault/conftest.py

PARAMS = {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2,
          "MPC_XY_VEL_MAX": 12.0, "MPC_XY_CRUISE": 5.0}
DURATION_S = 150.0


@pytest.fixture(scope="module")
def stream():
    from sim_hil.samples import state_to_sample
    from sim_hil.scenario import load_scenario
    from sim_hil.simulation import Simulation

    sc = load_scenario("demo-clouds")
    sim = Simulation(load_vehicle(sc.vehicle), sc, seed=3, model=sc.model)
    n = max(1, round(0.1 / sim.dt_s))
    out = []
    while sim.t_s < min(DURATION_S, sc.duration_s):
        for _ in range(n):
            sim.step()
        out.append(state_to_sample(sim.measure(), source="sim"))
    return load_vehicle(sc.vehicle), out


def run(vehicle, samples):
    p = Pipeline(vehicle, PipelineConfig(assume_writes_applied=True, margin_period_s=1.0))
    p.note_params(PARAMS)
    return p, [p.step(s) for s in samples]


def acting(steps):
    return [(round(s.decision.t_s, 1), s.decision.action) for s in steps if s.decision.action is not Action.NONE]


def test_baseline_acts_on_the_clouds(stream):
    vehicle, samples = stream
    _, steps = run(vehicle, samples)
    assert any(a is Action.LIMIT_SPEED for _, a in acting(steps)), "the scenario must make the policy act"


def test_one_hostile_timestamp_costs_one_sample(stream):
    vehicle, samples = stream
    _, base = run(vehicle, samples)
    k = len(samples) // 4
    bad = samples[:k] + [dataclasses.replace(samples[k], t_s=(2**32 - 1) / 1000.0)] + samples[k + 1:]
    p, steps = run(vehicle, bad)
    assert p.counts["clock_held"] == 1 and p.counts["clock_new_base"] == 0
    dropped = sum("out-of-order" in s.estimate.degraded_reason for s in steps)
    assert dropped == 0
    assert acting(steps) == acting(base)          # the same decisions as without the glitch
    assert not steps[k].margin.ok and steps[k].decision.action is Action.NONE


def test_reboot_resets_after_confirmation_and_is_not_blind(stream):
    vehicle, samples = stream
    k = len(samples) // 2
    t0 = samples[k].t_s - 0.5                      # the autopilot restarts its clock near zero
    rebooted = samples[:k] + [dataclasses.replace(s, t_s=s.t_s - t0) for s in samples[k:]]
    p, steps = run(vehicle, rebooted)
    assert p.counts["clock_new_base"] == 1
    assert any("reset" in n for n in p.notes)
    after = steps[k + 5:]
    # never blind: after the confirmation the estimate is fresh again on every sample
    assert all(s.estimate.t_s == s.sample.t_s for s in after)
    held = [s for s in steps[k:k + 5] if s.decision.reason.startswith("holding")]
    assert len(held) <= 2 and all(not s.margin.ok for s in held)


def test_absurd_telemetry_is_rejected_not_fused(stream):
    vehicle, samples = stream
    _, base = run(vehicle, samples)
    k = len(samples) // 5
    absurd = list(samples)
    for i in range(k, k + 30):                     # 3 s of a broken power module
        absurd[i] = dataclasses.replace(samples[i], battery_voltage_v=655.0 if i < k + 15 else samples[i].battery_voltage_v,
                                        battery_current_a=2000.0 if i % 2 else -2000.0)
    p, steps = run(vehicle, absurd)
    assert p.counts["implausible"] == 30
    assert p.limits.battery_current_max_a < 2000.0 < 655.0 * 10
    pc_max = max(s.estimate.pc_w for s in steps)
    pc_base = max(s.estimate.pc_w for s in base)
    assert math.isfinite(pc_max) and pc_max < 1.5 * pc_base
    assert acting(steps)[:1] == acting(base)[:1]   # no false early LIMIT_SPEED
