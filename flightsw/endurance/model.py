"""The diurnal energy model: an :class:`EnduranceSpec` (validated; errors name the key) and simulate().

Chain, per step of ``step_s`` seconds over ``days`` days from ``date`` at (``lat_deg``, ``lon_deg``):

    pvlib sun + clear-sky (sun.py) -> facet plane-of-array irradiance and cell temperature (geometry.py)
    -> P_g, PV power on the bus: overall eta, clearness k, temperature, MPPT (pv_power.py)
    -> P_c, the flight profile's consumption (consumption.py, Section VI drag power)
    -> stored energy and SoC with charge/discharge efficiency and a charge-power limit (battery.py)
    -> margins: excess time, charge margin, minimum SoC, 24 h balance (margins.py)

The paper's instantaneous self-power condition P_non = P_c / P_g <= 1 (Eq. 21-23) becomes, over
day and night, the condition that the battery never falls below its reserve.  The four inputs the
certificate treats as uncertain (clearness, consumption factor, eta, battery energy) are arguments
of :func:`evaluate` (arrays broadcast: one row per scenario); everything else is in the spec.

The irradiance sums depend only on the place, dates, grid, geometry and airspeeds, and are memoized
(:func:`irradiance_profile`, an LRU cache of a pure function): certificates evaluate the model
thousands of times on the same sky.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from flightsw.endurance import battery, consumption, geometry, margins, pv_power, sun
from flightsw.ouq.problems import ProblemError

MAX_DAYS = 30
#: per-day clearness inputs the response accepts (clearness_day_1 .. clearness_day_7)
MAX_DAILY_CLEARNESS = 7


class EnduranceError(ProblemError):
    """A bad endurance input; the message starts with the offending key (a ProblemError, so the CLI
    reports it as an input error with exit status 2)."""


#: key -> (lower, upper, inclusive-lower, unit/meaning): every numeric spec field's valid range
RANGES: dict[str, tuple[float, float, bool, str]] = {
    "lat_deg": (-90.0, 90.0, True, "latitude [deg], north +"),
    "lon_deg": (-180.0, 180.0, True, "longitude [deg], east +"),
    "days": (1.0 / 24.0, MAX_DAYS, True, "horizon [days]"),
    "step_s": (60.0, 3600.0, True, "time step [s]"),
    "start_solar_hour": (0.0, 24.0, True, "local solar hour of the start [h]"),
    "altitude_m": (-500.0, 20000.0, True, "altitude [m]"),
    "linke_turbidity": (1.0, 10.0, True, "Linke turbidity of the clear sky [-]"),
    "pv_area_m2": (0.0, 1e4, False, "PV area A_PV [m^2] (> 0)"),
    "hull_length_m": (0.0, 1e3, False, "hull length [m] (> 0)"),
    "hull_width_m": (0.0, 1e3, False, "hull width [m] (> 0)"),
    "hull_height_m": (0.0, 1e3, False, "hull height [m] (> 0)"),
    "heading_deg": (-360.0, 360.0, True, "hull heading [deg from north]"),
    "albedo": (0.0, 1.0, True, "ground albedo [-]"),
    "temp_air_c": (-90.0, 60.0, True, "air temperature [C]"),
    "gamma_per_k": (-0.02, 0.0, True, "PV power temperature coefficient [1/K]"),
    "mppt_efficiency": (0.0, 1.0, False, "MPPT efficiency (0, 1]"),
    "eta": (0.0, 1.0, False, "overall PV system efficiency (0, 1]"),
    "clearness": (0.0, 1.5, True, "clearness (cloud attenuation) factor [-]"),
    "consumption_factor": (0.0, 10.0, False, "consumption factor [-] (> 0)"),
    "battery_wh": (0.0, 1e7, False, "battery energy [Wh] (> 0)"),
    "charge_efficiency": (0.0, 1.0, False, "charge efficiency (0, 1]"),
    "discharge_efficiency": (0.0, 1.0, False, "discharge efficiency (0, 1]"),
    "charge_power_max_w": (0.0, 1e7, False, "charge-power limit [W] (> 0)"),
    "initial_soc": (0.0, 1.0, True, "state of charge at the start [0, 1]"),
    "reserve_soc": (0.0, 1.0, True, "reserve state of charge [0, 1]"),
    "avionics_w": (0.0, 1e6, True, "avionics power [W]"),
    "rho_kg_m3": (0.0, 10.0, False, "air density [kg/m^3] (> 0)"),
    "cd": (0.0, 10.0, False, "drag coefficient [-] (> 0)"),
    "frontal_area_m2": (0.0, 1e4, False, "frontal area [m^2] (> 0)"),
    "airspeed_m_s": (0.0, 100.0, True, "airspeed by day (station-keeping wind or cruise speed) [m/s]"),
    "night_airspeed_m_s": (0.0, 100.0, True, "airspeed by night [m/s]"),
    "propulsive_efficiency": (0.0, 1.0, False, "propulsive efficiency (0, 1]"),
}


def range_problem(key: str, value: Any) -> str | None:
    """Why ``value`` is not valid for ``key`` (None: valid)."""
    lo, hi, incl, what = RANGES[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return f"expected a finite number ({what}), got {value!r}"
    if value > hi or value < lo or (value == lo and not incl):
        br = "[" if incl else "("
        return f"{what}: must be in {br}{lo:g}, {hi:g}], got {value!r}"
    return None


@dataclass(frozen=True)
class EnduranceSpec:
    """Everything the diurnal model needs except the four uncertain inputs' values (SI units).

    pv_geometry: "sphere" | "flat" | "curved" (geometry.py); profile: "station" (holding against a
    wind of ``airspeed_m_s``) or "cruise" (at ``airspeed_m_s`` in still air); ``night_airspeed_m_s``
    < 0 means the same as by day (night = sun below the horizon at the step midpoint).
    """

    lat_deg: float
    lon_deg: float
    date: _dt.date
    days: float = 1.0
    step_s: float = 600.0
    start_solar_hour: float = 12.0
    altitude_m: float = 0.0
    linke_turbidity: float = 3.0
    pv_geometry: str = "sphere"
    pv_area_m2: float = 4.908738521234052
    hull_length_m: float = 2.5
    hull_width_m: float = 2.5
    hull_height_m: float = 2.5
    heading_deg: float = 0.0
    albedo: float = 0.2
    temp_air_c: float = 15.0
    gamma_per_k: float = -0.004
    mppt_efficiency: float = 0.95
    charge_efficiency: float = 0.95
    discharge_efficiency: float = 0.95
    charge_power_max_w: float = 444.0
    initial_soc: float = 1.0
    reserve_soc: float = 0.1
    avionics_w: float = 10.0
    rho_kg_m3: float = 1.2
    cd: float = 1.0
    frontal_area_m2: float = 4.908738521234052
    profile: str = "station"
    airspeed_m_s: float = 2.0
    night_airspeed_m_s: float = -1.0
    propulsive_efficiency: float = 1.0
    # nominal values of the uncertain inputs
    eta: float = 0.10
    clearness: float = 1.0
    consumption_factor: float = 1.0
    battery_wh: float = 444.0

    def problems(self) -> list[tuple[str, str]]:
        out = []
        for f in dataclasses.fields(self):
            if f.name in RANGES:
                v = getattr(self, f.name)
                if f.name == "night_airspeed_m_s" and isinstance(v, (int, float)) and v < 0:
                    continue
                why = range_problem(f.name, v)
                if why:
                    out.append((f.name, why))
        if not isinstance(self.date, _dt.date):
            out.append(("date", f"expected a date (YYYY-MM-DD), got {self.date!r}"))
        if self.pv_geometry not in geometry.GEOMETRIES:
            out.append(("pv_geometry", f"must be one of {', '.join(geometry.GEOMETRIES)}, got {self.pv_geometry!r}"))
        if self.profile not in consumption.PROFILES:
            out.append(("profile", f"must be one of {', '.join(consumption.PROFILES)}, got {self.profile!r}"))
        if not out and (self.days * 86400.0 / self.step_s) < 2:
            out.append(("step_s", f"the horizon of {self.days:g} days needs at least 2 steps of {self.step_s:g} s"))
        if not out and abs(self.days * 86400.0 / self.step_s - round(self.days * 86400.0 / self.step_s)) > 1e-6:
            out.append(("step_s", f"must divide the horizon ({self.days:g} days) into whole steps, got {self.step_s:g} s"))
        return out

    def validated(self) -> "EnduranceSpec":
        p = self.problems()
        if p:
            raise EnduranceError("; ".join(f"{k}: {why}" for k, why in p))
        return self

    def replace(self, **changes: Any) -> "EnduranceSpec":
        return dataclasses.replace(self, **changes)

    @property
    def night_speed(self) -> float:
        return self.airspeed_m_s if self.night_airspeed_m_s < 0 else self.night_airspeed_m_s

    @property
    def n_steps(self) -> int:
        return int(round(self.days * 86400.0 / self.step_s))


def spec_from_vehicle(vehicle: Any, *, lat_deg: float, lon_deg: float, date: _dt.date, **overrides: Any) -> EnduranceSpec:
    """A spec with the vehicle's hull, PV, battery and avionics (battery energy = capacity x 3.7 V/cell;
    charge limit 1 C; geometry from the hull shape: sphere / cuboid -> flat / ellipsoid -> curved)."""
    h, pv, b = vehicle.hull, vehicle.pv, vehicle.battery
    wh = b.capacity_ah * vehicle.battery_nominal_v
    base = dict(lat_deg=lat_deg, lon_deg=lon_deg, date=date,
                pv_geometry=geometry.SHAPE_GEOMETRY.get(h.shape, "flat"), pv_area_m2=pv.area_m2,
                hull_length_m=h.length_m, hull_width_m=h.width_m, hull_height_m=h.height_m,
                mppt_efficiency=pv.mppt_efficiency, charge_power_max_w=wh, avionics_w=vehicle.avionics_power_w,
                rho_kg_m3=vehicle.air_density_kg_m3, cd=h.drag_coefficient, frontal_area_m2=h.frontal_area_m2,
                eta=pv.efficiency, battery_wh=wh)
    base.update(overrides)
    return EnduranceSpec(**base).validated()


# --- the sky and the facets: memoized -------------------------------------------------------------

_PROFILE_FIELDS = ("lat_deg", "lon_deg", "date", "days", "step_s", "start_solar_hour", "altitude_m",
                   "linke_turbidity", "pv_geometry", "pv_area_m2", "hull_length_m", "hull_width_m",
                   "hull_height_m", "heading_deg", "albedo", "temp_air_c", "airspeed_m_s", "night_airspeed_m_s")


@dataclass(frozen=True)
class Profile:
    """The sky and the hull at clearness 1: sun (sun.SunProfile), facet sums, airspeed per step."""

    sun: sun.SunProfile
    sums: geometry.IrradianceSums
    airspeed_m_s: np.ndarray
    day_index: np.ndarray


def irradiance_profile(spec: EnduranceSpec) -> Profile:
    """The clear-sky profile of ``spec`` (memoized on the fields it depends on)."""
    return _profile(tuple(getattr(spec, f) for f in _PROFILE_FIELDS))


@functools.lru_cache(maxsize=256)
def _profile(key: tuple) -> Profile:
    s = dict(zip(_PROFILE_FIELDS, key))
    sp = sun.sun_profile(lat_deg=s["lat_deg"], lon_deg=s["lon_deg"], date=s["date"], days=s["days"],
                         step_s=s["step_s"], start_solar_hour=s["start_solar_hour"], altitude_m=s["altitude_m"],
                         linke_turbidity=s["linke_turbidity"])
    night = sp.elevation_deg <= 0.0
    night_v = s["airspeed_m_s"] if s["night_airspeed_m_s"] < 0 else s["night_airspeed_m_s"]
    v = np.where(night, night_v, s["airspeed_m_s"])
    fac = geometry.facets_for(s["pv_geometry"], s["pv_area_m2"], length_m=s["hull_length_m"],
                              width_m=s["hull_width_m"], height_m=s["hull_height_m"], heading_deg=s["heading_deg"])
    sums = geometry.irradiance_sums(fac, sp, albedo=s["albedo"], temp_air_c=s["temp_air_c"], wind_m_s=v)
    day = np.floor(sp.t_mid_s / 86400.0).astype(int)
    for a in (sums.s1_w, sums.s1_direct_w, sums.s2_w_k, v, day):
        a.setflags(write=False)
    return Profile(sp, sums, v, day)


# --- evaluation -------------------------------------------------------------------------------------

def _clearness_per_step(profile: Profile, clearness, daily: Mapping[int, Any] | None):
    """(..., n) clearness per step: ``clearness`` everywhere, day d's entry of ``daily`` on day d."""
    k = np.asarray(clearness, dtype=float)[..., None] * np.ones(profile.day_index.shape)
    if daily:
        for d, kd in daily.items():
            kd = np.asarray(kd, dtype=float)[..., None]
            k = np.where(profile.day_index == d, kd, k)
    return k


def powers(spec: EnduranceSpec, *, eta=None, clearness=None, consumption_factor=None,
           daily_clearness: Mapping[int, Any] | None = None, profile: Profile | None = None):
    """P_g and P_c per step [W] (arrays (..., n)) for the given inputs (defaults: the spec's nominal)."""
    prof = profile or irradiance_profile(spec)
    eta = spec.eta if eta is None else eta
    clearness = spec.clearness if clearness is None else clearness
    cf = spec.consumption_factor if consumption_factor is None else consumption_factor
    k = _clearness_per_step(prof, clearness, daily_clearness)
    pg = pv_power.bus_power_w(prof.sums.s1_w, prof.sums.s2_w_k, eta=np.asarray(eta, dtype=float)[..., None],
                              clearness=k, temp_air_c=spec.temp_air_c, gamma_per_k=spec.gamma_per_k,
                              mppt_efficiency=spec.mppt_efficiency)
    pc0 = consumption.consumption_w(prof.airspeed_m_s, avionics_w=spec.avionics_w, rho_kg_m3=spec.rho_kg_m3,
                                    cd=spec.cd, frontal_area_m2=spec.frontal_area_m2,
                                    propulsive_efficiency=spec.propulsive_efficiency)
    pc = np.asarray(cf, dtype=float)[..., None] * pc0
    pg, pc = np.broadcast_arrays(pg, pc)
    return pg, pc


def energy_trajectory(spec: EnduranceSpec, *, eta=None, clearness=None, consumption_factor=None, battery_wh=None,
                      daily_clearness: Mapping[int, Any] | None = None, profile: Profile | None = None):
    """(E [J] at the n+1 step ends, capacity [J], P_g, P_c [W] at the n steps) for the given inputs."""
    pg, pc = powers(spec, eta=eta, clearness=clearness, consumption_factor=consumption_factor,
                    daily_clearness=daily_clearness, profile=profile)
    cap = 3600.0 * np.asarray(spec.battery_wh if battery_wh is None else battery_wh, dtype=float)
    cap = np.broadcast_to(cap, pg.shape[:-1])
    d = battery.stored_power_w(pg - pc, charge_efficiency=spec.charge_efficiency,
                               discharge_efficiency=spec.discharge_efficiency,
                               charge_power_max_w=spec.charge_power_max_w) * spec.step_s
    e = battery.energy_j(d, capacity_j=cap, initial_j=spec.initial_soc * cap)
    return e, cap, pg, pc


def min_soc(spec: EnduranceSpec, **inputs: Any) -> np.ndarray:
    """Minimum state of charge over the horizon (the start included) for the given inputs."""
    e, cap, _, _ = energy_trajectory(spec, **inputs)
    return np.min(e, axis=-1) / cap


@dataclass(frozen=True)
class DiurnalResult:
    """One trajectory: times [s], SoC at step ends, powers at step midpoints [W], margins, verdict."""

    spec: EnduranceSpec
    t_end_s: np.ndarray
    t_mid_s: np.ndarray
    soc: np.ndarray
    pg_w: np.ndarray
    pc_w: np.ndarray
    sun_elevation_deg: np.ndarray
    capacity_j: float
    margins: margins.Margins

    @property
    def perpetual(self) -> bool:
        """Minimum SoC at or above the reserve and every 24 h balance closes."""
        return self.margins.min_soc >= self.spec.reserve_soc and bool(self.margins.balance_closes)

    def energy_in_j(self) -> float:
        return float(np.sum(self.pg_w) * self.spec.step_s)

    def to_dict(self) -> dict[str, Any]:
        m = self.margins
        h = 1.0 / 3600.0

        def hours(x):
            return None if x is None else (x * h if math.isfinite(x) else "inf")
        start = self.spec.date
        return {
            "min_soc": m.min_soc, "min_soc_at_h": m.min_soc_at_s * h, "reserve_soc": self.spec.reserve_soc,
            "excess_time_h": hours(m.excess_time_s), "charge_margin_h": hours(m.charge_margin_s),
            "balance_closes_24h": m.balance_closes, "perpetual": self.perpetual,
            "balance_24h": [{"soc_start": a, "soc_end": b} for a, b in m.balance_24h],
            "nights": [{"evening_h": hours(n.evening_s), "morning_h": hours(n.morning_s),
                        "excess_time_h": hours(n.excess_time_s)} for n in m.nights],
            "days": [{"morning_h": hours(d.morning_s), "evening_h": hours(d.evening_s),
                      "full_at_h": hours(d.full_at_s), "charge_margin_h": hours(d.charge_margin_s)} for d in m.days],
            "pv_energy_wh": self.energy_in_j() / 3600.0,
            "consumed_energy_wh": float(np.sum(self.pc_w) * self.spec.step_s) / 3600.0,
            "start_utc": sun.start_time_utc(start, self.spec.lon_deg, self.spec.start_solar_hour).isoformat(),
            "notes": list(m.notes),
        }


def simulate(spec: EnduranceSpec, **inputs: Any) -> DiurnalResult:
    """One trajectory with margins at scalar inputs (default: the spec's nominal values)."""
    spec.validated()
    prof = irradiance_profile(spec)
    e, cap, pg, pc = energy_trajectory(spec, profile=prof, **inputs)
    e, pg, pc, cap = e.reshape(-1), pg.reshape(-1), pc.reshape(-1), float(np.asarray(cap).reshape(-1)[0])
    t_end = np.arange(len(e)) * spec.step_s
    mg = margins.compute_margins(t_mid_s=prof.sun.t_mid_s, step_s=spec.step_s, energy_j=e, capacity_j=cap,
                                 pg_w=pg, pc_w=pc)
    return DiurnalResult(spec, t_end, prof.sun.t_mid_s, e / cap, pg, pc, prof.sun.elevation_deg, cap, mg)
