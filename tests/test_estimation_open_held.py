"""Opening the covariance for a disagreeing row never grows a held (consider) state (issue 15: on
HIL demo-clouds the battery-current bias's variance went 0.0025 -> 1846-2935 A^2 through a few
openings and P_c's one-sigma from 5.5 W to 0.8-2 kW for the rest of the flight)."""
from __future__ import annotations

import numpy as np

from flightsw.estimation.power_estimator import (BIAS, IPV, KEMF, LOAD, NX, OFFSET, SCALE, PowerEstimator, _H_BAT,
                                                 _NZ_BAT)
from flightsw.vehicle import load_vehicle


def _p_with_bias_correlation() -> list[float]:
    a = np.array([[0.05, 0.01, 0.00, 0.0, 0.0, 0.0],
                  [0.01, 0.20, -0.04, 0.0, 0.02, 0.01],
                  [0.00, -0.04, 0.05, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.03, 0.0, -0.01],
                  [0.0, 0.02, 0.0, 0.0, 0.06, 0.0],
                  [0.0, 0.01, 0.0, -0.01, 0.0, 0.02]])
    return (a @ a.T + 1e-3 * np.eye(NX)).ravel().tolist()


def test_opening_along_a_row_keeps_the_held_states_and_matches_the_innovation():
    est = PowerEstimator(load_vehicle("section7-sphere"))
    P0 = _p_with_bias_correlation()
    h = np.asarray(_H_BAT)
    r, y = 0.01, 3.0                                  # a 3 A disagreement of the battery-current row
    row = ("battery_current_a", 0.0, _H_BAT, r, _NZ_BAT, None, 1)
    hph = float(h @ np.array(P0).reshape(NX, NX) @ h)
    for held in ((BIAS,), (BIAS, SCALE, OFFSET, KEMF)):
        P = np.array(est._open_along(row, P0, y, hph, held)).reshape(NX, NX)
        P_0 = np.array(P0).reshape(NX, NX)
        for i in held:                                 # the held states' rows and columns untouched
            assert np.allclose(P[i], P_0[i]) and np.allclose(P[:, i], P_0[:, i])
        assert abs(float(h @ P @ h) + r - y * y) < 1e-9  # S matches y^2, as before
        assert np.linalg.eigvalsh(P).min() > 0.0         # still a covariance
        assert P[LOAD, LOAD] > P_0[LOAD, LOAD] or P[IPV, IPV] > P_0[IPV, IPV]
    # nothing held: the opening along P h of before
    P = np.array(est._open_along(row, P0, y, hph)).reshape(NX, NX)
    ph = np.array(P0).reshape(NX, NX) @ h
    alpha = (y * y - r) / hph - 1.0
    assert np.allclose(P, np.array(P0).reshape(NX, NX) + (alpha / hph) * np.outer(ph, ph))
