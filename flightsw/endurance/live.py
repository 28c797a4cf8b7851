"""Live and replay endurance: the AtlantikSolar margins and the night certificate from the present estimate.

The pipeline (:mod:`flightsw.pipeline`, the one object the service and replay both call) asks
:meth:`LiveEndurance.evaluate` at most once per ``period_s`` of *sample* time, so the service and a
replay of its log get the same numbers.  Pure: no clock (the time is the sample's, or the config's
UTC at sample time 0 plus ``t_s``), no I/O (pvlib's sky is memoized by :mod:`flightsw.endurance.model`).

What one evaluation does, from "now" over ``horizon_days`` (default 1.5 days: from any hour this holds
a whole night and the evening of a day):

* now: UTC from the sample's GPS time (``Sample.time_utc_s``) when present, else the config's
  ``utc_at_t0`` + ``t_s``; latitude and longitude from the sample's GPS fix (``Sample.lat_deg`` /
  ``lon_deg``) when present, else the config's.  The horizon starts at the step (``step_s``) boundary at
  or before now in local solar time, so the sky of a whole solar day is computed once per place (to
  0.01 deg) and day and sliced; it is computed in still air (the cells' Faiman cooling at the airspeed
  flown is an exact scaling of it) and :data:`FACETS_PER_STEP` facets per pipeline step
  (:meth:`LiveEndurance.advance`), so no step stalls the live link (the sphere's 1728 facets take
  0.15-0.2 s in one go); until it is ready the report says so and the fields stay NaN.  The start is
  off by less than one step, which the model's step already is;
* the state of charge: the sample's ``battery_remaining_frac`` (the last one seen when a sample lacks it);
* **the consumption is the present estimate P_c, not the vehicle model at a profile.**  The estimate is
  what the vehicle draws now: rotor power against residual buoyancy, propulsive and motor losses and the
  avionics actually drawn, none of which the profile model holds (Section VI counts drag power only,
  eta_prop = 1, which under-reads these vehicles' consumption several-fold: a margin from it would be
  optimistic).  The model is used only for how the consumption changes with speed: the night is flown
  at the present airspeed v (or ``night_airspeed_m_s``), and P_c(v') = P_c,est - P_drag(v) + P_drag(v')
  with the drag power of Section VI; the rest of the estimate is held constant through the night;
* the excess time and the charge margin (:mod:`flightsw.endurance.margins`, AtlantikSolar's
  definitions) of the nominal trajectory: clearness at its configured mean, consumption P_c,est;
* the night certificate U = sup P[min SoC over the horizon < reserve] (Eq. 21-23) over the admissible
  measures: clearness in [lower, upper] with its mean (one mean constraint), the consumption factor in
  the estimate's own bounds (``Estimate.pc_bounds_w`` / P_c, bounds only), the PV efficiency in
  [eta_lower_frac, 1 + (1 - eta_lower_frac)] x the vehicle's and the battery energy in
  [battery_lower_frac, 1] x its nominal (bounds only; ``flightsw endurance``'s defaults: -10 %, -5 %).
  The response is monotone in all (battery.py), so the bounds-only inputs sit at their worst corner and U is the closed form of one
  mean-constrained input: with k* the clearness at which the minimum SoC reaches the reserve,
  U = 0 (k* <= lower), (upper - mean) / (upper - k*) (lower < k* <= mean), 1 (k* > mean); k* is
  bracketed by a vectorized bisection to 1e-5 of the clearness range and U is taken at the bracket's
  safe end (never below the exact value).  The tests check it against :func:`certificate.certify` on
  the same problem;
* on request (the policy's night speed action), the largest airspeed with U <= epsilon on a 0.1 m/s grid
  (U assumed nondecreasing in the airspeed, as :func:`certificate.largest_airspeed` assumes).
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import inspect
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightsw.endurance import battery, geometry, sun
from flightsw.endurance import margins as _margins
from flightsw.endurance.model import Profile, powers, spec_from_vehicle
from flightsw.endurance.sun import SunProfile
from flightsw.records import Estimate, Sample, finite_number, is_finite

__all__ = ["LiveEnduranceParams", "LiveEndurance", "NightReport", "closed_form_u"]

_EPOCH = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
#: the speed grid of the inverse question [m/s]
SPEED_GRID_M_S = 0.1
#: PV facets of a pending sky computed per pipeline step (the sphere has 1728: 27 steps of ~5 ms)
FACETS_PER_STEP = 64
#: skies (place, solar day) kept
MAX_SKIES = 4


def faiman_coefficients() -> tuple[float, float]:
    """(u0, u1) of pvlib's Faiman model, T_cell - T_air = E / (u0 + u1 wind): a sky computed in still
    air scales exactly to any wind by u0 / (u0 + u1 wind).  Importing pvlib takes 0.5-2 s, so it happens
    when a :class:`LiveEndurance` is built (with the pipeline, before the service connects; inside a
    live step it would overflow the link's sample queue), and never for a vehicle without PV."""
    import pvlib

    par = inspect.signature(pvlib.temperature.faiman).parameters
    return float(par["u0"].default), float(par["u1"].default)


def parse_utc(text: str) -> float:
    """Seconds since 1970 UTC of an ISO 8601 time (a time without an offset is UTC)."""
    t = _dt.datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.timezone.utc)
    return (t - _EPOCH).total_seconds()


@dataclass(frozen=True)
class LiveEnduranceParams:
    """The config's ``[endurance]`` table (see the module docstring; SI units, seconds).

    enabled: compute at all (a vehicle without PV never computes: the Step fields stay NaN).
    period_s: at most one evaluation per this much sample time; between, the last values are carried.
    step_s, horizon_days: the diurnal model's grid (step_s divides a day; <= 600 s: hourly steps are
        up to 0.05-0.08 optimistic in minimum SoC, certificate.py).
    lat_deg, lon_deg, utc_at_t0: the place and the UTC at sample time 0 used when the sample carries
        no GPS fix / GPS time.
    reserve_soc, epsilon: the certificate's failure (min SoC < reserve) and its admissible probability.
    clearness_lower, clearness_upper, clearness_mean: the clearness (cloud attenuation) input.
    night_airspeed_m_s: the airspeed flown at night; < 0 = the present airspeed.
    propulsive_efficiency: divides the drag power when the speed changes (Section VI: 1).
    eta_lower_frac, battery_lower_frac: the worst corners of the PV efficiency and the battery energy.
    linke_turbidity, temp_air_c: the clear sky and the air temperature.
    """

    enabled: bool = True
    period_s: float = 600.0                            # [s] of sample time
    step_s: float = 600.0                              # [s], divides a day
    horizon_days: float = 1.5                          # whole steps
    lat_deg: float = 51.5                              # north +, without a GPS fix
    lon_deg: float = -0.47                             # east +
    utc_at_t0: str = "2025-06-21T12:00:00+00:00"       # ISO 8601, without GPS time
    reserve_soc: float = 0.1                           # failure: min SoC below it
    epsilon: float = 0.01                              # certified: U <= epsilon
    clearness_lower: float = 0.3                       # bounds and mean of the clearness
    clearness_upper: float = 1.0
    clearness_mean: float = 0.7
    night_airspeed_m_s: float = -1.0                   # < 0: the present airspeed
    propulsive_efficiency: float = 1.0                 # (0, 1]
    eta_lower_frac: float = 0.9                        # worst PV efficiency / the vehicle's
    battery_lower_frac: float = 0.95                   # worst battery energy / nominal
    linke_turbidity: float = 3.0                       # the clear sky's
    temp_air_c: float = 15.0                           # [C]

    def __post_init__(self) -> None:
        out = []
        if not isinstance(self.enabled, bool):
            out.append(f"enabled: must be true or false, got {self.enabled!r}")
        for name, lo, hi, lo_open in (("period_s", 1.0, 86400.0, False), ("step_s", 60.0, 3600.0, False),
                                      ("horizon_days", 0.25, 7.0, False), ("lat_deg", -90.0, 90.0, False),
                                      ("lon_deg", -180.0, 180.0, False), ("reserve_soc", 0.0, 1.0, False),
                                      ("epsilon", 0.0, 1.0, False), ("clearness_lower", 0.0, 1.5, False),
                                      ("clearness_upper", 0.0, 1.5, True), ("clearness_mean", 0.0, 1.5, False),
                                      ("night_airspeed_m_s", -1.0, 100.0, False),
                                      ("propulsive_efficiency", 0.0, 1.0, True),
                                      ("eta_lower_frac", 0.0, 1.0, True), ("battery_lower_frac", 0.0, 1.0, True),
                                      ("linke_turbidity", 1.0, 10.0, False), ("temp_air_c", -90.0, 60.0, False)):
            v = getattr(self, name)
            if not finite_number(v) or v > hi or v < lo or (lo_open and v == lo):
                out.append(f"{name}: must be a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {v!r}")
        if not out:
            if not self.clearness_lower <= self.clearness_mean <= self.clearness_upper:
                out.append(f"clearness_mean: must be within [clearness_lower, clearness_upper] = "
                           f"[{self.clearness_lower:g}, {self.clearness_upper:g}], got {self.clearness_mean!r}")
            elif not self.clearness_lower < self.clearness_upper:
                out.append("clearness_upper: must be > clearness_lower")
            if abs(86400.0 / self.step_s - round(86400.0 / self.step_s)) > 1e-9:
                out.append(f"step_s: must divide a day (86400 s) into whole steps, got {self.step_s!r}")
            n = self.horizon_days * 86400.0 / self.step_s
            if abs(n - round(n)) > 1e-6:
                out.append(f"horizon_days: must be whole steps of step_s = {self.step_s:g} s, got {self.horizon_days!r}")
        try:
            parse_utc(self.utc_at_t0)
        except (TypeError, ValueError) as exc:
            out.append(f"utc_at_t0: must be an ISO 8601 time such as 2025-06-21T12:00:00Z ({exc})")
        if out:
            raise ValueError("; ".join(out))


@dataclass(frozen=True)
class NightReport:
    """One evaluation (NaN where not known): margins [s], the certificate, and the allowed speed."""

    t_s: float
    excess_time_s: float = math.nan
    charge_margin_s: float = math.nan
    night_u: float = math.nan
    epsilon: float = math.nan
    min_soc: float = math.nan
    speed_m_s: float = math.nan
    allowed_speed_m_s: float | None = None   # the largest airspeed with U <= epsilon (when asked); None: none
    asked_speed: bool = False
    note: str = ""

    @property
    def fails(self) -> bool:
        return is_finite(self.night_u) and self.night_u > self.epsilon


def closed_form_u(min_soc_at, *, lower: float, upper: float, mean: float, reserve: float,
                  rounds: int = 3, points: int = 33) -> tuple[float, float, float]:
    """(U, k_lo, k_hi): sup P[min SoC < reserve] for one mean-constrained, monotone input (see module doc).

    ``min_soc_at(k)``: the minimum SoC at the clearness values ``k`` (an array), nondecreasing in k.
    k* lies in (k_lo, k_hi]; U is the value at the end that makes it largest.
    """
    ends = np.asarray(min_soc_at(np.array([lower, upper])), dtype=float)
    if not ends[1] >= reserve:
        return 1.0, upper, math.inf          # fails even in the clearest admissible sky
    if ends[0] >= reserve:
        return 0.0, -math.inf, lower         # holds even in the darkest
    lo, hi = lower, upper
    for _ in range(rounds):
        k = np.linspace(lo, hi, points)
        ok = np.asarray(min_soc_at(k), dtype=float) >= reserve
        j = int(np.argmax(ok))               # first grid point that holds (ok[-1] is True: hi holds)
        lo, hi = float(k[max(j - 1, 0)]), float(k[j])
    if hi > mean:                            # k* may exceed the mean: a Dirac at the mean fails
        return 1.0, lo, hi
    return (upper - mean) / (upper - hi), lo, hi


def _slice_profile(base: Profile, k: int, n: int, step_s: float) -> Profile:
    """Steps k .. k+n-1 of ``base`` as a profile of its own (times from its start)."""
    s = base.sun
    sl = slice(k, k + n)
    t_mid = (np.arange(n) + 0.5) * step_s
    sun = SunProfile(s.start_utc + _dt.timedelta(seconds=k * step_s), step_s, t_mid, s.zenith_deg[sl],
                     s.azimuth_deg[sl], s.ghi_w_m2[sl], s.dni_w_m2[sl], s.dhi_w_m2[sl])
    sums = dataclasses.replace(base.sums, s1_w=base.sums.s1_w[sl], s1_direct_w=base.sums.s1_direct_w[sl],
                               s2_w_k=base.sums.s2_w_k[sl])
    return Profile(sun, sums, base.airspeed_m_s[sl], np.floor(t_mid / 86400.0).astype(int))


@dataclass
class _SkyJob:
    """A sky (sun and facet sums in still air) computed a few facets per step."""

    key: tuple                  # (lat, lon, date, days, step)
    sun: SunProfile             # pvlib's sun and clear sky, computed when the job starts
    facets: geometry.Facets
    albedo: float
    temp_air_c: float
    done: int = 0               # facets summed so far
    s1: Any = 0.0               # the running IrradianceSums (arrays once a facet is in)
    s1d: Any = 0.0
    s2: Any = 0.0               # in still air

    def advance(self, n: int) -> bool:
        """Sum the next ``n`` facets; True when every facet is in."""
        f = self.facets
        sl = slice(self.done, self.done + n)
        part = geometry.Facets(f.area_m2[sl], f.tilt_deg[sl], f.azimuth_deg[sl])
        if part.area_m2.size:
            sums = geometry.irradiance_sums(part, self.sun, albedo=self.albedo, temp_air_c=self.temp_air_c,
                                            wind_m_s=0.0)
            self.s1, self.s1d, self.s2 = self.s1 + sums.s1_w, self.s1d + sums.s1_direct_w, self.s2 + sums.s2_w_k
        self.done += part.area_m2.size
        return self.done >= f.area_m2.size

    def profile(self) -> Profile:
        n = self.sun.t_mid_s.size
        z = np.zeros(n)
        sums = geometry.IrradianceSums(self.s1 + z, self.s1d + z, self.s2 + z)
        return Profile(self.sun, sums, z, np.floor(self.sun.t_mid_s / 86400.0).astype(int))


class LiveEndurance:
    """Evaluates the margins and the night certificate for one vehicle (see the module docstring)."""

    def __init__(self, vehicle: Any, params: LiveEnduranceParams):
        self.vehicle = vehicle
        self.params = params
        self._t0_utc = parse_utc(params.utc_at_t0)
        self._drag = 0.5 * vehicle.air_density_kg_m3 * vehicle.hull.drag_coefficient * vehicle.hull.frontal_area_m2
        self._skies: dict[tuple, Profile] = {}
        self._job: _SkyJob | None = None
        self._faiman_u0, self._faiman_u1 = faiman_coefficients()
        self._utc_minus_t_s: float | None = None     # GPS UTC - sample time at the last GPS time seen
        self._fix: tuple[float, float] | None = None  # the last GPS fix seen (lat, lon) [deg]

    def note_sample(self, sample: Sample) -> None:
        """Remember the sample's GPS time (as an offset to sample time) and fix, for the evaluations.

        The assembler lets ``time_utc_s`` go stale 2 s after the last SYSTEM_TIME like any field, but a
        clock offset once known stays true (drift is far below the model's step), and a vehicle moves
        kilometres, not the degrees that change the sun: so an evaluation that falls between two GPS
        messages, or after a GPS dropout, uses the last ones instead of falling back to the config's
        date and place (which can be another season).  Forgotten by :meth:`reset` (a reboot restarts
        the sample clock)."""
        gps_t = getattr(sample, "time_utc_s", None)
        if is_finite(gps_t) and is_finite(sample.t_s):
            self._utc_minus_t_s = float(gps_t) - float(sample.t_s)
        lat, lon = getattr(sample, "lat_deg", None), getattr(sample, "lon_deg", None)
        if is_finite(lat) and is_finite(lon) and abs(lat) <= 90 and abs(lon) <= 180:
            self._fix = (float(lat), float(lon))

    def reset(self) -> None:
        """Forget the GPS time offset and fix (the skies stay: they depend on place and day only)."""
        self._utc_minus_t_s = None
        self._fix = None

    def advance(self) -> None:
        """Compute FACETS_PER_STEP more facets of a pending sky (the pipeline calls it every step, so a
        sky costs a few ms per step instead of 0.1-0.2 s in one; by step count, so replay does the same)."""
        job = self._job
        if job is not None and job.advance(FACETS_PER_STEP):
            self._skies[job.key] = job.profile()
            while len(self._skies) > MAX_SKIES:
                del self._skies[next(iter(self._skies))]
            self._job = None

    def finish_sky(self) -> None:
        """Complete a pending sky at once (tools and tests that evaluate outside the pipeline)."""
        while self._job is not None:
            self.advance()

    def evaluate_now(self, estimate: Estimate, sample: Sample, **kw: Any) -> NightReport:
        """:meth:`evaluate`, computing a missing sky at once (not for the live step: it may take 0.2 s)."""
        r = self.evaluate(estimate, sample, **kw)
        if r.note.startswith("sky:"):
            self.finish_sky()
            r = self.evaluate(estimate, sample, **kw)
        return r

    def _sky(self, base) -> Profile | None:
        """The still-air sky of ``base`` (solar day from 0 h), or None while it is being computed."""
        key = (base.lat_deg, base.lon_deg, base.date, base.days, base.step_s)
        if key in self._skies:
            return self._skies[key]
        if self._job is None or self._job.key != key:
            sp = sun.sun_profile(lat_deg=base.lat_deg, lon_deg=base.lon_deg, date=base.date, days=base.days,
                                 step_s=base.step_s, start_solar_hour=0.0, altitude_m=base.altitude_m,
                                 linke_turbidity=base.linke_turbidity)
            fac = geometry.facets_for(base.pv_geometry, base.pv_area_m2, length_m=base.hull_length_m,
                                      width_m=base.hull_width_m, height_m=base.hull_height_m,
                                      heading_deg=base.heading_deg)
            self._job = _SkyJob(key, sp, fac, base.albedo, base.temp_air_c)
        return None

    def _drag_w(self, v: float) -> float:
        return self._drag * abs(v) ** 3 / self.params.propulsive_efficiency

    def now(self, sample: Sample) -> tuple[float, float, float, str]:
        """(UTC seconds, latitude, longitude, where they came from) for ``sample``: its GPS time and fix,
        else the last ones :meth:`note_sample` saw, else the config's."""
        p = self.params
        self.note_sample(sample)
        off, fix = self._utc_minus_t_s, self._fix
        gps = off is not None and is_finite(sample.t_s)
        utc = float(sample.t_s) + off if gps else self._t0_utc + float(sample.t_s)
        src = ("GPS time" if gps else "config time") + (", GPS fix" if fix is not None else ", config place")
        lat, lon = fix if fix is not None else (p.lat_deg, p.lon_deg)
        return utc, lat, lon, src

    def _setup(self, utc_s: float, lat: float, lon: float, soc: float, pc_w: float, speed: float,
               night_speed: float | None = None):
        """(spec, profile) of the horizon from now at airspeed ``speed`` (night at ``night_speed``)."""
        p = self.params
        solar = _EPOCH + _dt.timedelta(seconds=utc_s + lon / 15.0 * 3600.0)
        date = solar.date()
        sec = solar.hour * 3600 + solar.minute * 60 + solar.second + solar.microsecond * 1e-6
        k = int(sec // p.step_s)
        n = int(round(p.horizon_days * 86400.0 / p.step_s))
        v_night = speed if night_speed is None else night_speed
        # the consumption at the present speed is P_c,est: what the estimate holds beyond the drag
        base_w = max(pc_w - self._drag_w(speed), 0.0)
        cf = pc_w / (base_w + self._drag_w(speed)) if base_w + self._drag_w(speed) > 0 else 1.0
        # the sky: a whole solar day from 0 h plus the horizon, in still air, then sliced
        base = spec_from_vehicle(self.vehicle, lat_deg=round(lat, 2), lon_deg=round(lon, 2), date=date,
                                 days=p.horizon_days + 1.0, step_s=p.step_s, start_solar_hour=0.0,
                                 linke_turbidity=p.linke_turbidity, temp_air_c=p.temp_air_c, profile="cruise",
                                 airspeed_m_s=0.0, propulsive_efficiency=p.propulsive_efficiency)
        sky = self._sky(base)
        if sky is None:
            return None
        prof = _slice_profile(sky, k, n, p.step_s)
        night = prof.sun.elevation_deg <= 0.0
        v = np.where(night, v_night, speed)
        # the cells' cooling at the airspeed flown (Faiman: exact scaling from still air)
        prof = dataclasses.replace(prof, sums=dataclasses.replace(
            prof.sums, s2_w_k=prof.sums.s2_w_k * self._faiman_u0 / (self._faiman_u0 + self._faiman_u1 * v)), airspeed_m_s=v)
        pc0 = base_w + self._drag * np.abs(v) ** 3 / p.propulsive_efficiency
        spec = base.replace(days=p.horizon_days, start_solar_hour=k * p.step_s / 3600.0, initial_soc=soc,
                            reserve_soc=p.reserve_soc, clearness=p.clearness_mean).validated()
        return spec, prof, cf * pc0

    @staticmethod
    def _trajectory(spec, prof, pc_w, *, clearness, cf):
        """E [J] at the step ends, capacity [J], P_g, P_c [W] with P_c = cf x the per-step ``pc_w``."""
        pg, _ = powers(spec, clearness=clearness, profile=prof)
        pc = np.asarray(cf, dtype=float)[..., None] * pc_w
        pg, pc = np.broadcast_arrays(pg, pc)
        cap = np.broadcast_to(3600.0 * spec.battery_wh, pg.shape[:-1])
        d = battery.stored_power_w(pg - pc, charge_efficiency=spec.charge_efficiency,
                                   discharge_efficiency=spec.discharge_efficiency,
                                   charge_power_max_w=spec.charge_power_max_w) * spec.step_s
        return battery.energy_j(d, capacity_j=cap, initial_j=spec.initial_soc * cap), cap, pg, pc

    def _u(self, spec, prof, pc_w, cf_hi: float) -> float:
        p = self.params
        spec = spec.replace(eta=spec.eta * p.eta_lower_frac, battery_wh=spec.battery_wh * p.battery_lower_frac)

        def min_soc_at(k):
            e, cap, _, _ = self._trajectory(spec, prof, pc_w, clearness=np.asarray(k, dtype=float), cf=cf_hi)
            return np.min(e, axis=-1) / cap
        u, _, _ = closed_form_u(min_soc_at, lower=p.clearness_lower, upper=p.clearness_upper,
                                mean=p.clearness_mean, reserve=p.reserve_soc)
        return u

    def evaluate(self, estimate: Estimate, sample: Sample, *, soc: float | None, speed_m_s: float | None,
                 ask_speed: bool = False) -> NightReport:
        """The margins and the night certificate now (see the module docstring); never raises on bad data."""
        p = self.params
        t = float(estimate.t_s)
        pc = estimate.pc_w
        if not (is_finite(soc) and 0.0 <= soc <= 1.0):
            return NightReport(t, epsilon=p.epsilon, note="no state of charge")
        if not (is_finite(pc) and pc > 0):
            return NightReport(t, epsilon=p.epsilon, note="no usable consumption estimate P_c")
        v = abs(float(speed_m_s)) if is_finite(speed_m_s) else 0.0
        v = min(v, 100.0)
        lo_w, hi_w = estimate.pc_bounds_w
        cf_hi = min(max(float(hi_w) / pc, 1.0), 10.0) if is_finite(hi_w) else 1.0
        try:
            utc, lat, lon, src = self.now(sample)
            v_night = None if p.night_airspeed_m_s < 0 else p.night_airspeed_m_s
            setup = self._setup(utc, lat, lon, float(soc), float(pc), v, v_night)
            if setup is None:
                job = self._job
                return NightReport(t, epsilon=p.epsilon, note=f"sky: computing ({job.done if job else 0} of "
                                   f"{job.facets.area_m2.size if job else 0} facets)")
            spec, prof, pc_w = setup
            e, cap, pg, pcs = self._trajectory(spec, prof, pc_w, clearness=p.clearness_mean, cf=1.0)
            e, pg, pcs, cap = e.reshape(-1), pg.reshape(-1), pcs.reshape(-1), float(np.asarray(cap).reshape(-1)[0])
            mg = _margins.compute_margins(t_mid_s=prof.sun.t_mid_s, step_s=spec.step_s, energy_j=e,
                                          capacity_j=cap, pg_w=pg, pc_w=pcs)
            u = self._u(spec, prof, pc_w, cf_hi)
            allowed = None
            if ask_speed and u > p.epsilon:
                allowed = self._largest_speed(utc, lat, lon, float(soc), float(pc), v, cf_hi)
        except (ValueError, ArithmeticError) as exc:   # EnduranceError is a ValueError
            return NightReport(t, epsilon=p.epsilon, note=f"not computed: {exc}")

        def num(x):
            return float(x) if x is not None and math.isfinite(x) else (math.inf if x is not None else math.nan)
        return NightReport(t, excess_time_s=num(mg.excess_time_s), charge_margin_s=num(mg.charge_margin_s),
                           night_u=float(u), epsilon=p.epsilon, min_soc=float(mg.min_soc), speed_m_s=v,
                           allowed_speed_m_s=allowed, asked_speed=bool(ask_speed and u > p.epsilon),
                           note=f"{src}; consumption P_c,est = {pc:.1f} W at {v:.2f} m/s")

    def _largest_speed(self, utc, lat, lon, soc, pc, v_now, cf_hi) -> float | None:
        """Largest airspeed on the SPEED_GRID_M_S grid (<= the present one) with U <= epsilon; None: none.

        The consumption at speed v' is P_c,est - P_drag(v_now) + P_drag(v') (day and night alike)."""
        p = self.params
        base_w = max(pc - self._drag_w(v_now), 0.0)

        def ok(v: float) -> bool:
            pc_v = base_w + self._drag_w(v)
            setup = self._setup(utc, lat, lon, soc, pc_v, v, v)   # the same sky: computed already
            assert setup is not None
            return self._u(*setup, cf_hi) <= p.epsilon
        grid = SPEED_GRID_M_S
        lo, hi = 0, int(math.floor(v_now / grid + 1e-9))   # indices on the grid
        if not ok(0.0):
            return None
        if hi <= 0 or ok(hi * grid):
            return round(hi * grid, 6) if hi > 0 else 0.0
        while hi - lo > 1:                    # ok(lo), not ok(hi)
            mid = (lo + hi) // 2
            if ok(mid * grid):
                lo = mid
            else:
                hi = mid
        return round(lo * grid, 6)
