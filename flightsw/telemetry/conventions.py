"""The project's telemetry encodings, once: sim_hil, the live link, the log readers and the writers use these.

* Motor outputs: a value above :data:`PWM_THRESHOLD` (3) is PWM microseconds, mapped
  :data:`PWM_MIN_US`..:data:`PWM_MAX_US` (1000-2000 us) to duty 0..1; a value at or below it is
  an already normalized output (PX4's ACTUATOR_OUTPUT_STATUS on non-PWM outputs, a ULog's
  ``actuator_outputs``), clipped to [0, 1] (the rotors of these vehicles do not reverse).
* BATTERY_STATUS: ``voltages[]`` in mV with UINT16_MAX = "no cell"; the pack voltage travels in
  cell 0, the part above 65.534 V in cell 1 (MAVLink's rule for packs without cell data);
  ``current_battery`` in cA, -1 = not measured; ``battery_remaining`` in %, -1 = unknown.
  PX4 sends a battery without a current sensor as -1 A (-100 cA): no current, not a 1 A charge.
* The PV array / MPPT as a battery instance (:data:`PV_BATTERY_ID` = 1, PX4's BAT2):
  ``current_battery`` = :data:`PV_CURRENT_SIGN` x I_PV, i.e. negative while the array charges
  the bus; its ``voltages[0]`` is the array-side voltage.  A vehicle whose MPPT reports the other
  way round (ArduPilot's scripted battery) sets the sign to +1 in its config.
* ESC rpm <-> rotor speed [rad/s]: :data:`RAD_S_PER_RPM`; the magnitude is used.
* Flat-earth NED <-> geodetic around a home point with one Earth radius,
  :data:`EARTH_RADIUS_M` = 6,378,137 m (WGS-84 semi-major axis; ArduPilot's LATLON_TO_M uses
  it; PX4's map projection uses 6,371,000 m, a 0.1 % difference in local metres that cancels
  because sim_hil and flightsw convert with the same constant).
* Non-finite numbers in JSON: :func:`json_safe` writes NaN, +inf, -inf as the strings
  ``"nan"``, ``"inf"``, ``"-inf"`` (strict JSON, and unlike ``null`` it keeps what the value
  was); :func:`json_number` reads them back (and ``null`` as None).
"""
from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any, Iterable, Mapping, Sequence

UINT16_MAX = 65535
INT16_MAX = 32767
PWM_MIN_US = 1000.0
PWM_MAX_US = 2000.0
#: an actuator value above this is PWM [us]; at or below, a normalized output
PWM_THRESHOLD = 3.0
#: BATTERY_STATUS id of the PV/MPPT instance (sim_hil sends it; the project default for replay)
PV_BATTERY_ID = 1
#: pv_current_a = PV_CURRENT_SIGN x that instance's current (negative current = charging the bus)
PV_CURRENT_SIGN = -1.0
#: BATTERY_STATUS id of the flight battery
MAIN_BATTERY_ID = 0
RAD_S_PER_RPM = 2.0 * math.pi / 60.0
EARTH_RADIUS_M = 6378137.0
BATTERY_CELLS = 10


def _num(x: Any) -> float | None:
    """A float from a message field (int, float, numeric string, None); None if not a number."""
    if x is None or isinstance(x, bool):
        return None
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


# ---------------------------------------------------------------- motor outputs
def output_to_duty(value: Any) -> float:
    """One actuator output (PWM [us] or normalized) -> duty in [0, 1]; NaN when not a finite number."""
    v = _num(value)
    if v is None or not math.isfinite(v):
        return math.nan
    if v > PWM_THRESHOLD:
        v = (v - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US)
    return min(1.0, max(0.0, v))


def duty_from_outputs(values: Sequence[Any], count: int | None) -> tuple[float, ...] | None:
    """Per-motor duty from the first ``count`` actuator outputs (PWM [us] or normalized).

    With ``count`` None, the leading run of active (finite, non-zero) channels is used.
    None when there are fewer than ``count`` outputs or none of them is a number.
    """
    if count is None:
        n = 0
        for v in values:
            f = _num(v)
            if f is None or not math.isfinite(f) or f == 0:
                break
            n += 1
        count = n
    if count <= 0 or len(values) < count:
        return None
    out = tuple(output_to_duty(v) for v in values[:count])
    if all(math.isnan(x) for x in out):
        return None
    return out


def duty_to_pwm_us(duty: Any) -> float:
    """Duty in [0, 1] (clipped; NaN -> 0) -> PWM [us] (ACTUATOR_OUTPUT_STATUS carries it as a float)."""
    d = _num(duty)
    if d is None or not math.isfinite(d):
        d = 0.0
    return PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * min(1.0, max(0.0, d))


def duty_to_servo_raw(duty: Any) -> int:
    """Duty -> SERVO_OUTPUT_RAW ``servoN_raw`` [us, uint16]."""
    return int(round(duty_to_pwm_us(duty)))


# ---------------------------------------------------------------- BATTERY_STATUS
def cells_from_voltage(voltage_v: Any) -> list[int]:
    """BATTERY_STATUS ``voltages[10]`` [mV] for a pack voltage: all in cell 0, above 65.534 V spilling
    into cell 1; every cell UINT16_MAX (unknown) for a missing or non-finite voltage."""
    cells = [UINT16_MAX] * BATTERY_CELLS
    v = _num(voltage_v)
    if v is None or not math.isfinite(v):
        return cells
    mv = max(0, int(round(v * 1000.0)))
    if mv > UINT16_MAX - 1:
        cells[0] = UINT16_MAX - 1
        cells[1] = min(mv - (UINT16_MAX - 1), UINT16_MAX - 1)
    else:
        cells[0] = mv
    return cells


def voltage_from_cells(cells: Iterable[Any], cells_ext: Iterable[Any] = ()) -> float | None:
    """Pack voltage [V] = the sum of the valid cells of ``voltages`` and ``voltages_ext``
    (UINT16_MAX and 0 are "no cell"); None when no cell is valid."""
    total = 0.0
    n = 0
    for c in list(cells or ()) + list(cells_ext or ()):
        f = _num(c)
        if f is None or f in (UINT16_MAX, 0):
            continue
        total += f
        n += 1
    return total / 1000.0 if n else None


def current_to_ca(current_a: Any) -> int:
    """Battery current [A] -> ``current_battery`` [cA], clamped to int16; -1 (not measured) if missing."""
    a = _num(current_a)
    if a is None or not math.isfinite(a):
        return -1
    return int(max(-32768, min(32767, round(a * 100.0))))


def current_from_ca(ca: Any, autopilot: str = "") -> float | None:
    """``current_battery`` [cA] -> [A]; None for -1 (not measured) and for PX4's -1 A (-100 cA: no sensor)."""
    v = _num(ca)
    if v is None or v == -1:
        return None
    if autopilot == "px4" and v == -100:
        return None
    return v * 0.01


def remaining_to_pct(frac: Any) -> int:
    """State of charge in [0, 1] -> ``battery_remaining`` [%]; -1 when unknown."""
    f = _num(frac)
    if f is None or not math.isfinite(f):
        return -1
    return int(max(0, min(100, round(f * 100.0))))


def remaining_from_pct(pct: Any) -> float | None:
    """``battery_remaining`` [%] -> fraction in [0, 1]; None outside 0..100 (-1 = unknown)."""
    v = _num(pct)
    if v is None or not 0 <= v <= 100:
        return None
    return v / 100.0


def pv_current_from_battery(current_a: float | None, sign: float = PV_CURRENT_SIGN) -> float | None:
    """PV current into the bus [A] from the PV instance's battery current [A]."""
    return None if current_a is None else sign * current_a


def battery_current_from_pv(pv_current_a: Any, sign: float = PV_CURRENT_SIGN) -> float | None:
    """The PV instance's battery current [A] for a PV current into the bus (inverse; sign is +-1)."""
    v = _num(pv_current_a)
    return None if v is None else sign * v


# ---------------------------------------------------------------- ESC
def rpm_to_rad_s(rpm: Any) -> float:
    v = _num(rpm)
    return math.nan if v is None else abs(v) * RAD_S_PER_RPM


def rad_s_to_rpm(w: Any) -> int:
    """Rotor speed [rad/s] -> ESC_STATUS rpm (int32, clamped; NaN -> 0)."""
    v = _num(w)
    if v is None or not math.isfinite(v):
        return 0
    return int(max(-2**31, min(2**31 - 1, round(v / RAD_S_PER_RPM))))


# ---------------------------------------------------------------- geodetic
def ned_to_geodetic(home: tuple[float, float, float], n: float, e: float, d: float) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_amsl_m) of a NED offset [m] from home (lat_deg, lon_deg, alt_amsl_m), flat earth."""
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(n / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - d


def geodetic_to_ned(home: tuple[float, float, float], lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    """NED offset [m] of (lat_deg, lon_deg, alt_amsl_m) from home; the inverse of :func:`ned_to_geodetic`."""
    lat0, lon0, alt0 = home
    n = math.radians(lat - lat0) * EARTH_RADIUS_M
    e = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return n, e, alt0 - alt


# ---------------------------------------------------------------- JSON
NONFINITE_JSON = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def json_safe(obj: Any) -> Any:
    """``obj`` as strict-JSON-ready data: dataclasses and mappings to dicts, tuples to lists, enums to
    their value, numpy scalars to Python, and NaN / inf / -inf to "nan" / "inf" / "-inf"."""
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: json_safe(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return json_safe(obj.value)
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    item = getattr(obj, "item", None)
    if callable(item):  # numpy scalar
        try:
            return json_safe(item())
        except (TypeError, ValueError):
            pass
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):  # numpy array
        return json_safe(tolist())
    return obj


def json_number(x: Any) -> float | None:
    """A number written by :func:`json_safe` (or a plain number / null) -> float or None."""
    if isinstance(x, str):
        v = NONFINITE_JSON.get(x.strip().lower())
        if v is not None:
            return v
        try:
            return float(x)
        except ValueError:
            return None
    return _num(x)
