"""Section VI solar-powered speed against the paper's published numbers."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightsw.physics import envelope as env
from flightsw.vehicle import PAPER_AIR_DENSITY_KG_M3, SHIPPED, load_vehicle

RHO = 1.2


# --- Eq. (28) cuboid, Fig. 8 -------------------------------------------------

def test_cuboid_quadrotor_full_top_7_9():
    # Brunel quadrotor, L/b = 3, eta 20 %, C_dmax 2: the paper prints 7.9 (7.937 rounded).
    v = env.cuboid_solar_speed_m_s(0.20, 3.0, rho_kg_m3=RHO)
    assert v == pytest.approx(7.9, rel=0.006)


def test_cuboid_quadrotor_updated_ratio_about_4():
    # (L/b)_updated = 2 A_PV / (C_d_new a b) = 2 x 0.47 / (1 x 2) = 0.47.
    ratio = env.updated_aspect_ratio(0.47, 2.0 * 1.0, cd=1.0, shape="cuboid")
    assert ratio == pytest.approx(0.47, abs=1e-12)
    v = env.cuboid_solar_speed_m_s(0.20, ratio, rho_kg_m3=RHO)
    # "about 4 m/s" was read off Fig. 8; Eq. (28) gives 4.28.
    assert 3.9 <= v <= 4.4


def test_quadrotor_file_reproduces_updated_case():
    e = env.vehicle_envelope(load_vehicle("brunel-quadrotor"))
    assert e["updated_aspect_ratio"] == pytest.approx(0.47, abs=0.005)
    assert 3.9 <= e["solar_speed_m_s"] <= 4.4
    assert e["full_coverage_solar_speed_m_s"] == pytest.approx(7.9, rel=0.006)
    assert e["plot_solar_speed_m_s"] == pytest.approx(e["solar_speed_m_s"], rel=1e-12)


# --- Eq. (29) ellipsoid, Fig. 9-10 -------------------------------------------

def test_ellipsoid_octorotor_full_top_5_07():
    assert env.ellipsoid_solar_speed_m_s(0.05, 2.5 / 1.6) == pytest.approx(5.07, abs=0.005)


def test_ellipsoid_octorotor_updated_about_2_5():
    a_pv = 26 * 0.076 * 0.305
    ratio = env.updated_aspect_ratio(a_pv, math.pi * 2.5 * 1.6 / 4, cd=1.0, shape="ellipsoid")
    assert ratio == pytest.approx(0.19, abs=0.005)
    assert env.ellipsoid_solar_speed_m_s(0.05, 0.19) == pytest.approx(2.5, rel=0.02)
    e = env.vehicle_envelope(load_vehicle("brunel-octorotor"))
    assert e["updated_aspect_ratio"] == pytest.approx(0.19, abs=0.005)
    assert e["solar_speed_m_s"] == pytest.approx(2.5, rel=0.02)
    assert e["full_coverage_solar_speed_m_s"] == pytest.approx(5.07, abs=0.005)


def test_trirotor_4_35_within_plot_reading_tolerance():
    # Eq. (29) with the file's values gives 4.39 m/s; the paper reports 4.35,
    # "by interpolating for eta = 8.9 % in the plot in Figure 9" (and L/D
    # rounded to 0.57), i.e. a reading off a plot: 1.5 % covers that reading.
    e = env.vehicle_envelope(load_vehicle("brunel-trirotor"))
    assert e["updated_aspect_ratio"] == pytest.approx(0.57, abs=0.005)
    assert e["solar_speed_m_s"] == pytest.approx(4.35, rel=0.015)
    assert e["solar_speed_m_s"] == pytest.approx(4.39, abs=0.005)


@pytest.mark.parametrize("eta, published", [(0.05, 16.8197), (0.10, 21.1915)])
def test_trirotor_low_drag_cases(eta, published):
    e = env.vehicle_envelope(load_vehicle("brunel-trirotor"), cd=0.005, eta=eta)
    assert e["updated_aspect_ratio"] == pytest.approx(57.1, abs=0.05)
    # The paper evaluated at the rounded (L/D)_updated = 57.1 ...
    assert env.ellipsoid_solar_speed_m_s(eta, 57.1) == pytest.approx(published, rel=2e-5)
    # ... the file's exact 57.14 differs by 0.03 %.
    assert e["solar_speed_m_s"] == pytest.approx(published, rel=1e-3)


def test_section7_sphere_5_5():
    e = env.vehicle_envelope(load_vehicle("section7-sphere"))
    assert e["solar_speed_m_s"] == pytest.approx(5.5, rel=0.002)
    assert env.ellipsoid_solar_speed_m_s(0.10, 1.0) == pytest.approx(5.5, rel=0.002)


# --- the air density the paper used -------------------------------------------

PUBLISHED = [
    # (speed m/s, eta, aspect ratio, plot C_dmax, tolerance on rho)
    (16.8197, 0.05, 57.1, 1.0, 0.001),    # given to 4 decimals
    (21.1915, 0.10, 57.1, 1.0, 0.001),
    (5.07, 0.05, 1.5625, 1.0, 0.005),     # 3 significant digits: +-0.1 % in v, +-0.3 % in rho
    (5.5, 0.10, 1.0, 1.0, 0.005),
    (7.9, 0.20, 3.0, 2.0, 0.02),          # 7.94 printed as 7.9: -0.5 % in v, +1.4 % in rho
]


@pytest.mark.parametrize("v, eta, ratio, cd_plot, tol", PUBLISHED)
def test_each_published_speed_implies_rho_1_20(v, eta, ratio, cd_plot, tol):
    rho = env.air_density_from_speed_kg_m3(v, eta=eta, aspect_ratio=ratio, cd_plot=cd_plot)
    assert rho == pytest.approx(1.20, rel=tol)


def test_rho_is_the_single_value_consistent_with_all_published_numbers():
    rhos = np.array([env.air_density_from_speed_kg_m3(v, eta=e, aspect_ratio=r, cd_plot=c) for v, e, r, c, _ in PUBLISHED])
    # The precise numbers pin rho to 1.200 to three decimals; the standard 1.225 is excluded.
    assert np.round(rhos[:2], 3).tolist() == [1.2, 1.2]
    assert np.all(np.abs(rhos - 1.225) > 0.005)
    assert env.PAPER_AIR_DENSITY_KG_M3 == PAPER_AIR_DENSITY_KG_M3 == 1.2
    for name in SHIPPED:
        assert load_vehicle(name).air_density_kg_m3 == pytest.approx(1.2)


# --- general relations ------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(
    eta=st.floats(0.01, 0.4), a_pv=st.floats(0.01, 20.0), area=st.floats(0.1, 20.0),
    cd=st.floats(0.005, 2.0), rho=st.floats(0.5, 1.4), shape=st.sampled_from(["cuboid", "ellipsoid"]),
)
def test_updated_ratio_reading_equals_general_formula(eta, a_pv, area, cd, rho, shape):
    ratio = env.updated_aspect_ratio(a_pv, area, cd=cd, shape=shape)
    fn = env.cuboid_solar_speed_m_s if shape == "cuboid" else env.ellipsoid_solar_speed_m_s
    v_plot = fn(eta, ratio, rho_kg_m3=rho, cd_max=env.PLOT_CD_MAX[shape])
    v_gen = env.solar_speed_m_s(eta * 1000.0 * a_pv, rho_kg_m3=rho, cd=cd, frontal_area_m2=area)
    assert v_plot == pytest.approx(v_gen, rel=1e-12)
    assert env.drag_power_w(v_gen, rho_kg_m3=rho, cd=cd, area_m2=area) == pytest.approx(eta * 1000.0 * a_pv, rel=1e-9)


@settings(max_examples=100, deadline=None)
@given(v1=st.floats(0.0, 100.0), dv=st.floats(1e-6, 50.0), rho=st.floats(0.1, 1.5),
       cd=st.floats(1e-3, 3.0), area=st.floats(1e-2, 50.0))
def test_drag_power_monotone_in_speed(v1, dv, rho, cd, area):
    p1 = env.drag_power_w(v1, rho_kg_m3=rho, cd=cd, area_m2=area)
    p2 = env.drag_power_w(v1 + dv, rho_kg_m3=rho, cd=cd, area_m2=area)
    assert p2 > p1 >= 0.0


@settings(max_examples=60, deadline=None)
@given(pg=st.floats(1.0, 2000.0), frac=st.floats(0.01, 0.99), mass=st.floats(1.0, 50.0),
       cd=st.floats(0.01, 2.0), area=st.floats(0.1, 10.0))
def test_acceleration_bound_is_the_power_balance(pg, frac, mass, cd, area):
    v_solar = env.solar_speed_m_s(pg, rho_kg_m3=RHO, cd=cd, frontal_area_m2=area)
    v = frac * v_solar
    a = env.acceleration_bound_m_s2(v, pg_w=pg, rho_kg_m3=RHO, cd=cd, area_m2=area, mass_kg=mass)
    # Fig. 11: 1/2 rho Cd A v^3 + m a v = P_g, a > 0 below v_solar.
    assert env.drag_power_w(v, rho_kg_m3=RHO, cd=cd, area_m2=area) + mass * a * v == pytest.approx(pg, rel=1e-9)
    assert a > 0
    # The inverse (speed bound at that acceleration) gives back v.
    assert env.speed_bound_m_s(a, pg_w=pg, rho_kg_m3=RHO, cd=cd, area_m2=area, mass_kg=mass) == pytest.approx(v, rel=1e-8)


def test_acceleration_bound_edges():
    kw = dict(pg_w=100.0, rho_kg_m3=RHO, cd=1.0, area_m2=1.0, mass_kg=10.0)
    v_solar = env.solar_speed_m_s(100.0, rho_kg_m3=RHO, cd=1.0, frontal_area_m2=1.0)
    assert env.acceleration_bound_m_s2(v_solar, **kw) == pytest.approx(0.0, abs=1e-9)
    assert env.acceleration_bound_m_s2(1.2 * v_solar, **kw) < 0
    assert env.acceleration_bound_m_s2(0.0, **kw) == math.inf
    a = env.acceleration_bound_m_s2(np.array([1.0, 2.0, 3.0]), **kw)
    assert a.shape == (3,) and np.all(np.diff(a) < 0)
    assert env.speed_bound_m_s(0.0, **kw) == pytest.approx(v_solar, rel=1e-9)
    # Avionics load lowers the speed; P_g below it gives 0.
    assert env.solar_speed_m_s(100.0, rho_kg_m3=RHO, cd=1.0, frontal_area_m2=1.0, avionics_w=20.0) < v_solar
    assert env.solar_speed_m_s(10.0, rho_kg_m3=RHO, cd=1.0, frontal_area_m2=1.0, avionics_w=20.0) == 0.0


def test_vehicle_envelope_overrides_and_errors():
    v = load_vehicle("section7-sphere")
    base = env.vehicle_envelope(v)
    assert base["pg_w"] == pytest.approx(0.10 * 1000 * math.pi * 1.25**2)
    half_g = env.vehicle_envelope(v, irradiance_w_m2=500.0)
    assert half_g["solar_speed_m_s"] == pytest.approx(base["solar_speed_m_s"] * 0.5 ** (1 / 3))
    bigger = env.vehicle_envelope(v, pv_area_m2=2 * v.pv.area_m2)
    assert bigger["solar_speed_m_s"] == pytest.approx(base["solar_speed_m_s"] * 2 ** (1 / 3))
    assert base["solar_speed_with_avionics_m_s"] < base["solar_speed_m_s"]
    rows = base["acceleration_bound"]
    assert len(rows) == 10 and rows[-1]["speed_m_s"] == pytest.approx(base["solar_speed_m_s"])
    with pytest.raises(ValueError, match="eta"):
        env.vehicle_envelope(v, eta=20.0)
    with pytest.raises(ValueError, match="cd"):
        env.vehicle_envelope(v, cd=-1.0)
    with pytest.raises(ValueError, match="unknown envelope override 'speed'"):
        env.vehicle_envelope(v, speed=3.0)
    with pytest.raises(ValueError, match="shape"):
        env.updated_aspect_ratio(1.0, 1.0, cd=1.0, shape="torus")
