"""The hull's PV surface as flat facets, and the plane-of-array irradiance on each from pvlib.

Three geometries (``GEOMETRIES``):

* ``sphere`` (Section VII's spherical hull): the cells act as a sphere whose cross-section is the PV
  area A_PV (the paper's convention P_g = eta G A_PV, A_PV = pi r^2).  A sphere's projected area does
  not depend on the sun's direction, so the direct part is DNI * A_PV at every sun position; the
  sphere also collects sky diffuse (2 DHI A_PV for an isotropic sky) and ground-reflected light.
* ``flat`` (a cuboid's top, Eq. 28): one horizontal panel of area A_PV.
* ``curved`` (an ellipsoid's top, Eq. 29): the upper half of the ellipsoid hull (length L along the
  heading, width b, height D), the cells spread uniformly over it, scaled so that their horizontal
  projection is A_PV (the paper's projected PV area pi b L / 4 when fully covered).  Each facet has its
  own tilt and azimuth, so the incidence is taken per panel.

Every facet's irradiance comes from ``pvlib.irradiance.get_total_irradiance`` (isotropic sky, ground
albedo), its cell temperature from ``pvlib.temperature.faiman`` with the airspeed as the wind.  The
sphere is integrated by facets too (a latitude-longitude mesh of the full sphere): no hand-written
geometry beyond the facet normals and areas.

What the PV power needs is two sums over facets per time step, at clearness 1 (clear sky):
S1 = sum_i A_i E_i [W] and S2 = sum_i A_i E_i (T_i - T_air) [W K].  The Faiman model is linear in the
irradiance (T - T_air = E / (u0 + u1 w)), so at a clearness k every facet gets k E_i and
T_i - T_air = k (T_i(1) - T_air) exactly; :mod:`flightsw.endurance.pv_power` uses that.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GEOMETRIES = ("sphere", "flat", "curved")
#: hull shape of a vehicle file -> default PV geometry
SHAPE_GEOMETRY = {"sphere": "sphere", "cuboid": "flat", "ellipsoid": "curved"}


@dataclass(frozen=True)
class Facets:
    """Flat PV facets: area [m^2], tilt from horizontal [deg] (0 up, 180 down), azimuth [deg from N]."""

    area_m2: np.ndarray
    tilt_deg: np.ndarray
    azimuth_deg: np.ndarray

    @property
    def projected_horizontal_m2(self) -> float:
        up = np.cos(np.radians(self.tilt_deg))
        return float(np.sum(self.area_m2 * np.maximum(up, 0.0)))


def sphere_facets(pv_area_m2: float, *, n_polar: int = 36, n_azimuth: int = 48) -> Facets:
    """The full sphere of cross-section ``pv_area_m2`` (radius sqrt(A/pi)) on a polar x azimuth mesh.

    Each facet has its exact spherical-band area and the normal at its mid polar and azimuth angle
    (the midpoint rule: the direct part, sum_i A_i max(cos aoi_i, 0), is DNI * A_PV to O(step^2),
    within 0.1 % on the default mesh).  Total area 4 A_PV, horizontal projection of the upper half A_PV.
    """
    r2 = pv_area_m2 / math.pi
    edges = np.linspace(0.0, math.pi, n_polar + 1)
    band = 2.0 * math.pi * r2 * (np.cos(edges[:-1]) - np.cos(edges[1:])) / n_azimuth
    theta = np.degrees(0.5 * (edges[:-1] + edges[1:]))
    phi = (np.arange(n_azimuth) + 0.5) * 360.0 / n_azimuth
    tilt, az = np.meshgrid(theta, phi, indexing="ij")
    area = np.repeat(band[:, None], n_azimuth, axis=1)
    return Facets(area.ravel(), tilt.ravel(), az.ravel())


def flat_facets(pv_area_m2: float) -> Facets:
    """One horizontal panel of area ``pv_area_m2`` (a cuboid's top, Eq. 28)."""
    return Facets(np.array([float(pv_area_m2)]), np.array([0.0]), np.array([0.0]))


def curved_facets(pv_area_m2: float, *, length_m: float, width_m: float, height_m: float,
                  heading_deg: float = 0.0, n_polar: int = 12, n_azimuth: int = 36) -> Facets:
    """Upper half of the ellipsoid hull (semi-axes L/2 along the heading, b/2 across, D/2 up), cells
    spread uniformly, scaled so their horizontal projection is ``pv_area_m2`` (Eq. 29's pi b L / 4)."""
    ax, ay, az_ = 0.5 * length_m, 0.5 * width_m, 0.5 * height_m
    th = (np.arange(n_polar) + 0.5) * (0.5 * math.pi / n_polar)
    ph = (np.arange(n_azimuth) + 0.5) * (2.0 * math.pi / n_azimuth)
    T, P = np.meshgrid(th, ph, indexing="ij")
    dth, dph = 0.5 * math.pi / n_polar, 2.0 * math.pi / n_azimuth
    # r(t, p) = (ax sin t cos p, ay sin t sin p, az cos t); area element |r_t x r_p| dt dp
    rt = np.stack([ax * np.cos(T) * np.cos(P), ay * np.cos(T) * np.sin(P), -az_ * np.sin(T)])
    rp = np.stack([-ax * np.sin(T) * np.sin(P), ay * np.sin(T) * np.cos(P), np.zeros_like(T)])
    nvec = np.cross(rt, rp, axis=0)
    norm = np.linalg.norm(nvec, axis=0)
    nvec = nvec / norm
    nvec = np.where(nvec[2] < 0, -nvec, nvec)          # outward (up) on the upper half
    area = norm * dth * dph
    proj = np.sum(area * nvec[2])
    area = area * (pv_area_m2 / proj)
    tilt = np.degrees(np.arccos(np.clip(nvec[2], -1.0, 1.0)))
    # body x forward (the heading), y to starboard: azimuth clockwise from north
    azim = (heading_deg + np.degrees(np.arctan2(nvec[1], nvec[0]))) % 360.0
    return Facets(area.ravel(), tilt.ravel(), azim.ravel())


def facets_for(geometry: str, pv_area_m2: float, *, length_m: float = 1.0, width_m: float = 1.0,
               height_m: float = 1.0, heading_deg: float = 0.0) -> Facets:
    if geometry == "sphere":
        return sphere_facets(pv_area_m2)
    if geometry == "flat":
        return flat_facets(pv_area_m2)
    if geometry == "curved":
        return curved_facets(pv_area_m2, length_m=length_m, width_m=width_m, height_m=height_m,
                             heading_deg=heading_deg)
    raise ValueError(f"pv_geometry: must be one of {GEOMETRIES}, got {geometry!r}")


@dataclass(frozen=True)
class IrradianceSums:
    """Per time step, at clearness 1: incident power on the cells and its temperature-weighted sum.

    s1_w = sum_i A_i E_i [W]; s1_direct_w its direct part; s2_w_k = sum_i A_i E_i (T_i - T_air) [W K].
    """

    s1_w: np.ndarray
    s1_direct_w: np.ndarray
    s2_w_k: np.ndarray


def irradiance_sums(facets: Facets, sun, *, albedo: float, temp_air_c: float,
                    wind_m_s: np.ndarray | float) -> IrradianceSums:
    """pvlib plane-of-array irradiance and Faiman cell temperature on every facet, summed (see module doc)."""
    import pvlib

    tilt = facets.tilt_deg[:, None]
    azim = facets.azimuth_deg[:, None]
    poa = pvlib.irradiance.get_total_irradiance(
        tilt, azim, sun.zenith_deg[None, :], sun.azimuth_deg[None, :], sun.dni_w_m2[None, :],
        sun.ghi_w_m2[None, :], sun.dhi_w_m2[None, :], albedo=albedo, model="isotropic")
    e = np.nan_to_num(np.asarray(poa["poa_global"], dtype=float), nan=0.0)
    e = np.maximum(e, 0.0)
    ed = np.maximum(np.nan_to_num(np.asarray(poa["poa_direct"], dtype=float), nan=0.0), 0.0)
    wind = np.broadcast_to(np.asarray(wind_m_s, dtype=float), sun.zenith_deg.shape)[None, :]
    tcell = np.asarray(pvlib.temperature.faiman(e, temp_air_c, wind), dtype=float)
    a = facets.area_m2[:, None]
    return IrradianceSums(np.sum(a * e, axis=0), np.sum(a * ed, axis=0),
                          np.sum(a * e * (tcell - temp_air_c), axis=0))
