"""StreamingQuantiles against numpy's exact quantiles of the same stream."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flightsw.quantiles import StreamingQuantiles


@pytest.mark.parametrize("dist", ["lognormal", "uniform", "bimodal"])
def test_quantiles_within_relative_accuracy_of_numpy(dist):
    rng = np.random.default_rng(7)
    n = 200_000
    x = {"lognormal": rng.lognormal(0.0, 1.5, n), "uniform": rng.uniform(0.2, 40.0, n),
         "bimodal": np.concatenate([rng.normal(1.0, 0.05, n // 2), rng.normal(300.0, 20.0, n // 2)])}[dist]
    x = np.abs(x)
    sk = StreamingQuantiles(rel_accuracy=0.01)
    for v in x:
        sk.add(v)
    for q in (0.01, 0.25, 0.5, 0.9, 0.99, 0.999):
        exact = float(np.quantile(x, q, method="inverted_cdf"))
        assert abs(sk.quantile(q) - exact) <= 0.01 * exact + 1e-12, (q, sk.quantile(q), exact)
    assert sk.count == n and sk.quantile(1.0) == pytest.approx(x.max(), rel=0.01)
    assert sk.buckets < 1200          # memory is buckets, not values
    assert sk.mean == pytest.approx(float(x.mean()), rel=1e-9)


def test_bad_values_are_counted_apart_and_never_enter():
    sk = StreamingQuantiles()
    for v in (1.0, math.nan, -3.0, math.inf, 2.0, 0.0):
        sk.add(v)
    assert sk.count == 3 and sk.rejected == 3
    assert sk.quantile(0.0) == 0.0 and sk.quantile(1.0) == pytest.approx(2.0, rel=0.01)
    assert math.isnan(StreamingQuantiles().quantile(0.5))
    with pytest.raises(ValueError, match="q must be in"):
        sk.quantile(1.5)
    with pytest.raises(ValueError, match="rel_accuracy"):
        StreamingQuantiles(rel_accuracy=0.0)
