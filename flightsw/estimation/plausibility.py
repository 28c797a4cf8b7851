"""Physically impossible telemetry for *this* vehicle is a sensor fault, not data.

A finite but absurd value (655 V on a 4S pack, +-327 A on a vehicle whose
rotors can draw 60 A) passes every NaN check and, fused, drives P_c to a
megawatt and the policy to a false LIMIT_SPEED.  The limits here come from
the vehicle file alone, with wide margins, so that nothing a healthy sensor on
the right vehicle can report is ever rejected:

* pack voltage in ``[cells x 2.5 V, cells x 4.35 V x 1.05]`` (no Li-ion cell
  reads below 2.5 V and stays usable; 4.35 V is a high-voltage LiPo's full);
* battery current magnitude below ``current_margin`` x (the rotors' current at
  full speed, Eq. 12-15 torque over k_t, through the ESC, plus avionics, plus
  the PV array's current), which covers charging from the array too;
* PV current below ``current_margin`` x the larger of the array's short-circuit
  current and its peak power (1.4 suns) over the lowest pack voltage (an
  MPPT's output current);
* per-ESC current below ``current_margin`` x one rotor's full-speed current,
  rotor speed below 2 x ``max_speed_rad_s``.

A rejected field becomes NaN (the records convention: provided but unusable),
so the estimator counts it as bad data and never fuses it.  Pure.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from flightsw.records import Sample
from flightsw.vehicle import Vehicle

__all__ = ["PlausibilityLimits", "screen_sample"]

NAN = float("nan")


@dataclass(frozen=True)
class PlausibilityLimits:
    """Ranges outside which a reading is impossible for the vehicle (SI units)."""

    voltage_min_v: float
    voltage_max_v: float
    battery_current_max_a: float
    pv_current_max_a: float
    esc_current_max_a: float
    rotor_speed_max_rad_s: float

    @classmethod
    def from_vehicle(cls, v: Vehicle, *, current_margin: float = 3.0) -> "PlausibilityLimits":
        if not (math.isfinite(current_margin) and current_margin >= 1.0):
            raise ValueError(f"current_margin must be finite and >= 1, got {current_margin!r}")
        m, b = v.motor, v.battery
        w = m.max_speed_rad_s
        torque_nm = m.prop_drag_nm_s2_rad2 * w * w + m.prop_damping_nm_s_rad * w   # Eq. 12-15 load at full speed
        rotor_a = torque_nm / m.kt_nm_a / max(m.esc_efficiency, 0.05)
        v_min = 2.5 * b.cells_series
        pv_a = max(v.pv_isc_array_a, 1.4 * v.pv.efficiency * 1000.0 * v.pv.area_m2 / v_min)
        load_a = v.rotors.count * rotor_a + v.avionics_power_w / v_min
        return cls(voltage_min_v=v_min, voltage_max_v=4.35 * 1.05 * b.cells_series,
                   battery_current_max_a=current_margin * (load_a + pv_a),
                   pv_current_max_a=current_margin * pv_a,
                   esc_current_max_a=current_margin * rotor_a,
                   rotor_speed_max_rad_s=2.0 * w)


def _bad(x: float | None, lo: float, hi: float) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x) and not lo <= x <= hi


def screen_sample(sample: Sample, lim: PlausibilityLimits) -> tuple[Sample, tuple[str, ...]]:
    """The sample with impossible readings replaced by NaN, and what was rejected."""
    upd: dict[str, object] = {}
    why: list[str] = []
    if _bad(sample.battery_voltage_v, lim.voltage_min_v, lim.voltage_max_v):
        why.append(f"battery_voltage_v {sample.battery_voltage_v:g} V outside [{lim.voltage_min_v:g}, "
                   f"{lim.voltage_max_v:g}] V")
        upd["battery_voltage_v"] = NAN
    for name, hi in (("battery_current_a", lim.battery_current_max_a), ("pv_current_a", lim.pv_current_max_a)):
        x = getattr(sample, name)
        if _bad(x, -hi, hi):
            why.append(f"{name} {x:g} A beyond +-{hi:.0f} A")
            upd[name] = NAN
    for name, lo, hi in (("esc_current_a", -lim.esc_current_max_a, lim.esc_current_max_a),
                         ("rotor_speed_rad_s", -lim.rotor_speed_max_rad_s, lim.rotor_speed_max_rad_s)):
        xs = getattr(sample, name)
        if xs is not None and any(_bad(x, lo, hi) for x in xs):
            why.append(f"{name} {tuple(round(x, 3) for x in xs)} beyond +-{hi:.0f}")
            upd[name] = tuple(NAN if _bad(x, lo, hi) else x for x in xs)
    if not upd:
        return sample, ()
    return dataclasses.replace(sample, **upd), tuple(why)
