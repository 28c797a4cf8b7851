"""Environment: irradiance profiles (clear sky, passing clouds, dusk), sun
position, ambient temperature, wind with turbulence and discrete gusts.

Everything is a deterministic function of time ``t_s`` once built: random
clouds, gust times and turbulence phases are drawn once from the scenario's
seed, so a run does not depend on how often the environment is sampled.

Irradiance convention: ``irradiance_w_m2`` is the irradiance on a surface
normal to the sun (what a sun-tracking pyranometer reads; the paper's G of
P_g = eta G A_PV).  A fraction ``diffuse_fraction`` of it is diffuse and
reaches a tilted panel with the isotropic sky factor (1 + cos tilt) / 2; the
rest is beam and reaches it with cos(angle of incidence).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Cloud:
    """A passing cloud: transmittance ``transmittance`` between t_start and t_start + duration,
    with cosine ramps of ``ramp_s`` on each side (edge of the cloud)."""

    t_start_s: float
    duration_s: float
    transmittance: float = 0.3
    ramp_s: float = 5.0

    def factor(self, t_s: float) -> float:
        t0 = self.t_start_s
        t1 = t0 + self.duration_s
        if t_s <= t0 - self.ramp_s or t_s >= t1 + self.ramp_s:
            return 1.0
        if t0 <= t_s <= t1:
            return self.transmittance
        # cosine edge: 1 -> transmittance over ramp_s
        x = (t0 - t_s) / self.ramp_s if t_s < t0 else (t_s - t1) / self.ramp_s
        w = 0.5 - 0.5 * math.cos(math.pi * x)  # 0 at the cloud edge, 1 outside
        return self.transmittance + (1.0 - self.transmittance) * w


@dataclass(frozen=True)
class RandomClouds:
    """Clouds at Poisson times: ``rate_per_min`` mean arrivals, uniform duration and transmittance."""

    rate_per_min: float = 0.0
    duration_s: tuple[float, float] = (20.0, 60.0)
    transmittance: tuple[float, float] = (0.2, 0.6)
    ramp_s: float = 5.0
    horizon_s: float = 3600.0


@dataclass(frozen=True)
class IrradianceConfig:
    """profile: "constant", "clear-sky" (from sun elevation, Kasten-Young air mass),
    "table" (piecewise linear ``table`` of (t_s, G))."""

    profile: str = "constant"
    irradiance_w_m2: float = 1000.0
    diffuse_fraction: float = 0.1
    table: tuple[tuple[float, float], ...] = ()
    clouds: tuple[Cloud, ...] = ()
    random_clouds: RandomClouds = field(default_factory=RandomClouds)


@dataclass(frozen=True)
class SunConfig:
    """Sun position: fixed (elevation_deg, azimuth_deg); or a linear ramp from
    elevation_deg to elevation_end_deg over ramp_s (dusk); or computed from
    latitude_deg, day_of_year and solar_time_h at t = 0 when mode = "solar"."""

    mode: str = "fixed"  # "fixed" | "ramp" | "solar"
    elevation_deg: float = 60.0
    azimuth_deg: float = 180.0
    elevation_end_deg: float = 0.0
    azimuth_end_deg: float | None = None
    ramp_s: float = 600.0
    latitude_deg: float = 51.53
    day_of_year: int = 172
    solar_time_h: float = 12.0


@dataclass(frozen=True)
class Gust:
    """Discrete 1-cosine gust: wind += amplitude * (1 - cos(2 pi (t - t0)/duration)) / 2."""

    t_start_s: float
    duration_s: float
    amplitude_ned_m_s: tuple[float, float, float]


@dataclass(frozen=True)
class WindConfig:
    """Mean wind (NED, the direction the air moves to), turbulence and gusts.

    Turbulence: each axis a sum of ``turbulence_modes`` sinusoids with log-spaced
    frequencies in [0.01, 1] Hz, random phases, scaled to the standard deviation
    ``turbulence_std_m_s`` (vertical: half), a stationary Dryden-like spectrum.
    """

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_std_m_s: float = 0.0
    turbulence_modes: int = 8
    gusts: tuple[Gust, ...] = ()
    random_gust_rate_per_min: float = 0.0
    random_gust_amplitude_m_s: float = 2.0
    random_gust_duration_s: tuple[float, float] = (2.0, 8.0)
    horizon_s: float = 3600.0


@dataclass(frozen=True)
class EnvironmentConfig:
    irradiance: IrradianceConfig = field(default_factory=IrradianceConfig)
    sun: SunConfig = field(default_factory=SunConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    ambient_temp_c: float = 20.0


def clear_sky_factor(elevation_rad: float) -> float:
    """Beam transmission relative to the sun at zenith: 0.7^(AM^0.678 - 1) (Meinel),
    AM from Kasten-Young; 0 below the horizon."""
    if elevation_rad <= 0.0:
        return 0.0
    e_deg = math.degrees(elevation_rad)
    am = 1.0 / (math.sin(elevation_rad) + 0.50572 * (e_deg + 6.07995) ** -1.6364)
    return 0.7 ** (am**0.678 - 1.0)


def solar_position_rad(latitude_deg: float, day_of_year: int, solar_time_h: float) -> tuple[float, float]:
    """(elevation, azimuth from north, clockwise) [rad] from declination and hour angle."""
    decl = math.radians(23.44) * math.sin(2.0 * math.pi * (284 + day_of_year) / 365.0)
    lat = math.radians(latitude_deg)
    h = math.radians(15.0 * (solar_time_h - 12.0))
    sin_el = math.sin(lat) * math.sin(decl) + math.cos(lat) * math.cos(decl) * math.cos(h)
    el = math.asin(max(-1.0, min(1.0, sin_el)))
    cos_az = (math.sin(decl) - math.sin(el) * math.sin(lat)) / max(1e-9, math.cos(el) * math.cos(lat))
    az = math.acos(max(-1.0, min(1.0, cos_az)))
    if h > 0:
        az = 2.0 * math.pi - az
    return el, az


class Environment:
    """Evaluates the environment at time t (pure in t after construction)."""

    def __init__(self, cfg: EnvironmentConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        irr = cfg.irradiance
        clouds = list(irr.clouds)
        rc = irr.random_clouds
        if rc.rate_per_min > 0:
            t = 0.0
            while True:
                t += float(rng.exponential(60.0 / rc.rate_per_min))
                if t > rc.horizon_s:
                    break
                d = float(rng.uniform(*rc.duration_s))
                tr = float(rng.uniform(*rc.transmittance))
                clouds.append(Cloud(t, d, tr, rc.ramp_s))
                t += d
        self.clouds = tuple(sorted(clouds, key=lambda c: c.t_start_s))
        w = cfg.wind
        gusts = list(w.gusts)
        if w.random_gust_rate_per_min > 0:
            t = 0.0
            while True:
                t += float(rng.exponential(60.0 / w.random_gust_rate_per_min))
                if t > w.horizon_s:
                    break
                d = float(rng.uniform(*w.random_gust_duration_s))
                ang = float(rng.uniform(0, 2 * math.pi))
                a = w.random_gust_amplitude_m_s
                gusts.append(Gust(t, d, (a * math.cos(ang), a * math.sin(ang), 0.0)))
        self.gusts = tuple(gusts)
        n = max(0, int(w.turbulence_modes)) if w.turbulence_std_m_s > 0 else 0
        self._modes: list[tuple[float, float, float, float]] = []  # (omega, ph_n, ph_e, ph_d)
        if n:
            freqs = np.logspace(-2, 0, n)
            # amplitude per mode so that the sum has std sigma: a = sigma sqrt(2/n)
            self._amp = w.turbulence_std_m_s * math.sqrt(2.0 / n)
            for f in freqs:
                ph = rng.uniform(0, 2 * math.pi, 3)
                self._modes.append((2 * math.pi * float(f), float(ph[0]), float(ph[1]), float(ph[2])))
        else:
            self._amp = 0.0
        tab = irr.table
        self._tab_t = [p[0] for p in tab]
        self._tab_g = [p[1] for p in tab]

    # -- sun / irradiance -------------------------------------------------------
    def sun_rad(self, t_s: float) -> tuple[float, float]:
        """(elevation, azimuth) [rad] of the sun at t."""
        s = self.cfg.sun
        if s.mode == "solar":
            return solar_position_rad(s.latitude_deg, s.day_of_year, s.solar_time_h + t_s / 3600.0)
        if s.mode == "ramp":
            x = min(1.0, max(0.0, t_s / s.ramp_s)) if s.ramp_s > 0 else 1.0
            el = s.elevation_deg + (s.elevation_end_deg - s.elevation_deg) * x
            az_end = s.azimuth_deg if s.azimuth_end_deg is None else s.azimuth_end_deg
            az = s.azimuth_deg + (az_end - s.azimuth_deg) * x
            return math.radians(el), math.radians(az)
        return math.radians(s.elevation_deg), math.radians(s.azimuth_deg)

    def cloud_factor(self, t_s: float) -> float:
        f = 1.0
        for c in self.clouds:
            if c.t_start_s - c.ramp_s > t_s:
                break
            f *= c.factor(t_s)
        return f

    def clear_irradiance_w_m2(self, t_s: float) -> float:
        irr = self.cfg.irradiance
        if irr.profile == "clear-sky":
            el, _ = self.sun_rad(t_s)
            return irr.irradiance_w_m2 * clear_sky_factor(el)
        if irr.profile == "table":
            tt, gg = self._tab_t, self._tab_g
            if t_s <= tt[0]:
                return gg[0]
            if t_s >= tt[-1]:
                return gg[-1]
            i = 0
            while tt[i + 1] < t_s:
                i += 1
            return gg[i] + (gg[i + 1] - gg[i]) * (t_s - tt[i]) / (tt[i + 1] - tt[i])
        return irr.irradiance_w_m2

    def irradiance_w_m2(self, t_s: float) -> float:
        """Sun-normal irradiance incl. diffuse [W/m^2] with clouds applied."""
        return self.clear_irradiance_w_m2(t_s) * self.cloud_factor(t_s)

    # -- wind --------------------------------------------------------------------
    def wind_ned_m_s(self, t_s: float) -> tuple[float, float, float]:
        w = self.cfg.wind
        n, e, d = w.mean_ned_m_s
        if self._modes:
            a = self._amp
            sn = se = sd = 0.0
            for om, pn, pe, pd in self._modes:
                x = om * t_s
                sn += math.sin(x + pn)
                se += math.sin(x + pe)
                sd += math.sin(x + pd)
            n += a * sn
            e += a * se
            d += 0.5 * a * sd
        for g in self.gusts:
            dt = t_s - g.t_start_s
            if 0.0 <= dt <= g.duration_s:
                k = 0.5 * (1.0 - math.cos(2.0 * math.pi * dt / g.duration_s))
                n += k * g.amplitude_ned_m_s[0]
                e += k * g.amplitude_ned_m_s[1]
                d += k * g.amplitude_ned_m_s[2]
        return n, e, d
