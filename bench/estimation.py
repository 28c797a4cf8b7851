"""Score the power estimator against the sim_hil truth, and time one update.

Runs each scenario in lockstep in-process (no MAVLink): step the plant,
take ``truth()`` and ``measure()``, feed ``state_to_sample(measure())`` to
:class:`flightsw.estimation.PowerEstimator` started from a wrong prior
(I_PV = 0 A), and score against the truth:

- ``ipv_rmse_pct_isc``: RMSE of I_PV after the warm-up, % of the array I_SC;
- ``pc_rmse_pct``: RMSE of P_c = V I_L after the warm-up, % of the mean true P_c;
- ``nees_in_band_frac``: fraction of samples whose NEES on (I_PV, I_L) lies
  in the two-sided 95 % chi-square band (2 dof);
- ``nis_in_band_frac``: same for the NIS of the fused measurements (dof = rows);
- ``converge_s``: time after which the I_PV error stays within 5 % of I_SC;
- ``updates_per_s``: one estimator step (sample -> Estimate), compared with a
  bare filterpy ``predict`` + ``update`` of the same size in the same run
  (``ratio_to_filterpy`` = ours / bare).

Each scenario flies: those with an automatic reference fly their own mission
(``[reference]``); the others (clear-sky, dusk: ground start, no reference,
because the MAVLink and service tests use them that way) are armed, take off
to 10 m and, from t = 15 s, fly :data:`BENCH_MISSION`, out-and-back legs
along north (the sphere's only horizontal thrust axis) at 2-3 m/s with
altitude changes, so P_c is a real flight load and not the hover avionics.

``--seeds`` re-runs every scenario with other seeds (default: only the
scenario's own seed); the per-seed figures are under ``seeds`` in the JSON and
the worst case of each figure over all seeds under ``worst``.

``--drop esc_current_a`` withholds ESC current telemetry (motor model only).

``--plant VEHICLE.toml`` flies that vehicle in every scenario while the estimator
is given the scenario's own vehicle file (the plant is not the model).

``--mismatch-seeds N`` scores plants drawn within the scenario vehicle's
``[uncertainty]`` (:func:`mismatched_vehicle`, seeds 1..N) in each scenario and
in two configurations, as flown (ESC current reported) and ``no-esc`` (ESC
current withheld); under ``mismatch`` per configuration: the figures of every
seed, and ``worst`` over seeds (max P_c / I_PV RMSE, min NEES in-band fraction).
``--jobs`` runs them in parallel processes.  Where I_PV is unobservable (no working PV
sensor, no ESC current) I_PV is also scored after the online calibration has converged,
by the estimator's own learned-parameter uncertainty (:func:`calibration_converged`), in
that flight (``online_cal_*``) and on a second flight with the vehicle file calibrated on
a first :data:`CALIBRATION_SCENARIO` flight of the same plant (``calibrated_*``); ``ipv_sd_ok_*``
scores I_PV there over the samples whose reported I_PV one-sigma is <= :data:`IPV_SD_OK_FRAC_ISC` I_SC
(where the estimator itself claims a 2-sigma within the 5 % target).

``--logs [DIR]`` replays every real log in DIR (default ``../shared/data``; ArduPilot
.bin / .log, PX4 .ulg) through the estimator with the vehicle built from the log
(non-solar ``generic-multirotor``) and prints per log the P_c integral against
the measured integral of V I_b (%), the fraction of measured battery-current
samples rejected, and times the estimator on the first log's samples.

The timing (``ratio_to_filterpy``) is always measured: our step against a bare
filterpy ``predict`` + ``update`` of the same size (6 states, 4 rows) in the same run.

``python bench/estimation.py [--json] [--duration S] [--scenario NAME ...] [--seeds 11 12] [--drop FIELD]
[--plant VEHICLE.toml] [--mismatch-seeds N [--jobs J]] [--logs [DIR]]``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightsw.estimation import STATE_NAMES, EstimatorParams, PowerEstimator  # noqa: E402
from flightsw.records import Sample  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402

SCENARIOS = ("clear-sky", "passing-clouds", "gusty", "pv-sensor-absent", "pv-sensor-stuck")
#: (north_m, alt_m, speed_m_s) legs flown by scenarios without their own reference.
BENCH_MISSION = ((250.0, 12.0, 2.5), (0.0, 18.0, 3.0), (300.0, 10.0, 2.0), (0.0, 14.0, 2.8))
#: Two-sided 95 % NEES band for the 2-dof (I_PV, I_L) error.
NEES_BAND = tuple(chi2.ppf([0.025, 0.975], 2))


def mismatched_vehicle(vehicle, seed: int):
    """A plant vehicle drawn within ``vehicle.uncertainty``: each parameter x U(1 - tol, 1 + tol).

    Motor constants, winding resistance, ESC efficiency (at most 1), propeller
    coefficients, avionics power and PV efficiency: what a real build differs
    from its vehicle file by.  Deterministic in ``seed``.
    """
    from flightsw.vehicle import with_overrides

    u = vehicle.uncertainty
    rng = np.random.default_rng(seed)
    m = vehicle.motor
    draws = {}
    for key in ("kt_nm_a", "ke_v_s_rad", "resistance_ohm", "esc_efficiency", "prop_damping_nm_s_rad",
                "prop_drag_nm_s2_rad2", "thrust_constant_n_s2_rad2"):
        draws[f"motor.{key}"] = getattr(m, key) * (1.0 + getattr(u, key) * rng.uniform(-1.0, 1.0))
    draws["motor.esc_efficiency"] = min(draws["motor.esc_efficiency"], 0.995)
    draws["avionics_power_w"] = vehicle.avionics_power_w * (1.0 + u.avionics_power_w * rng.uniform(-1.0, 1.0))
    if vehicle.has_pv:
        draws["pv.efficiency"] = vehicle.pv.efficiency * (1.0 + u.pv_efficiency * rng.uniform(-1.0, 1.0))
    return with_overrides(vehicle, **draws), {k: float(v) for k, v in draws.items()}


def _sim_stream(name: str, duration_s: float | None, sample_dt_s: float, seed: int | None,
                plant=None):
    """Yield (vehicle, scenario, seed) then (measured Sample, truth Sample) pairs from sim_hil.

    ``plant``: the Vehicle the simulator flies, when it is not the one the
    estimator is told about (the scenario's own vehicle, yielded first).
    """
    from sim_hil.autopilot import MissionItem
    from sim_hil.samples import state_to_sample  # S's converter: what the pipeline sees
    from sim_hil.scenario import load_scenario
    from sim_hil.simulation import Simulation

    sc = load_scenario(name)
    vehicle = load_vehicle(sc.vehicle)
    sim = Simulation(vehicle if plant is None else plant, sc, seed=seed, model=sc.model)
    mission_at = math.inf
    if not sc.reference.auto:  # fly it: arm, take off, then BENCH_MISSION
        sim.arm()
        sim.takeoff(10.0)
        sim.set_mission([MissionItem(*sim.ned_to_global(n_m, 0.0, 0.0)[:2], alt, speed_m_s=v,
                                     acceptance_radius_m=10.0, hold_s=8.0, seq=i)
                         for i, (n_m, alt, v) in enumerate(BENCH_MISSION)])
        mission_at = 15.0
    yield vehicle, sc, sim.seed
    n = max(1, round(sample_dt_s / sim.dt_s))
    t_end = sc.duration_s if duration_s is None else min(duration_s, sc.duration_s)
    while sim.t_s < t_end:
        for _ in range(n):
            sim.step()
        if sim.t_s >= mission_at:
            sim.start_mission()
            mission_at = math.inf
        yield state_to_sample(sim.measure(), source="sim"), state_to_sample(sim.truth(), source="truth")


#: The online calibration has converged (``cal_converged``) at a sample when the load one-sigma its learned
#: parameters leave at that sample's operating point (``PowerEstimator.learned_load_std_a``: s, a and k with
#: their covariance, the estimator's own uncertainty, never the truth), is at most this fraction of I_SC (a third of the 5 % I_PV target)
#: after the load was measured for ``converge_min_time_s`` (or the vehicle file is calibrated).
CAL_CONVERGED_FRAC_ISC = 0.05 / 3.0

#: Where I_PV is unobservable, ``ipv_sd_ok_*`` scores I_PV over the samples whose reported I_PV one-sigma (the
#: estimator's whole covariance, the systematic model error at that operating point included) is at most this
#: fraction of I_SC: its 2-sigma interval within the 5 % target.  The learned-parameter criterion above ignores
#: what a learned scale cannot absorb at an operating point far from where it was learned.
IPV_SD_OK_FRAC_ISC = 0.025


def calibration_converged(est, isc_a: float) -> bool:
    """The estimator's learned motor-model scale and offset pin the load within CAL_CONVERGED_FRAC_ISC I_SC."""
    if est.learned()["learned_s"] < est.params.converge_min_time_s:
        return False
    return est.learned_load_std_a() <= CAL_CONVERGED_FRAC_ISC * isc_a


def score(name: str, *, duration_s: float | None, sample_dt_s: float = 0.05, seed: int | None = None,
          warmup_s: float = 10.0, keep_samples: list | None = None, drop: tuple[str, ...] = (),
          plant=None, mismatch_seed: int | None = None, estimator_vehicle=None) -> dict:
    """Figures of one scenario run (``seed`` None = the scenario's own seed).

    ``drop``: Sample fields withheld from the estimator (e.g. ``esc_current_a``:
    an autopilot without ESC current telemetry, motor model only).
    ``plant``: a Vehicle (or a vehicle file) the simulator flies instead of the
    scenario's; ``mismatch_seed``: draw the plant within the scenario vehicle's
    ``[uncertainty]`` (:func:`mismatched_vehicle`).  The estimator is always
    given the scenario's vehicle file: the plant is not its model (``estimator_vehicle``: that file
    calibrated, e.g. by :func:`calibrated_from_flight`).

    ``ipv_cal_rmse_pct_isc``: where I_PV is unobservable (ESC current withheld and no working PV
    sensor: absent, or from the time it sticks or drops out), the I_PV RMSE over the samples after
    the warm-up where the online calibration has converged by the estimator's own uncertainty
    (:func:`calibration_converged`; NaN when it never did or I_PV is observable throughout),
    ``cal_converged_frac`` the fraction of those unobservable samples.
    """
    drawn = None
    if plant is not None and not hasattr(plant, "motor"):
        plant = load_vehicle(plant)
    if mismatch_seed is not None:
        from sim_hil.scenario import load_scenario

        plant, drawn = mismatched_vehicle(load_vehicle(load_scenario(name).vehicle), mismatch_seed)
    gen = _sim_stream(name, duration_s, sample_dt_s, seed, plant=plant)
    vehicle, sc, used_seed = next(gen)
    isc = vehicle.pv_isc_array_a
    est = PowerEstimator(vehicle if estimator_vehicle is None else estimator_vehicle,
                         EstimatorParams(prior_ipv_a=0.0))
    rows = []
    for meas, truth in gen:
        if drop:
            meas = dataclasses.replace(meas, **{f: None for f in drop})
        e = est.update(meas)
        if keep_samples is not None:
            keep_samples.append(meas)
        ipv_t = truth.pv_current_a if truth.pv_current_a is not None else 0.0
        load_t = truth.battery_current_a + ipv_t  # Eq. (16): I_b = I_L - I_PV
        v_t = truth.battery_voltage_v
        P = np.array(e.covariance)[:2, :2]
        err = np.array([e.ipv_a - ipv_t, e.pc_w / e.bus_voltage_v - load_t])
        try:
            nees = float(err @ np.linalg.solve(P, err))
        except np.linalg.LinAlgError:
            nees = math.inf
        nis_p = chi2.cdf(est.last_nis, est.last_nis_dof) if est.last_nis_dof else math.nan
        rows.append((meas.t_s, e.ipv_a, ipv_t, e.pc_w, v_t * load_t, nees, nis_p, e.degraded,
                     calibration_converged(est, isc), e.ipv_std_a))
    a = np.array(rows, dtype=float)
    t, ipv_e, ipv_t, pc_e, pc_t, nees, nis_p, degr, cal, sd_ipv = a.T
    within = np.abs(ipv_e - ipv_t) <= 0.05 * isc
    bad = np.flatnonzero(~within)
    converge_s = float(t[bad[-1] + 1] - t[0]) if bad.size and bad[-1] + 1 < t.size else (
        0.0 if not bad.size else math.inf)
    late = t >= t[0] + warmup_s
    nis_ok = ~np.isnan(nis_p[late])
    # I_PV unobservable: no ESC current and no working PV sensor (absent, or after it sticks / drops out)
    pv_fails = min((f.t_start_s for f in sc.faults if getattr(f, "field", None) == "pv_current_a"
                    and f.kind in ("sensor_stuck", "sensor_dropout")), default=None)
    if "esc_current_a" not in drop or sc.sensors.pv and pv_fails is None:
        unobs = np.zeros_like(late)
    else:
        unobs = t >= (pv_fails if sc.sensors.pv else -math.inf)
    cal_ok = late & unobs & (cal > 0.5)
    sd_ok = late & unobs & (sd_ipv <= IPV_SD_OK_FRAC_ISC * isc)
    out = {
        "vehicle": vehicle.name,
        "seed": used_seed,
        "samples": int(t.size),
        "duration_s": float(t[-1] - t[0]),
        "isc_a": isc,
        "ipv_rmse_pct_isc": float(np.sqrt(np.mean((ipv_e[late] - ipv_t[late]) ** 2)) / isc * 100),
        "pc_rmse_pct": float(np.sqrt(np.mean((pc_e[late] - pc_t[late]) ** 2)) / abs(np.mean(pc_t[late])) * 100),
        "mean_pc_w": float(np.mean(pc_t[late])),
        "mean_ipv_a": float(np.mean(ipv_t[late])),
        "nees_in_band_frac": float(np.mean((nees[late] >= NEES_BAND[0]) & (nees[late] <= NEES_BAND[1]))),
        "nees_below_upper_frac": float(np.mean(nees[late] <= NEES_BAND[1])),
        "nis_in_band_frac": float(np.mean((nis_p[late][nis_ok] >= 0.025) & (nis_p[late][nis_ok] <= 0.975))),
        "converge_s": converge_s,
        # over the unobservable samples after the warm-up (NaN where there are none)
        "cal_converged_frac": float(np.sum(cal_ok) / np.sum(late & unobs)) if np.any(late & unobs) else math.nan,
        "ipv_cal_rmse_pct_isc": float(np.sqrt(np.mean((ipv_e[cal_ok] - ipv_t[cal_ok]) ** 2)) / isc * 100)
        if cal_ok.any() else math.nan,
        "cal_converged_at_s": float(t[np.argmax(cal_ok)] - t[0]) if cal_ok.any() else math.nan,
        # over the unobservable samples after the warm-up whose reported I_PV one-sigma <= IPV_SD_OK_FRAC_ISC I_SC
        "ipv_sd_ok_frac": float(np.sum(sd_ok) / np.sum(late & unobs)) if np.any(late & unobs) else math.nan,
        "ipv_sd_ok_rmse_pct_isc": float(np.sqrt(np.mean((ipv_e[sd_ok] - ipv_t[sd_ok]) ** 2)) / isc * 100)
        if sd_ok.any() else math.nan,
        "degraded_frac": float(np.mean(degr[late])),
        "pv_sensor": bool(sc.sensors.pv),
        # a PV sensor that sticks or drops out (a scenario fault) informs I_PV only until then
        "pv_sensor_fails_at_s": pv_fails,
        "pv_sensor_noise_pct_isc": float(sc.sensors.noise.get("pv_current_a", 0.0)) / isc * 100,
        "stats": {k: v for k, v in est.stats.items() if v},
        "withheld": list(drop),
    }
    if plant is not None:
        out["plant"] = plant.name
    if drawn is not None:
        out["mismatch_seed"] = mismatch_seed
        out["plant_draw"] = drawn
    return out


def synthetic_samples(n: int = 4000, seed: int = 0) -> list[Sample]:
    """Seeded steady-state samples (physics.motor) when no sim run is available."""
    from flightsw.physics import motor as pm

    v = load_vehicle("brunel-quadrotor")
    rng = np.random.default_rng(seed)
    out, t = [], 0.0
    for _ in range(n):
        t += 0.05
        d = np.clip(0.45 + 0.1 * np.sin(t / 3 + np.arange(4)), 0, 1)
        w = pm.steady_rotor_speed_rad_s(v.motor, d * 15.5)
        ia = pm.armature_current_a(v.motor, d * 15.5, w)
        load = float(np.sum(d * 15.5 * ia)) / (0.95 * 15.5) + v.avionics_power_w / 15.5
        out.append(Sample(t_s=t, battery_voltage_v=15.5 + rng.normal(0, 0.02),
                          battery_current_a=load - 5.0 + rng.normal(0, 0.1),
                          motor_duty=tuple(d), rotor_speed_rad_s=tuple(w + rng.normal(0, 2, 4))))
    return out


def time_updates(vehicle, samples: list[Sample], repeat: int = 15) -> dict:
    """Best-of-``repeat`` time of one estimator step, and of bare filterpy in the same run.

    The bare filterpy loop is ``predict`` + ``update`` on a filter of the same
    size (6 states), with 4 measurement rows (what one sim sample fuses:
    battery current, motor model, ESC current, PV current) and, as the earlier
    figure did, with 2 rows.  The three loops are interleaved so machine load
    hits them alike.
    """
    from filterpy.kalman import predict, update

    nx = len(STATE_NAMES)
    x, P, F, Q = np.zeros(nx), np.eye(nx), np.eye(nx), np.eye(nx) * 1e-3
    H4 = np.array([[-1.0, 1, 1, 0, 0, 0], [0, 1, 0, -3.0, -1.0, -20.0], [0, 1, 0, 0, -1.0, 0], [1.0, 0, 0, 0, 0, 0]])
    R4, z4 = np.diag([0.01, 0.02, 0.03, 0.04]), np.array([1.0, 0.5, 0.2, 0.1])
    H2, R2, z2 = H4[:2].copy(), R4[:2, :2].copy(), z4[:2].copy()
    n = len(samples)

    def bare(z, R, H) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            x1, P1 = predict(x, P, F, Q)
            update(x1, P1, z, R, H)
        return time.perf_counter() - t0

    best = base4 = base2 = math.inf
    for _ in range(repeat):
        est = PowerEstimator(vehicle)
        t0 = time.perf_counter()
        for s in samples:
            est.update(s)
        best = min(best, time.perf_counter() - t0)
        base4 = min(base4, bare(z4, R4, H4))
        base2 = min(base2, bare(z2, R2, H2))
    return {"updates_per_s": n / best, "us_per_update": best / n * 1e6,
            "baseline_filterpy_predict_update_per_s": n / base4, "baseline_us": base4 / n * 1e6,
            "baseline_rows": 4, "baseline_states": nx,
            "baseline_2row_filterpy_predict_update_per_s": n / base2, "baseline_2row_us": base2 / n * 1e6,
            "timed_samples": n, "timing_repeats": repeat}


#: Figures kept per mismatch seed (see ``--mismatch-seeds``).
_MISMATCH_KEYS = ("pc_rmse_pct", "ipv_rmse_pct_isc", "nees_in_band_frac", "nees_below_upper_frac",
                  "nis_in_band_frac", "converge_s", "mean_pc_w", "mean_ipv_a", "degraded_frac",
                  "cal_converged_frac", "ipv_cal_rmse_pct_isc", "cal_converged_at_s", "ipv_sd_ok_frac",
                  "ipv_sd_ok_rmse_pct_isc")

#: Where I_PV is unobservable (no working PV sensor, no ESC current) the same plant first flies this
#: scenario (PV sensor, same fields withheld), ``flightsw calibrate``'s learning is run on that flight,
#: and the configuration is flown again with the calibrated vehicle file (``calibrated`` per run).
CALIBRATION_SCENARIO = "clear-sky"


def calibrated_from_flight(name: str, seed: int, drop: tuple[str, ...], duration_s: float,
                           sample_dt_s: float) -> tuple[object, dict]:
    """(calibrated Vehicle or None, calibration result): mismatch plant ``seed`` flies CALIBRATION_SCENARIO.

    The calibration is :func:`flightsw.commands.calibrate.calibrate_flights` on the measured samples of
    that flight (the fields ``drop`` withheld), from the scenario ``name``'s vehicle file.
    """
    from flightsw.commands.calibrate import calibrate_flights
    from sim_hil.scenario import load_scenario

    base = load_vehicle(load_scenario(name).vehicle)
    if load_scenario(CALIBRATION_SCENARIO).vehicle != load_scenario(name).vehicle:
        raise ValueError(f"{CALIBRATION_SCENARIO} flies another vehicle than {name}")
    kept: list = []
    score(CALIBRATION_SCENARIO, duration_s=duration_s, sample_dt_s=sample_dt_s, mismatch_seed=seed, drop=drop,
          keep_samples=kept)
    return calibrate_flights([(f"{CALIBRATION_SCENARIO} plant {seed}", kept, "bench")], base)


def _mismatch_run(job: tuple) -> tuple:
    """One (configuration, seed) of ``--mismatch-seeds`` (a module-level function: picklable)."""
    name, drop, seed, duration_s, sample_dt_s = job
    try:
        r = score(name, duration_s=duration_s, sample_dt_s=sample_dt_s, mismatch_seed=seed, drop=drop)
        out = {k: r[k] for k in _MISMATCH_KEYS}
        out["battery_current_rejected"] = r["stats"].get("battery_current_a.rejected", 0)
        out["samples"] = r["samples"]
        out["pv_sensor"] = r["pv_sensor"]
        out["pv_sensor_fails_at_s"] = r["pv_sensor_fails_at_s"]
        if "esc_current_a" in drop and not (r["pv_sensor"] and r["pv_sensor_fails_at_s"] is None):
            cal, res = calibrated_from_flight(name, seed, drop, duration_s, sample_dt_s)
            c = {"calibrated": res["calibrated"]}
            if cal is not None:
                rc = score(name, duration_s=duration_s, sample_dt_s=sample_dt_s, mismatch_seed=seed, drop=drop,
                           estimator_vehicle=cal)
                c.update({k: rc[k] for k in _MISMATCH_KEYS})
                c.update({k: res[k] for k in ("motor_current_scale", "motor_current_scale_std", "load_offset_w",
                                              "load_offset_std_w", "model_residual_a", "backemf_gain",
                                              "backemf_gain_std")})
            out["calibrated"] = c
    except Exception as exc:  # one failing plant must not hide the others
        out = {"error": f"{type(exc).__name__}: {exc}"}
    return name, drop, seed, out


def mismatch_table(names, n_seeds: int, *, duration_s: float, sample_dt_s: float = 0.05,
                   drops: tuple[tuple[str, ...], ...] = ((), ("esc_current_a",)), jobs: int = 1) -> dict:
    """Per configuration (scenario, withheld fields): figures of seeds 1..n_seeds and ``worst`` over them.

    Configuration label: the scenario name, with `` no-esc`` when ESC current is
    withheld.  ``observable``: I_PV is observable in that configuration (a PV
    sensor or ESC current); where it is not, I_PV and P_c are as good as the
    model's tolerances allow and only the NEES (honesty) target applies.
    """
    work = [(name, drop, seed, duration_s, sample_dt_s) for name in names for drop in drops
            for seed in range(1, n_seeds + 1)]
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs) as pool:
            done = pool.map(_mismatch_run, work, chunksize=1)
    else:
        done = [_mismatch_run(j) for j in work]
    table: dict = {}
    for name, drop, seed, out in done:
        label = name + (" no-esc" if "esc_current_a" in drop else "") + "".join(
            f" -{f}" for f in drop if f != "esc_current_a")
        cfg = table.setdefault(label, {"scenario": name, "withheld": list(drop), "seeds": {}})
        cfg["seeds"][str(seed)] = out
    for label, cfg in table.items():
        runs = [r for r in cfg["seeds"].values() if "error" not in r]
        if not runs:
            continue
        # I_PV observable: ESC current, or a PV sensor that keeps working (one that sticks
        # or drops out mid-run leaves I_PV unobservable from then on)
        working_pv = runs[0]["pv_sensor"] and runs[0].get("pv_sensor_fails_at_s") is None
        cfg["observable"] = bool(working_pv or "esc_current_a" not in cfg["withheld"])
        w = {k: max(r[k] for r in runs) for k in ("pc_rmse_pct", "ipv_rmse_pct_isc", "battery_current_rejected")}
        w.update({k: min(r[k] for r in runs) for k in ("nees_in_band_frac", "nis_in_band_frac")})
        w["worst_seed_pc"] = max(cfg["seeds"], key=lambda k: cfg["seeds"][k].get("pc_rmse_pct", -1.0))
        w["worst_seed_nees"] = min(cfg["seeds"], key=lambda k: cfg["seeds"][k].get("nees_in_band_frac", 2.0))
        w["nees_runs_ge_0.8"] = sum(r["nees_in_band_frac"] >= 0.8 for r in runs)
        w["pc_runs_le_3"] = sum(r["pc_rmse_pct"] <= 3.0 for r in runs)
        if not cfg["observable"]:
            # I_PV where the calibration has converged (by the estimator's own learned-parameter
            # uncertainty): online in this flight, and carried from a calibration flight
            conv = [r for r in runs if r["cal_converged_frac"] > 0.0]
            w["online_cal_converged_runs"] = len(conv)
            w["online_cal_ipv_rmse_pct_isc"] = max((r["ipv_cal_rmse_pct_isc"] for r in conv), default=math.nan)
            w["ipv_sd_ok_rmse_pct_isc"] = max((r["ipv_sd_ok_rmse_pct_isc"] for r in runs
                                               if not math.isnan(r["ipv_sd_ok_rmse_pct_isc"])), default=math.nan)
            w["ipv_sd_ok_frac_min"] = min(r["ipv_sd_ok_frac"] for r in runs)
            cr = [r["calibrated"] for r in runs if r.get("calibrated", {}).get("calibrated")]
            w["calibrated_runs"] = len(cr)
            w["calibrated_converged_runs"] = sum(c["cal_converged_frac"] > 0.0 for c in cr)
            for k in ("ipv_rmse_pct_isc", "ipv_cal_rmse_pct_isc", "pc_rmse_pct", "ipv_sd_ok_rmse_pct_isc"):
                vals = [c[k] for c in cr if not math.isnan(c[k])]
                w[f"calibrated_{k}"] = max(vals, default=math.nan)
            w["calibrated_nees_in_band_frac"] = min((c["nees_in_band_frac"] for c in cr), default=math.nan)
        w["runs"] = len(runs)
        cfg["worst"] = w
        cfg["median"] = {k: float(np.median([r[k] for r in runs]))
                         for k in ("pc_rmse_pct", "ipv_rmse_pct_isc", "nees_in_band_frac")}
    return table


def log_figures(path) -> tuple[dict, object, list]:
    """(figures, vehicle, samples) of the estimator over one real log (non-solar generic vehicle from the log).

    ``pc_integral_err_pct``: (integral of P_c dt - integral of V I_b dt) / the latter, over the
    samples that carry both; ``battery_rejected_frac``: battery-current samples rejected by the gate
    over those reported.
    """
    from flightsw.commands.calibrate import log_samples_and_vehicle

    samples, veh, why = log_samples_and_vehicle(path)
    est = PowerEstimator(veh)
    e_meas = e_est = 0.0
    t_prev = None
    n_bat = 0
    pg_max = 0.0
    for smp in samples:
        e = est.update(smp)
        pg_max = max(pg_max, e.pg_w)
        ib, vb = smp.battery_current_a, smp.battery_voltage_v
        ok = ib is not None and vb is not None and math.isfinite(ib) and math.isfinite(vb)
        n_bat += ok
        if t_prev is not None and ok:
            e_meas += vb * ib * (smp.t_s - t_prev)
            e_est += e.pc_w * (smp.t_s - t_prev)
        t_prev = smp.t_s
    rej = est.stats.get("battery_current_a.rejected", 0)
    out = {"vehicle": veh.name, "vehicle_from_log": why, "rotors": veh.rotors.count,
           "cells": veh.battery.cells_series, "samples": len(samples), "battery_samples": n_bat,
           "measured_wh": e_meas / 3600.0, "pc_integral_wh": e_est / 3600.0,
           "pc_integral_err_pct": (e_est - e_meas) / abs(e_meas) * 100.0 if e_meas else math.nan,
           "battery_rejected": rej, "battery_rejected_frac": rej / n_bat if n_bat else math.nan,
           "max_pg_w": pg_max, "stats": {k: v for k, v in est.stats.items() if v}}
    return out, veh, samples


#: Real log suffixes ``--logs`` reads.
LOG_SUFFIXES = (".bin", ".ulg", ".log", ".tlog")

#: Figures summarized over seeds (worst case: max for errors, min for fractions).
_WORST_MAX = ("ipv_rmse_pct_isc", "pc_rmse_pct", "converge_s")
_WORST_MIN = ("nees_in_band_frac", "nis_in_band_frac")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--duration", type=float, default=240.0, help="seconds of each scenario [s]")
    ap.add_argument("--sample-dt", type=float, default=0.05, help="telemetry period fed to the estimator [s]")
    ap.add_argument("--scenario", action="append", help="scenario name (repeatable); default: the five")
    ap.add_argument("--seed", type=int, default=None,
                    help="seed of the main run (default: each scenario's own seed)")
    ap.add_argument("--drop", action="append", default=[],
                    help="withhold a Sample field from the estimator (repeatable), e.g. esc_current_a")
    ap.add_argument("--seeds", type=int, nargs="*", default=[],
                    help="extra seeds: every scenario is re-run with each and reported under 'seeds'")
    ap.add_argument("--plant", metavar="VEHICLE.toml", default=None,
                    help="the vehicle sim_hil flies in every scenario (the estimator gets the scenario's)")
    ap.add_argument("--mismatch-seeds", type=int, default=0, metavar="N",
                    help="score N plants drawn within the vehicle's [uncertainty], with and without ESC current")
    ap.add_argument("--jobs", type=int, default=1, help="parallel processes for --mismatch-seeds")
    ap.add_argument("--logs", nargs="?", const=str(Path(__file__).resolve().parents[2] / "shared" / "data"),
                    default=None, metavar="DIR", help="score every real log in DIR (default ../shared/data)")
    a = ap.parse_args(argv)
    if a.mismatch_seeds < 0 or a.jobs < 1:
        ap.error("--mismatch-seeds must be >= 0 and --jobs >= 1")
    plant = None
    if a.plant is not None:
        plant = load_vehicle(a.plant)
    result: dict = {"scenarios": {}}
    kept: list[Sample] = []
    vehicle = None
    if a.logs is not None:
        logs = sorted(p for p in Path(a.logs).iterdir() if p.suffix.lower() in LOG_SUFFIXES)
        if not logs:
            ap.error(f"--logs: no {'/'.join(LOG_SUFFIXES)} file in {a.logs}")
        result["logs"] = {}
        for path in logs:
            try:
                figs, veh, smp = log_figures(path)
            except Exception as exc:  # an unreadable log must not hide the others
                result["logs"][path.name] = {"error": f"{type(exc).__name__}: {exc}"}
                continue
            result["logs"][path.name] = figs
            if not kept and len(smp) >= 200:
                kept, vehicle = smp, veh
                result["timing_log"] = path.name
    try:
        import sim_hil.simulation  # noqa: F401
        have_sim = True
    except ImportError as exc:
        have_sim = False
        result["sim_missing"] = str(exc)
    run_scenarios = a.logs is None or bool(a.scenario) or a.mismatch_seeds > 0 or plant is not None
    if have_sim and run_scenarios:
        names = a.scenario or SCENARIOS
        if a.mismatch_seeds:
            drops = (tuple(a.drop),) if a.drop else ((), ("esc_current_a",))
            result["mismatch"] = mismatch_table(names, a.mismatch_seeds, duration_s=a.duration,
                                                sample_dt_s=a.sample_dt, drops=drops, jobs=a.jobs)
        for name in (names if not a.mismatch_seeds or a.seeds else names[:1]):
            keep = kept if not kept else None
            try:
                result["scenarios"][name] = score(name, duration_s=a.duration, sample_dt_s=a.sample_dt,
                                                  seed=a.seed, keep_samples=keep,
                                                  drop=tuple(a.drop), plant=plant)
            except Exception as exc:  # a missing scenario must not hide the others
                result["scenarios"][name] = {"error": f"{type(exc).__name__}: {exc}"}
                continue
            if vehicle is None:
                vehicle = load_vehicle(result["scenarios"][name]["vehicle"])
        if a.seeds:
            per: dict = {}
            for seed in a.seeds:
                per[str(seed)] = {}
                for name in names:
                    try:
                        per[str(seed)][name] = score(name, duration_s=a.duration, sample_dt_s=a.sample_dt,
                                                     seed=seed, drop=tuple(a.drop), plant=plant)
                    except Exception as exc:
                        per[str(seed)][name] = {"error": f"{type(exc).__name__}: {exc}"}
            result["seeds"] = per
            worst: dict = {}
            for name in names:
                runs = [r for r in [result["scenarios"].get(name, {})] + [per[k][name] for k in per]
                        if "error" not in r]
                if runs:
                    w = {k: max(r[k] for r in runs) for k in _WORST_MAX}
                    w.update({k: min(r[k] for r in runs) for k in _WORST_MIN})
                    w["seeds"] = [r["seed"] for r in runs]
                    worst[name] = w
            result["worst"] = worst
    if not kept:
        kept = synthetic_samples()
        vehicle = load_vehicle("brunel-quadrotor")
        result["timing_source"] = "synthetic"
    else:
        result["timing_source"] = "sim"
    result.update(time_updates(vehicle, kept[:4000]))
    result["ratio_to_filterpy"] = result["updates_per_s"] / result["baseline_filterpy_predict_update_per_s"]
    result["ratio_to_filterpy_2row"] = result["updates_per_s"] / result["baseline_2row_filterpy_predict_update_per_s"]
    result["command"] = "python bench/estimation.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if a.json:
        print(json.dumps(result, indent=2, default=float))
    else:
        def line(label: str, r: dict) -> None:
            if "error" in r:
                print(f"{label:24s} ERROR {r['error']}")
                return
            print(f"{label:24s} I_PV RMSE {r['ipv_rmse_pct_isc']:5.2f} % Isc  P_c RMSE {r['pc_rmse_pct']:5.2f} %"
                  f" (mean P_c {r['mean_pc_w']:6.1f} W)  NEES in band {r['nees_in_band_frac']:.2f}"
                  f"  NIS in band {r['nis_in_band_frac']:.2f}  converge {r['converge_s']:.2f} s"
                  f"  (pv sensor: {r['pv_sensor']})")

        for name, r in result["scenarios"].items():
            line(f"{name} [{r.get('seed', '?')}]", r)
        for seed, rs in result.get("seeds", {}).items():
            for name, r in rs.items():
                line(f"{name} [{seed}]", r)
        for label, cfg in result.get("mismatch", {}).items():
            w = cfg.get("worst")
            if w is None:
                print(f"{label:28s} ERROR {next(iter(cfg['seeds'].values()))}")
                continue
            med = cfg["median"]
            print(f"{label:28s} worst of {w['runs']} plants: P_c RMSE {w['pc_rmse_pct']:6.2f} %"
                  f" (median {med['pc_rmse_pct']:5.2f})  I_PV RMSE {w['ipv_rmse_pct_isc']:5.2f} % Isc"
                  f" (median {med['ipv_rmse_pct_isc']:5.2f})  NEES in band min {w['nees_in_band_frac']:.2f}"
                  f" (median {med['nees_in_band_frac']:.2f}, {w['nees_runs_ge_0.8']}/{w['runs']} runs >= 0.8)"
                  f"  I_b rejected max {w['battery_current_rejected']}"
                  f"  {'observable' if cfg.get('observable') else 'I_PV unobservable'}")
            if not cfg.get("observable"):
                print(f"{'':28s} online calibration converged in {w['online_cal_converged_runs']}/{w['runs']} runs:"
                      f" I_PV RMSE after it {w['online_cal_ipv_rmse_pct_isc']:5.2f} % Isc (worst);"
                      f" calibrated on {CALIBRATION_SCENARIO} first ({w['calibrated_runs']} runs,"
                      f" {w['calibrated_converged_runs']} converged): I_PV RMSE {w['calibrated_ipv_rmse_pct_isc']:5.2f}"
                      f" % Isc, after convergence {w['calibrated_ipv_cal_rmse_pct_isc']:5.2f} % Isc, P_c RMSE"
                      f" {w['calibrated_pc_rmse_pct']:5.2f} %, NEES in band min {w['calibrated_nees_in_band_frac']:.2f}")
                print(f"{'':28s} where the reported I_PV one-sigma <= {100 * IPV_SD_OK_FRAC_ISC:g} % Isc (min"
                      f" {w['ipv_sd_ok_frac_min']:.2f} of the samples): I_PV RMSE {w['ipv_sd_ok_rmse_pct_isc']:5.2f} % Isc,"
                      f" calibrated {w['calibrated_ipv_sd_ok_rmse_pct_isc']:5.2f} % Isc (worst)")
        for name, r in result.get("logs", {}).items():
            if "error" in r:
                print(f"{name:40s} ERROR {r['error']}")
                continue
            print(f"{name:40s} {r['rotors']} rotors {r['cells']}S: P_c integral {r['pc_integral_wh']:.4f} Wh vs "
                  f"measured V*I_b {r['measured_wh']:.4f} Wh ({r['pc_integral_err_pct']:+.2f} %); battery current "
                  f"rejected {r['battery_rejected']} of {r['battery_samples']} ({100 * r['battery_rejected_frac']:.2f} %)")
        if "sim_missing" in result:
            print(f"sim_hil.simulation not available ({result['sim_missing']}): timing only")
        print(f"updates_per_s {result['updates_per_s']:.0f} ({result['us_per_update']:.1f} us); "
              f"bare filterpy predict+update {result['baseline_filterpy_predict_update_per_s']:.0f}/s (4 rows),"
              f" {result['baseline_2row_filterpy_predict_update_per_s']:.0f}/s (2 rows); "
              f"ratio {result['ratio_to_filterpy']:.2f} / {result['ratio_to_filterpy_2row']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
