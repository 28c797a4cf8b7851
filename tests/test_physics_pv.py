"""PV single-diode model, Eq. (18)-(20), and the Figure 6 cell."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from flightsw.physics import pv
from flightsw.vehicle import SHIPPED, load_vehicle

FIG6 = pv.FIG6_CELL


@pytest.fixture(scope="module")
def cell() -> pv.SingleDiode:
    return pv.fit_single_diode(FIG6["isc_a"], FIG6["voc_v"], FIG6["vmp_v"], FIG6["imp_a"], ideality=FIG6["ideality"])


def test_fig6_cell_operating_point(cell):
    vmp, imp, pmp = pv.max_power_point(cell)
    assert vmp == pytest.approx(0.58, rel=1e-4)
    assert imp == pytest.approx(5.93, rel=1e-4)
    # The paper prints 3.42 W for 5.93 A x 0.58 V (= 3.44 W): within its rounding.
    assert pmp == pytest.approx(3.42, rel=0.01)
    assert pmp == pytest.approx(0.58 * 5.93, rel=1e-6)
    # 22.5 % cell efficiency: 22.0 % on the full 125 mm square, 22.4 % on the pseudo-square wafer.
    assert 0.215 < pmp / (1000.0 * FIG6["area_m2"]) < 0.225
    assert pmp / (1000.0 * FIG6["wafer_area_m2"]) == pytest.approx(0.225, abs=0.002)
    assert pv.short_circuit_current_a(cell) == pytest.approx(FIG6["isc_a"], rel=1e-9)
    assert pv.open_circuit_voltage_v(cell) == pytest.approx(FIG6["voc_v"], rel=1e-9)


def test_fit_is_physical_and_solves_the_implicit_equation(cell):
    assert cell.rs_ohm > 0 and cell.rsh_ohm > 0 and cell.i0_a > 0
    assert cell.iph_a >= FIG6["isc_a"]  # I_ph = I_sc (1 + R_s/R_sh) + diode term at V = 0
    v = np.linspace(-0.2, 1.0, 301)
    i = pv.pv_current_a(cell, v)
    res = pv.diode_residual_a(cell, v, i)
    assert np.max(np.abs(res)) < 1e-10


def test_lambert_solution_matches_independent_root_finding(cell):
    # Bracketed bisection of the residual of Eq. (18)-(20) is an independent solver.
    for v in (0.0, 0.3, 0.55, 0.6, 0.67, 0.7, 0.9):
        f = lambda i: float(pv.diode_residual_a(cell, v, i))  # noqa: E731
        ref = brentq(f, -1e4, 1e2, xtol=1e-14)
        assert float(pv.pv_current_a(cell, v)) == pytest.approx(ref, abs=1e-9)


def test_fit_without_ideality_uses_infinite_shunt_and_matches_points():
    m = pv.fit_single_diode(6.28, 0.682, 0.58, 5.93)
    assert math.isinf(m.rsh_ohm) and 1.0 < m.ideality < 2.0
    vmp, imp, _ = pv.max_power_point(m)
    assert (vmp, imp) == (pytest.approx(0.58, rel=1e-4), pytest.approx(5.93, rel=1e-4))
    assert pv.open_circuit_voltage_v(m) == pytest.approx(0.682, rel=1e-9)


def test_fit_for_a_module_with_cells_series():
    m = pv.fit_single_diode(0.30, 8.5, 6.5, 0.25, ideality=1.5, cells_series=12)
    assert m.cells_series == 12
    vmp, imp, _ = pv.max_power_point(m)
    assert vmp == pytest.approx(6.5, rel=1e-4) and imp == pytest.approx(0.25, rel=1e-4)


@pytest.mark.parametrize("args, kw, match", [
    ((6.2, 0.68, 0.58, 5.93), {"ideality": 1.3}, "no physical single-diode fit"),
    ((6.2, 0.68, 0.70, 5.93), {}, "vmp_v"),
    ((6.2, 0.68, 0.58, 6.5), {}, "imp_a"),
    ((-1.0, 0.68, 0.58, 5.93), {}, "isc_a"),
    ((6.28, 0.682, 0.58, 5.93), {"ideality": 0.0}, "ideality"),
])
def test_fit_refuses_bad_datasheets(args, kw, match):
    with pytest.raises(ValueError, match=match):
        pv.fit_single_diode(*args, **kw)


@settings(max_examples=80, deadline=None)
@given(frac=st.floats(0.0, 1.0), g=st.floats(1.0, 1400.0), t=st.floats(-30.0, 90.0),
       ns=st.integers(1, 60), npar=st.integers(1, 8))
def test_current_bounded_and_monotone_on_0_voc(frac, g, t, ns, npar):
    m = dataclasses.replace(pv.fit_single_diode(6.28, 0.682, 0.58, 5.93, ideality=1.2),
                            cells_series=ns, strings_parallel=npar)
    voc = pv.open_circuit_voltage_v(m, irradiance_w_m2=g, cell_temp_c=t)
    isc = pv.short_circuit_current_a(m, irradiance_w_m2=g, cell_temp_c=t)
    v = np.linspace(0.0, voc, 64)
    i = pv.pv_current_a(m, v, irradiance_w_m2=g, cell_temp_c=t)
    assert np.all(np.isfinite(i))
    assert np.all((i >= 0.0) & (i <= isc))
    assert np.all(np.diff(i) <= 1e-12 * isc)
    vi = frac * voc
    ii = pv.pv_current_a(m, vi, irradiance_w_m2=g, cell_temp_c=t)
    assert 0.0 <= ii <= isc


@settings(max_examples=60, deadline=None)
@given(v=st.floats(-50.0, 1e5), rs=st.sampled_from([0.0, 1e-12, 1e-6, 1e-3, 0.5]),
       rsh=st.sampled_from([1e-2, 1.0, 1e3, 1e9, math.inf]))
def test_never_nan_far_beyond_voc_for_any_resistances(v, rs, rsh):
    m = pv.SingleDiode(iph_a=6.0, i0_a=1e-9, rs_ohm=rs, rsh_ohm=rsh, ideality=1.2)
    i = pv.pv_current_a(m, np.array([v, 0.0, 0.5]))
    assert np.all(np.isfinite(i))
    assert pv.open_circuit_voltage_v(m) >= 0.0
    # Monotone in V everywhere (a diode + resistors is a passive decreasing curve).
    grid = np.linspace(-1.0, 3.0, 200)
    assert np.all(np.diff(pv.pv_current_a(m, grid)) <= 1e-9)


def test_series_parallel_scaling(cell):
    arr = dataclasses.replace(cell, cells_series=36, strings_parallel=4)
    v_cell = np.linspace(0.0, 0.68, 50)
    assert np.allclose(pv.pv_current_a(arr, 36 * v_cell), 4 * pv.pv_current_a(cell, v_cell), rtol=1e-12, atol=1e-12)
    assert pv.open_circuit_voltage_v(arr) == pytest.approx(36 * pv.open_circuit_voltage_v(cell))
    assert pv.max_power_point(arr)[2] == pytest.approx(144 * pv.max_power_point(cell)[2], rel=1e-6)


def test_temperature_and_irradiance_dependence(cell):
    vocs = [pv.open_circuit_voltage_v(cell, cell_temp_c=t) for t in (0.0, 25.0, 50.0, 75.0)]
    assert np.all(np.diff(vocs) < 0)
    dvoc_dt = (vocs[2] - vocs[1]) / 25.0
    assert -2.5e-3 < dvoc_dt < -1.5e-3  # crystalline Si: about -2 mV/K per cell
    isc25 = pv.short_circuit_current_a(cell)
    isc50 = pv.short_circuit_current_a(cell, cell_temp_c=50.0)
    assert isc50 / isc25 - 1 == pytest.approx(cell.temp_coeff_isc_per_k * 25.0, rel=0.02)
    assert pv.max_power_point(cell, cell_temp_c=60.0)[2] < pv.max_power_point(cell)[2]
    # Isc proportional to irradiance; no light, no power.
    assert pv.short_circuit_current_a(cell, irradiance_w_m2=500.0) == pytest.approx(0.5 * isc25, rel=1e-6)
    assert pv.max_power_point(cell, irradiance_w_m2=0.0) == (0.0, 0.0, 0.0)
    assert pv.short_circuit_current_a(cell, irradiance_w_m2=-10.0) == 0.0


def test_iv_curve(cell):
    v, i, p = pv.iv_curve(cell, irradiance_w_m2=800.0, cell_temp_c=40.0, n=101)
    assert v.shape == i.shape == p.shape == (101,)
    assert v[0] == 0.0 and v[-1] == pytest.approx(pv.open_circuit_voltage_v(cell, irradiance_w_m2=800.0, cell_temp_c=40.0))
    assert np.allclose(p, v * i)
    assert i[-1] == pytest.approx(0.0, abs=1e-9)
    assert p.max() <= pv.max_power_point(cell, irradiance_w_m2=800.0, cell_temp_c=40.0)[2] + 1e-9


@pytest.mark.parametrize("name", SHIPPED)
def test_array_model_derated_to_eta_g_a(name):
    v = load_vehicle(name)
    m = pv.array_model(v)
    assert m.cells_series == v.pv.cells_series and m.strings_parallel == v.pv.strings_parallel
    _, _, pmp = pv.max_power_point(m)
    assert pmp == pytest.approx(v.pv.efficiency * 1000.0 * v.pv.area_m2, rel=1e-6)
    assert pmp == pytest.approx(v.solar_power_w, rel=1e-6)
    k = pv.pv_derate_factor(v)
    assert 0.0 < k <= 1.0
    bare = pv.array_model(v, derate=False)
    # Derate scales current only: same V_oc, current x k everywhere.
    assert pv.open_circuit_voltage_v(m) == pytest.approx(pv.open_circuit_voltage_v(bare), rel=1e-9)
    vv = np.linspace(0.0, pv.open_circuit_voltage_v(bare), 20)
    assert np.allclose(pv.pv_current_a(m, vv), k * pv.pv_current_a(bare, vv), rtol=1e-9, atol=1e-9)


def test_cell_temperature():
    assert pv.cell_temperature_c(20.0, 0.0) == pytest.approx(20.0)
    hot = pv.cell_temperature_c(20.0, 1000.0, 0.0)
    windy = pv.cell_temperature_c(20.0, 1000.0, 8.0)
    assert hot > windy > 20.0
    assert hot == pytest.approx(60.0)  # 20 + 1000/25


def test_incidence_factor():
    assert pv.incidence_factor(math.pi / 2, 0.0, 0.0, 0.0, 0.0) == pytest.approx(1.0)
    assert pv.incidence_factor(math.pi / 6, 0.0, 0.0, 0.0, 1.0) == pytest.approx(0.5)  # level panel: sin(elevation)
    # Nose-down pitch toward a northern sun at 45 deg faces the panel straight at it.
    assert pv.incidence_factor(math.pi / 4, 0.0, 0.0, -math.pi / 4, 0.0) == pytest.approx(1.0)
    assert pv.incidence_factor(math.pi / 4, 0.0, 0.0, math.pi / 4, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert pv.incidence_factor(-0.1, 0.0, 0.0, 0.0, 0.0) == 0.0  # night
    assert pv.incidence_factor(0.3, 0.0, math.pi, 0.0, 0.0) == 0.0  # upside down
    arr = pv.incidence_factor(np.array([0.2, 0.8, 1.4]), 0.0, 0.0, 0.0, 0.0)
    assert np.allclose(arr, np.sin([0.2, 0.8, 1.4]))


def test_bad_inputs_are_named(cell):
    with pytest.raises(ValueError, match="voltage_v"):
        pv.pv_current_a(cell, float("nan"))
    with pytest.raises(ValueError, match="cell_temp_c"):
        pv.pv_current_a(cell, 0.3, cell_temp_c=-300.0)
    with pytest.raises(ValueError, match="i0_a"):
        pv.SingleDiode(iph_a=1.0, i0_a=0.0, rs_ohm=0.0, rsh_ohm=1.0, ideality=1.0)
