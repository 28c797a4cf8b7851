"""Sun position and clear-sky irradiance over one or several days, from pvlib.

The time grid: ``days`` days of steps of ``step_s`` seconds starting on a date at a local *solar*
hour (``start_solar_hour``: 12 is the sun's transit, approximately; UTC = solar hour - lon/15 h,
ignoring the equation of time, at most about 16 min).  Powers are evaluated at step midpoints and
held over each step.

Nothing here is hand-written astronomy: the sun position is ``pvlib.solarposition`` (NREL SPA through
``Location.get_solarposition``) and the clear-sky irradiance ``Location.get_clearsky`` with the
Ineichen-Perez model at a given Linke turbidity (passing it avoids pvlib's climatology file lookup,
so the model does no I/O).  The paper's Section VI uses a flat 1 kW/m^2; this module replaces it by
the irradiance of the actual place, day and hour, which the paper's overall efficiency eta then
multiplies (Section IV: eta already includes "the angle of incidence, temperature, altitude, and
time of the day and year" when a single number is used).
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np

SECONDS_PER_DAY = 86400.0


@dataclass(frozen=True)
class SunProfile:
    """Sun and clear-sky irradiance at the step midpoints (arrays of shape (n_steps,)).

    start_utc: the grid's start; t_mid_s: midpoints [s since start]; zenith_deg (apparent),
    azimuth_deg (clockwise from north); ghi/dni/dhi_w_m2 clear-sky global horizontal, direct normal
    and diffuse horizontal irradiance [W/m^2].
    """

    start_utc: _dt.datetime
    step_s: float
    t_mid_s: np.ndarray
    zenith_deg: np.ndarray
    azimuth_deg: np.ndarray
    ghi_w_m2: np.ndarray
    dni_w_m2: np.ndarray
    dhi_w_m2: np.ndarray

    @property
    def elevation_deg(self) -> np.ndarray:
        return 90.0 - self.zenith_deg


def start_time_utc(date: _dt.date, lon_deg: float, start_solar_hour: float) -> _dt.datetime:
    """UTC time of the local solar hour ``start_solar_hour`` on ``date`` at longitude ``lon_deg`` (east +)."""
    midnight = _dt.datetime(date.year, date.month, date.day, tzinfo=_dt.timezone.utc)
    return midnight + _dt.timedelta(hours=float(start_solar_hour) - float(lon_deg) / 15.0)


def sun_profile(*, lat_deg: float, lon_deg: float, date: _dt.date, days: float, step_s: float,
                start_solar_hour: float = 12.0, altitude_m: float = 0.0,
                linke_turbidity: float = 3.0) -> SunProfile:
    """pvlib's solar position and Ineichen clear-sky irradiance on the grid (see the module docstring)."""
    import pandas as pd
    import pvlib

    n = int(round(days * SECONDS_PER_DAY / step_s))
    start = start_time_utc(date, lon_deg, start_solar_hour)
    t_mid = (np.arange(n) + 0.5) * step_s
    times = pd.DatetimeIndex([pd.Timestamp(start)]) .repeat(n) + pd.to_timedelta(t_mid, unit="s")
    loc = pvlib.location.Location(lat_deg, lon_deg, tz="UTC", altitude=altitude_m)
    sp = loc.get_solarposition(times)
    cs = loc.get_clearsky(times, model="ineichen", solar_position=sp, linke_turbidity=linke_turbidity)
    def arr(s):
        return np.nan_to_num(np.asarray(s, dtype=float), nan=0.0)
    return SunProfile(start, float(step_s), t_mid, arr(sp["apparent_zenith"]), arr(sp["azimuth"]),
                      np.maximum(arr(cs["ghi"]), 0.0), np.maximum(arr(cs["dni"]), 0.0),
                      np.maximum(arr(cs["dhi"]), 0.0))
