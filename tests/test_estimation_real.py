"""The estimator on data it did not make (issue 12): real logs, a plant that is not its model,
vehicles without PV, several batteries, no current sensor.

Real logs are read from ../shared/data/ (never copied here); those tests skip when it is absent.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flightsw.estimation import PowerEstimator
from flightsw.pipeline import Pipeline
from flightsw.records import Action, Sample
from flightsw.vehicle import VehicleError, load_vehicle, vehicle_from_dict, with_overrides

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
QUAD = DATA / "px4-quadrotor-fmuv6c-8s-lowbatt.ulg"
TWO = DATA / "px4-cubeorange-two-batteries.ulg"


def _need(path: Path) -> None:
    if not path.exists():
        pytest.skip(f"{path} absent (real logs live in ../shared/data/)")


def _replay(path: Path):
    """(samples, report, estimator, measured Wh of V*I_b, estimated Wh of P_c) over a real log."""
    from flightsw.adapters.logs import open_log

    r = open_log(path)
    samples = list(r)
    volts = [s.battery_voltage_v for s in samples if s.battery_voltage_v]
    cells = max(1, round(max(volts) / 4.2 + 0.49))
    n = next((len(s.motor_duty) for s in samples if s.motor_duty), 4)
    veh = with_overrides(load_vehicle("generic-multirotor"), **{"battery.cells_series": cells, "rotors.count": n})
    est = PowerEstimator(veh)
    e_meas = e_est = 0.0
    t_prev = None
    for s in samples:
        e = est.update(s)
        assert e.pg_w == 0.0 and e.ipv_a == 0.0  # no phantom PV power
        if t_prev is not None and s.battery_current_a is not None and s.battery_voltage_v:
            e_meas += s.battery_voltage_v * s.battery_current_a * (s.t_s - t_prev)
            e_est += e.pc_w * (s.t_s - t_prev)
        t_prev = s.t_s
    return samples, r.report, est, e_meas / 3600.0, e_est / 3600.0


def test_real_px4_quadrotor_battery_current_is_not_gated_out():
    _need(QUAD)
    samples, rep, est, wh_meas, wh_est = _replay(QUAD)
    n_bat = sum(1 for s in samples if s.battery_current_a is not None)
    assert n_bat > 400
    assert est.stats["battery_current_a.rejected"] <= 0.01 * n_bat, est.stats
    assert wh_meas == pytest.approx(12.31, abs=0.05)  # the data README's figure
    assert abs(wh_est - wh_meas) <= 0.02 * wh_meas, (wh_est, wh_meas)


def test_real_two_battery_ulog_uses_every_instance():
    _need(TWO)
    samples, rep, est, wh_meas, wh_est = _replay(TWO)
    note = next(n for n in rep.notes if n.startswith("battery_status instances"))
    assert "0:" in note and "1:" in note and "[0, 1]" in note
    # both packs: 0.011 + 0.128 Wh (data README), not instance 0's 0.011 Wh alone
    assert wh_meas == pytest.approx(0.139, abs=0.01)
    assert abs(wh_est - wh_meas) <= 0.02 * wh_meas, (wh_est, wh_meas)


def test_mismatched_plant_keeps_pc_pinned_and_nees_in_band():
    """sim_hil flies a plant drawn within the vehicle's tolerances; the estimator gets the file."""
    pytest.importorskip("sim_hil.simulation")
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import estimation as bench

    r = bench.score("clear-sky", duration_s=60.0, mismatch_seed=1)
    assert r["plant_draw"]["motor.resistance_ohm"] != load_vehicle("section7-sphere").motor.resistance_ohm
    assert r["pc_rmse_pct"] <= 3.0, r
    assert r["nees_in_band_frac"] >= 0.8, r
    assert r["stats"].get("battery_current_a.rejected", 0) <= 0.01 * r["samples"], r["stats"]


def _sphere_dict(**pv):
    import tomllib

    from flightsw.vehicle import shipped_vehicle_path

    d = tomllib.loads(shipped_vehicle_path("section7-sphere").read_text())
    if pv is not None:
        d["pv"] = dict(d["pv"], **pv)
    return d


def test_vehicle_without_pv_is_valid():
    v = vehicle_from_dict(_sphere_dict(area_m2=0.0))
    assert not v.has_pv and v.solar_power_w == 0.0 and v.pv_isc_array_a == 0.0
    d = _sphere_dict()
    del d["pv"]
    assert not vehicle_from_dict(d).has_pv
    assert not load_vehicle("generic-multirotor").has_pv
    with pytest.raises(VehicleError, match="pv.area_m2"):
        vehicle_from_dict(_sphere_dict(area_m2=-1.0))
    d = _sphere_dict()
    d["uncertainty"] = {"resistance_ohm": -0.1}
    with pytest.raises(VehicleError, match="uncertainty.resistance_ohm"):
        vehicle_from_dict(d)


def _flight(n: int, *, current: bool = True, pv: float | None = None):
    rng = np.random.default_rng(3)
    for k in range(n):
        t = 0.1 * (k + 1)
        i = 8.0 + 2.0 * math.sin(t / 4.0)
        yield Sample(t_s=t, battery_voltage_v=15.2 + rng.normal(0, 0.02),
                     battery_current_a=(i + rng.normal(0, 0.1)) if current else math.nan,
                     pv_current_a=None if pv is None else pv + 0.01 * k, motor_duty=(0.5, 0.5, 0.5, 0.5), armed=True, landed=False)


def test_non_solar_vehicle_no_phantom_pv_and_no_retune():
    veh = load_vehicle("generic-multirotor")
    pipe = Pipeline(veh)
    steps = [pipe.step(s) for s in _flight(600, pv=3.0)]  # a stray PV reading is ignored
    e = steps[-1].estimate
    assert e.ipv_a == 0.0 and e.pg_w == 0.0 and e.ipv_std_a == 0.0
    assert e.converged
    assert abs(e.pc_w - 15.2 * (8.0 + 2.0 * math.sin(60.0 / 4.0))) < 0.05 * e.pc_w
    assert all(st.decision.action is Action.NONE for st in steps)
    assert steps[-1].margin.upper_bound == 1.0 and "no PV" in steps[-1].margin.note
    assert sum("no retune" in n for n in pipe.notes) == 1  # said once
    # the pipeline's plausibility screen already masks it; the bare estimator ignores it too
    est = PowerEstimator(veh)
    for s in _flight(50, pv=3.0):
        assert est.update(s).pg_w == 0.0
    assert est.stats["pv_ignored_no_pv"] == 50


def test_no_current_sensor_is_prior_only_and_never_acted_on():
    veh = load_vehicle("brunel-quadrotor")
    pipe = Pipeline(veh)
    steps = [pipe.step(s) for s in _flight(600, current=False)]
    e = steps[-1].estimate
    assert not e.converged and "prior only" in e.convergence_reason
    assert all(st.decision.action is Action.NONE for st in steps)


def _bench():
    pytest.importorskip("sim_hil.simulation")
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import estimation as bench

    return bench


def test_mismatched_plant_does_not_move_the_measured_load_through_the_bias():
    """PV sensor + battery current, no ESC current, on a sim_hil plant drawn within the tolerances.

    The battery-current bias b is inseparable from the load (battery - PV = I_L + b); while it
    was learned against the motor model it drifted to 0.5 A (10 sigma of its prior) in 50 s here,
    and P_c followed it.  Now it is a consider state and P_c stays on V (I_b + I_PV)."""
    import dataclasses

    from flightsw.estimation import EstimatorParams
    from sim_hil.scenario import load_scenario

    bench = _bench()
    plant, _ = bench.mismatched_vehicle(load_vehicle(load_scenario("gusty").vehicle), 2)
    gen = bench._sim_stream("gusty", 60.0, 0.05, None, plant=plant)
    veh, _, _ = next(gen)
    est = PowerEstimator(veh, EstimatorParams(prior_ipv_a=0.0))
    err, pcs = [], []
    for m, tr in gen:
        e = est.update(dataclasses.replace(m, esc_current_a=None))
        if m.t_s > 10.0:
            pc_t = tr.battery_voltage_v * (tr.battery_current_a + tr.pv_current_a)
            err.append(e.pc_w - pc_t)
            pcs.append(pc_t)
    b = est._x[2]
    assert abs(b) <= 3.0 * EstimatorParams().prior_bias_std_a, b
    assert float(np.sqrt(np.mean(np.square(err)))) <= 0.03 * float(np.mean(pcs))


def test_mismatched_plant_transients_battery_current_not_rejected():
    """The sphere's rotor transients on a plant off the model (mismatch seed 1, no ESC current):
    the model's transient is wrong by 5-40 A, the battery current is smooth; it was rejected
    534 times in 240 s (P_c RMSE 37 %).  Its own trend now vouches for it."""
    bench = _bench()
    r = bench.score("clear-sky", duration_s=60.0, mismatch_seed=1, drop=("esc_current_a",))
    assert r["stats"].get("battery_current_a.rejected", 0) <= 0.01 * r["samples"], r["stats"]
    assert r["pc_rmse_pct"] <= 6.0, r["pc_rmse_pct"]  # 4.7 % measured (was 37 % over 240 s)



def test_mismatched_plant_load_steps_accepted_and_glitches_still_rejected():
    """Passing clouds on mismatch plant 17, PV sensor, no ESC current (the bench's worst run: P_c RMSE 5.6 %).

    The sphere's rotors reverse through zero and the battery current steps by 8-19 A within one
    sample while the modelled motor current lags (the model row's RMS innovation is ~8 A on this
    plant); each step's first sample was rejected (9 in 240 s, 400-700 W of P_c error each).  A
    step within the model's demonstrated error, or one agreeing with the model's own level, is the
    model's fault: accepted.  A 40 A single-sample glitch on a quiet stretch is still rejected."""
    import dataclasses

    from flightsw.estimation import EstimatorParams
    from sim_hil.scenario import load_scenario

    bench = _bench()
    plant, _ = bench.mismatched_vehicle(load_vehicle(load_scenario("passing-clouds").vehicle), 17)
    gen = bench._sim_stream("passing-clouds", 200.0, 0.05, None, plant=plant)
    veh, _, _ = next(gen)
    est = PowerEstimator(veh, EstimatorParams(prior_ipv_a=0.0))
    glitch_at = (30.0, 40.0, 70.0)  # quiet stretches (P_c 30-100 W; at 50 s, mid-manoeuvre, the trend test lets it in)
    err, pcs, glitch_err = [], [], []
    for m, tr in gen:
        m = dataclasses.replace(m, esc_current_a=None)
        glitch = any(abs(m.t_s - tg) < 0.026 for tg in glitch_at)
        if glitch:
            m = dataclasses.replace(m, battery_current_a=m.battery_current_a + 40.0)
        e = est.update(m)
        pc_t = tr.battery_voltage_v * (tr.battery_current_a + tr.pv_current_a)
        if glitch:
            glitch_err.append(abs(e.pc_w - pc_t))
        elif m.t_s > 10.0:
            err.append(e.pc_w - pc_t)
            pcs.append(pc_t)
    assert est.stats["battery_current_a.rejected"] == len(glitch_at), est.stats  # the glitches, nothing else
    assert max(glitch_err) < 0.2 * 40.0 * veh.battery_nominal_v, glitch_err
    assert float(np.sqrt(np.mean(np.square(err)))) <= 0.03 * float(np.mean(pcs))


#: Plausible present PX4 values, so the policy has something it could write.
_PX4_PARAMS = {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 8.0, "MPC_XY_VEL_I_ACC": 0.8, "MPC_XY_VEL_D_ACC": 0.0,
               "MPC_XY_VEL_MAX": 6.0, "MPC_XY_CRUISE": 5.0, "MPC_ACC_HOR": 1.0, "MPC_ACC_HOR_MAX": 2.0}


def _hard_flight(n: int, *, battery: bool, pv: bool):
    """Brunel quadrotor at duty ~0.85 (P_c ~ 535 W from physics.motor) in 2 A of PV: U = 1."""
    from flightsw.physics import motor as pm

    veh = load_vehicle("brunel-quadrotor")
    m = veh.motor
    rng = np.random.default_rng(3)
    for k in range(n):
        t, vb = 0.1 * (k + 1), 15.2
        d = np.clip(0.85 + 0.05 * np.sin(t / 3.0 + np.arange(4)), 0.0, 1.0)
        w = pm.steady_rotor_speed_rad_s(m, d * vb)
        load = float(np.sum(pm.duty_power_w(d, vb, pm.armature_current_a(m, d * vb, w)) / m.esc_efficiency)
                     ) / vb + veh.avionics_power_w / vb
        yield Sample(t_s=t, battery_voltage_v=vb + rng.normal(0, 0.02),
                     battery_current_a=(load - 2.0 + rng.normal(0, 0.1)) if battery else None,
                     pv_current_a=(2.0 + rng.normal(0, 0.05)) if pv else None,
                     motor_duty=tuple(d + rng.normal(0, 0.0005, 4)), rotor_speed_rad_s=tuple(w + rng.normal(0, 5.0, 4)),
                     armed=True, landed=False, velocity_ned_m_s=(4.0, 0.0, 0.0), battery_remaining_frac=0.8)


def test_prior_only_estimate_never_leads_to_a_write():
    """The same hard flight (the load far above P_g) with and without the current information.

    With a PV sensor the policy writes (LIMIT_SPEED within 10 s); with neither battery nor PV
    current the estimate is the prior on I_PV and the motor model: flagged 'prior only', never
    converged, and no decision writes anything for 120 s although its U is 1 as well."""
    veh = load_vehicle("brunel-quadrotor")
    for battery, pv, acts in ((True, True, True), (False, True, True), (False, False, False)):
        pipe = Pipeline(veh)
        pipe.note_params(_PX4_PARAMS)
        steps = [pipe.step(s) for s in _hard_flight(1200, battery=battery, pv=pv)]
        wrote = [st.decision for st in steps if st.decision.acts or st.decision.writes]
        assert bool(wrote) is acts, (battery, pv, wrote[:2])
        if not acts:
            assert all("prior only" in st.estimate.convergence_reason and not st.estimate.converged for st in steps)
            assert all("not converged (prior only" in st.decision.reason for st in steps[100:])
            assert steps[-1].margin.upper_bound == 1.0  # the margin it computed would have acted


def test_bench_scores_ipv_after_calibration_only_where_the_estimator_says_it_converged():
    """bench/estimation's I_PV-after-calibration figure (no PV sensor, no ESC current, a plant off the
    model): convergence is the estimator's own learned-parameter uncertainty, never the truth.  Without
    anything that measures the load nothing is learned, so nothing is scored; with the vehicle file
    calibrated on a first flight of the same plant with the PV sensor it has converged."""
    bench = _bench()
    drop = ("esc_current_a",)
    r = bench.score("pv-sensor-absent", duration_s=40.0, mismatch_seed=1, drop=drop)
    assert r["cal_converged_frac"] == 0.0 and math.isnan(r["ipv_cal_rmse_pct_isc"]), r
    cal, res = bench.calibrated_from_flight("pv-sensor-absent", 1, drop, 60.0, 0.05)
    assert res["calibrated"] and cal.uncertainty.calibrated, res
    rc = bench.score("pv-sensor-absent", duration_s=40.0, mismatch_seed=1, drop=drop, estimator_vehicle=cal)
    assert rc["cal_converged_frac"] >= 0.9 and math.isfinite(rc["ipv_cal_rmse_pct_isc"]), rc
    assert rc["nees_in_band_frac"] >= 0.8, rc
    # I_PV observable (ESC current): not an unobservable sample, not scored
    ro = bench.score("pv-sensor-absent", duration_s=20.0, mismatch_seed=1)
    assert math.isnan(ro["cal_converged_frac"]), ro


def test_calibrated_vehicle_carries_to_operating_points_it_was_not_learned_at():
    """A vehicle file calibrated on a clear-sky flight of a plant off the model (bench plant 17), then
    flown without PV sensor and ESC current (pv-sensor-absent): for 100 s one rotor works near its
    back-EMF balance against the other, the net modelled motor current is near 0 while the plant draws
    10-13 A.  With a scale and offset alone the model's load was 5 A low there (I_PV 7.4 % of I_SC over
    the bench flight; back-EMF / resistance tolerances: no scale on the net current absorbs that); with
    the back-EMF gain k learned too (I_L = I_av + a + s I_m + k B) and the rotor filter's drive-gain error,
    I_PV is within 5 % of I_SC and the reported covariance still covers the error (NEES in band >= 0.8)."""
    bench = _bench()
    drop = ("esc_current_a",)
    cal, res = bench.calibrated_from_flight("pv-sensor-absent", 17, drop, 240.0, 0.05)
    assert res["calibrated"] and cal.uncertainty.calibrated, res
    assert cal.uncertainty.backemf_gain_std > 0.0 and cal.uncertainty.backemf_learned_std_a > 0.0, res
    rc = bench.score("pv-sensor-absent", duration_s=120.0, mismatch_seed=17, drop=drop, estimator_vehicle=cal)
    assert rc["ipv_rmse_pct_isc"] <= 5.0, rc
    assert rc["nees_in_band_frac"] >= 0.8, rc


def test_what_is_learned_before_the_pv_sensor_sticks_carries_to_a_climb():
    """bench/estimation's ``ipv_cal_*`` and ``ipv_sd_ok_*``: I_PV (no working PV sensor, no ESC current)
    after the online calibration converged, and over the samples whose reported I_PV one-sigma is <= 2.5 %
    of I_SC.  Plant 7 / pv-sensor-stuck: the motor model learned before the sensor sticks (low load) is
    carried to a 30 A climb.  A scale on the net motor current was 10 A off there (I_PV 8.9 % of I_SC);
    with the back-EMF gain and the rotor filter's drive-gain error it is within 5 %, and NEES stays in band."""
    bench = _bench()
    r = bench.score("pv-sensor-stuck", duration_s=240.0, mismatch_seed=7, drop=("esc_current_a",))
    assert r["cal_converged_frac"] >= 0.9 and r["ipv_cal_rmse_pct_isc"] <= 5.0, r
    assert r["ipv_sd_ok_frac"] > 0.0 and r["ipv_sd_ok_rmse_pct_isc"] <= 5.0, r
    assert r["nees_in_band_frac"] >= 0.8, r
