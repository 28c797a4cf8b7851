"""Solar-powered speed and the velocity/acceleration bound, paper Section VI.

A neutrally buoyant vehicle cruising at constant airspeed v needs the drag
power P_c = 1/2 rho C_d A v^3 (Eq. 1 and 6); the solar-powered speed is the v
where P_c = P_g (P_non = 1), P_g = eta G A_PV with the paper's overall PV
system efficiency eta and irradiance G (1000 W/m^2 in Section VI):

    v_solar = [eta G A_PV / (1/2 rho C_d A)]^(1/3)

- Eq. (28), cuboid a x b x L, PV on the a x L top, frontal area a b:
  v^3 = 2 G eta (L/b) / (rho C_dmax), the paper's [1000 eta L/(rho b)] for C_dmax = 2.
- Eq. (29), ellipsoid (width b, height D, length L), projected PV area
  pi b L / 4, frontal area pi b D / 4:
  v^3 = 2 G eta (L/D) / (rho C_dmax), the paper's [1000 eta L/(0.5 rho D)] for C_dmax = 1.
- "Updated" aspect ratio for partial PV coverage and another drag
  coefficient C_d_new: (L/b or L/D)_updated = C_d,plot A_PV / (C_d_new A_frontal),
  where C_d,plot is the C_dmax the plot was drawn with (2 for Fig. 8, 1 for
  Fig. 9-10).  Entering Eq. (28)/(29) with the updated ratio gives exactly the
  general formula above.
- Figure 11: with acceleration, P_c = 1/2 rho C_d A v^3 + m a v, so the
  largest self-powered acceleration at airspeed v is
  a_max(v) = (P_g - 1/2 rho C_d A v^3) / (m v).

Air density.  The paper never states rho; its published numbers imply
rho = 1.20 kg/m^3 (solve rho = 2 G eta r / (C_d v^3) for each):
16.8197 m/s (eta 5 %, (L/D)_upd = 57.1, C_d 1) and 21.1915 m/s (eta 10 %)
give 1.2000; 5.07 m/s (eta 5 %, L/D 1.5625) gives 1.199; 5.5 m/s (eta 10 %,
L/D 1) 1.202; 7.9 m/s (eta 20 %, L/b 3, C_d 2) 1.217 (7.94 rounded down).
``tests/test_physics_envelope.py`` re-derives these.  The values read off the
plots (about 4, about 2.5 and 4.35 m/s) are consistent but too coarse to fix rho.

All functions are pure; speeds in m/s, powers in W, areas in m^2.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "PAPER_AIR_DENSITY_KG_M3",
    "PLOT_CD_MAX",
    "drag_power_w",
    "solar_speed_m_s",
    "cuboid_solar_speed_m_s",
    "ellipsoid_solar_speed_m_s",
    "updated_aspect_ratio",
    "air_density_from_speed_kg_m3",
    "acceleration_bound_m_s2",
    "speed_bound_m_s",
    "vehicle_envelope",
]

#: Air density implied by the paper's Section VI numbers [kg/m^3] (see module docstring).
PAPER_AIR_DENSITY_KG_M3 = 1.2
#: C_dmax each of the paper's reference plots was drawn with (Fig. 8 cuboid, Fig. 9-10 ellipsoid).
PLOT_CD_MAX = {"cuboid": 2.0, "ellipsoid": 1.0, "sphere": 1.0}


def _out(x: Any) -> Any:
    a = np.asarray(x, dtype=float)
    return float(a) if a.ndim == 0 else a


def _positive(name: str, value: Any) -> None:
    a = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def drag_power_w(speed_m_s: Any, *, rho_kg_m3: float, cd: float, area_m2: float) -> Any:
    """Drag power P_c = 1/2 rho C_d A |v|^3 [W] (Section VI, from Eq. 1 and 6)."""
    v = np.abs(np.asarray(speed_m_s, dtype=float))
    return _out(0.5 * rho_kg_m3 * cd * area_m2 * v**3)


def solar_speed_m_s(pg_w: Any, *, rho_kg_m3: float, cd: float, frontal_area_m2: float, avionics_w: Any = 0.0) -> Any:
    """Airspeed where 1/2 rho C_d A v^3 = P_g - P_avionics [m/s] (P_non = 1, Section VI).

    avionics_w = 0 is the paper's definition (all of P_g goes to propulsion).
    Returns 0 when P_g does not exceed the avionics load.
    """
    _positive("rho_kg_m3", rho_kg_m3)
    _positive("cd", cd)
    _positive("frontal_area_m2", frontal_area_m2)
    net = np.maximum(np.asarray(pg_w, dtype=float) - np.asarray(avionics_w, dtype=float), 0.0)
    return _out(np.cbrt(net / (0.5 * rho_kg_m3 * cd * frontal_area_m2)))


def cuboid_solar_speed_m_s(
    eta: Any, l_over_b: Any, *, rho_kg_m3: float = PAPER_AIR_DENSITY_KG_M3,
    irradiance_w_m2: float = 1000.0, cd_max: float = 2.0,
) -> Any:
    """Eq. (28) for a cuboid a x b x L with PV on the a x L top [m/s].

    v = [G eta a L / (1/2 rho C_dmax a b)]^(1/3) = [2 G eta (L/b) / (rho C_dmax)]^(1/3);
    eta is a fraction (0.2 = 20 %).  Fig. 8 plots this with C_dmax = 2.
    """
    _positive("rho_kg_m3", rho_kg_m3)
    _positive("cd_max", cd_max)
    e = np.clip(np.asarray(eta, dtype=float), 0.0, None)
    r = np.clip(np.asarray(l_over_b, dtype=float), 0.0, None)
    return _out(np.cbrt(2.0 * irradiance_w_m2 * e * r / (rho_kg_m3 * cd_max)))


def ellipsoid_solar_speed_m_s(
    eta: Any, l_over_d: Any, *, rho_kg_m3: float = PAPER_AIR_DENSITY_KG_M3,
    irradiance_w_m2: float = 1000.0, cd_max: float = 1.0,
) -> Any:
    """Eq. (29) for an ellipsoid with projected PV area pi b L/4, frontal area pi b D/4 [m/s].

    v = [G eta (pi b L/4) / (1/2 rho C_dmax pi b D/4)]^(1/3) = [2 G eta (L/D) / (rho C_dmax)]^(1/3).
    Fig. 9 and 10 plot this with C_dmax = 1.
    """
    _positive("rho_kg_m3", rho_kg_m3)
    _positive("cd_max", cd_max)
    e = np.clip(np.asarray(eta, dtype=float), 0.0, None)
    r = np.clip(np.asarray(l_over_d, dtype=float), 0.0, None)
    return _out(np.cbrt(2.0 * irradiance_w_m2 * e * r / (rho_kg_m3 * cd_max)))


def updated_aspect_ratio(
    pv_area_m2: float, frontal_area_m2: float, *, cd: float, shape: str = "ellipsoid",
    cd_plot: float | None = None,
) -> float:
    """(L/b)_updated or (L/D)_updated = C_d,plot A_PV / (C_d A_frontal) [-] (Section VI).

    Lets Fig. 8 (cuboid, C_d,plot = 2) or Fig. 9/10 (ellipsoid, C_d,plot = 1)
    be read for any PV area A_PV [m^2] and drag coefficient C_d (the paper's
    C_d_new).  Examples: quadrotor 2 x 0.47/(1 x 2) = 0.47; octorotor
    0.60/(pi 2.5 x 1.6/4) = 0.19; trirotor 0.432/(0.5 x 1.512) = 0.57, and
    57.1 with C_d = 0.005.
    """
    if cd_plot is None:
        if shape not in PLOT_CD_MAX:
            raise ValueError(f"shape must be one of {sorted(PLOT_CD_MAX)}, got {shape!r}")
        cd_plot = PLOT_CD_MAX[shape]
    _positive("cd", cd)
    _positive("frontal_area_m2", frontal_area_m2)
    return float(cd_plot * pv_area_m2 / (cd * frontal_area_m2))


def air_density_from_speed_kg_m3(
    speed_m_s: float, *, eta: float, aspect_ratio: float, cd_plot: float, irradiance_w_m2: float = 1000.0
) -> float:
    """Invert Eq. (28)/(29): rho = 2 G eta r / (C_d,plot v^3) [kg/m^3] (to recover the paper's rho)."""
    _positive("speed_m_s", speed_m_s)
    return float(2.0 * irradiance_w_m2 * eta * aspect_ratio / (cd_plot * speed_m_s**3))


def acceleration_bound_m_s2(
    speed_m_s: Any, *, pg_w: float, rho_kg_m3: float, cd: float, area_m2: float, mass_kg: float,
    avionics_w: float = 0.0,
) -> Any:
    """Largest self-powered acceleration a(v) = (P_g - P_av - 1/2 rho C_d A v^3)/(m v) [m/s^2] (Fig. 11).

    From 1/2 rho C_d A v^3 + m a v = P_g (P_non = 1).  Negative beyond the
    solar-powered speed (the vehicle must decelerate); +inf at v = 0.
    mass_kg includes the added mass.
    """
    _positive("mass_kg", mass_kg)
    v = np.abs(np.asarray(speed_m_s, dtype=float))
    surplus = pg_w - avionics_w - 0.5 * rho_kg_m3 * cd * area_m2 * v**3
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(v > 0, surplus / (mass_kg * np.where(v > 0, v, 1.0)), np.inf)
    return _out(a)


def speed_bound_m_s(
    accel_m_s2: Any, *, pg_w: float, rho_kg_m3: float, cd: float, area_m2: float, mass_kg: float,
    avionics_w: float = 0.0,
) -> Any:
    """Largest airspeed v with 1/2 rho C_d A v^3 + m a v <= P_g - P_av at acceleration a [m/s] (Fig. 11).

    The left side is increasing in v for a >= 0, so the root is unique
    (found by Newton with bisection safeguard); for a < 0 the largest root is
    returned.  0 when no positive speed satisfies the bound.
    """
    a_arr = np.asarray(accel_m_s2, dtype=float)
    k = 0.5 * rho_kg_m3 * cd * area_m2
    p = max(pg_w - avionics_w, 0.0)
    out = np.empty(a_arr.shape)
    for idx, a in np.ndenumerate(a_arr):
        # Upper bracket: the pure-drag speed, enlarged when a < 0 lets the vehicle go faster.
        hi = (p / k) ** (1 / 3) if p > 0 else 0.0
        if a < 0:
            hi = max(hi, math.sqrt(-mass_kg * a / k)) * 2.0 + 1.0
        lo = 0.0
        f = lambda v: k * v**3 + mass_kg * a * v - p  # noqa: E731
        if hi <= 0 or f(hi) < 0:
            out[idx] = 0.0 if hi <= 0 else hi
            continue
        for _ in range(200):  # bisection: the bracket [lo, hi] with f(lo) <= 0 < f(hi)
            mid = 0.5 * (lo + hi)
            if f(mid) > 0:
                hi = mid
            else:
                lo = mid
            if hi - lo < 1e-12 * max(1.0, hi):
                break
        out[idx] = lo
    return _out(out)


def vehicle_envelope(vehicle: Any, **overrides: Any) -> dict[str, Any]:
    """Section VI envelope of a :class:`flightsw.vehicle.Vehicle`.

    overrides (all optional): eta (fraction), irradiance_w_m2, cd, pv_area_m2,
    rho_kg_m3, avionics_w, mass_kg, accel_points (int, rows of the Fig. 11 table).
    Keys of the returned dict name their units:

    - solar_speed_m_s: the paper's v_solar (all of P_g to propulsion);
    - solar_speed_with_avionics_m_s: the same with the avionics load deducted;
    - pg_w = eta G A_PV; aspect_ratio (L/b or L/D), updated_aspect_ratio,
      plot_cd_max, plot_solar_speed_m_s (Eq. 28/29 read at the updated ratio,
      equal to solar_speed_m_s), full_coverage_solar_speed_m_s (whole top face
      covered, plot C_dmax: the paper's 7.9 / 5.07 / 5.5 m/s cases);
    - acceleration_bound: list of {speed_m_s, accel_m_s2} (Fig. 11).
    """
    known = {"eta", "irradiance_w_m2", "cd", "pv_area_m2", "rho_kg_m3", "avionics_w", "mass_kg", "accel_points"}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"unknown envelope override {sorted(unknown)[0]!r} (known: {', '.join(sorted(known))})")
    ov = {k: v for k, v in overrides.items() if v is not None}
    eta = float(ov.get("eta", vehicle.pv.efficiency))
    g = float(ov.get("irradiance_w_m2", vehicle.irradiance_w_m2))
    cd = float(ov.get("cd", vehicle.hull.drag_coefficient))
    a_pv = float(ov.get("pv_area_m2", vehicle.pv.area_m2))
    rho = float(ov.get("rho_kg_m3", vehicle.air_density_kg_m3))
    p_av = float(ov.get("avionics_w", vehicle.avionics_power_w))
    mass = float(ov.get("mass_kg", vehicle.mass_kg))
    n_acc = int(ov.get("accel_points", 10))
    for name, val in (("eta", eta), ("cd", cd), ("pv_area_m2", a_pv), ("rho_kg_m3", rho), ("mass_kg", mass)):
        if not math.isfinite(val) or val <= 0:
            raise ValueError(f"{name} must be finite and > 0, got {val!r}")
    if eta > 1:
        raise ValueError(f"eta is a fraction in (0, 1], got {eta!r} (20 % is 0.2)")
    for name, val in (("irradiance_w_m2", g), ("avionics_w", p_av)):
        if not math.isfinite(val) or val < 0:
            raise ValueError(f"{name} must be finite and >= 0, got {val!r}")
    if n_acc < 2:
        raise ValueError(f"accel_points must be >= 2, got {n_acc}")

    hull = vehicle.hull
    shape = hull.shape
    area = float(hull.frontal_area_m2)
    pg = eta * g * a_pv
    cd_plot = PLOT_CD_MAX[shape]
    ratio = float(hull.length_m / hull.height_m)  # L/b (cuboid) or L/D (ellipsoid, sphere)
    ratio_upd = updated_aspect_ratio(a_pv, area, cd=cd, cd_plot=cd_plot)
    plot_fn = cuboid_solar_speed_m_s if shape == "cuboid" else ellipsoid_solar_speed_m_s
    v_plot = plot_fn(eta, ratio_upd, rho_kg_m3=rho, irradiance_w_m2=g, cd_max=cd_plot)
    v_full = plot_fn(eta, ratio, rho_kg_m3=rho, irradiance_w_m2=g, cd_max=cd_plot)
    if shape == "cuboid":
        top_area = hull.width_m * hull.length_m
    else:
        top_area = math.pi * hull.width_m * hull.length_m / 4.0
    v_solar = solar_speed_m_s(pg, rho_kg_m3=rho, cd=cd, frontal_area_m2=area)
    v_av = solar_speed_m_s(pg, rho_kg_m3=rho, cd=cd, frontal_area_m2=area, avionics_w=p_av)
    speeds = np.linspace(v_solar / n_acc, v_solar, n_acc) if v_solar > 0 else np.zeros(0)
    acc = acceleration_bound_m_s2(speeds, pg_w=pg, rho_kg_m3=rho, cd=cd, area_m2=area, mass_kg=mass)
    return {
        "vehicle": vehicle.name,
        "shape": shape,
        "eta": eta,
        "irradiance_w_m2": g,
        "pv_area_m2": a_pv,
        "frontal_area_m2": area,
        "top_area_m2": float(top_area),
        "drag_coefficient": cd,
        "air_density_kg_m3": rho,
        "mass_kg": mass,
        "avionics_power_w": p_av,
        "pg_w": float(pg),
        "solar_speed_m_s": float(v_solar),
        "solar_speed_with_avionics_m_s": float(v_av),
        "drag_power_at_solar_speed_w": float(drag_power_w(v_solar, rho_kg_m3=rho, cd=cd, area_m2=area)),
        "aspect_ratio": ratio,
        "aspect_ratio_name": "L/b" if shape == "cuboid" else "L/D",
        "updated_aspect_ratio": ratio_upd,
        "plot_cd_max": cd_plot,
        "plot_solar_speed_m_s": float(v_plot),
        "full_coverage_solar_speed_m_s": float(v_full),
        "acceleration_bound": [
            {"speed_m_s": float(v), "accel_m_s2": float(a)} for v, a in zip(np.atleast_1d(speeds), np.atleast_1d(acc))
        ],
    }
