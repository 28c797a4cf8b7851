"""PV power on the bus from the facet sums: overall efficiency, cell temperature, MPPT efficiency.

    P_array = (eta / eta_mppt) * k * [S1 (1 + gamma (T_air - 25 C)) + gamma k S2]
    P_bus   = eta_mppt * P_array

eta is the paper's overall PV system efficiency (Section IV-VI: P_g = eta G A_PV under the
reference condition, direct normal 1000 W/m^2 on the projected PV area, cells at 25 C), which in
Section VI includes the MPPT: the array's own efficiency is eta / eta_mppt and the MPPT's eta_mppt.
k is the clearness (cloud attenuation: every irradiance component scaled by k); gamma [1/K] the
power temperature coefficient (pvlib's PVWatts form 1 + gamma (T_cell - 25)); S1, S2 the facet
sums of :mod:`flightsw.endurance.geometry` (the Faiman temperature is linear in irradiance, so the
k-dependence is exact).  P_g of Eq. (21)-(29) is P_bus here.
"""
from __future__ import annotations

import numpy as np


def array_power_w(s1_w, s2_w_k, *, eta, clearness, temp_air_c: float, gamma_per_k: float,
                  mppt_efficiency: float):
    """PV array DC power [W] at the MPP before the MPPT (see the module docstring); arrays broadcast."""
    k = np.asarray(clearness, dtype=float)
    p = (np.asarray(eta, dtype=float) / mppt_efficiency) * k * (
        s1_w * (1.0 + gamma_per_k * (temp_air_c - 25.0)) + gamma_per_k * k * s2_w_k)
    return np.maximum(p, 0.0)


def bus_power_w(s1_w, s2_w_k, *, eta, clearness, temp_air_c: float, gamma_per_k: float,
                mppt_efficiency: float):
    """PV power delivered to the bus, P_g [W] = eta_mppt * P_array."""
    return mppt_efficiency * array_power_w(s1_w, s2_w_k, eta=eta, clearness=clearness, temp_air_c=temp_air_c,
                                           gamma_per_k=gamma_per_k, mppt_efficiency=mppt_efficiency)
