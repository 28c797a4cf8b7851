"""The OUQ response ``endurance_soc_deficit``: reserve SoC minus the minimum SoC over the horizon.

Registered in :data:`flightsw.ouq.responses.RESPONSES`, so a problem file (``flightsw ouq``) or the
``flightsw endurance`` command states the certificate of issue 17 in the framework of Eq. (21)-(23):
failure is ``min SoC < reserve``, i.e. the response exceeds the threshold 0, and
U = sup P[reserve_soc - min_soc > 0] over the admissible measures of the uncertain inputs.

Arguments are numbers only (the date as year, month, day; the PV geometry as a code: 0 sphere, 1 flat,
2 curved).  The inputs that may be uncertain are ``eta``, ``clearness`` (every day) or
``clearness_day_1`` .. ``clearness_day_7`` (one day each; -1 = use ``clearness``),
``consumption_factor``, ``battery_wh``; every other argument sets the sky or the grid and must be a
constant (``check`` says so, naming the key).  Monotone signs (battery.py's reflection formula): the
deficit decreases with eta, clearness and battery energy and increases with the consumption factor.
"""
from __future__ import annotations

import datetime as _dt
import functools
import math
from typing import Any, Mapping

import numpy as np

from flightsw.ouq.responses import Response

GEOMETRY_CODES = ("sphere", "flat", "curved")
UNCERTAIN = ("eta", "clearness", "consumption_factor", "battery_wh") + tuple(
    f"clearness_day_{d}" for d in range(1, 8))

_SPEC_NUMERIC = ("lat_deg", "lon_deg", "days", "step_s", "start_solar_hour", "altitude_m", "linke_turbidity",
                 "pv_area_m2", "hull_length_m", "hull_width_m", "hull_height_m", "heading_deg", "albedo",
                 "temp_air_c", "gamma_per_k", "mppt_efficiency", "charge_efficiency", "discharge_efficiency",
                 "charge_power_max_w", "initial_soc", "reserve_soc", "avionics_w", "rho_kg_m3", "cd",
                 "frontal_area_m2", "airspeed_m_s", "night_airspeed_m_s", "propulsive_efficiency")
ARGUMENTS = ("year", "month", "day", "pv_geometry_code") + _SPEC_NUMERIC + UNCERTAIN

#: defaults: the Section VII sphere at Brunel (51.5 N, 0.47 W) on 21 June, 1 day from solar noon
DEFAULTS: dict[str, float] = {
    "year": 2025.0, "month": 6.0, "day": 21.0, "pv_geometry_code": 0.0, "lat_deg": 51.5, "lon_deg": -0.47,
    "days": 1.0, "step_s": 600.0, "start_solar_hour": 12.0, "altitude_m": 0.0, "linke_turbidity": 3.0,
    "pv_area_m2": 4.908738521234052, "hull_length_m": 2.5, "hull_width_m": 2.5, "hull_height_m": 2.5,
    "heading_deg": 0.0, "albedo": 0.2, "temp_air_c": 15.0, "gamma_per_k": -0.004, "mppt_efficiency": 0.95,
    "charge_efficiency": 0.95, "discharge_efficiency": 0.95, "charge_power_max_w": 444.0, "initial_soc": 1.0,
    "reserve_soc": 0.1, "avionics_w": 10.0, "rho_kg_m3": 1.2, "cd": 1.0, "frontal_area_m2": 4.908738521234052,
    "airspeed_m_s": 2.0, "night_airspeed_m_s": -1.0, "propulsive_efficiency": 1.0,
    "eta": 0.10, "clearness": 1.0, "consumption_factor": 1.0, "battery_wh": 444.0,
    **{f"clearness_day_{d}": -1.0 for d in range(1, 8)},
}
SIGNS = {"eta": -1, "clearness": -1, "consumption_factor": 1, "battery_wh": -1,
         **{f"clearness_day_{d}": -1 for d in range(1, 8)}}


def spec_from_arguments(a: Mapping[str, Any]):
    """The :class:`EnduranceSpec` of the response's scalar arguments (not validated here)."""
    from flightsw.endurance.model import EnduranceSpec
    date = _dt.date(int(a["year"]), int(a["month"]), int(a["day"]))
    return EnduranceSpec(date=date, pv_geometry=GEOMETRY_CODES[int(a["pv_geometry_code"])],
                         **{k: float(a[k]) for k in _SPEC_NUMERIC})


_CONSTANT_KEYS = ("year", "month", "day", "pv_geometry_code") + _SPEC_NUMERIC


def _scalar(v) -> float:
    return float(v) if isinstance(v, (float, int)) else float(np.asarray(v, dtype=float).reshape(-1)[0])


@functools.lru_cache(maxsize=64)
def _prepared(key: tuple):
    """The validated-free spec and its memoized sky for the constants ``key`` (a solver calls the
    response hundreds of times on the same constants: build them once)."""
    from flightsw.endurance.model import irradiance_profile
    spec = spec_from_arguments(dict(zip(_CONSTANT_KEYS, key)))
    return spec, irradiance_profile(spec)


def endurance_soc_deficit(**kw):
    """reserve_soc - min SoC over the horizon (failure: > 0), vectorized over the uncertain inputs."""
    from flightsw.endurance.model import min_soc
    spec, prof = _prepared(tuple(_scalar(kw[k]) for k in _CONSTANT_KEYS))
    args = {k: np.asarray(kw[k], dtype=float) for k in ("eta", "clearness", "consumption_factor", "battery_wh")}
    daily = {}
    for d in range(1, 8):
        v = kw[f"clearness_day_{d}"]
        if isinstance(v, (float, int)) and v < 0:
            continue
        v = np.asarray(v, dtype=float)
        if np.any(v >= 0):
            daily[d - 1] = np.where(v >= 0, v, args["clearness"])
    shape = np.broadcast_shapes(*[a.shape for a in args.values()], *[v.shape for v in daily.values()])
    args = {k: np.broadcast_to(a, shape) for k, a in args.items()}
    daily = {d: np.broadcast_to(v, shape) for d, v in daily.items()}
    with np.errstate(divide="ignore", invalid="ignore"):
        m = min_soc(spec, eta=args["eta"], clearness=args["clearness"], consumption_factor=args["consumption_factor"],
                    battery_wh=args["battery_wh"], daily_clearness=daily or None, profile=prof)
    out = spec.reserve_soc - m
    return np.where(np.isfinite(out), out, np.inf)


def check(constants: Mapping[str, float], inputs: tuple[str, ...]) -> list[tuple[str, str]]:
    """Every argument in its range; the sky and grid constants may not be uncertain inputs."""
    from flightsw.endurance.model import MAX_DAYS, RANGES, range_problem
    out = []
    for k in inputs:
        if k not in UNCERTAIN:
            out.append((k, f"must be a constant (it sets the sky, the grid or the vehicle); the uncertain "
                           f"inputs are {', '.join(UNCERTAIN[:4])} and clearness_day_1..7"))
    if out:
        return out
    a = {**DEFAULTS, **constants}
    for k in _SPEC_NUMERIC + UNCERTAIN[:4]:
        if k in inputs:
            continue
        if k == "night_airspeed_m_s" and a[k] < 0:
            continue
        why = range_problem(k, a[k])
        if why:
            out.append((k, why))
    try:
        _dt.date(int(a["year"]), int(a["month"]), int(a["day"]))
        if any(a[k] != int(a[k]) for k in ("year", "month", "day")) or not 1900 <= a["year"] <= 2200:
            raise ValueError("year 1900-2200, whole numbers")
    except (ValueError, OverflowError) as exc:
        out.append(("day", f"year/month/day do not form a date ({exc}), got "
                           f"{a['year']!r}-{a['month']!r}-{a['day']!r}"))
    if a["pv_geometry_code"] not in (0.0, 1.0, 2.0):
        out.append(("pv_geometry_code", f"must be 0 (sphere), 1 (flat) or 2 (curved), got {a['pv_geometry_code']!r}"))
    for d in range(1, 8):
        k = f"clearness_day_{d}"
        if k not in inputs and a[k] >= 0 and range_problem("clearness", a[k]):
            out.append((k, range_problem("clearness", a[k]) or ""))
        if (k in inputs or a[k] >= 0) and d > math.ceil(a["days"] - 1e-9):
            out.append((k, f"day {d} is beyond the horizon of {a['days']:g} days"))
    if not out:
        steps = a["days"] * 86400.0 / a["step_s"]
        if abs(steps - round(steps)) > 1e-6 or steps < 2:
            out.append(("step_s", f"must divide the horizon ({a['days']:g} days) into at least 2 whole steps, "
                                  f"got {a['step_s']:g} s"))
        elif a["days"] > MAX_DAYS:
            out.append(("days", f"at most {MAX_DAYS}"))
    return out


ENDURANCE_SOC_DEFICIT = Response(
    "endurance_soc_deficit", endurance_soc_deficit, ARGUMENTS, DEFAULTS, SIGNS, None,
    "reserve_soc - min SoC over the days (diurnal pvlib model; fails when > 0)", check=check)
