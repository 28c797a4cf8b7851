"""``flightsw calibrate`` on the real logs in ../shared/data (issue 12): what a log teaches, what it
cannot, and that the calibrated vehicle file predicts a held-out part of the same flight better.

The logs are read from ../shared/data/ (never copied here); the tests skip when it is absent.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from test_estimation_real import DATA, QUAD, _need  # the real logs' folder, and the skip when absent

from flightsw.cli import main
from flightsw.commands.calibrate import MIN_LEARNING_ROWS, calibrate_flights, log_samples_and_vehicle
from flightsw.estimation import PowerEstimator
from flightsw.vehicle import load_vehicle

OLD_BIN = DATA / "arducopter-3.1.3-2014-10-18.bin"


def test_px4_log_teaches_the_motor_model(tmp_path, capsys):
    _need(QUAD)
    out = tmp_path / "quad-calibrated.toml"
    assert main(["calibrate", str(QUAD), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"wrote {out}" in said and "learning updates" in said
    v = load_vehicle(out)  # it loads back
    u = v.uncertainty
    assert u.calibrated and u.calibrated_from == (QUAD.name,)
    # measured: scale 0.194 +- 0.003 (the generic vehicle's motors draw ~5x what this quad's do)
    assert 0.15 < u.motor_current_scale < 0.25, u.motor_current_scale
    assert 0.0 < u.motor_current_scale_std < 0.02
    assert 0.0 < u.model_residual_a < 2.0  # measured 0.74 A
    assert not v.has_pv and v.rotors.count == 4 and v.battery.cells_series == 8


def test_log_without_motor_outputs_teaches_nothing(tmp_path, capsys):
    _need(OLD_BIN)
    out = tmp_path / "never.toml"
    assert main(["calibrate", str(OLD_BIN), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "taught nothing" in err and "no motor outputs" in err and "nothing written" in err
    assert not out.exists()


def test_missing_log_is_an_error(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path / "absent.ulg"), "--out", str(tmp_path / "x.toml")]) == 2
    assert "no such log" in capsys.readouterr().err


def _model_only_pc_errors(vehicle, samples) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P_c - measured V I_b, measured V I_b, P_c one-sigma) with the battery current withheld."""
    est = PowerEstimator(vehicle)
    err, meas, sd = [], [], []
    for s in samples:
        e = est.update(dataclasses.replace(s, battery_current_a=None))
        ib, vb = s.battery_current_a, s.battery_voltage_v
        if ib is not None and vb and math.isfinite(ib) and math.isfinite(vb):
            err.append(e.pc_w - vb * ib)
            meas.append(vb * ib)
            sd.append(e.pc_std_w)
    return np.array(err), np.array(meas), np.array(sd)


def test_calibrated_vehicle_predicts_a_held_out_part_of_the_flight_better():
    """Calibrate on the first 60 % of the PX4 flight, then predict P_c on the last 40 % from the
    motor model alone (battery current withheld), scored against the measured V I_b.

    Measured: uncalibrated RMSE 2159 W (mean P_c 519 W), calibrated 24 W; both honest
    (97 % / 99 % of samples within 2 sigma)."""
    _need(QUAD)
    samples, veh, why = log_samples_and_vehicle(QUAD)
    cut = samples[0].t_s + 0.6 * (samples[-1].t_s - samples[0].t_s)
    train = [s for s in samples if s.t_s < cut]
    held = [s for s in samples if s.t_s >= cut]
    cal, result = calibrate_flights([("first 60 %", train, why)], veh)
    assert cal is not None and result["logs"][0]["learning_rows"] >= MIN_LEARNING_ROWS
    err0, meas, sd0 = _model_only_pc_errors(veh, held)
    err1, _, sd1 = _model_only_pc_errors(cal, held)
    assert len(meas) > 150
    rmse0, rmse1 = float(np.sqrt(np.mean(err0 ** 2))), float(np.sqrt(np.mean(err1 ** 2)))
    mean_pc = float(np.mean(meas))
    assert rmse1 < 0.1 * rmse0, (rmse0, rmse1)
    assert rmse1 < 0.15 * mean_pc, (rmse1, mean_pc)
    # the calibrated file is honest about what is left: the error within its reported spread
    assert float(np.mean(np.abs(err1) <= 2.0 * sd1)) >= 0.9
