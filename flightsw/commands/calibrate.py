"""``flightsw calibrate LOG... [--vehicle V] --out V-calibrated.toml``: learn the vehicle from real logs.

The power estimator's motor-model scale s, additive load a and back-EMF gain k
(I_L = I_av + a + s I_m + k B, Eq. 12-16; B the motors' back-EMF current) are
learned wherever they are observable: the battery current
measures the load (a vehicle without PV, or a PV/MPPT current sensor) or ESC
currents are logged, and the log carries the motor outputs the model needs.
The logs are flown one after another, each starting from what the previous ones
taught (carried across flights), and the result is written as the vehicle file
with a calibrated ``[uncertainty]`` table (``motor_current_scale`` and its
one-sigma, ``load_offset_w`` and its one-sigma, ``backemf_gain`` with its one-sigma,
its correlation with the scale and the RMS back-EMF current it was learned at, the
model residual, the logs).
Loaded again (``--vehicle V-calibrated.toml`` anywhere), the estimator starts
from those values and uses the residual, not the declared tolerances, for what a
later flight cannot reveal.

A log that teaches nothing (no battery current, no motor outputs, I_PV unknown)
is listed with the reason; when no log teaches anything, nothing is written
(exit 2).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

HELP = "learn the motor-model scale and avionics load from real logs; write a calibrated vehicle file"

#: A log teaches the model when at least this many motor-model rows were fused while the load was measured.
MIN_LEARNING_ROWS = 50


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", help="ArduPilot .bin/.log, PX4 .ulg or .tlog flight logs")
    p.add_argument("--vehicle", default=None,
                   help="vehicle name or TOML file the logs were flown with (default: the non-solar "
                        "generic-multirotor built from the first log)")
    p.add_argument("--out", required=True, help="calibrated vehicle file to write (TOML)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def log_samples_and_vehicle(path, vehicle=None) -> tuple[list, Any, str]:
    """(samples, Vehicle, where the vehicle came from) of one log.

    ``vehicle``: a Vehicle, a shipped name or a TOML path; None = the non-solar
    generic multirotor with the rotor count, cells and capacity the log says
    (:func:`flightsw.replay.analysis.generic_vehicle`).
    """
    from flightsw.adapters.logs import detect_format, open_log
    from flightsw.adapters.logs.flightinfo import FlightInfo, read_flight_info
    from flightsw.vehicle import Vehicle, load_vehicle

    path = os.fspath(path)
    if vehicle is None:
        from flightsw.replay.analysis import generic_vehicle

        try:
            info = read_flight_info(path, detect_format(path))
        except (OSError, ValueError):
            info = None
        veh, why = generic_vehicle(info or FlightInfo())
    else:
        veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
        why = f"vehicle {veh.name}"
    samples = list(open_log(path, motor_count=veh.rotors.count))
    if veh.rotors.count and not any(s.motor_duty for s in samples) and vehicle is None:
        why += "; the log has no motor outputs"
    return samples, veh, why


def calibrate(paths, vehicle=None) -> tuple[Any, dict]:
    """(calibrated Vehicle or None, result) from the logs ``paths``, flown in order.

    Each log's estimator starts from the previous logs' posterior (a vehicle
    with the calibration so far).  The result lists per log what it taught.
    """
    base = None
    flights = []
    for path in paths:
        samples, veh, why = log_samples_and_vehicle(path, vehicle if vehicle is not None else base)
        base = base or veh
        flights.append((os.fspath(path), samples, why))
    return calibrate_flights(flights, base)


def calibrate_flights(flights, base) -> tuple[Any, dict]:
    """:func:`calibrate` on flights given as (name, samples, vehicle note), all flown by ``base``."""
    from flightsw.estimation import PowerEstimator
    from flightsw.vehicle import with_overrides

    cal = None  # the vehicle calibrated so far
    per: list[dict] = []
    for path, samples, why in flights:
        est = PowerEstimator(cal if cal is not None else base)
        vs = []
        for s in samples:
            est.update(s)
            if s.battery_voltage_v is not None and math.isfinite(s.battery_voltage_v) and s.battery_voltage_v > 0:
                vs.append(s.battery_voltage_v)
        got = est.learned()
        row: dict[str, Any] = {"log": os.fspath(path), "vehicle": why, "samples": len(samples), **got}
        if got["learning_rows"] < MIN_LEARNING_ROWS:
            row["taught"] = False
            row["why_not"] = _why_not(samples, base)
            per.append(row)
            continue
        row["taught"] = True
        v_mean = sum(vs) / len(vs) if vs else base.battery_nominal_v
        prev = (cal or base).uncertainty
        cal = with_overrides(base, **{
            "uncertainty.motor_current_scale": got["motor_current_scale"],
            "uncertainty.motor_current_scale_std": max(got["motor_current_scale_std"], 1e-4),
            "uncertainty.load_offset_w": got["load_offset_a"] * v_mean,
            "uncertainty.load_offset_std_w": got["load_offset_std_a"] * v_mean,
            "uncertainty.model_residual_a": got["model_residual_a"],
            "uncertainty.backemf_gain": got["backemf_gain"],
            "uncertainty.backemf_gain_std": max(got["backemf_gain_std"], 1e-5),
            "uncertainty.scale_backemf_correlation": got["scale_backemf_correlation"],
            "uncertainty.backemf_learned_mean_a": got["backemf_learned_mean_a"],
            "uncertainty.backemf_learned_std_a": got["backemf_learned_std_a"],
            "uncertainty.calibrated_from": tuple(prev.calibrated_from) + (Path(path).name,),
        })
        row["load_offset_w"] = got["load_offset_a"] * v_mean
        per.append(row)
    result = {"vehicle": base.name if base is not None else None, "logs": per, "calibrated": cal is not None}
    if cal is not None:
        u = cal.uncertainty
        result.update(motor_current_scale=u.motor_current_scale, motor_current_scale_std=u.motor_current_scale_std,
                      load_offset_w=u.load_offset_w, load_offset_std_w=u.load_offset_std_w,
                      model_residual_a=u.model_residual_a, backemf_gain=u.backemf_gain,
                      backemf_gain_std=u.backemf_gain_std, scale_backemf_correlation=u.scale_backemf_correlation)
    return cal, result


def _why_not(samples, veh) -> str:
    """Why a log taught the model nothing."""
    if not any(s.battery_current_a is not None and math.isfinite(s.battery_current_a) for s in samples):
        return "no battery current in the log"
    if not any(s.motor_duty or s.rotor_speed_rad_s for s in samples):
        return "no motor outputs or rotor speeds in the log (the motor model has no input)"
    if veh.has_pv and not any(s.pv_current_a is not None or s.esc_current_a is not None for s in samples):
        return "a solar vehicle without PV or ESC current: I_PV is unknown, the load is not measured"
    return f"fewer than {MIN_LEARNING_ROWS} motor-model updates while the load was measured"


def vehicle_toml(v) -> str:
    """A vehicle file (TOML) that loads back to ``v`` (no ``[pv]`` table for a vehicle without PV)."""
    d = dataclasses.asdict(v)
    lines = [f"# written by flightsw calibrate from {', '.join(v.uncertainty.calibrated_from) or 'no log'}"]
    tables = {}
    for k, val in d.items():
        if isinstance(val, dict):
            tables[k] = val
        else:
            lines.append(f"{k} = {_toml_value(val)}")
    for k, tab in tables.items():
        if k == "pv" and not v.has_pv:
            continue
        lines.append("")
        lines.append(f"[{k}]")
        lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in tab.items())
    return "\n".join(lines) + "\n"


def _toml_value(x) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, (int, float)):
        return repr(x)
    if isinstance(x, str):
        return json.dumps(x)
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_toml_value(e) for e in x) + "]"
    raise TypeError(f"cannot write {type(x).__name__} to TOML")


def run(args) -> int:
    from flightsw.vehicle import load_vehicle, vehicle_from_dict

    missing = [p for p in args.logs if not Path(p).is_file()]
    if missing:
        print(f"error: no such log: {', '.join(missing)}", file=sys.stderr)
        return 2
    cal, result = calibrate(args.logs, args.vehicle)
    if cal is None:
        if args.json:
            print(json.dumps(result, indent=2, default=str))
        for row in result["logs"]:
            print(f"error: {row['log']}: taught nothing: {row.get('why_not')}", file=sys.stderr)
        print("error: nothing written: no log made the motor model observable", file=sys.stderr)
        return 2
    text = vehicle_toml(cal)
    import tomllib

    vehicle_from_dict(tomllib.loads(text), source=args.out)  # it must load back before it is written
    out = Path(args.out)
    out.write_text(text)
    load_vehicle(out)
    result["out"] = str(out)
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    else:
        for row in result["logs"]:
            what = (f"scale {row['motor_current_scale']:.3f} +- {row['motor_current_scale_std']:.3f}, back-EMF gain "
                    f"{row['backemf_gain']:+.4f} +- {row['backemf_gain_std']:.4f}, offset "
                    f"{row['load_offset_w']:+.1f} W, residual {row['model_residual_a']:.2f} A, "
                    f"{row['learning_rows']} learning updates" if row["taught"] else f"taught nothing: {row['why_not']}")
            print(f"{row['log']}: {what}")
        print(f"wrote {out}: motor_current_scale {result['motor_current_scale']:.3f} +- "
              f"{result['motor_current_scale_std']:.3f}, backemf_gain {result['backemf_gain']:+.4f} +- "
              f"{result['backemf_gain_std']:.4f}, load_offset_w {result['load_offset_w']:+.2f} +- "
              f"{result['load_offset_std_w']:.2f} W, model_residual_a {result['model_residual_a']:.2f} A")
    return 0
