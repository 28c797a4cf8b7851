"""``flightsw envelope`` end to end: JSON output, overrides, plots, bad input."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from flightsw.cli import main
from flightsw.vehicle import shipped_vehicle_path


def _json(capsys, *argv: str) -> dict:
    assert main(["envelope", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_trirotor_and_units_in_keys(capsys):
    out = _json(capsys, "--vehicle", "brunel-trirotor")
    assert out["solar_speed_m_s"] == pytest.approx(4.39, abs=0.005)
    assert out["pg_w"] == pytest.approx(0.089 * 1000 * 0.432)
    for key in ("pg_w", "pv_area_m2", "frontal_area_m2", "irradiance_w_m2", "air_density_kg_m3"):
        assert key in out
    row = out["acceleration_bound"][0]
    assert set(row) == {"speed_m_s", "accel_m_s2"} and row["accel_m_s2"] > 0


def test_overrides_reproduce_paper_low_drag_cases(capsys):
    assert _json(capsys, "--vehicle", "brunel-trirotor", "--cd", "0.005", "--eta", "0.05")["solar_speed_m_s"] == \
        pytest.approx(16.82, abs=0.01)
    assert _json(capsys, "--vehicle", "brunel-trirotor", "--cd", "0.005", "--eta", "0.10")["solar_speed_m_s"] == \
        pytest.approx(21.19, abs=0.01)
    # Cuboid full top face at 20 %: --pv-area 6 m^2 with the plot's C_dmax 2 gives the paper's 7.9.
    out = _json(capsys, "--vehicle", "brunel-quadrotor", "--pv-area", "6", "--cd", "2")
    assert out["solar_speed_m_s"] == pytest.approx(7.9, rel=0.006)
    out = _json(capsys, "--vehicle", "section7-sphere", "--irradiance", "0")
    assert out["solar_speed_m_s"] == 0.0 and out["acceleration_bound"] == []


def test_text_output_from_a_file_path(capsys):
    assert main(["envelope", "--vehicle", str(shipped_vehicle_path("section7-sphere"))]) == 0
    text = capsys.readouterr().out
    assert "solar speed        5.503 m/s" in text


def test_plots_written(tmp_path, capsys):
    out = _json(capsys, "--vehicle", "brunel-octorotor", "--plot", str(tmp_path / "figs"))
    names = sorted(Path(p).name for p in out["plots"])
    assert names == ["fig08_cuboid_solar_speed.png", "fig09_ellipsoid_solar_speed.png",
                     "fig10_ellipsoid_solar_speed_wide.png", "fig11_acceleration_bound.png"]
    for p in out["plots"]:
        data = Path(p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_bad_vehicle_file_exit_2_names_key(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(shipped_vehicle_path("brunel-quadrotor").read_text().replace("drag_coefficient = 1.0", "drag_coefficient = -1.0"))
    assert main(["envelope", "--vehicle", str(p)]) == 2
    err = capsys.readouterr().err
    assert "hull.drag_coefficient" in err and "must be > 0" in err


@pytest.mark.parametrize("argv, word", [
    (["--eta", "20"], "--eta"),
    (["--cd", "0"], "--cd"),
    (["--pv-area", "-1"], "--pv-area"),
    (["--irradiance", "nan"], "--irradiance"),
])
def test_bad_options_exit_2(capsys, argv, word):
    assert main(["envelope", "--vehicle", "brunel-trirotor", *argv]) == 2
    assert word in capsys.readouterr().err


def test_console_entry_point_subprocess():
    r = subprocess.run([sys.executable, "-m", "flightsw", "envelope", "--vehicle", "section7-sphere", "--json"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["solar_speed_m_s"] == pytest.approx(5.5, rel=0.002)
    r = subprocess.run([sys.executable, "-m", "flightsw", "envelope", "--vehicle", "no-such-vehicle"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such vehicle" in r.stderr
