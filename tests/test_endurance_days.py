"""Issue 17, sim_hil days: seeded days drawn inside the certificate's admissible set and flown by
sim_hil/days.py's own step loop at 60 s over 24-72 h never fall below reserve more often than U
(the certificate at the command's default 600 s step)."""
from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest

pytest.importorskip("pvlib")

from flightsw.endurance.certificate import Uncertainty, certify  # noqa: E402
from flightsw.endurance.model import min_soc, spec_from_vehicle  # noqa: E402
from flightsw.vehicle import load_vehicle  # noqa: E402
from sim_hil import days  # noqa: E402

N_DAYS = 400


def _case(n_days, wind, cons_mean, date=dt.date(2025, 6, 21)):
    s = spec_from_vehicle(load_vehicle("section7-sphere"), lat_deg=51.5, lon_deg=-0.47, date=date, days=n_days,
                          step_s=600, airspeed_m_s=wind, reserve_soc=0.2)
    unc = {"clearness": Uncertainty(0.3, 1.0, 0.75), "consumption_factor": Uncertainty(0.9, 1.2, cons_mean),
           "eta": Uncertainty(0.9 * s.eta, 1.1 * s.eta), "battery_wh": Uncertainty(0.95 * s.battery_wh, s.battery_wh)}
    return s, unc


@pytest.mark.parametrize("n_days,wind,cons_mean", [(3, 1.97, None), (3, 1.97, 1.0), (1, 1.97, 1.0)])
def test_seeded_days_never_fall_below_reserve_more_often_than_u(n_days, wind, cons_mean):
    s, unc = _case(n_days, wind, cons_mean)
    c = certify(s, unc)
    u = c.result.upper_bound_max                         # the rigorous upper end
    rng = np.random.default_rng(17)
    worst = {k: c.result.upper_scenario.points[k][0] for k, v in unc.items() if v.mean is None}
    measures = [c.result.upper_scenario] + [days.random_admissible_measure(unc, rng, fixed=worst if i % 2 else None)
                                           for i in range(6)]
    seen = []
    for i, m in enumerate(measures):
        for k, v in unc.items():                          # inside the admissible set
            assert all(v.lower - 1e-12 <= p <= v.upper + 1e-12 for p in m.points[k])
            if v.mean is not None:
                assert m.mean(k) == pytest.approx(v.mean, abs=1e-9)
        x, w = days.support_days(m)
        flown = days.fly_days(s, x)
        exact = float(np.dot(w, flown.below_reserve))
        assert exact <= u + 1e-9, (i, exact, u)           # every support day flown once, weighted
        fam = days.run_family(s, m, n_days=N_DAYS, seed=100 + i)
        slack = 3.1 * math.sqrt(max(u * (1 - u), 0.0) / N_DAYS)    # one-sided binomial, ~1e-3
        assert fam.frequency <= u + slack, (i, fam.frequency, u)
        seen.append(exact)
        # the simulated days agree with the certificate's model at its own 600 s step (at 3600 s
        # the model's minimum SoC is up to ~0.05 above the 60 s days': too coarse to certify)
        ref = min_soc(s, **{k: fam.inputs[k] for k in days.INPUTS})
        assert np.max(np.abs(fam.min_soc - ref)) < 2e-3
    assert max(seen) > 0.05                                # some measures do fail: the check is not vacuous


def test_24_to_72_hours_run_far_faster_than_real_time_without_mavlink():
    s, unc = _case(1, 1.97, 1.0, date=dt.date(2025, 7, 3))           # a sky not yet memoized: pvlib included
    m = certify(s, unc, thorough=False).result.upper_scenario
    fam = days.run_family(s, m, n_days=1, seed=0)
    assert fam.simulated_s == 24 * 3600.0 and fam.realtime_factor >= 500.0, fam.wall_s
    s, unc = _case(3, 1.97, 1.0)                                      # 72 h, 400 days at once
    fam = days.run_family(s, certify(s, unc).result.upper_scenario, n_days=N_DAYS, seed=1)
    assert fam.simulated_s == 72 * 3600.0 and fam.realtime_factor >= 500.0 * N_DAYS, fam.wall_s
