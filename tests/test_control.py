"""Closed loop, gain maps, selection, Table 1 and retiming (flightsw.control)."""
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from flightsw.control.closed_loop import (
    PlantParams, SimConfig, figure12, reference_by_name, simulate_batch, simulate_pair_scipy,
)
from flightsw.control.gain_map import compute_gain_map
from flightsw.control.retiming import (
    RetimeLimits, Waypoint, accel_bound_m_s2, leg_peak_pnon, limits_for_vehicle, retime_mission,
    solar_speed_m_s,
)
from flightsw.control.selection import PerformanceBounds, admissible_mask, check_gains, select_gains
from flightsw.vehicle import load_vehicle

VEHICLE = load_vehicle("section7-sphere")
PLANT = PlantParams.from_vehicle(VEHICLE)
SHORT = SimConfig(t_end_s=8.0)


def test_plant_from_section7_vehicle():
    assert PLANT.pg_w == pytest.approx(0.1 * 1000 * math.pi * 1.25**2)
    assert PLANT.mass_kg == 11.3
    assert PLANT.drag_k == pytest.approx(0.5 * 1.2 * 1.0 * math.pi * 1.25**2)


@pytest.mark.parametrize("ref,limit", [("step", None), ("Z2", None), ("ramp1", None), ("Z5", None),
                                       ("step", 150.0)])
def test_batch_equals_per_pair_solve_ivp(ref, limit):
    plant = PlantParams.from_vehicle(VEHICLE, force_limit_n=limit)
    pairs = [(100.0, 100.0, 0.0), (900.0, 20.0, 0.0), (300.0, 600.0, 5.0), (40.0, 5.0, 1.0)]
    kp, kd, ki = (np.array(c) for c in zip(*pairs))
    batch = simulate_batch(kp, kd, ki, reference=ref, plant=plant, config=SHORT)
    for i, (a, b, c) in enumerate(pairs):
        base = simulate_pair_scipy(a, b, c, reference=ref, plant=plant, config=SHORT).at(())
        got = batch.at(i)
        assert got["max_pnon"] == pytest.approx(base["max_pnon"], rel=0.01, abs=1e-6)
        for k in ("max_position_m", "overshoot_m", "max_speed_m_s", "max_force_n"):
            assert got[k] == pytest.approx(base[k], rel=0.01, abs=1e-4), k
        for k in ("rise_time_s", "settling_time_s"):
            if math.isfinite(base[k]) or math.isfinite(got[k]):
                assert got[k] == pytest.approx(base[k], abs=0.02), k


def test_physics_of_the_loop():
    # P_non grows with k_P and falls with k_D (Fig. 23); overshoot falls with k_D (Fig. 24)
    kp = np.array([200.0, 800.0, 800.0])
    kd = np.array([50.0, 50.0, 500.0])
    m = simulate_batch(kp, kd, reference="step", plant=PLANT, config=SHORT)
    assert m.max_pnon[1] > m.max_pnon[0] and m.max_pnon[1] > m.max_pnon[2]
    assert m.overshoot_m[1] > m.overshoot_m[2]
    with pytest.raises(ValueError, match="kd_f"):
        simulate_batch(1.0, -1.0, plant=PLANT)
    with pytest.raises(ValueError, match="Z9"):
        figure12("Z9")
    assert reference_by_name("ramp5").rate_m_s(1.0) == 5.0


def test_table1_and_kp_kd_100_are_admissible():
    bounds = PerformanceBounds()
    checks = check_gains([("step", 122.8, 10.8, 150.8, "step"), ("ramp", 122.8, 10.8, 150.8, "ramp1"),
                          ("100/100", 100.0, 0.0, 100.0, "step")], bounds, plant=PLANT, config=SimConfig(t_end_s=10))
    for c in checks:
        assert c.metrics["max_pnon"] <= 1.0, c.label
        assert c.self_powered and c.admissible, c.label
    step100 = checks[2].metrics
    assert step100["overshoot_m"] < 1e-3          # "no overshoot" (Section VIII)
    assert step100["max_position_m"] <= 1.6       # the 1.6 m displacement bound


def test_gain_map_selection_small_grid():
    g = compute_gain_map(13, 1000, 1000, plant=PLANT, config=SHORT)
    assert g.pnon().shape == (13, 13)
    sel = select_gains(g, PerformanceBounds())
    assert sel.count > 0 and sel.recommended is not None
    r = sel.recommended
    assert r["max_pnon"] <= 1.0 and r["overshoot_m"] <= 0.6 and r["max_speed_m_s"] >= 1.0
    assert "P_non" in sel.reason
    mask_hi, _ = admissible_mask(g, pg_w=PLANT.pg_w)
    mask_lo, _ = admissible_mask(g, pg_interval=(0.3 * PLANT.pg_w, PLANT.pg_w))
    assert mask_lo.sum() < mask_hi.sum() and not (mask_lo & ~mask_hi).any()
    for prefer in ("margin", "fast"):
        s = select_gains(g, prefer=prefer)
        row, col = g.index_of(s.recommended["kp_f"], s.recommended["kd_f"])
        assert mask_hi[row, col]
    assert select_gains(g, prefer="margin").recommended["max_pnon"] <= r["max_pnon"]


def test_cli_gains_map_and_table1(tmp_path, capsys):
    from flightsw.cli import main

    assert main(["gains", "map", "--n", "9", "--t-end-s", "6", "--out", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["files"]) == 4
    for f in out["files"]:
        assert open(f, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert main(["gains", "table1", "--json", "--t-end-s", "10"]) == 0
    t1 = json.loads(capsys.readouterr().out)
    assert t1["ok"] is True
    assert main(["gains", "select", "--n", "5", "--pg-w", "-3"]) == 2


# --- retiming -----------------------------------------------------------------

wp = st.builds(Waypoint, st.floats(-500, 500), st.floats(-500, 500), st.floats(-50, 0),
               st.one_of(st.none(), st.floats(0.5, 15.0)))


@settings(max_examples=150, deadline=None)
@given(st.lists(wp, min_size=2, max_size=8), st.floats(30.0, 2000.0), st.floats(1.0, 40.0),
       st.one_of(st.none(), st.floats(0.3, 10.0)))
def test_retiming_respects_fig11_and_caps(points, pg_w, mass_kg, cert):
    lim = RetimeLimits(pg_w=pg_w, mass_kg=mass_kg, rho_kg_m3=1.2, cd=1.0, area_m2=4.9, certified_speed_m_s=cert)
    mission = retime_mission(points, lim)
    assert len(mission.legs) == len(points) - 1
    for leg in mission.legs:
        assert leg.speed_m_s <= lim.solar_speed_m_s * lim.speed_margin + 1e-9
        if cert is not None:
            assert leg.speed_m_s <= cert + 1e-9
        assert leg.speed_m_s <= leg.requested_speed_m_s + 1e-9
        if leg.speed_m_s > 0:
            # Fig. 11: 1/2 rho Cd A v^3 + m a v <= P_g over the whole speed-up
            assert leg_peak_pnon(leg, lim) <= 1.0 + 1e-9
            assert leg.accel_m_s2 <= accel_bound_m_s2(leg.speed_m_s, pg_w=pg_w, rho_kg_m3=1.2, cd=1.0,
                                                      area_m2=4.9, mass_kg=mass_kg) + 1e-12
            assert leg.duration_s >= leg.distance_m / leg.speed_m_s - 1e-9


def test_retiming_section7_numbers():
    lim = limits_for_vehicle(VEHICLE)
    assert lim.solar_speed_m_s == pytest.approx(5.5, abs=0.05)  # Section VII: about 5.5 m/s
    pts = [Waypoint(0, 0), Waypoint(100, 0, speed_m_s=8.0), Waypoint(100, 50, speed_m_s=2.0)]
    m = retime_mission(pts, lim)
    assert m.legs[0].speed_m_s == pytest.approx(0.9 * lim.solar_speed_m_s)
    assert m.legs[0].limited_by == "solar_speed"
    assert m.legs[1].speed_m_s == 2.0 and m.legs[1].limited_by == "requested"
    assert m.total_duration_s > m.requested_duration_s
    dark = retime_mission(pts, limits_for_vehicle(VEHICLE, pg_w=5.0, include_avionics=True))
    assert not dark.feasible and "no usable surplus" in dark.reason
    assert solar_speed_m_s(0.0, rho_kg_m3=1.2, cd=1.0, area_m2=1.0) == 0.0
    with pytest.raises(ValueError, match="two waypoints"):
        retime_mission(pts[:1], lim)


def test_retiming_formulas_agree_with_physics_envelope():
    envelope = pytest.importorskip("flightsw.physics.envelope")
    for pg in (50.0, 490.87, 1500.0):
        assert solar_speed_m_s(pg, rho_kg_m3=1.2, cd=1.0, area_m2=4.9087) == pytest.approx(
            envelope.solar_speed_m_s(pg, rho_kg_m3=1.2, cd=1.0, frontal_area_m2=4.9087))
        for v in (0.5, 2.0, 4.0):
            assert accel_bound_m_s2(v, pg_w=pg, rho_kg_m3=1.2, cd=1.0, area_m2=4.9087, mass_kg=11.3) == \
                pytest.approx(envelope.acceleration_bound_m_s2(v, pg_w=pg, rho_kg_m3=1.2, cd=1.0, area_m2=4.9087,
                                                               mass_kg=11.3))
