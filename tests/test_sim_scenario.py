"""Scenarios: loading and errors, determinism, environment, sensors and faults, truth log."""
from __future__ import annotations

import math

import pytest

from flightsw.records import Sample
from flightsw.vehicle import load_vehicle
from sim_hil.params import ParamStore
from sim_hil.samples import state_to_sample
from sim_hil.scenario import SHIPPED, ScenarioError, load_scenario, profile_value, scenario_from_dict
from sim_hil.simulation import STATE_FIELDS, Simulation
from sim_hil.truth_log import TruthLogWriter, read_truth_log

SPHERE = load_vehicle("section7-sphere")


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load_and_step(name):
    sc = load_scenario(name)
    assert sc.name == name
    sim = Simulation(SPHERE, sc)
    sim.run_until(0.2)
    s = sim.truth()
    assert all(math.isfinite(v) for v in s.position_ned_m + (s.battery_voltage_v, s.load_power_w))


@pytest.mark.parametrize("data, key", [
    ({"irradiance": {"profil": "constant"}}, "irradiance.profil"),
    ({"irradiance": {"profile": "sunny"}}, "irradiance.profile"),
    ({"wind": {"mean_ned_m_s": [1, 2]}}, "wind.mean_ned_m_s"),
    ({"faults": [{"kind": "sensor_stuck", "field": "nope"}]}, "faults[0].field"),
    ({"faults": [{"kind": "meteor"}]}, "faults[0].kind"),
    ({"params": {"MPC_XY_P": -3.0}}, "MPC_XY_P"),
    ({"params": {"NOT_A_PARAM": 1.0}}, "NOT_A_PARAM"),
    ({"reference": {"z": {"kind": "Z9"}}}, "reference.z.kind"),
    ({"irradiance": {"clouds": [{"t_start_s": 3.0}]}}, "irradiance.clouds[0].duration_s"),
    ({"seed": 1.5}, "seed"),
    ({"dt_s": 1.0}, "dt_s"),
    ({"sensors": {"noise": {"pv_current_a": -1.0}}}, "sensors.noise.pv_current_a"),
])
def test_errors_name_the_key(data, key):
    with pytest.raises(ScenarioError, match=key.replace("[", r"\[").replace("]", r"\]")):
        scenario_from_dict(data, source="t.toml")


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario"):
        load_scenario("no-such-scenario")
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = = 1")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def _trace(seed, t_end=4.0):
    sim = Simulation(SPHERE, load_scenario("gusty"), seed=seed)
    sim.arm()
    sim.takeoff(3.0)
    out = []
    while sim.t_s < t_end:
        sim.step()
        if sim.steps % 50 == 0:
            out.append((sim.truth(), sim.measure()))
    return out


def test_same_seed_same_run_other_seed_differs():
    a, b, c = _trace(11), _trace(11), _trace(12)
    assert a == b
    assert [m for _, m in a] != [m for _, m in c]
    assert [t.wind_ned_m_s for t, _ in a] != [t.wind_ned_m_s for t, _ in c]


def test_measure_is_repeatable_within_a_step():
    sim = Simulation(SPHERE, load_scenario("clear-sky"))
    sim.run_until(0.5)
    assert sim.measure() == sim.measure()
    assert sim.measure().battery_voltage_v != sim.truth().battery_voltage_v  # noise is on


def test_cloud_and_string_loss_cut_pv_power():
    sc = scenario_from_dict({
        "irradiance": {"profile": "constant", "clouds": [{"t_start_s": 2.0, "duration_s": 2.0, "transmittance": 0.25, "ramp_s": 0.5}]},
        "faults": [{"kind": "pv_string_loss", "strings": 2, "t_start_s": 6.0}],
        "reference": {"auto": True, "start_alt_m": 5.0}, "sensors": {"noise": {}},
    })
    sim = Simulation(SPHERE, sc)
    sim.run_until(1.0)
    sun = sim.truth().pv_power_w
    sim.run_until(3.0)
    cloud = sim.truth().pv_power_w
    sim.run_until(5.5)
    back = sim.truth().pv_power_w
    sim.run_until(7.0)
    lost = sim.truth().pv_power_w
    assert 0.15 * sun < cloud < 0.3 * sun  # diode model at a quarter of the irradiance
    assert back == pytest.approx(sun, rel=0.02)
    assert lost == pytest.approx(back * 6 / 8, rel=0.02)  # 2 of 8 strings lost


def test_dusk_irradiance_falls_to_zero():
    sim = Simulation(SPHERE, load_scenario("dusk"))
    g0 = sim.env.irradiance_w_m2(0.0)
    assert g0 > 300
    assert sim.env.irradiance_w_m2(450.0) < g0
    assert sim.env.irradiance_w_m2(900.0) == 0.0


def test_pv_sensor_absent_and_stuck_and_dropout():
    sim = Simulation(SPHERE, load_scenario("pv-sensor-absent"))
    sim.run_until(0.5)
    m = sim.measure()
    assert m.pv_current_a is None and m.pv_voltage_v is None
    assert sim.truth().pv_current_a > 0
    sc = scenario_from_dict({
        "irradiance": {"profile": "constant", "clouds": [{"t_start_s": 2.0, "duration_s": 5.0, "transmittance": 0.3, "ramp_s": 0.5}]},
        "faults": [{"kind": "sensor_stuck", "field": "pv_current_a", "t_start_s": 1.0},
                   {"kind": "sensor_dropout", "field": "battery_current_a", "t_start_s": 1.0, "t_end_s": 2.0}],
    })
    sim = Simulation(SPHERE, sc)
    sim.run_until(1.5)
    stuck = sim.measure().pv_current_a
    assert sim.measure().battery_current_a is None
    sim.run_until(4.0)
    m = sim.measure()
    assert m.pv_current_a == stuck
    assert sim.truth().pv_current_a < 0.5 * stuck  # the cloud is there, the reading is not
    assert m.battery_current_a is not None  # dropout over


def test_profiles():
    from sim_hil.scenario import AxisReference as A
    assert profile_value(A("step", amplitude_m=2.0), 0.1) == 2.0
    assert profile_value(A("ramp", slope_m_s=5.0), 2.0) == 10.0
    assert profile_value(A("Z3", period_s=10.0), 6.0) == 0.0
    assert profile_value(A("Z4", period_s=10.0), 5.0) == pytest.approx(1.0)
    assert profile_value(A("Z2", period_s=10.0), 1.0) == pytest.approx(0.5)
    assert profile_value(A("step"), -0.1) == 0.0


def test_truth_log_round_trip_and_sample(tmp_path):
    sim = Simulation(SPHERE, load_scenario("pv-sensor-absent"))
    path = tmp_path / "truth.csv"
    with TruthLogWriter(path, meta="scenario=pv-sensor-absent") as w:
        sim.add_listener(w)
        sim.run_until(0.5)
    rows = read_truth_log(path)
    assert len(rows) == sim.steps
    last, tr = rows[-1], sim.truth()
    assert last["t_s"] == tr.t_s
    assert last["pv_current_a"] == tr.pv_current_a
    assert last["position_ned_m"] == tr.position_ned_m
    assert last["rotor_speed_rad_s"] == tr.rotor_speed_rad_s
    smp = state_to_sample(sim.measure())
    assert isinstance(smp, Sample) and smp.pv_current_a is None and smp.battery_voltage_v > 40
    assert "pv_current_a" in STATE_FIELDS


def test_param_store_types_and_order():
    ps = ParamStore()
    assert ps.param_type("MPC_XY_P") == "REAL32" and ps.param_type("BAT1_N_CELLS") == "INT32"
    assert ps.name_at(ps.index("MPC_Z_P")) == "MPC_Z_P"
    v0 = ps.version
    assert ps.set("BAT1_N_CELLS", 6) == 6.0 and ps.version == v0 + 1
    with pytest.raises(ValueError, match="BAT1_N_CELLS"):
        ps.set("BAT1_N_CELLS", 6.5)


def test_one_file_lists_every_problem_with_its_key_path(tmp_path):
    """Three errors in three tables and an unknown key: one ScenarioError lists all four (issue 13)."""
    p = tmp_path / "three.toml"
    p.write_text('seed = 1.5\n[home]\nlatitude_deg = 95.0\n[wind]\nmean_ned_m_s = [1.0, 2.0]\n'
                 '[[faults]]\nkind = "meteor"\n[sensors]\ncolour = "red"\n')
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    keys = [k for k, _ in ei.value.problems]
    assert sorted(keys) == ["faults[0].kind", "home.latitude_deg", "seed", "sensors.colour",
                            "wind.mean_ned_m_s"], str(ei.value)
    lines = str(ei.value).splitlines()
    assert len(lines) == 5 and all(ln.startswith(f"{p}: ") for ln in lines), lines
    assert f"{p}: sensors.colour: unknown key (known: pv, noise, bias)" in lines


def test_scenario_rules_hold_inside_arrays_of_tables():
    doc = {"irradiance": {"clouds": [{"t_start_s": 1.0, "duration_s": 2.0}, {"t_start_s": 1.0, "duration_s": -2.0}]},
           "faults": [{"kind": "sensor_stuck", "field": "pv_current_a", "t_start_s": 5.0, "t_end_s": 4.0}],
           "reference": {"waypoints": [{"east_m": 1.0}]}}
    with pytest.raises(ScenarioError) as ei:
        scenario_from_dict(doc)
    assert [k for k, _ in ei.value.problems] == ["irradiance.clouds[1].duration_s", "reference.waypoints[0].north_m",
                                                  "faults[0].t_end_s"], str(ei.value)
    assert scenario_from_dict({"faults": [{"kind": "pv_string_loss"}]}).faults[0].t_end_s == math.inf
