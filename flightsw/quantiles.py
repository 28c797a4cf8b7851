"""Streaming quantiles in bounded memory, for a service that runs for months.

A sorted list of every latency grows without bound (10 Hz x 90 days = 7.8 million
values).  This sketch keeps counts in logarithmic buckets instead, so any quantile
it returns is within a relative error ``rel_accuracy`` of an observed value of that
rank (the DDSketch construction: bucket i holds values in (gamma^(i-1), gamma^i],
gamma = (1 + a) / (1 - a), and the bucket's representative 2 gamma^i / (gamma + 1)
is within a of every value in it).  Memory is one integer per occupied bucket:
values spanning 1 us to 1 hour at 1 % need about 1,100 buckets, whatever the count.

Pure: no clocks, no I/O.  Non-finite and negative inputs are counted apart
(they are evidence, not latencies) and never enter the quantiles.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class StreamingQuantiles:
    """Quantiles of a stream of non-negative values with relative accuracy ``rel_accuracy``.

    ``min_value``: values below it (including 0) share one bucket and report as 0.
    """

    rel_accuracy: float = 0.01
    min_value: float = 1e-6
    count: int = 0
    rejected: int = 0              # NaN, inf or negative values offered (not in the quantiles)
    low_count: int = 0             # values below min_value
    total: float = 0.0
    max_value: float = 0.0
    _buckets: dict[int, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not (0.0 < self.rel_accuracy < 1.0):
            raise ValueError(f"StreamingQuantiles.rel_accuracy: must be in (0, 1), not {self.rel_accuracy!r}")
        if not (self.min_value > 0.0 and math.isfinite(self.min_value)):
            raise ValueError(f"StreamingQuantiles.min_value: must be a positive number, not {self.min_value!r}")
        self._gamma = (1.0 + self.rel_accuracy) / (1.0 - self.rel_accuracy)
        self._log_gamma = math.log(self._gamma)

    def add(self, value: float) -> None:
        v = float(value)
        if not math.isfinite(v) or v < 0.0:
            self.rejected += 1
            return
        self.count += 1
        self.total += v
        if v > self.max_value:
            self.max_value = v
        if v < self.min_value:
            self.low_count += 1
            return
        i = math.ceil(math.log(v) / self._log_gamma)
        self._buckets[i] = self._buckets.get(i, 0) + 1

    def __len__(self) -> int:
        return self.count

    @property
    def buckets(self) -> int:
        """Occupied buckets (the memory in use, one int each)."""
        return len(self._buckets) + (1 if self.low_count else 0)

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def quantile(self, q: float) -> float:
        """The value of rank ``ceil(q * count)`` (q in [0, 1]) within ``rel_accuracy``; NaN when empty."""
        if not (0.0 <= q <= 1.0):
            raise ValueError(f"quantile: q must be in [0, 1], not {q!r}")
        if self.count == 0:
            return math.nan
        rank = max(1, math.ceil(q * self.count))
        seen = self.low_count
        if rank <= seen:
            return 0.0
        for i in sorted(self._buckets):
            seen += self._buckets[i]
            if seen >= rank:
                # never report above the largest value seen (the top bucket's representative can be)
                return min(2.0 * self._gamma ** i / (self._gamma + 1.0), self.max_value)
        return self.max_value
