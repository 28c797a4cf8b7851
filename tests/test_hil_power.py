"""The plant's battery and MPPT on the HIL data path (issue 15): what the CAN feed publishes is the
period's mean current, as a power module reports it, not an aliased snapshot of the duty ESCs'
current ripple."""
from __future__ import annotations

import dataclasses

import pytest

from sim_hil.hil.profile import load_profile
from sim_hil.hil.world import HilWorld
from sim_hil.scenario import Fault, load_scenario

HOVER = 0.27   # section7-sphere's hover duty (duty ESCs)


def _jittering_world(scenario="clear-sky"):
    w = HilWorld(load_profile("section7-sphere"), scenario, seed=3, dt_s=0.005)
    for _ in range(400):  # spin the rotors up to hover duty (2 s)
        w.step([HOVER] * 4, "ardupilot")
    w.power_reading()      # start a new averaging period
    return w


def _jitter(w, steps=40):
    """A 100 Hz flight-control loop's output jitter around hover (+-0.03 every other step):
    returns the plant's battery current at every step."""
    currents = []
    for k in range(steps):
        d = HOVER + (0.03 if (k // 2) % 2 else -0.03)
        w.step([d] * 4, "ardupilot")
        currents.append(w.sim.plant.out.battery_current_a)
    return currents


def test_power_reading_is_the_mean_current_of_the_period_not_a_snapshot():
    w = _jittering_world()
    currents = _jitter(w)
    mean = sum(currents) / len(currents)
    spread = max(currents) - min(currents)
    assert spread > 5.0, spread                  # the ripple a snapshot would alias (several A)
    snap = w.sim.measure().battery_current_a
    got = w.power_reading()
    noise = got.battery_current_a - mean        # the scenario's sensor noise on the mean
    sigma = load_scenario("clear-sky").sensors.noise.get("battery_current_a", 0.0)
    assert abs(noise) <= 4.0 * sigma + 1e-9, (got.battery_current_a, mean, sigma)
    assert abs(snap - mean) > 1.0                # the snapshot is far from the mean here
    assert got.pv_power_w == pytest.approx(got.battery_voltage_v * got.pv_current_a)
    # a new period starts after a reading
    currents2 = _jitter(w, steps=20)
    got2 = w.power_reading()
    assert abs(got2.battery_current_a - sum(currents2) / len(currents2)) <= 4.0 * sigma + 1e-9


def test_without_noise_the_reading_is_exactly_the_mean():
    sc = load_scenario("clear-sky")
    quiet = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, noise={}, bias={}))
    w = _jittering_world(quiet)
    currents = _jitter(w)
    assert w.power_reading().battery_current_a == pytest.approx(sum(currents) / len(currents), abs=1e-9)
    # no step since the last reading: the instantaneous values
    assert w.power_reading().battery_current_a == pytest.approx(w.sim.plant.out.battery_current_a, abs=1e-9)


def test_stuck_and_dropped_out_sensors_stay_so():
    sc = load_scenario("clear-sky")
    faults = (Fault(kind="sensor_stuck", field="battery_current_a", t_start_s=2.1),
              Fault(kind="sensor_dropout", field="pv_current_a", t_start_s=2.1))
    w = _jittering_world(dataclasses.replace(sc, faults=faults))
    _jitter(w, steps=30)   # past the faults' start (2.1 s)
    w.power_reading()
    stuck = w.sim.measure().battery_current_a
    _jitter(w)
    got = w.power_reading()
    assert got.battery_current_a == stuck
    assert got.pv_current_a is None
