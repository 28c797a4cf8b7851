"""Battery pack model: open-circuit voltage against state of charge, internal
resistance, capacity (a Rint equivalent circuit).

Terminal voltage V = OCV(SoC) - R I_b with I_b > 0 discharging (MAVLink
BATTERY_STATUS convention).  For a given net bus power P = V I_b (load minus
PV, Eq. 16 times v_a) the current follows from R I_b^2 - OCV I_b + P = 0.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from flightsw.vehicle import Battery

#: Normalised Li-ion (NMC) OCV shape: (SoC, (OCV - V_empty) / (V_full - V_empty)).
_SHAPE = (
    (0.00, 0.00), (0.05, 0.20), (0.10, 0.33), (0.20, 0.45), (0.30, 0.52), (0.40, 0.57),
    (0.50, 0.62), (0.60, 0.68), (0.70, 0.75), (0.80, 0.83), (0.90, 0.91), (1.00, 1.00),
)
_SOC = [s for s, _ in _SHAPE]
_FR = [f for _, f in _SHAPE]


def ocv_fraction(soc: float) -> float:
    """Normalised OCV in [0, 1] for SoC in [0, 1] (clipped), piecewise linear."""
    if soc <= 0.0:
        return 0.0
    if soc >= 1.0:
        return 1.0
    i = bisect.bisect_right(_SOC, soc) - 1
    s0, s1 = _SOC[i], _SOC[i + 1]
    return _FR[i] + (_FR[i + 1] - _FR[i]) * (soc - s0) / (s1 - s0)


@dataclass
class BatteryState:
    soc_frac: float
    consumed_ah: float
    voltage_v: float
    current_a: float
    ocv_v: float


class BatteryModel:
    """Pack of ``cells_series`` cells: capacity [Ah], R_int [Ohm], OCV(SoC) [V]."""

    def __init__(self, spec: Battery, *, initial_soc: float = 1.0) -> None:
        if not 0.0 <= initial_soc <= 1.0:
            raise ValueError(f"initial_soc: must be in [0, 1], got {initial_soc!r}")
        self.spec = spec
        self.capacity_ah = spec.capacity_ah
        self.r_ohm = spec.internal_resistance_ohm
        self.v_empty = spec.cell_voltage_empty_v * spec.cells_series
        self.v_full = spec.cell_voltage_full_v * spec.cells_series
        self.initial_soc = initial_soc
        self.consumed_ah = 0.0
        self.current_a = 0.0
        self.voltage_v = self.ocv_v()

    @property
    def soc_frac(self) -> float:
        return min(1.0, max(0.0, self.initial_soc - self.consumed_ah / self.capacity_ah))

    def ocv_v(self, soc: float | None = None) -> float:
        """Open-circuit pack voltage [V] at ``soc`` (default: present SoC)."""
        s = self.soc_frac if soc is None else soc
        return self.v_empty + (self.v_full - self.v_empty) * ocv_fraction(s)

    def current_for_power(self, net_power_w: float, ocv_v: float | None = None) -> tuple[float, float]:
        """(I_b [A], V [V]) delivering ``net_power_w`` at the terminals (negative = charging).

        Beyond the pack's maximum power OCV^2 / 4R the current is capped at OCV / 2R
        (the voltage then collapses to OCV / 2, which a real pack would not survive).
        """
        e = self.ocv_v() if ocv_v is None else ocv_v
        r = self.r_ohm
        disc = e * e - 4.0 * r * net_power_w
        if disc < 0.0:
            disc = 0.0
        i = (e - math.sqrt(disc)) / (2.0 * r)
        return i, e - r * i

    def advance(self, current_a: float, dt_s: float) -> None:
        """Integrate charge: consumed_ah += I dt / 3600 (charging lowers it, SoC <= 1)."""
        self.consumed_ah += current_a * dt_s / 3600.0
        floor = (self.initial_soc - 1.0) * self.capacity_ah  # SoC cannot exceed 1
        if self.consumed_ah < floor:
            self.consumed_ah = floor
        self.current_a = current_a

    def state(self) -> BatteryState:
        return BatteryState(self.soc_frac, self.consumed_ah, self.voltage_v, self.current_a, self.ocv_v())
