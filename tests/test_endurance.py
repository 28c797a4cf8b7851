"""Issue 17: the diurnal energy model and the perpetual-flight OUQ certificate.

Checks against things flightsw did not write: pvlib's own transposition + PVWatts + Faiman chain at
1-minute resolution, the closed-form irradiance of a sphere, a step-by-step battery loop, hand-made
power profiles whose margins are known exactly, and brute-force / Monte Carlo searches over
admissible measures for the OUQ bound.
"""
from __future__ import annotations

import datetime as dt
import json
import math

import numpy as np
import pytest

pvlib = pytest.importorskip("pvlib")
import pandas as pd  # noqa: E402

from flightsw.endurance import battery, geometry, margins  # noqa: E402
from flightsw.endurance.certificate import Uncertainty, certify, largest_airspeed  # noqa: E402
from flightsw.endurance.model import EnduranceError, simulate, spec_from_vehicle  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402

BRUNEL = dict(lat_deg=51.5, lon_deg=-0.47)


def _pvlib_daily_energy_wh(facets, *, lat, lon, date, eta, mppt, gamma, temp_air, wind, albedo=0.2, turb=3.0):
    """pvlib end to end at 1-minute resolution: clear sky, isotropic POA per facet, Faiman, PVWatts DC."""
    start = pd.Timestamp(dt.datetime(date.year, date.month, date.day, tzinfo=dt.timezone.utc)) \
        + pd.Timedelta(hours=12 - lon / 15.0)
    times = pd.date_range(start + pd.Timedelta(seconds=30), periods=1440, freq="60s")
    loc = pvlib.location.Location(lat, lon, tz="UTC", altitude=0.0)
    sp = loc.get_solarposition(times)
    cs = loc.get_clearsky(times, model="ineichen", solar_position=sp, linke_turbidity=turb)
    col = lambda x: np.asarray(x, dtype=float)[None, :]      # noqa: E731 - facets x times, one pvlib call
    poa = pvlib.irradiance.get_total_irradiance(facets.tilt_deg[:, None], facets.azimuth_deg[:, None],
                                                col(sp["apparent_zenith"]), col(sp["azimuth"]), col(cs["dni"]),
                                                col(cs["ghi"]), col(cs["dhi"]), albedo=albedo, model="isotropic")
    g = np.clip(np.nan_to_num(np.asarray(poa["poa_global"], dtype=float)), 0.0, None)
    tc = pvlib.temperature.faiman(g, temp_air, wind)
    pdc0 = eta / mppt * 1000.0 * facets.area_m2[:, None]      # PVWatts: pdc0 at 1000 W/m^2, 25 C
    total = np.sum(np.asarray(pvlib.pvsystem.pvwatts_dc(g, tc, pdc0, gamma)), axis=0)
    return float(np.sum(mppt * total) * 60.0 / 3600.0)


@pytest.mark.parametrize("name,date,lat,lon", [
    ("brunel-quadrotor", dt.date(2025, 6, 21), 51.5, -0.47),       # flat top
    ("brunel-octorotor", dt.date(2025, 3, 20), 40.0, -3.7),        # curved top
    ("brunel-trirotor", dt.date(2025, 1, 15), -33.9, 151.2),        # curved top, southern summer
    ("section7-sphere", dt.date(2025, 12, 21), 51.5, -0.47),        # sphere, Brunel in winter
    ("section7-sphere", dt.date(2025, 6, 21), 51.5, -0.47),         # sphere, Brunel in summer
])
def test_daily_pv_energy_matches_pvlib_within_1_percent(name, date, lat, lon):
    v = load_vehicle(name)
    s = spec_from_vehicle(v, lat_deg=lat, lon_deg=lon, date=date, days=1, step_s=600, airspeed_m_s=2.0)
    r = simulate(s)
    fac = geometry.facets_for(s.pv_geometry, s.pv_area_m2, length_m=s.hull_length_m, width_m=s.hull_width_m,
                              height_m=s.hull_height_m)
    ref = _pvlib_daily_energy_wh(fac, lat=lat, lon=lon, date=date, eta=s.eta, mppt=s.mppt_efficiency,
                                 gamma=s.gamma_per_k, temp_air=s.temp_air_c, wind=2.0)
    assert r.energy_in_j() / 3600.0 == pytest.approx(ref, rel=0.01)


def test_sphere_collects_dni_times_cross_section_from_any_direction_plus_closed_form_diffuse():
    a = 4.908738521234052
    f = geometry.sphere_facets(a)
    times = pd.date_range("2025-06-21 03:00", periods=40, freq="30min", tz="UTC")
    loc = pvlib.location.Location(51.5, -0.47, tz="UTC", altitude=0.0)
    sp = loc.get_solarposition(times)
    cs = loc.get_clearsky(times, model="ineichen", solar_position=sp, linke_turbidity=3.0)

    class Sun:
        zenith_deg = np.asarray(sp["apparent_zenith"])
        azimuth_deg = np.asarray(sp["azimuth"])
        dni_w_m2, ghi_w_m2, dhi_w_m2 = (np.asarray(cs[k]) for k in ("dni", "ghi", "dhi"))
    s = geometry.irradiance_sums(f, Sun, albedo=0.2, temp_air_c=15.0, wind_m_s=2.0)
    up = Sun.zenith_deg < 90
    # direct part: DNI * A whatever the sun's direction (projected area of a sphere)
    np.testing.assert_allclose(s.s1_direct_w[up], Sun.dni_w_m2[up] * a, rtol=3e-3, atol=1e-6)
    # isotropic sky and ground on a full sphere: 2 DHI A + 2 albedo GHI A (integral of (1 +- cos)/2)
    closed = a * (Sun.dni_w_m2 * up + 2 * Sun.dhi_w_m2 + 2 * 0.2 * Sun.ghi_w_m2)
    np.testing.assert_allclose(s.s1_w[up], closed[up], rtol=3e-3)


def test_battery_closed_form_equals_step_loop_and_conserves_energy():
    rng = np.random.default_rng(3)
    d = rng.normal(0, 50.0, size=(5, 300))
    cap = np.array([400.0, 800.0, 1e9, 300.0, 650.0])
    e0 = 0.7 * cap
    e = battery.energy_j(d, capacity_j=cap, initial_j=e0)
    for i in range(5):
        x, ref = e0[i], [e0[i]]
        for dk in d[i]:
            x = min(cap[i], x + dk)
            ref.append(x)
        np.testing.assert_allclose(e[i], ref, rtol=1e-13, atol=1e-6)
    cur = battery.curtailed_j(d, capacity_j=cap, initial_j=e0)
    np.testing.assert_allclose(e[:, -1], e0 + d.sum(axis=1) - cur[:, -1], rtol=1e-12, atol=1e-6)   # E_end = E_0 + in - out - curtailed
    assert cur[2, -1] == pytest.approx(0.0)          # an unbounded battery curtails nothing


def test_lossless_day_energy_balance_identity():
    v = load_vehicle("section7-sphere")
    s = spec_from_vehicle(v, **BRUNEL, date=dt.date(2025, 12, 21), days=2, step_s=900, airspeed_m_s=1.0,
                          charge_efficiency=1.0, discharge_efficiency=1.0, charge_power_max_w=1e6,
                          battery_wh=1e6, initial_soc=0.5)
    r = simulate(s)
    de = (r.soc[-1] - r.soc[0]) * r.capacity_j
    assert de == pytest.approx(np.sum(r.pg_w - r.pc_w) * s.step_s, rel=1e-9)


def test_margins_of_a_square_wave_day_are_exact():
    step = 600.0
    t_mid = (np.arange(144) + 0.5) * step          # one day from 06:00: 12 h of sun, 12 h of night
    pg = np.where(t_mid < 12 * 3600, 300.0, 0.0)
    pc = np.full_like(pg, 100.0)
    cap = 3600.0 * 2000.0
    d = battery.stored_power_w(pg - pc, charge_efficiency=1.0, discharge_efficiency=1.0, charge_power_max_w=1e9) * step
    e = battery.energy_j(d, capacity_j=cap, initial_j=0.5 * cap)
    m = margins.compute_margins(t_mid_s=t_mid, step_s=step, energy_j=e, capacity_j=cap, pg_w=pg, pc_w=pc)
    # +200 W from SoC 0.5 fills 1000 Wh in 5 h; full until the evening crossing at 12 h (found by
    # interpolating between step midpoints: within half a step of the true edge)
    assert m.days[0].full_at_s == pytest.approx(5 * 3600.0)
    assert m.days[0].charge_margin_s == pytest.approx(12 * 3600.0 - 5 * 3600.0, abs=step / 2)
    assert m.min_soc == pytest.approx(0.4)        # 100 W for 12 h from full: 2000 - 1200 Wh
    assert m.balance_closes is False               # ends at 0.4 < 0.5


def test_margins_excess_time_is_energy_at_morning_over_consumption():
    step = 600.0
    t_mid = (np.arange(144) + 0.5) * step          # from 18:00: 12 h night then day
    pg = np.where(t_mid >= 12 * 3600, 400.0, 0.0)
    pc = np.full_like(pg, 50.0)
    cap = 3600.0 * 1000.0
    d = battery.stored_power_w(pg - pc, charge_efficiency=1.0, discharge_efficiency=1.0, charge_power_max_w=1e9) * step
    e = battery.energy_j(d, capacity_j=cap, initial_j=cap)
    m = margins.compute_margins(t_mid_s=t_mid, step_s=step, energy_j=e, capacity_j=cap, pg_w=pg, pc_w=pc)
    # 1000 Wh - 600 Wh at the morning crossing; 400 Wh / 50 W = 8 h
    assert m.excess_time_s / 3600.0 == pytest.approx(8.0, abs=0.1)


def _spec(**kw):
    v = load_vehicle("section7-sphere")
    base = dict(date=dt.date(2025, 6, 21), days=2, step_s=3600, airspeed_m_s=2.0, initial_soc=0.8, reserve_soc=0.2)
    base.update(kw)
    return spec_from_vehicle(v, **BRUNEL, **base)


UNC = {"clearness": Uncertainty(0.3, 1.0, 0.75), "consumption_factor": Uncertainty(0.9, 1.2),
       "eta": Uncertainty(0.09, 0.11), "battery_wh": Uncertainty(420.0, 444.0)}


def _fails(spec, **x):
    from flightsw.endurance.model import min_soc
    return min_soc(spec, **x) < spec.reserve_soc


@pytest.mark.parametrize("wind", [1.6, 1.9, 2.2])
def test_certificate_matches_brute_force_over_two_point_measures(wind):
    s = _spec(airspeed_m_s=wind)
    c = certify(s, UNC, thorough=False)
    assert c.result.certified_upper and c.result.tolerance <= 1e-3
    # brute force: every two-point clearness measure with mean 0.75 on a grid, the others at the worst corner
    a = np.linspace(0.3, 0.75, 91)
    b = np.linspace(0.75, 1.0, 51)
    A, B = np.meshgrid(a, b, indexing="ij")
    with np.errstate(invalid="ignore", divide="ignore"):
        p = np.where(B > A, (B - 0.75) / (B - A), 1.0)      # weight on a
    worst = dict(consumption_factor=1.2, eta=0.09, battery_wh=420.0)
    fa = _fails(s, clearness=A.ravel(), **{k: np.full(A.size, v) for k, v in worst.items()}).reshape(A.shape)
    fb = _fails(s, clearness=B.ravel(), **{k: np.full(A.size, v) for k, v in worst.items()}).reshape(A.shape)
    pof = p * fa + (1 - p) * fb
    assert pof.max() <= c.upper + 1e-9                     # no admissible measure beats U
    assert pof.max() >= c.upper - 0.02                     # and the grid gets close to it
    # Monte Carlo over random admissible product measures (two points for every input)
    rng = np.random.default_rng(0)
    for _ in range(200):
        xs = {}
        for k, u in UNC.items():
            m = u.mean if u.mean is not None else rng.uniform(u.lower, u.upper)
            lo, hi = rng.uniform(u.lower, m), rng.uniform(m, u.upper)
            w = (hi - m) / (hi - lo) if hi > lo else 1.0
            xs[k] = ((lo, hi), (w, 1 - w))
        names = list(xs)
        grid = np.array(np.meshgrid(*[xs[n][0] for n in names], indexing="ij")).reshape(len(names), -1)
        wts = np.prod(np.array(np.meshgrid(*[xs[n][1] for n in names], indexing="ij")).reshape(len(names), -1), axis=0)
        f = _fails(s, **{n: grid[i] for i, n in enumerate(names)})
        assert float(np.dot(wts, f)) <= c.upper + 1e-9


def test_largest_wind_is_certified_and_consistent():
    s = _spec()
    r = largest_airspeed(s, UNC, epsilon=0.0, bracket=(0.0, 5.0), tol=0.02)
    assert r.value is not None and r.certified
    below = certify(s.replace(airspeed_m_s=r.value), UNC, thorough=False)
    above = certify(s.replace(airspeed_m_s=r.value + 0.05), UNC, thorough=False)
    assert below.upper == 0.0 and above.upper > 0.0


def test_example_problem_file_and_key_errors(tmp_path):
    from pathlib import Path

    from flightsw.ouq.problems import ProblemError, load_problem
    ex = Path(__file__).resolve().parents[1] / "examples" / "ouq" / "endurance_section7_sphere.toml"
    p = load_problem(ex)
    assert p.response.name == "endurance_soc_deficit"
    bad = tmp_path / "bad.toml"
    bad.write_text(ex.read_text().replace("lat_deg = 51.5", "lat_deg = 95.0"))
    with pytest.raises(ProblemError, match=r"constants\.lat_deg"):
        load_problem(bad)
    bad.write_text(ex.read_text().replace("[inputs.battery_wh]", "[inputs.albedo]"))
    with pytest.raises(ProblemError, match=r"inputs\.albedo: must be a constant"):
        load_problem(bad)
    with pytest.raises(EnduranceError, match="reserve_soc"):
        _spec(reserve_soc=1.5)


def test_cli_json_and_bad_input(capsys):
    from flightsw.cli import main
    rc = main(["endurance", "--days", "1", "--step", "3600", "--profile", "station:1", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["nominal"]["perpetual"] in (True, False)
    assert out["certificate"]["bracket_width"] <= 1e-3
    assert math.isfinite(out["largest_airspeed"]["value"])
    assert main(["endurance", "--lat", "91"]) == 2
    assert "lat_deg" in capsys.readouterr().err


def test_declared_monotone_signs_hold_on_the_model():
    from flightsw.endurance.response import SIGNS
    s = _spec(airspeed_m_s=1.9)
    nominal = dict(clearness=0.15, consumption_factor=1.0, eta=0.05, battery_wh=432.0)   # dull: all four matter
    lo = dict(clearness=0.02, consumption_factor=0.5, eta=0.01, battery_wh=100.0)
    hi = dict(clearness=1.0, consumption_factor=1.2, eta=0.11, battery_wh=444.0)
    from flightsw.endurance.model import min_soc
    for k in nominal:
        grid = np.linspace(lo[k], hi[k], 25)
        kw = {n: np.full(grid.size, v) for n, v in nominal.items()}
        kw[k] = grid
        deficit = s.reserve_soc - min_soc(s, **kw)
        diffs = np.diff(deficit)
        assert np.all(SIGNS[k] * diffs >= -1e-12), k      # the declared direction, never the other
        assert np.any(SIGNS[k] * diffs > 0), k
