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

from flightsw import schema
from flightsw.schema import SchemaError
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


class ScenarioError(SchemaError):
    """A scenario file is malformed; one ``file: key.path: problem`` line per problem."""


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
# A scenario file has the shape of _ScenarioFile; flightsw.schema checks it (every problem at once).

#: Largest magnitude of any number in a scenario (times [s], positions [m], ...); a week is 6e5 s.
MAX_MAGNITUDE = 1e7


@dataclass(frozen=True)
class _EnvironmentFile:
    """The ``[environment]`` table (the irradiance, sun and wind are tables of their own)."""

    ambient_temp_c: float = 20.0


def _file_fields() -> list:
    """Scenario's fields as a file holds them: ``[environment]``'s irradiance, sun and wind are tables
    of their own, the name defaults to the file stem, ``source`` is not in the file."""
    split = [("environment", _EnvironmentFile), ("irradiance", IrradianceConfig), ("sun", SunConfig),
             ("wind", WindConfig)]
    out: list = []
    for f in dataclasses.fields(Scenario):
        if f.name == "environment":
            out += [(n, cls, field(default_factory=cls)) for n, cls in split]
        elif f.name == "name":
            out.append(("name", str, field(default="")))
        elif f.name != "source":
            out.append((f.name, f.type, field(default=f.default, default_factory=f.default_factory)))
    return out


# The shape of a scenario file (see the module doc), checked by SCHEMA.
_ScenarioFile = dataclasses.make_dataclass("_ScenarioFile", _file_fields(), frozen=True)
_ScenarioFile.__module__ = __name__  # its annotations are this module's names


def _params_problems(params: Mapping[str, float]):
    """Every [params] entry is a ParamStore parameter within its published range."""
    from sim_hil.params import ParamError, ParamStore
    store = ParamStore()
    for k, v in params.items():
        try:
            store.check(k, v)
        except ParamError as exc:
            msg = str(exc)
            yield k, msg[len(k) + 2:] if msg.startswith(f"{k}: ") else msg


def _end_time(v: float) -> str | None:
    """A fault's end: a finite time or inf (until the end of the run)."""
    return None if v == math.inf else schema.finite(MAX_MAGNITUDE)(v)


def _fault_problems(f: Fault):
    if f.kind != "pv_string_loss" and f.field not in MEASURED_FIELDS:
        yield "field", f"must name a measured field ({', '.join(MEASURED_FIELDS)}), got {f.field!r}"
    if f.t_end_s <= f.t_start_s:
        yield "t_end_s", "must be after t_start_s"


def _needs_table(kind_field: str):
    def invariant(obj: Any):
        if getattr(obj, kind_field) == "table" and not obj.table:
            yield "table", f'needed when {kind_field} = "table"'
    return invariant


def _reference_problems(r: Reference):
    if r.auto and r.waypoints and (r.x.kind != "none" or r.z.kind != "none"):
        yield "waypoints", "give either waypoints or x/z references, not both"


_NONNEG = schema.in_range(0.0)
_FRACTION = schema.in_range(0.0, 1.0)
_LATITUDE = schema.in_range(-90.0, 90.0)
_TIMES = (schema.non_empty, schema.non_decreasing(0))
_HORIZON = schema.in_range(0.0, 86400.0)
_RATE = schema.in_range(0.0, 60.0)

#: Every scenario rule, by class and field (the environment and plant classes are not this module's).
SCHEMA = schema.Schema(
    checks={
        _ScenarioFile: {"model": schema.one_of("6dof", "3dof"), "seed": schema.in_range(0, 2**32 - 1),
                        "dt_s": schema.in_range(1e-4, 0.05), "duration_s": schema.in_range(0.0, 1e6),
                        "params": (schema.OWN_NUMBERS, _params_problems)},
        _EnvironmentFile: {"ambient_temp_c": schema.in_range(-60.0, 60.0)},
        Home: {"latitude_deg": _LATITUDE, "longitude_deg": schema.in_range(-180.0, 180.0)},
        PlantConfig: {"esc_bandwidth_rad_s": schema.in_range(0.1), "esc_current_limit_a": schema.in_range(1.0),
                      "ground_alt_m": _NONNEG, "pv_update_s": schema.in_range(1e-3), "initial_soc": _FRACTION,
                      "pv_derate": _FRACTION, "pv_incidence": schema.one_of("auto", "flat", "sphere", "none")},
        IrradianceConfig: {"profile": schema.one_of("constant", "clear-sky", "table"),
                           "irradiance_w_m2": schema.in_range(0.0, 1500.0), "diffuse_fraction": _FRACTION,
                           "table": _TIMES},
        Cloud: {"duration_s": _NONNEG, "transmittance": _FRACTION, "ramp_s": schema.in_range(1e-3)},
        RandomClouds: {"rate_per_min": _RATE, "duration_s": schema.ordered_pair,
                       "transmittance": schema.ordered_pair, "ramp_s": schema.in_range(1e-3), "horizon_s": _HORIZON},
        SunConfig: {"mode": schema.one_of("fixed", "ramp", "solar"), "elevation_deg": _LATITUDE,
                    "elevation_end_deg": _LATITUDE, "ramp_s": _NONNEG, "latitude_deg": _LATITUDE,
                    "day_of_year": schema.in_range(1, 366)},
        Gust: {"duration_s": schema.in_range(1e-3)},
        WindConfig: {"turbulence_std_m_s": _NONNEG, "turbulence_modes": schema.in_range(1, 64),
                     "random_gust_rate_per_min": _RATE, "random_gust_amplitude_m_s": _NONNEG,
                     "random_gust_duration_s": schema.ordered_pair, "horizon_s": _HORIZON},
        Reference: {"start_alt_m": _NONNEG, "t_start_s": _NONNEG},
        AxisReference: {"kind": schema.one_of(*AXIS_KINDS), "period_s": schema.in_range(1e-3), "table": _TIMES},
        Waypoint: {"speed_m_s": _NONNEG, "hold_s": _NONNEG, "acceptance_radius_m": _NONNEG},
        Sensors: {"noise": (schema.keys_in(MEASURED_FIELDS, "measured field"), schema.each(_NONNEG)),
                  "bias": schema.keys_in(MEASURED_FIELDS, "measured field")},
        Fault: {"kind": schema.one_of(*FAULT_KINDS), "t_start_s": _NONNEG,
                "t_end_s": (schema.OWN_NUMBERS, _end_time), "strings": schema.in_range(1)},
    },
    invariants={IrradianceConfig: (_needs_table("profile"),), AxisReference: (_needs_table("kind"),),
                Reference: (_reference_problems,), Fault: (_fault_problems,)},
    numbers=schema.finite(MAX_MAGNITUDE),
    error=ScenarioError,
)


def scenario_from_dict(data: Mapping[str, Any], *, source: str = "<dict>", name: str = "") -> Scenario:
    """Build and validate a Scenario; ScenarioError lists every problem, each with its key path."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f"expected a table, got {type(data).__name__}", source=source)
    f = SCHEMA.build(_ScenarioFile, data, source=source)
    from sim_hil.params import ParamStore
    store = ParamStore()
    return Scenario(
        name=f.name or name or "scenario", description=f.description, vehicle=f.vehicle, model=f.model,
        seed=f.seed, dt_s=f.dt_s, duration_s=f.duration_s, home=f.home, plant=f.plant,
        environment=EnvironmentConfig(f.irradiance, f.sun, f.wind, f.environment.ambient_temp_c),
        params={k: store.check(k, v) for k, v in f.params.items()}, reference=f.reference,
        sensors=dataclasses.replace(f.sensors, noise={**DEFAULT_NOISE, **f.sensors.noise}),
        faults=f.faults, source=source)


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
        raise ScenarioError(f"no such scenario file (shipped: {', '.join(SHIPPED)})", source=str(name_or_path))
    from flightsw.userfiles import UserFileError, load_document
    try:
        data = load_document(p, "toml")
    except UserFileError as exc:
        raise ScenarioError(str(exc), source=str(p)) from None
    return scenario_from_dict(data, source=str(p), name=p.stem)
