"""Battery energy and state of charge with charge/discharge efficiency and a charge-power limit.

Per step of length dt the bus surplus P_net = P_g - P_c charges the battery with
eta_c min(P_net, P_charge_max) (the MPPT curtails the rest), a deficit draws |P_net| / eta_d.  The
stored energy E is capped at the capacity C (the MPPT curtails when full) and is not floored: a
negative E is a deficit the battery could not cover (the vehicle has failed by then).

With N_k the cumulative stored-energy change (which does not depend on E), the cap gives the
discrete Skorokhod reflection, evaluated in closed form for all steps and all scenarios at once:

    E_k = min(E_0 + N_k, C + N_k - max(0, max_{j<=k} N_j))

which is E_{k+1} = min(C, E_k + dN_k) step by step (the test checks it against that loop).  It
also shows that min_k E_k / C is nondecreasing in C and in every dN_k, hence in the PV power
and nonincreasing in the consumption: the monotonicity the OUQ certificate relies on.
"""
from __future__ import annotations

import numpy as np


def stored_power_w(p_net_w, *, charge_efficiency: float, discharge_efficiency: float, charge_power_max_w):
    """Rate of change of the stored energy [W] for a bus surplus ``p_net_w`` (see the module docstring)."""
    p = np.asarray(p_net_w, dtype=float)
    charge = charge_efficiency * np.minimum(np.maximum(p, 0.0), charge_power_max_w)
    return np.where(p > 0.0, charge, p / discharge_efficiency)


def energy_j(d_stored_j, *, capacity_j, initial_j):
    """Stored energy [J] at the step ends, shape (..., n+1) with E_0 first (closed-form reflection)."""
    d = np.asarray(d_stored_j, dtype=float)
    cap = np.asarray(capacity_j, dtype=float)[..., None]
    e0 = np.asarray(initial_j, dtype=float)[..., None]
    n = np.cumsum(d, axis=-1)
    m = np.maximum.accumulate(np.maximum(n, 0.0), axis=-1)
    e = np.minimum(e0 + n, cap + n - m)
    return np.concatenate([np.broadcast_to(e0, e.shape[:-1] + (1,)), e], axis=-1)


def curtailed_j(d_stored_j, *, capacity_j, initial_j):
    """Energy the cap turned away up to each step end [J] (E_0 + N_k - E_k): for the balance identity."""
    d = np.asarray(d_stored_j, dtype=float)
    n = np.cumsum(d, axis=-1)
    e = energy_j(d, capacity_j=capacity_j, initial_j=initial_j)[..., 1:]
    return np.asarray(initial_j, dtype=float)[..., None] + n - e
