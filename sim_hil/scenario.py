"""Scenarios: TOML files describing environment, reference, sensors, faults, seed.

Schema (every table optional; unknown keys are refused with an error naming them):

```toml
name = "clear-sky"            # defaults to the file stem
description = "..."
vehicle = "section7-sphere"   # default vehicle (a shipped name or a path)
model = "6dof"                # "6dof" | "3dof" (Section VII longitudinal)
seed = 0                      # same seed, same run
dt_s = 0.005                  # fixed integration / control step [s]
duration_s = 600.0            # suggested run length [s] (tests, demo, bench)

[home]                        # geodetic home (NED origin)
latitude_deg = 51.5327
longitude_deg = -0.4757
altitude_m = 30.0             # AMSL [m]

[plant]                       # sim_hil.plant.PlantConfig fields
reversible_rotors = true      # omitted: true when buoyancy_fraction >= 0.9
cg_below_cb_m = 0.0
esc_bandwidth_rad_s = 25.0
pv_incidence = "auto"         # auto | flat | sphere | none
pv_derate = 0.5               # omitted: bus power = eta G A_PV at nominal G, 25 C
initial_soc = 1.0
rotor_positions_m = [[0,0,1.25], [-1.65,0,0]]   # explicit layout (with rotor_axes, rotor_torque_sign)

[environment]
ambient_temp_c = 20.0

[irradiance]
profile = "constant"          # constant | clear-sky | table
irradiance_w_m2 = 1000.0      # constant value, or clear-sky value with the sun at zenith
diffuse_fraction = 0.1
table = [[0.0, 1000.0], [60.0, 400.0]]            # profile = "table": (t_s, W/m^2)
[[irradiance.clouds]]         # passing clouds (any number)
t_start_s = 60.0
duration_s = 40.0
transmittance = 0.25
ramp_s = 8.0
[irradiance.random_clouds]    # Poisson clouds drawn from the seed
rate_per_min = 1.0
duration_s = [20.0, 60.0]
transmittance = [0.2, 0.6]

[sun]
mode = "fixed"                # fixed | ramp (dusk) | solar
elevation_deg = 60.0
azimuth_deg = 180.0
elevation_end_deg = 0.0       # ramp
ramp_s = 600.0                # ramp
latitude_deg = 51.5           # solar
day_of_year = 172             # solar
solar_time_h = 12.0           # solar, at t = 0

[wind]
mean_ned_m_s = [0.0, 0.0, 0.0]
turbulence_std_m_s = 0.0
random_gust_rate_per_min = 0.0
random_gust_amplitude_m_s = 2.0
[[wind.gusts]]
t_start_s = 30.0
duration_s = 5.0
amplitude_ned_m_s = [2.0, 0.0, 0.0]

[params]                      # PX4 parameter overrides at start (ParamStore names)
MPC_XY_CRUISE = 3.0

[reference]                   # what the vehicle flies by itself when auto = true
auto = false                  # true: start airborne, armed, in OFFBOARD (x/z) or MISSION (waypoints)
start_alt_m = 5.0             # initial altitude above home for auto
t_start_s = 1.0               # reference start time
[reference.x]                 # north set-point [m] relative to the start
kind = "ramp"                 # none | step | ramp | Z1..Z5 | table
amplitude_m = 1.0             # step / profile amplitude
slope_m_s = 1.0               # ramp slope
period_s = 10.0               # Z3 / Z4 period
table = [[0, 0], [10, 5]]
[reference.z]                 # altitude set-point [m, up] relative to start_alt_m
kind = "step"
[[reference.waypoints]]       # mission (relative to home); becomes the loaded mission
north_m = 500.0
east_m = 0.0
alt_m = 10.0
speed_m_s = 3.0
hold_s = 0.0

[sensors]
pv = true                     # false: no PV sensor (pv_* measurements are None)
[sensors.noise]               # one-sigma white noise per measured field (units of the field)
battery_voltage_v = 0.02
[sensors.bias]
battery_current_a = 0.1

[[faults]]
kind = "pv_string_loss"       # pv_string_loss | sensor_dropout | sensor_stuck
t_start_s = 100.0
t_end_s = 200.0               # omitted: until the end
strings = 2                   # pv_string_loss: strings lost
field = "pv_current_a"        # sensor_dropout / sensor_stuck: the measured field
```

Figure 12 of the paper is an image; the Z2..Z5 shapes here are assumptions
(documented in :func:`profile_value`): Z1 unit step, Z2 a trapezoidal duty
cycle, Z3 a square wave, Z4 a raised-cosine wave, Z5 a staircase up and down.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from flightsw.records import finite_number
from sim_hil.environment import (
    Cloud, EnvironmentConfig, Gust, IrradianceConfig, RandomClouds, SunConfig, WindConfig,
)
from sim_hil.plant import PlantConfig

SHIPPED = ("clear-sky", "passing-clouds", "dusk", "gusty", "pv-sensor-absent", "pv-sensor-stuck",
           "step-reference", "demo-clouds")

#: Fields of VehicleState that sensors measure (noise / bias / dropout / stuck apply).
MEASURED_FIELDS = (
    "position_ned_m", "velocity_ned_m_s", "attitude_rpy_rad", "body_rates_rad_s",
    "battery_voltage_v", "battery_current_a", "battery_remaining_frac",
    "pv_voltage_v", "pv_current_a", "pv_power_w", "rotor_speed_rad_s", "esc_current_a",
    "esc_voltage_v", "irradiance_w_m2", "cell_temp_c", "airspeed_m_s",
)

DEFAULT_NOISE = {
    "position_ned_m": 0.05, "velocity_ned_m_s": 0.03, "attitude_rpy_rad": 0.002,
    "body_rates_rad_s": 0.002, "battery_voltage_v": 0.02, "battery_current_a": 0.1,
    "pv_voltage_v": 0.05, "pv_current_a": 0.05, "rotor_speed_rad_s": 2.0,
    "esc_current_a": 0.1, "esc_voltage_v": 0.02, "irradiance_w_m2": 5.0, "cell_temp_c": 0.1,
    "airspeed_m_s": 0.1,
}

FAULT_KINDS = ("pv_string_loss", "sensor_dropout", "sensor_stuck")
AXIS_KINDS = ("none", "step", "ramp", "Z1", "Z2", "Z3", "Z4", "Z5", "table")


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the offending key."""


@dataclass(frozen=True)
class AxisReference:
    kind: str = "none"
    amplitude_m: float = 1.0
    slope_m_s: float = 1.0
    period_s: float = 10.0
    table: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Waypoint:
    north_m: float
    east_m: float = 0.0
    alt_m: float = 10.0
    speed_m_s: float | None = None
    hold_s: float = 0.0
    acceptance_radius_m: float | None = None


@dataclass(frozen=True)
class Reference:
    auto: bool = False
    start_alt_m: float = 5.0
    t_start_s: float = 1.0
    x: AxisReference = field(default_factory=AxisReference)
    z: AxisReference = field(default_factory=AxisReference)
    waypoints: tuple[Waypoint, ...] = ()


@dataclass(frozen=True)
class Fault:
    kind: str
    t_start_s: float = 0.0
    t_end_s: float = math.inf
    strings: int = 1
    field: str = ""

    def active(self, t_s: float) -> bool:
        return self.t_start_s <= t_s < self.t_end_s


@dataclass(frozen=True)
class Sensors:
    pv: bool = True
    noise: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_NOISE))
    bias: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Home:
    latitude_deg: float = 51.5327
    longitude_deg: float = -0.4757
    altitude_m: float = 30.0


@dataclass(frozen=True)
class Scenario:
    name: str = "default"
    description: str = ""
    vehicle: str = "section7-sphere"
    model: str = "6dof"
    seed: int = 0
    dt_s: float = 0.005
    duration_s: float = 600.0
    home: Home = field(default_factory=Home)
    plant: PlantConfig = field(default_factory=PlantConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    params: Mapping[str, float] = field(default_factory=dict)
    reference: Reference = field(default_factory=Reference)
    sensors: Sensors = field(default_factory=Sensors)
    faults: tuple[Fault, ...] = ()
    source: str = "<default>"


# --- profiles ---------------------------------------------------------------------

def profile_value(ax: AxisReference, tau_s: float) -> float:
    """Set-point offset [m] of an axis reference at time tau since the reference start.

    step/Z1: amplitude for tau >= 0.  ramp: slope * tau.  Z2: trapezoid, up over
    period/5, hold 2 period/5, down over period/5, then 0.  Z3: square wave of
    the period (first half high).  Z4: raised cosine amplitude (1 - cos(2 pi tau/T))/2.
    Z5: staircase of 4 steps of amplitude/2 every period/2 (0, A/2, A, A/2, 0 ...).
    table: piecewise linear (tau, value).
    """
    k = ax.kind
    if k == "none" or tau_s < 0:
        return 0.0 if k != "table" or not ax.table else ax.table[0][1] if tau_s < 0 else _table(ax.table, tau_s)
    a, per = ax.amplitude_m, ax.period_s
    if k in ("step", "Z1"):
        return a
    if k == "ramp":
        return ax.slope_m_s * tau_s
    if k == "Z2":
        r = per / 5.0
        if tau_s < r:
            return a * tau_s / r
        if tau_s < 3 * r:
            return a
        if tau_s < 4 * r:
            return a * (4 * r - tau_s) / r
        return 0.0
    if k == "Z3":
        return a if (tau_s % per) < per / 2 else 0.0
    if k == "Z4":
        return a * 0.5 * (1.0 - math.cos(2 * math.pi * tau_s / per))
    if k == "Z5":
        steps = (0.0, 0.5, 1.0, 0.5)
        return a * steps[int(tau_s // (per / 2)) % 4]
    return _table(ax.table, tau_s)


def _table(tab, t):
    if t <= tab[0][0]:
        return tab[0][1]
    for (t0, v0), (t1, v1) in zip(tab, tab[1:]):
        if t <= t1:
            return v0 + (v1 - v0) * (t - t0) / (t1 - t0) if t1 > t0 else v1
    return tab[-1][1]


# --- parsing ----------------------------------------------------------------------

#: Largest magnitude of any number in a scenario (times [s], positions [m], ...); a week is 6e5 s.
MAX_MAGNITUDE = 1e7


def _finite(c: Any) -> bool:
    """A real number (not a bool), finite, of magnitude at most MAX_MAGNITUDE."""
    return finite_number(c, MAX_MAGNITUDE)


def _num(d: Mapping, key: str, where: str, default: Any = None, *, lo: float | None = None,
         hi: float | None = None, integer: bool = False, allow_inf: bool = False) -> Any:
    if key not in d:
        return default
    v = d[key]
    name = f"{where}.{key}" if where else key
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{name}: expected a number, got {v!r}")
    if not _finite(v) and not (allow_inf and v == math.inf):
        raise ScenarioError(f"{name}: must be finite with magnitude at most {MAX_MAGNITUDE:g}, got {v!r}")
    if integer:
        if int(v) != v:
            raise ScenarioError(f"{name}: expected an integer, got {v!r}")
        v = int(v)
    else:
        v = float(v)
    if lo is not None and v < lo:
        raise ScenarioError(f"{name}: must be >= {lo:g}, got {v!r}")
    if hi is not None and v > hi:
        raise ScenarioError(f"{name}: must be <= {hi:g}, got {v!r}")
    return v


def _str(d, key, where, default, choices=None):
    if key not in d:
        return default
    v = d[key]
    name = f"{where}.{key}" if where else key
    if not isinstance(v, str):
        raise ScenarioError(f"{name}: expected a string, got {v!r}")
    if choices and v not in choices:
        raise ScenarioError(f"{name}: must be one of {', '.join(choices)}, got {v!r}")
    return v


def _bool(d, key, where, default):
    if key not in d:
        return default
    v = d[key]
    if not isinstance(v, bool):
        raise ScenarioError(f"{where}.{key}: expected true or false, got {v!r}")
    return v


def _vec(d, key, where, n, default):
    if key not in d:
        return default
    v = d[key]
    name = f"{where}.{key}"
    if not isinstance(v, list) or len(v) != n or not all(_finite(c) for c in v):
        raise ScenarioError(f"{name}: expected a list of {n} finite numbers, got {v!r}")
    return tuple(float(c) for c in v)


def _pairs(d, key, where, default=()):
    if key not in d:
        return default
    v = d[key]
    name = f"{where}.{key}"
    if not isinstance(v, list) or not v or not all(
        isinstance(p, list) and len(p) == 2 and all(_finite(c) for c in p) for p in v
    ):
        raise ScenarioError(f"{name}: expected a non-empty list of [t, value] pairs of finite numbers, got {v!r}")
    out = tuple((float(a), float(b)) for a, b in v)
    if any(b[0] < a[0] for a, b in zip(out, out[1:])):
        raise ScenarioError(f"{name}: times must not decrease")
    return out


def _table_of(d, key, where) -> Mapping:
    v = d.get(key, {})
    if not isinstance(v, Mapping):
        raise ScenarioError(f"{where + '.' if where else ''}{key}: expected a table, got {v!r}")
    return v


def _only(d: Mapping, allowed: set[str], where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise ScenarioError(f"{where + '.' if where else ''}{extra[0]}: unknown key")


def _range2(d, key, where, default):
    v = _vec(d, key, where, 2, default)
    if v[0] > v[1]:
        raise ScenarioError(f"{where}.{key}: lower bound above upper bound")
    return v


def _axis(d: Mapping, where: str) -> AxisReference:
    _only(d, {"kind", "amplitude_m", "slope_m_s", "period_s", "table"}, where)
    kind = _str(d, "kind", where, "none", AXIS_KINDS)
    tab = _pairs(d, "table", where)
    if kind == "table" and not tab:
        raise ScenarioError(f"{where}.table: needed when kind = \"table\"")
    return AxisReference(kind, _num(d, "amplitude_m", where, 1.0), _num(d, "slope_m_s", where, 1.0),
                         _num(d, "period_s", where, 10.0, lo=1e-3), tab)


def scenario_from_dict(data: Mapping[str, Any], *, source: str = "<dict>", name: str = "") -> Scenario:
    """Build and validate a Scenario; ScenarioError names the key."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{source}: expected a table, got {type(data).__name__}")
    try:
        return _parse(data, source, name)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def _parse(d: Mapping[str, Any], source: str, stem: str) -> Scenario:
    from sim_hil.params import ParamError, ParamStore

    top = {"name", "description", "vehicle", "model", "seed", "dt_s", "duration_s", "home", "plant",
           "environment", "irradiance", "sun", "wind", "params", "reference", "sensors", "faults"}
    _only(d, top, "")
    name = _str(d, "name", "", stem or "scenario")
    desc = _str(d, "description", "", "")
    vehicle = _str(d, "vehicle", "", "section7-sphere")
    model = _str(d, "model", "", "6dof", ("6dof", "3dof"))
    seed = _num(d, "seed", "", 0, lo=0, hi=2**32 - 1, integer=True)
    dt = _num(d, "dt_s", "", 0.005, lo=1e-4, hi=0.05)
    dur = _num(d, "duration_s", "", 600.0, lo=0.0, hi=1e6)
    h = _table_of(d, "home", "")
    _only(h, {"latitude_deg", "longitude_deg", "altitude_m"}, "home")
    home = Home(_num(h, "latitude_deg", "home", 51.5327, lo=-90, hi=90),
                _num(h, "longitude_deg", "home", -0.4757, lo=-180, hi=180),
                _num(h, "altitude_m", "home", 30.0))
    # plant
    p = _table_of(d, "plant", "")
    pf = {f.name for f in dataclasses.fields(PlantConfig)}
    _only(p, pf, "plant")
    pk: dict[str, Any] = {}
    if "reversible_rotors" in p:
        pk["reversible_rotors"] = _bool(p, "reversible_rotors", "plant", None)
    for k, lo in (("cg_below_cb_m", None), ("esc_bandwidth_rad_s", 0.1), ("esc_current_limit_a", 1.0), ("ground_alt_m", 0.0), ("pv_update_s", 1e-3)):
        if k in p:
            pk[k] = _num(p, k, "plant", lo=lo)
    if "initial_soc" in p:
        pk["initial_soc"] = _num(p, "initial_soc", "plant", lo=0.0, hi=1.0)
    if "pv_derate" in p:
        pk["pv_derate"] = _num(p, "pv_derate", "plant", lo=0.0, hi=1.0)
    if "pv_incidence" in p:
        pk["pv_incidence"] = _str(p, "pv_incidence", "plant", "auto", ("auto", "flat", "sphere", "none"))
    for k in ("rotor_positions_m", "rotor_axes"):
        if k in p:
            v = p[k]
            if not isinstance(v, list) or not all(isinstance(r, list) and len(r) == 3 and all(_finite(c) for c in r)
                                                  for r in v):
                raise ScenarioError(f"plant.{k}: expected a list of [x, y, z] rows of finite numbers")
            pk[k] = tuple(tuple(float(c) for c in r) for r in v)
    if "rotor_torque_sign" in p:
        v = p["rotor_torque_sign"]
        if not isinstance(v, list) or not all(_finite(c) for c in v):
            raise ScenarioError("plant.rotor_torque_sign: expected a list of finite numbers")
        pk["rotor_torque_sign"] = tuple(float(c) for c in v)
    try:
        plant = PlantConfig(**pk)
    except (TypeError, ValueError) as exc:
        msg = str(exc)
        raise ScenarioError(msg if msg.startswith("plant.") else f"plant: {msg}") from None
    # environment
    e = _table_of(d, "environment", "")
    _only(e, {"ambient_temp_c"}, "environment")
    ir = _table_of(d, "irradiance", "")
    _only(ir, {"profile", "irradiance_w_m2", "diffuse_fraction", "table", "clouds", "random_clouds"}, "irradiance")
    clouds = []
    cl = ir.get("clouds", [])
    if not isinstance(cl, list):
        raise ScenarioError("irradiance.clouds: expected an array of tables ([[irradiance.clouds]])")
    for i, c in enumerate(cl):
        w = f"irradiance.clouds[{i}]"
        if not isinstance(c, Mapping):
            raise ScenarioError(f"{w}: expected a table")
        _only(c, {"t_start_s", "duration_s", "transmittance", "ramp_s"}, w)
        for req in ("t_start_s", "duration_s"):
            if req not in c:
                raise ScenarioError(f"{w}.{req}: missing required key")
        clouds.append(Cloud(_num(c, "t_start_s", w), _num(c, "duration_s", w, lo=0.0),
                            _num(c, "transmittance", w, 0.3, lo=0.0, hi=1.0), _num(c, "ramp_s", w, 5.0, lo=1e-3)))
    rc = _table_of(ir, "random_clouds", "irradiance")
    _only(rc, {"rate_per_min", "duration_s", "transmittance", "ramp_s", "horizon_s"}, "irradiance.random_clouds")
    w = "irradiance.random_clouds"
    rclouds = RandomClouds(_num(rc, "rate_per_min", w, 0.0, lo=0.0, hi=60.0), _range2(rc, "duration_s", w, (20.0, 60.0)),
                           _range2(rc, "transmittance", w, (0.2, 0.6)), _num(rc, "ramp_s", w, 5.0, lo=1e-3),
                           _num(rc, "horizon_s", w, 3600.0, lo=0.0, hi=86400.0))
    prof = _str(ir, "profile", "irradiance", "constant", ("constant", "clear-sky", "table"))
    tab = _pairs(ir, "table", "irradiance")
    if prof == "table" and not tab:
        raise ScenarioError("irradiance.table: needed when profile = \"table\"")
    irr = IrradianceConfig(prof, _num(ir, "irradiance_w_m2", "irradiance", 1000.0, lo=0.0, hi=1500.0),
                           _num(ir, "diffuse_fraction", "irradiance", 0.1, lo=0.0, hi=1.0), tab, tuple(clouds), rclouds)
    s = _table_of(d, "sun", "")
    _only(s, {f.name for f in dataclasses.fields(SunConfig)}, "sun")
    sun = SunConfig(
        _str(s, "mode", "sun", "fixed", ("fixed", "ramp", "solar")),
        _num(s, "elevation_deg", "sun", 60.0, lo=-90, hi=90), _num(s, "azimuth_deg", "sun", 180.0),
        _num(s, "elevation_end_deg", "sun", 0.0, lo=-90, hi=90), _num(s, "azimuth_end_deg", "sun", None),
        _num(s, "ramp_s", "sun", 600.0, lo=0.0), _num(s, "latitude_deg", "sun", 51.53, lo=-90, hi=90),
        _num(s, "day_of_year", "sun", 172, lo=1, hi=366, integer=True), _num(s, "solar_time_h", "sun", 12.0),
    )
    wd = _table_of(d, "wind", "")
    _only(wd, {f.name for f in dataclasses.fields(WindConfig)}, "wind")
    gusts = []
    gl = wd.get("gusts", [])
    if not isinstance(gl, list):
        raise ScenarioError("wind.gusts: expected an array of tables ([[wind.gusts]])")
    for i, g in enumerate(gl):
        w = f"wind.gusts[{i}]"
        if not isinstance(g, Mapping):
            raise ScenarioError(f"{w}: expected a table")
        _only(g, {"t_start_s", "duration_s", "amplitude_ned_m_s"}, w)
        for req in ("t_start_s", "duration_s", "amplitude_ned_m_s"):
            if req not in g:
                raise ScenarioError(f"{w}.{req}: missing required key")
        gusts.append(Gust(_num(g, "t_start_s", w), _num(g, "duration_s", w, lo=1e-3), _vec(g, "amplitude_ned_m_s", w, 3, None)))
    wind = WindConfig(
        _vec(wd, "mean_ned_m_s", "wind", 3, (0.0, 0.0, 0.0)), _num(wd, "turbulence_std_m_s", "wind", 0.0, lo=0.0),
        _num(wd, "turbulence_modes", "wind", 8, lo=1, hi=64, integer=True), tuple(gusts),
        _num(wd, "random_gust_rate_per_min", "wind", 0.0, lo=0.0, hi=60.0), _num(wd, "random_gust_amplitude_m_s", "wind", 2.0, lo=0.0),
        _range2(wd, "random_gust_duration_s", "wind", (2.0, 8.0)), _num(wd, "horizon_s", "wind", 3600.0, lo=0.0, hi=86400.0),
    )
    env = EnvironmentConfig(irr, sun, wind, _num(e, "ambient_temp_c", "environment", 20.0, lo=-60, hi=60))
    # params
    pr = _table_of(d, "params", "")
    store = ParamStore()
    params: dict[str, float] = {}
    for k, v in pr.items():
        try:
            params[k] = store.check(k, v)
        except ParamError as exc:
            raise ScenarioError(f"params.{exc}") from None
    # reference
    r = _table_of(d, "reference", "")
    _only(r, {"auto", "start_alt_m", "t_start_s", "x", "z", "waypoints"}, "reference")
    wps = []
    wl = r.get("waypoints", [])
    if not isinstance(wl, list):
        raise ScenarioError("reference.waypoints: expected an array of tables ([[reference.waypoints]])")
    for i, wp in enumerate(wl):
        w = f"reference.waypoints[{i}]"
        if not isinstance(wp, Mapping):
            raise ScenarioError(f"{w}: expected a table")
        _only(wp, {"north_m", "east_m", "alt_m", "speed_m_s", "hold_s", "acceptance_radius_m"}, w)
        if "north_m" not in wp:
            raise ScenarioError(f"{w}.north_m: missing required key")
        wps.append(Waypoint(_num(wp, "north_m", w), _num(wp, "east_m", w, 0.0), _num(wp, "alt_m", w, 10.0),
                            _num(wp, "speed_m_s", w, None, lo=0.0), _num(wp, "hold_s", w, 0.0, lo=0.0),
                            _num(wp, "acceptance_radius_m", w, None, lo=0.0)))
    ref = Reference(_bool(r, "auto", "reference", False), _num(r, "start_alt_m", "reference", 5.0, lo=0.0),
                    _num(r, "t_start_s", "reference", 1.0, lo=0.0),
                    _axis(_table_of(r, "x", "reference"), "reference.x"),
                    _axis(_table_of(r, "z", "reference"), "reference.z"), tuple(wps))
    if ref.auto and ref.waypoints and (ref.x.kind != "none" or ref.z.kind != "none"):
        raise ScenarioError("reference.waypoints: give either waypoints or x/z references, not both")
    # sensors
    se = _table_of(d, "sensors", "")
    _only(se, {"pv", "noise", "bias"}, "sensors")
    noise = dict(DEFAULT_NOISE)
    for k, v in _table_of(se, "noise", "sensors").items():
        if k not in MEASURED_FIELDS:
            raise ScenarioError(f"sensors.noise.{k}: unknown measured field (known: {', '.join(MEASURED_FIELDS)})")
        noise[k] = _num({k: v}, k, "sensors.noise", lo=0.0)
    bias = {}
    for k, v in _table_of(se, "bias", "sensors").items():
        if k not in MEASURED_FIELDS:
            raise ScenarioError(f"sensors.bias.{k}: unknown measured field (known: {', '.join(MEASURED_FIELDS)})")
        bias[k] = _num({k: v}, k, "sensors.bias")
    sensors = Sensors(_bool(se, "pv", "sensors", True), noise, bias)
    # faults
    faults = []
    fl = d.get("faults", [])
    if not isinstance(fl, list):
        raise ScenarioError("faults: expected an array of tables ([[faults]])")
    for i, f in enumerate(fl):
        w = f"faults[{i}]"
        if not isinstance(f, Mapping):
            raise ScenarioError(f"{w}: expected a table")
        _only(f, {"kind", "t_start_s", "t_end_s", "strings", "field"}, w)
        if "kind" not in f:
            raise ScenarioError(f"{w}.kind: missing required key")
        kind = _str(f, "kind", w, "", FAULT_KINDS)
        fld = _str(f, "field", w, "")
        if kind != "pv_string_loss" and fld not in MEASURED_FIELDS:
            raise ScenarioError(f"{w}.field: must name a measured field ({', '.join(MEASURED_FIELDS)}), got {fld!r}")
        t0 = _num(f, "t_start_s", w, 0.0, lo=0.0)
        t1 = _num(f, "t_end_s", w, math.inf, allow_inf=True)
        if t1 <= t0:
            raise ScenarioError(f"{w}.t_end_s: must be after t_start_s")
        faults.append(Fault(kind, t0, t1, _num(f, "strings", w, 1, lo=1, integer=True), fld))
    return Scenario(name, desc, vehicle, model, seed, dt, dur, home, plant, env, params, ref, sensors,
                    tuple(faults), source)


def shipped_scenario_path(name: str) -> Path:
    return Path(str(resources.files("sim_hil") / "scenarios" / f"{name}.toml"))


def load_scenario(name_or_path: str | Path | None = None) -> Scenario:
    """A shipped scenario by name (see :data:`SHIPPED`), a TOML path, or None for clear-sky."""
    if name_or_path is None:
        name_or_path = "clear-sky"
    p = Path(name_or_path)
    if not p.suffix and str(name_or_path) in SHIPPED:
        p = shipped_scenario_path(str(name_or_path))
    if not p.exists():
        raise ScenarioError(f"{name_or_path}: no such scenario file (shipped: {', '.join(SHIPPED)})")
    from flightsw.userfiles import UserFileError, load_document
    try:
        data = load_document(p, "toml")
    except UserFileError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    return scenario_from_dict(data, source=str(p), name=p.stem)
