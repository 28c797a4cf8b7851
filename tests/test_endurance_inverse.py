"""Issue 17: the inverse questions of the perpetual-flight certificate (largest cruise speed, the
window of start dates at a latitude) and the latitude x day-of-year map, each checked against
certificates computed directly at and just beyond the answer."""
from __future__ import annotations

import datetime as dt
import json

import pytest

pytest.importorskip("pvlib")

from flightsw.endurance.certificate import Uncertainty, certify, date_window, largest_airspeed, perpetual_map  # noqa: E402
from flightsw.endurance.model import spec_from_vehicle  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402

UNC = {"clearness": Uncertainty(0.3, 1.0, 0.75), "consumption_factor": Uncertainty(0.9, 1.2),
       "eta": Uncertainty(0.09, 0.11), "battery_wh": Uncertainty(420.0, 444.0)}


def _spec(**kw):
    base = dict(lat_deg=51.5, lon_deg=-0.47, date=dt.date(2025, 6, 21), days=1, step_s=3600, airspeed_m_s=1.8,
                reserve_soc=0.2)
    base.update(kw)
    return spec_from_vehicle(load_vehicle("section7-sphere"), **base)


def test_date_window_ends_hold_and_the_days_beyond_fail():
    s = _spec()
    w = date_window(s, UNC, epsilon=0.0)
    assert w["solstice_ok"] and not w["all_year"]
    early, late = dt.date.fromisoformat(w["earliest"]), dt.date.fromisoformat(w["latest"])
    assert early < dt.date(2025, 6, 21) < late and w["days"] == (late - early).days + 1
    one = dt.timedelta(days=1)
    for d, ok in ((early, True), (late, True), (early - one, False), (late + one, False)):
        assert certify(s.replace(date=d), UNC, thorough=False).holds is ok, d
    assert not certify(s.replace(date=dt.date(2025, 12, 21)), UNC, thorough=False).holds   # winter: no


def test_largest_cruise_speed_with_two_mean_constraints_is_certified_by_the_bracket():
    s = _spec(profile="cruise", days=2, airspeed_m_s=1.0)
    unc = dict(UNC, consumption_factor=Uncertainty(0.9, 1.2, 1.0))
    eps = 0.2
    r = largest_airspeed(s, unc, epsilon=eps, bracket=(0.0, 5.0), tol=0.01)
    assert r.value is not None and 0.5 < r.value < 5.0 and r.certified
    at = certify(s.replace(airspeed_m_s=r.value), unc, epsilon=eps, thorough=False)
    beyond = certify(s.replace(airspeed_m_s=r.value + 0.02), unc, epsilon=eps, thorough=False)
    assert at.holds and at.result.tolerance <= 1e-3
    assert beyond.result.upper_bound > eps            # attained by an admissible scenario: truly not certified
    # the mean constraint on the consumption matters at epsilon > 0: the bounds-only answer is lower
    r1 = largest_airspeed(s, UNC, epsilon=eps, bracket=(0.0, 5.0), tol=0.01)
    assert r1.value < r.value


def test_perpetual_map_matches_direct_certificates_and_the_seasons():
    s = _spec()
    grid = perpetual_map(s, UNC, lats_deg=[0.0, 51.5], days_of_year=[172, 355])
    assert grid["certified_perpetual"][1] == [True, False]        # Brunel: June yes, December no
    for i, lat in enumerate(grid["lat_deg"]):
        for j, doy in enumerate(grid["day_of_year"]):
            d = dt.date(2025, 1, 1) + dt.timedelta(days=doy - 1)
            c = certify(s.replace(lat_deg=lat, date=d), UNC, thorough=False)
            assert grid["upper_bound_max"][i][j] == c.result.upper_bound_max
            assert grid["certified_perpetual"][i][j] is c.holds


def test_cli_plot_writes_the_map(tmp_path, capsys):
    from flightsw.cli import main
    rc = main(["endurance", "--days", "1", "--step", "3600", "--profile", "station:1.8", "--inverse", "none",
               "--plot", str(tmp_path), "--map-step", "70,180", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert (tmp_path / "map.png").stat().st_size > 1000 and str(tmp_path / "map.png") in out["plots"]
    assert out["map"]["lat_deg"] == [-70.0, 0.0, 70.0] and out["map"]["day_of_year"] == [1, 181, 361]
    with pytest.raises(SystemExit) as exc:                          # argparse: a usage error
        main(["endurance", "--plot", str(tmp_path), "--map-step", "0,14"])
    assert exc.value.code == 2 and "--map-step" in capsys.readouterr().err
