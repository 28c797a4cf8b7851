"""Typed records that cross layer boundaries, with SI units in every name.

The core (estimation, OUQ, control) reads and writes only these records; the
adapters translate MAVLink, CAN and log formats into them and back.

Conventions
-----------
* Time ``t_s`` is seconds on the source's monotonic clock (vehicle boot time
  for live telemetry, log time for replay).  The core never reads a clock.
* A field that the source does not provide is ``None``.  A field that the
  source provided but is unusable (NaN, inf) is kept as given so the
  estimator can count it as bad data; the estimator never propagates it.
* Battery current is positive when the battery discharges (MAVLink's
  BATTERY_STATUS convention).  PV current is positive into the bus.
* NED frame for positions and velocities (PX4 / MAVLink LOCAL_POSITION_NED).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Mapping


def is_finite(x: float | None) -> bool:
    """True when ``x`` is a real finite number (not None, NaN or inf)."""
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def finite_number(x: object, max_magnitude: float = math.inf) -> bool:
    """True when ``x`` is a real number (not a bool), finite, with ``|x| <= max_magnitude``.

    Never raises: an integer too large for a float (a file can hold 10**400) is simply not finite.
    """
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(x) and abs(x) <= max_magnitude
    except OverflowError:
        return False


@dataclass(frozen=True, slots=True)
class Sample:
    """One telemetry sample, as the autopilot and the power sensors report it.

    Attributes (units in the names; ``None`` = not reported by this source):
        t_s: sample time [s].
        battery_voltage_v: bus / battery voltage [V].
        battery_current_a: battery current [A], positive = discharging.
        battery_remaining_frac: state of charge in [0, 1].
        pv_current_a: PV array (or MPPT output) current into the bus [A].
        pv_voltage_v: PV array voltage [V].
        motor_duty: per-motor PWM duty cycle / normalized output in [0, 1].
        rotor_speed_rad_s: per-rotor speed from ESC telemetry [rad/s].
        esc_current_a: per-ESC current from ESC telemetry [A].
        position_ned_m: (north, east, down) [m].
        velocity_ned_m_s: (north, east, down) [m/s].
        attitude_rpy_rad: (roll, pitch, yaw) [rad].
        airspeed_m_s: airspeed [m/s] when measured.
        irradiance_w_m2: measured irradiance [W/m^2] (pyranometer), rare.
        lat_deg, lon_deg: GPS fix [deg] (north +, east +) when the source has one.
        time_utc_s: GPS / system UTC time of the sample [s since 1970] when the source has it.
        source: where the sample came from ("mavsdk", "tlog", "truth", ...).
        armed: the autopilot reports its motors armed (None = not reported).
        landed: the autopilot reports the vehicle on the ground (None = not
            reported).  The retune policy by default takes no action while
            ``armed is False`` or ``landed is True``; None never blocks, so
            logs without this information replay as before.
    """

    t_s: float
    battery_voltage_v: float | None = None
    battery_current_a: float | None = None
    battery_remaining_frac: float | None = None
    pv_current_a: float | None = None
    pv_voltage_v: float | None = None
    motor_duty: tuple[float, ...] | None = None
    rotor_speed_rad_s: tuple[float, ...] | None = None
    esc_current_a: tuple[float, ...] | None = None
    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] | None = None
    attitude_rpy_rad: tuple[float, float, float] | None = None
    airspeed_m_s: float | None = None
    irradiance_w_m2: float | None = None
    source: str = ""
    armed: bool | None = None
    landed: bool | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    time_utc_s: float | None = None

    @property
    def ground_speed_m_s(self) -> float | None:
        """Horizontal speed from ``velocity_ned_m_s`` [m/s], or None."""
        v = self.velocity_ned_m_s
        if v is None or not (is_finite(v[0]) and is_finite(v[1])):
            return None
        return math.hypot(v[0], v[1])


@dataclass(frozen=True, slots=True)
class Estimate:
    """Power-balance estimate at ``t_s`` with one-sigma uncertainties.

    ``pnon = pc_w / pg_w`` (the paper's nondimensional power, Section V).
    ``*_bounds`` are physical intervals the OUQ layer may use as the support
    of each input (mean +- k sigma intersected with physical limits such as
    0 <= I_PV <= I_SC).

    ``converged``: the estimator's stated convergence criterion holds (see
    :class:`flightsw.estimation.EstimatorParams`, ``converge_*``: I_PV
    informed by a measurement, its one-sigma small against I_SC, enough
    accepted updates and enough vehicle time); an estimate from the prior only
    is never converged.  ``convergence_reason`` says what is missing (empty
    when converged).  The retune policy acts only on converged estimates.
    """

    t_s: float
    ipv_a: float
    ipv_std_a: float
    pg_w: float
    pg_std_w: float
    pc_w: float
    pc_std_w: float
    pnon: float
    pnon_std: float
    bus_voltage_v: float
    ipv_bounds_a: tuple[float, float]
    pg_bounds_w: tuple[float, float]
    pc_bounds_w: tuple[float, float]
    inputs_used: tuple[str, ...] = ()
    degraded: bool = False
    degraded_reason: str = ""
    covariance: tuple[tuple[float, ...], ...] = ()
    state_names: tuple[str, ...] = ()
    converged: bool = False
    convergence_reason: str = ""


@dataclass(frozen=True, slots=True)
class Margin:
    """OUQ self-power margin at ``t_s`` (Eq. 21-23).

    upper_bound / lower_bound: optimal bounds U(A), L(A) on P[P_non > 1].
    epsilon: the admissible failure probability of Eq. (21).
    pnon_sup: deterministic sup of P_non over the input box (epsilon = 0 case).
    certified_speed_m_s: largest cruise speed with U(A) <= epsilon, if computed.
    ok: True when upper_bound <= epsilon.
    """

    t_s: float
    upper_bound: float
    lower_bound: float
    epsilon: float
    pnon_sup: float
    ok: bool
    certified_speed_m_s: float | None = None
    certified: bool = False
    note: str = ""


class Action(str, enum.Enum):
    """What the retune policy decides (issue 6)."""

    NONE = "NONE"
    RETUNE_GAINS = "RETUNE_GAINS"
    LIMIT_SPEED = "LIMIT_SPEED"
    RESTORE = "RESTORE"


@dataclass(frozen=True, slots=True)
class ParamWrite:
    """One autopilot parameter change the policy asks for.

    ``name`` is the autopilot's own spelling (PX4 ``MPC_XY_VEL_MAX``,
    ArduPilot ``WPNAV_SPEED``); ``value`` is in the autopilot's own unit for
    that parameter, given in ``unit``.
    """

    name: str
    value: float
    previous: float | None = None
    unit: str = ""
    is_int: bool = False


@dataclass(frozen=True, slots=True)
class Decision:
    """A policy decision with its reason and the numbers behind it."""

    t_s: float
    action: Action
    reason: str
    writes: tuple[ParamWrite, ...] = ()
    numbers: Mapping[str, float] = field(default_factory=dict)

    @property
    def acts(self) -> bool:
        return self.action is not Action.NONE


@dataclass(frozen=True, slots=True)
class Step:
    """What the pipeline produced for one sample: the shared live/replay output.

    excess_time_s, charge_margin_s: the AtlantikSolar margins from the present estimate and state of
        charge [s]; night_certificate_u: U = sup P[min SoC < reserve] through the coming night
        (:mod:`flightsw.endurance.live`).  A negative excess time is the energy the battery lacks at the
        morning in hours of P_c (the vehicle would run flat that long before sunrise); inf: no night
        consumption.  Evaluated at most once per ``[endurance] period_s`` of sample
        time and carried between evaluations; NaN before the first one, when it cannot be computed
        (no state of charge, no P_c) and on a vehicle without PV.
    """

    sample: Sample
    estimate: Estimate
    margin: Margin
    decision: Decision
    excess_time_s: float = math.nan
    charge_margin_s: float = math.nan
    night_certificate_u: float = math.nan
