"""Consumption of a flight profile: station keeping against a wind, or a cruise at an airspeed.

A neutrally buoyant hull (Section VI) holding its position against a steady wind w flies at airspeed
w; one cruising at v in still air flies at airspeed v.  Either way the propulsive power is the drag
power of Section VI (Eq. 1 and 6, the power behind Eq. 28-29):

    P_c = P_avionics + 1/2 rho C_d A v_air^3 / eta_prop

with ``flightsw.physics.envelope.drag_power_w`` for the drag power.  eta_prop (propeller, motor, ESC)
is 1 in the paper's Section VI, which counts drag power only.
"""
from __future__ import annotations

import numpy as np

from flightsw.physics.envelope import drag_power_w

PROFILES = ("station", "cruise")


def consumption_w(airspeed_m_s, *, avionics_w: float, rho_kg_m3: float, cd: float, frontal_area_m2: float,
                  propulsive_efficiency: float = 1.0):
    """P_c [W] at the airspeed(s) (see the module docstring); arrays broadcast."""
    drag = np.asarray(drag_power_w(airspeed_m_s, rho_kg_m3=rho_kg_m3, cd=cd, area_m2=frontal_area_m2), dtype=float)
    return avionics_w + drag / propulsive_efficiency
