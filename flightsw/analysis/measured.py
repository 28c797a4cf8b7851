"""What a flight log measured, before any model: energy, charge, power, flight time, cell voltage.

All integrals are trapezoidal over the log's own sample times and skip any interval longer than
``gap_s`` (a logging gap is not a constant load) or with a non-finite end.  Battery current is
positive when discharging (MAVLink / PX4 / ArduPilot convention), so energy out of a battery is
positive and a charging instance (a PV / MPPT channel logged as a battery) integrates negative.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np


@dataclass(frozen=True)
class BatteryMeasured:
    """One battery instance's measured figures (None where the log lacks the channel)."""

    instance: int
    cells: int | None
    energy_wh: float | None          # integral of V I dt [Wh], discharging positive
    charge_mah: float | None         # integral of I dt [mAh]
    reported_mah: float | None       # the autopilot's own count over the log (CurrTot / discharged_mah) [mAh]
    reported_wh: float | None        # the autopilot's own energy count (BAT.EnrgTot) [Wh]
    mean_power_w: float | None
    peak_power_w: float | None
    peak_current_a: float | None
    min_voltage_v: float | None
    max_voltage_v: float | None
    min_cell_v: float | None         # per-cell minimum [V]: the log's cell voltages, else pack / cells
    min_cell_v_source: str
    duration_s: float
    samples: int
    charging: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _arr(x: Sequence[float]) -> np.ndarray:
    return np.asarray([math.nan if v is None else v for v in x], dtype=float)


def trapezoid(t: Sequence[float], y: Sequence[float], gap_s: float = 5.0) -> tuple[float | None, int]:
    """(integral of y dt over intervals <= gap_s with both ends finite, intervals skipped as gaps)."""
    ta, ya = _arr(t), _arr(y)
    if ta.size < 2:
        return None, 0
    dt = np.diff(ta)
    ok = (dt > 0) & np.isfinite(ya[:-1]) & np.isfinite(ya[1:])
    gaps = int(np.count_nonzero(dt > gap_s))
    ok &= dt <= gap_s
    if not ok.any():
        return None, gaps
    return float(np.sum(0.5 * (ya[:-1] + ya[1:])[ok] * dt[ok])), gaps


def battery_measured(instance: int, t: Sequence[float], v: Sequence[float], i: Sequence[float], *,
                     cells: int | None = None, reported_mah: tuple[float, float] | None = None,
                     reported_wh: tuple[float, float] | None = None, min_cell_v_reported: float | None = None,
                     charging: bool = False, gap_s: float = 5.0) -> BatteryMeasured:
    """The measured figures of one battery series (see module doc)."""
    ta, va, ia = _arr(t), _arr(v), _arr(i)
    p = va * ia
    e, _ = trapezoid(ta, p, gap_s)
    q, _ = trapezoid(ta, ia, gap_s)
    dur = float(ta[-1] - ta[0]) if ta.size >= 2 else 0.0
    fin_v = va[np.isfinite(va) & (va > 0)]
    fin_p = p[np.isfinite(p)]
    fin_i = ia[np.isfinite(ia)]
    vmin = float(fin_v.min()) if fin_v.size else None
    if min_cell_v_reported is not None:
        cell, src = float(min_cell_v_reported), "the log's cell voltages"
    elif vmin is not None and cells:
        cell, src = vmin / cells, f"lowest pack voltage / {cells} cells (average cell)"
    else:
        cell, src = None, "no cell count"
    return BatteryMeasured(
        instance=instance, cells=cells,
        energy_wh=None if e is None else e / 3600.0,
        charge_mah=None if q is None else q / 3.6,
        reported_mah=None if reported_mah is None else reported_mah[1] - reported_mah[0],
        reported_wh=None if reported_wh is None else reported_wh[1] - reported_wh[0],
        mean_power_w=(e / dur) if (e is not None and dur > 0) else None,
        peak_power_w=float(fin_p.max()) if fin_p.size else None,
        peak_current_a=float(fin_i.max()) if fin_i.size else None,
        min_voltage_v=vmin, max_voltage_v=float(fin_v.max()) if fin_v.size else None,
        min_cell_v=cell, min_cell_v_source=src, duration_s=dur, samples=int(ta.size), charging=charging)


def armed_intervals(events: Sequence[dict], t_end_s: float | None) -> list[tuple[float, float]]:
    """[(armed at, disarmed at)] from a timeline's arm / disarm events (an open one ends at ``t_end_s``)."""
    out: list[tuple[float, float]] = []
    start = None
    for e in sorted(events, key=lambda e: e["t_s"]):
        if e["kind"] == "arm" and start is None:
            start = e["t_s"]
        elif e["kind"] == "disarm" and start is not None:
            out.append((start, e["t_s"]))
            start = None
    if start is not None and t_end_s is not None and t_end_s > start:
        out.append((start, t_end_s))
    return out


def flight_time(events: Sequence[dict], t_s: Sequence[float], current_a: Sequence[float] | None = None,
                gap_s: float = 5.0) -> tuple[float | None, str]:
    """(flight time [s], how it was measured): armed time from the log's events, else the time the
    battery current was above 20 % of its peak (a vehicle on the ground draws little), else None."""
    ta = _arr(t_s)
    end = float(ta[-1]) if ta.size else None
    iv = armed_intervals(events, end)
    if iv:
        return float(sum(b - a for a, b in iv)), "armed time (arm / disarm events)"
    if current_a is not None and ta.size >= 2:
        ia = _arr(current_a)
        fin = ia[np.isfinite(ia)]
        if fin.size and fin.max() > 0:
            on = ia > 0.2 * fin.max()
            dt = np.diff(ta)
            ok = on[:-1] & (dt > 0) & (dt <= gap_s)
            return float(np.sum(dt[ok])), "time with battery current above 20 % of its peak (no arming events)"
    return None, "no arming events and no battery current"


def bus_power(series: Sequence[tuple[Sequence[float], Sequence[float], Sequence[float]]],
              hold_s: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(t, total V I of all given batteries) on the first series' times; each other series' last reading
    within ``hold_s`` is added (batteries log at their own times)."""
    if not series:
        return np.zeros(0), np.zeros(0)
    t0 = _arr(series[0][0])
    total = _arr(series[0][1]) * _arr(series[0][2])
    for t, v, i in series[1:]:
        ta, pa = _arr(t), _arr(v) * _arr(i)
        if ta.size == 0:
            continue
        k = np.searchsorted(ta, t0, side="right") - 1
        ok = (k >= 0)
        kk = np.clip(k, 0, ta.size - 1)
        fresh = ok & ((t0 - ta[kk]) <= hold_s) & np.isfinite(pa[kk])
        total = total + np.where(fresh, pa[kk], 0.0)
    return t0, total
