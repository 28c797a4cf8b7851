"""Mission retiming under the solar power budget (Section VI, Figure 11).

Cruise: the solar-powered speed solves P_c = P_g with P_c = 1/2 rho C_d A v^3
(Section VI), optionally less the avionics load, and is further capped by an
OUQ-certified speed when one is given (the largest speed with U(A) <= eps).

Acceleration: with P_c = 1/2 rho C_d A v^3 + m a v (Eq. 1 and 6 with
dv/dt != 0), P_non = 1 gives Figure 11's bound

    a_max(v) = (P_g - P_av - 1/2 rho C_d A v^3) / (m v).

a_max falls with v, so a constant acceleration a <= a_max(v_cruise) keeps the
whole speed-up from rest to v_cruise inside the bound; that is what the
autopilot's single acceleration limit (MPC_ACC_HOR / WPNAV_ACCEL) can express.
Each leg is flown rest-to-rest with a trapezoidal (or triangular) speed
profile at that acceleration.  Pure functions of their inputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from flightsw.physics import envelope
from flightsw.physics.envelope import drag_power_w

__all__ = [
    "Waypoint", "RetimeLimits", "Leg", "RetimedMission", "drag_power_w", "solar_speed_m_s",
    "accel_bound_m_s2", "retime_mission", "limits_for_vehicle", "leg_peak_pnon", "leg_duration_s",
]


def solar_speed_m_s(pg_w: float, *, rho_kg_m3: float, cd: float, area_m2: float,
                    avionics_w: float = 0.0) -> float:
    """Speed where 1/2 rho C_d A v^3 = P_g - P_av [m/s] (Section VI); 0 if no surplus.

    :func:`flightsw.physics.envelope.solar_speed_m_s` as a float.
    """
    return float(envelope.solar_speed_m_s(pg_w, rho_kg_m3=rho_kg_m3, cd=cd, frontal_area_m2=area_m2,
                                          avionics_w=avionics_w))


def accel_bound_m_s2(speed_m_s: float, *, pg_w: float, rho_kg_m3: float, cd: float, area_m2: float,
                     mass_kg: float, avionics_w: float = 0.0) -> float:
    """Figure 11: largest a with 1/2 rho C_d A v^3 + m a v <= P_g - P_av [m/s^2].

    inf at v = 0; negative above the solar-powered speed
    (:func:`flightsw.physics.envelope.acceleration_bound_m_s2` as a float).
    """
    return float(envelope.acceleration_bound_m_s2(speed_m_s, pg_w=pg_w, rho_kg_m3=rho_kg_m3, cd=cd,
                                                  area_m2=area_m2, mass_kg=mass_kg, avionics_w=avionics_w))


@dataclass(frozen=True)
class Waypoint:
    """A mission item in local NED [m]; speed_m_s is the requested speed of the leg
    that ends here (None = the mission's default speed)."""

    north_m: float
    east_m: float
    down_m: float = 0.0
    speed_m_s: float | None = None


@dataclass(frozen=True)
class RetimeLimits:
    """Power budget and vehicle for retiming (SI).

    speed_margin: fraction of the solar-powered speed allowed for cruise (< 1
    leaves power for acceleration and keeps a_max(v_cruise) > 0).
    accel_margin: fraction of Figure 11's a_max(v_cruise) used.
    max_accel_m_s2: an extra cap (e.g. the airframe's), None = none.
    """

    pg_w: float
    mass_kg: float
    rho_kg_m3: float
    cd: float
    area_m2: float
    avionics_w: float = 0.0
    certified_speed_m_s: float | None = None
    speed_margin: float = 0.9
    accel_margin: float = 0.9
    max_accel_m_s2: float | None = None
    min_speed_m_s: float = 0.2

    def __post_init__(self) -> None:
        for name in ("pg_w", "avionics_w"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RetimeLimits.{name} must be finite and >= 0, got {v!r}")
        for name in ("mass_kg", "rho_kg_m3", "cd", "area_m2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RetimeLimits.{name} must be finite and > 0, got {v!r}")
        for name in ("speed_margin", "accel_margin"):
            v = getattr(self, name)
            if not 0 < v < 1 + 1e-12:
                raise ValueError(f"RetimeLimits.{name} must be in (0, 1], got {v!r}")
        c = self.certified_speed_m_s
        if c is not None and not (math.isfinite(c) and c >= 0):
            raise ValueError(f"RetimeLimits.certified_speed_m_s must be finite and >= 0, got {c!r}")

    @property
    def solar_speed_m_s(self) -> float:
        return solar_speed_m_s(self.pg_w, rho_kg_m3=self.rho_kg_m3, cd=self.cd, area_m2=self.area_m2,
                               avionics_w=self.avionics_w)

    @property
    def speed_cap_m_s(self) -> float:
        """min(speed_margin * solar speed, certified speed) [m/s]."""
        cap = self.speed_margin * self.solar_speed_m_s
        if self.certified_speed_m_s is not None:
            cap = min(cap, self.certified_speed_m_s)
        return cap

    def accel_for_speed(self, speed_m_s: float) -> float:
        """Constant acceleration [m/s^2] inside Figure 11's bound up to ``speed_m_s``."""
        if speed_m_s <= 0:
            return 0.0
        a = self.accel_margin * accel_bound_m_s2(
            speed_m_s, pg_w=self.pg_w, rho_kg_m3=self.rho_kg_m3, cd=self.cd, area_m2=self.area_m2,
            mass_kg=self.mass_kg, avionics_w=self.avionics_w)
        if self.max_accel_m_s2 is not None:
            a = min(a, self.max_accel_m_s2)
        return max(a, 0.0)


def limits_for_vehicle(vehicle, *, pg_w: float | None = None, certified_speed_m_s: float | None = None,
                       include_avionics: bool = False, **kw) -> RetimeLimits:
    """:class:`RetimeLimits` from a :class:`flightsw.vehicle.Vehicle` (P_g defaults to eta G A_PV)."""
    return RetimeLimits(
        pg_w=float(vehicle.solar_power_w if pg_w is None else pg_w), mass_kg=vehicle.mass_kg,
        rho_kg_m3=vehicle.air_density_kg_m3, cd=vehicle.hull.drag_coefficient,
        area_m2=vehicle.hull.frontal_area_m2,
        avionics_w=vehicle.avionics_power_w if include_avionics else 0.0,
        certified_speed_m_s=certified_speed_m_s, **kw)


@dataclass(frozen=True)
class Leg:
    """One re-timed leg: cruise speed, acceleration and duration (rest to rest)."""

    index: int
    distance_m: float
    requested_speed_m_s: float
    speed_m_s: float
    accel_m_s2: float
    duration_s: float
    limited_by: str


@dataclass(frozen=True)
class RetimedMission:
    legs: tuple[Leg, ...]
    speed_cap_m_s: float
    solar_speed_m_s: float
    total_duration_s: float
    requested_duration_s: float
    feasible: bool
    reason: str

    @property
    def speeds_m_s(self) -> tuple[float, ...]:
        return tuple(leg.speed_m_s for leg in self.legs)

    @property
    def durations_s(self) -> tuple[float, ...]:
        return tuple(leg.duration_s for leg in self.legs)


def leg_duration_s(distance_m: float, speed_m_s: float, accel_m_s2: float) -> float:
    """Rest-to-rest time over distance_m with cruise speed and constant accel/decel [s]."""
    if distance_m <= 0:
        return 0.0
    if speed_m_s <= 0 or accel_m_s2 <= 0:
        return math.inf
    d_ramp = speed_m_s * speed_m_s / accel_m_s2  # accelerate + decelerate
    if distance_m >= d_ramp:
        return 2.0 * speed_m_s / accel_m_s2 + (distance_m - d_ramp) / speed_m_s
    return 2.0 * math.sqrt(distance_m / accel_m_s2)  # triangular: never reaches cruise


def leg_peak_pnon(leg: Leg, limits: RetimeLimits, n: int = 200) -> float:
    """max over 0 < v <= leg speed of (1/2 rho C_d A v^3 + m a v + P_av) / P_g while accelerating."""
    if leg.speed_m_s <= 0 or limits.pg_w <= 0:
        return 0.0 if leg.speed_m_s <= 0 else math.inf
    worst = 0.0
    for i in range(1, n + 1):
        v = leg.speed_m_s * i / n
        pc = drag_power_w(v, rho_kg_m3=limits.rho_kg_m3, cd=limits.cd, area_m2=limits.area_m2) \
            + limits.mass_kg * leg.accel_m_s2 * v + limits.avionics_w
        worst = max(worst, pc / limits.pg_w)
    return worst


def retime_mission(waypoints: Sequence[Waypoint], limits: RetimeLimits, *,
                   default_speed_m_s: float = 5.0) -> RetimedMission:
    """Cap each leg's speed at the certified solar speed and re-time it (Fig. 11 accel).

    ``waypoints[0]`` is the start; leg i goes from waypoints[i] to waypoints[i+1]
    at the requested speed of waypoints[i+1] (or ``default_speed_m_s``).
    """
    if len(waypoints) < 2:
        raise ValueError("retime_mission: need at least two waypoints (a start and one target)")
    if not (math.isfinite(default_speed_m_s) and default_speed_m_s > 0):
        raise ValueError(f"default_speed_m_s must be finite and > 0, got {default_speed_m_s!r}")
    for i, w in enumerate(waypoints):
        if not all(math.isfinite(c) for c in (w.north_m, w.east_m, w.down_m)):
            raise ValueError(f"waypoint {i}: coordinates must be finite")
        if w.speed_m_s is not None and not (math.isfinite(w.speed_m_s) and w.speed_m_s > 0):
            raise ValueError(f"waypoint {i}: speed_m_s must be finite and > 0, got {w.speed_m_s!r}")
    cap = limits.speed_cap_m_s
    cert = limits.certified_speed_m_s
    feasible = cap >= limits.min_speed_m_s
    legs = []
    total = 0.0
    requested_total = 0.0
    for i, (a, b) in enumerate(zip(waypoints, waypoints[1:])):
        d = math.dist((a.north_m, a.east_m, a.down_m), (b.north_m, b.east_m, b.down_m))
        req = b.speed_m_s if b.speed_m_s is not None else default_speed_m_s
        if req <= cap:
            v, why = req, "requested"
        elif cert is not None and cert <= limits.speed_margin * limits.solar_speed_m_s:
            v, why = cap, "certified_speed"
        else:
            v, why = cap, "solar_speed"
        if not feasible:
            v, why = 0.0, "no_power_surplus"
        acc = limits.accel_for_speed(v)
        dur = leg_duration_s(d, v, acc)
        legs.append(Leg(i, d, req, v, acc, dur, why))
        total += dur
        requested_total += d / req if d > 0 else 0.0
    if feasible:
        reason = f"cruise capped at {cap:.2f} m/s (solar speed {limits.solar_speed_m_s:.2f} m/s" + (
            f", certified {cert:.2f} m/s)" if cert is not None else ")")
    else:
        reason = (f"speed cap {cap:.2f} m/s below the minimum {limits.min_speed_m_s:.2f} m/s: "
                  f"P_g = {limits.pg_w:.1f} W leaves no usable surplus; hold instead of flying")
    return RetimedMission(tuple(legs), cap, limits.solar_speed_m_s, total, requested_total, feasible, reason)
