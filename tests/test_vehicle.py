"""Vehicle files: shipped vehicles match the paper; bad files are refused naming the key."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from flightsw.vehicle import (
    SHIPPED,
    Vehicle,
    VehicleError,
    load_vehicle,
    shipped_vehicle_path,
    with_overrides,
)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_vehicles_load(name):
    v = load_vehicle(name)
    assert isinstance(v, Vehicle) and v.name == name
    assert v.assumed, "values the paper does not give must be listed as assumed"
    assert "motor.*" in v.assumed and "battery.*" in v.assumed
    # Loading by path gives the same vehicle.
    assert load_vehicle(shipped_vehicle_path(name)) == v


def test_paper_geometry_and_pv():
    q = load_vehicle("brunel-quadrotor")
    assert (q.hull.shape, q.hull.length_m, q.hull.width_m, q.hull.height_m) == ("cuboid", 3.0, 2.0, 1.0)
    assert q.pv.area_m2 == pytest.approx(30 * 0.125 * 0.125) and q.pv.efficiency == 0.20
    o = load_vehicle("brunel-octorotor")
    assert o.hull.frontal_area_m2 == pytest.approx(math.pi * 2.5 * 1.6 / 4)
    assert o.pv.area_m2 == pytest.approx(26 * 0.076 * 0.305) and o.pv.efficiency == 0.05
    t = load_vehicle("brunel-trirotor")
    assert t.hull.frontal_area_m2 == pytest.approx(math.pi * 1.75 * 1.10 / 4)
    assert (t.pv.area_m2, t.pv.efficiency, t.hull.drag_coefficient) == (0.432, 0.089, 0.5)
    s = load_vehicle("section7-sphere")
    assert (s.mass_kg, s.inertia_kg_m2[1], s.rotors.arm_length_m) == (11.3, 2.76, 1.65)
    assert s.hull.frontal_area_m2 == pytest.approx(math.pi * 1.25**2) == s.pv.area_m2
    assert (s.pv.efficiency, s.buoyancy_fraction, s.rotors.count) == (0.10, 1.0, 2)
    assert s.solar_power_w == pytest.approx(0.1 * 1000 * math.pi * 1.25**2)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "v.toml"
    p.write_text(text)
    return p


BASE = shipped_vehicle_path("section7-sphere").read_text()


@pytest.mark.parametrize("old, new, key", [
    ("mass_kg = 11.3", "mass_kg = -1.0", "mass_kg"),
    ("mass_kg = 11.3", 'mass_kg = "heavy"', "mass_kg"),
    ("mass_kg = 11.3", "", "mass_kg: missing"),
    ('shape = "sphere"', 'shape = "torus"', "hull.shape"),
    ("efficiency = 0.10 ", "efficiency = 1.5 ", "pv.efficiency"),
    ("efficiency = 0.10 ", "efficiency = 0.30 ", "pv.efficiency"),  # above the cells' own 22 %
    ("cell_vmp_v = 0.58 ", "cell_vmp_v = 0.70 ", "pv.cell_vmp_v"),
    ("ideality = 1.2 ", "ideality = 1.6 ", "pv.ideality"),  # datasheet point cannot be fitted
    ("strings_parallel = 8", "strings_parallel = 10", "pv.area_m2"),  # more cells than area
    ("cells_series = 36", "cells_series = 36.5", "pv.cells_series"),
    ("tilt_deg = [0.0, 90.0]", "tilt_deg = [0.0]", "rotors.tilt_deg"),
    ("buoyancy_fraction = 1.0 ", "buoyancy_fraction = -0.1 ", "buoyancy_fraction"),
    ("inertia_kg_m2 = [2.76, 2.76, 2.76]", "inertia_kg_m2 = [2.76, 0.0, 2.76]", "inertia_kg_m2"),
    ("[battery]", "[battery]\nvoltage = 3", "battery.voltage: unknown key"),
    ("[battery]", "colour = 3\n[battery]", "colour: unknown key"),
])
def test_bad_files_name_the_key(tmp_path, old, new, key):
    assert old in BASE
    p = _write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(VehicleError, match=key.replace("[", r"\[").replace(".", r"\.")) as exc:
        load_vehicle(p)
    assert str(p) in str(exc.value)


def test_rotors_must_lift_what_buoyancy_does_not(tmp_path):
    text = BASE.replace("buoyancy_fraction = 1.0 ", "buoyancy_fraction = 0.0 ", 1)
    text = text.replace("thrust_constant_n_s2_rad2 = 6.0e-5", "thrust_constant_n_s2_rad2 = 1.0e-5", 1)
    with pytest.raises(VehicleError, match="buoyancy_fraction: rotors give"):
        load_vehicle(_write(tmp_path, text))
    load_vehicle(_write(tmp_path, text.replace("buoyancy_fraction = 0.0 ", "buoyancy_fraction = 0.9 ")))


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(VehicleError, match="not valid TOML"):
        load_vehicle(_write(tmp_path, "mass_kg = = 3"))
    with pytest.raises(VehicleError, match="no such vehicle file"):
        load_vehicle(tmp_path / "nope.toml")
    with pytest.raises(VehicleError, match="no such vehicle"):
        load_vehicle("brunel-zeppelin")
    # A missing section is named too.
    text = BASE[: BASE.index("[battery]")]
    with pytest.raises(VehicleError, match="battery"):
        load_vehicle(_write(tmp_path, text))


def test_with_overrides():
    v = load_vehicle("brunel-trirotor")
    w = with_overrides(v, **{"pv.efficiency": 0.05, "hull.drag_coefficient": 0.005, "mass_kg": 6.0})
    assert (w.pv.efficiency, w.hull.drag_coefficient, w.mass_kg) == (0.05, 0.005, 6.0)
    assert v.pv.efficiency == 0.089  # the original is untouched (frozen)


def test_one_file_lists_every_problem_with_its_key_path(tmp_path):
    """Three errors in three tables and an unknown key: one VehicleError lists all four (issue 13)."""
    text = (BASE.replace("mass_kg = 11.3", 'mass_kg = "heavy"', 1)
            .replace('shape = "sphere"', 'shape = "torus"', 1)
            .replace("cells_series = 36", "cells_series = 36.5", 1)
            .replace("[battery]", "[battery]\nvoltage = 3", 1))
    p = _write(tmp_path, text)
    with pytest.raises(VehicleError) as ei:
        load_vehicle(p)
    keys = [k for k, _ in ei.value.problems]
    assert sorted(keys) == ["battery.voltage", "hull.shape", "mass_kg", "pv.cells_series"], str(ei.value)
    lines = str(ei.value).splitlines()
    assert len(lines) == 4 and all(ln.startswith(f"{p}: ") for ln in lines), lines
    assert f"{p}: battery.voltage: unknown key (known: cells_series, capacity_ah," in str(ei.value)


def test_cross_key_rules_of_different_tables_are_all_reported(tmp_path):
    text = (BASE.replace("cell_vmp_v = 0.58 ", "cell_vmp_v = 0.70 ", 1)
            .replace("tilt_deg = [0.0, 90.0]", "tilt_deg = [0.0]", 1))
    with pytest.raises(VehicleError) as ei:
        load_vehicle(_write(tmp_path, text))
    assert {"pv.cell_vmp_v", "rotors.tilt_deg"} <= {k for k, _ in ei.value.problems}, str(ei.value)
