"""Battery health over a flight: internal resistance, sag-compensated voltage, state of charge, time left.

Pure: plain functions and a small class over numpy; the caller passes the logged series.

**Internal resistance** by recursive least squares, the method of PX4's battery library
(``src/lib/battery``): the pack is modelled as ``V = OCV - R I`` with regressor ``x = [1, -I]``
and state ``theta = [OCV, R]``; each sample with the battery discharging updates

    e = V - x' theta,   k = P x / (lambda + x' P x),   theta += k e,   P = (P - k x' P) / lambda

with forgetting factor ``lambda`` (0.95, PX4's) so the estimate follows the pack as it warms and
drains.  As in PX4 an update is accepted only when it shrinks the covariance (its Frobenius norm);
otherwise only the OCV is re-centred on the reading (``OCV = V + R I``): at a steady hover the
regressor carries no information about R and an unguarded RLS would drift along it.  The start is
PX4's: ``theta = [V, 0.005 n]``, ``P = diag(1.5 n, 0.1 n)`` for an ``n``-cell pack.  Unlike PX4 a
negative R is kept internally but never published (the published value is clipped at 0, as PX4's).

**Sag-compensated voltage**: ``V + R I`` (the resting voltage the pack would show unloaded).

**State of charge** from the compensated per-cell voltage, linear between ``v_empty`` and
``v_full`` per cell (PX4's ``BATn_V_EMPTY`` / ``BATn_V_CHARGED`` model), low-pass filtered
(``tau_s``).  With a capacity (from the log's parameters, or learned here once the voltage SoC has
fallen far enough: consumed charge / SoC drop), the SoC is coulomb counted from the first voltage
estimate and pulled slowly toward the voltage estimate, so it follows every mAh without jumping.

**Remaining flight time**: SoC x capacity / current, the current low-pass filtered over ``tau_s``
and the result predicted forward (the last value minus the time passed) and pulled toward the new
figure over ``tau_s``, so a gust does not make it jump.  It is given only while the pack carries a
flight load: the filtered current above ``flight_load_frac`` of the flight's median discharge current
(post-flight analysis: the median is the whole log's).  On the ground at idle current the figure
would be hours and would then take a minute to fall after take-off; instead the estimate starts
when the load does, from the current at that moment.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

#: PX4's RLS constants (per cell; scaled by the cell count)
LAMBDA = 0.95
R_DEFAULT_OHM_PER_CELL = 0.005
P_OCV_PER_CELL = 1.5
P_R_PER_CELL = 0.1


@dataclass(frozen=True)
class HealthParams:
    """Tuning of :func:`battery_health` (SI units)."""

    forgetting: float = LAMBDA
    min_current_a: float = 0.1          # update the RLS only while discharging more than this [A]
    v_empty_cell_v: float = 3.5         # per-cell voltage at 0 % (PX4 BATn_V_EMPTY default range 3.5-3.6)
    v_full_cell_v: float = 4.05         # per-cell voltage at 100 % (PX4 BATn_V_CHARGED default)
    tau_s: float = 10.0                 # low-pass time constant of SoC and current [s]
    learn_capacity_min_drop: float = 0.3  # learn the capacity only once the voltage SoC fell this much
    coulomb_pull_per_s: float = 0.002   # how fast the coulomb-counted SoC leans on the voltage SoC [1/s]
    covariance_gate: bool = True        # PX4's "only update if the estimate improves"
    flight_load_frac: float = 0.5       # remaining time only while the current is above this x the median


class InternalResistanceRLS:
    """Recursive least squares on (V, I) -> (open-circuit voltage [V], pack internal resistance [Ohm])."""

    def __init__(self, cells: int, voltage_v: float, params: HealthParams = HealthParams()) -> None:
        n = max(1, int(cells))
        self.cells = n
        self.params = params
        # theta = (OCV, R) and the 2 x 2 covariance P, as plain floats: a reading is a few dozen flops,
        # where numpy's per-call overhead on 2-vectors cost ~20 us
        self._th = (float(voltage_v), R_DEFAULT_OHM_PER_CELL * n)
        self._P = (P_OCV_PER_CELL * n, 0.0, 0.0, P_R_PER_CELL * n)
        self.norm = math.hypot(self._P[0], self._P[3])
        self.accepted = 0
        self.rejected = 0

    @property
    def theta(self) -> np.ndarray:
        return np.array(self._th)

    @property
    def P(self) -> np.ndarray:
        return np.array(self._P).reshape(2, 2)

    def update(self, voltage_v: float, current_a: float) -> tuple[float, float]:
        """One reading; returns (OCV [V], R [Ohm], unclipped)."""
        lam = self.params.forgetting
        th0, th1 = self._th
        p00, p01, p10, p11 = self._P
        i = current_a  # x = (1, -i)
        err = voltage_v - (th0 - i * th1)
        px0, px1 = p00 - i * p01, p10 - i * p11            # P x
        s = lam + px0 - i * px1                            # lam + x' P x
        k0, k1 = px0 / s, px1 / s
        xp0, xp1 = p00 - i * p10, p01 - i * p11            # x' P
        q00, q01 = (p00 - k0 * xp0) / lam, (p01 - k0 * xp1) / lam
        q10, q11 = (p10 - k1 * xp0) / lam, (p11 - k1 * xp1) / lam
        norm = math.sqrt(q00 * q00 + q01 * q01 + q10 * q10 + q11 * q11)
        if not self.params.covariance_gate or norm < self.norm:
            self._th = (th0 + k0 * err, th1 + k1 * err)
            self._P = (q00, q01, q10, q11)
            self.norm = norm
            self.accepted += 1
        else:
            self._th = (voltage_v + th1 * current_a, th1)
            self.rejected += 1
        return self._th


def _lowpass(prev: float, x: float, dt: float, tau: float) -> float:
    if not math.isfinite(prev):
        return x
    a = dt / (dt + tau) if tau > 0 else 1.0
    return prev + a * (x - prev)


def battery_health(t_s: Sequence[float], voltage_v: Sequence[float], current_a: Sequence[float], *, cells: int,
                   capacity_mah: float | None = None, params: HealthParams = HealthParams()) -> dict[str, Any]:
    """Battery health series over a flight (module doc).  Returns columns (lists, one per sample):

    ``t_s``, ``r_ohm`` (pack, clipped at 0), ``r_cell_ohm``, ``ocv_v``, ``v_comp_v``, ``soc_voltage``,
    ``soc``, ``remaining_s``; and scalars ``r_final_ohm``, ``r_cell_final_ohm``, ``capacity_mah`` (used),
    ``capacity_source``, ``rls_accepted``, ``rls_rejected``, ``max_soc_step``, ``notes``.
    """
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(voltage_v, dtype=float)
    i = np.asarray(current_a, dtype=float)
    n = t.size
    out_r = np.full(n, np.nan)
    out_ocv = np.full(n, np.nan)
    out_vc = np.full(n, np.nan)
    out_socv = np.full(n, np.nan)
    out_soc = np.full(n, np.nan)
    out_rem = np.full(n, np.nan)
    notes: list[str] = []
    cells = max(1, int(cells))
    p = params
    rls = None
    soc_v_f = math.nan
    soc_c = math.nan
    i_f = math.nan
    rem_prev = math.nan
    consumed_mah = 0.0
    soc_v_start = math.nan
    cap = capacity_mah if capacity_mah and capacity_mah > 0 else None
    cap_src = "the log's parameters" if cap else ""
    learned_cap = None
    span = p.v_full_cell_v - p.v_empty_cell_v
    last_t = math.nan
    dis = i[np.isfinite(i) & (i > p.min_current_a)]
    load_a = max(p.min_current_a, p.flight_load_frac * float(np.median(dis))) if dis.size else math.inf
    loaded = False
    for k in range(n):
        tk, vk, ik = t[k], v[k], i[k]
        if not (math.isfinite(tk) and math.isfinite(vk) and vk > 0):
            continue
        dt = tk - last_t if math.isfinite(last_t) else 0.0
        if dt < 0:
            continue
        last_t = tk
        i_ok = math.isfinite(ik)
        if rls is None:
            rls = InternalResistanceRLS(cells, vk + (R_DEFAULT_OHM_PER_CELL * cells * ik if i_ok else 0.0), p)
        r = max(rls._th[1], 0.0)
        if i_ok and ik > p.min_current_a:
            _, r_raw = rls.update(vk, ik)
            r = max(r_raw, 0.0)
        out_r[k] = r
        out_ocv[k] = rls._th[0]
        vc = vk + r * (ik if i_ok and ik > 0 else 0.0)
        out_vc[k] = vc
        soc_inst = min(1.0, max(0.0, (vc / cells - p.v_empty_cell_v) / span))
        soc_v_f = _lowpass(soc_v_f, soc_inst, dt, p.tau_s)
        out_socv[k] = soc_v_f
        if not math.isfinite(soc_v_start):
            soc_v_start = soc_v_f
        if i_ok and dt > 0 and dt <= 5.0:
            consumed_mah += ik * dt / 3.6
            i_f = _lowpass(i_f, ik, dt, p.tau_s)
        elif i_ok and not math.isfinite(i_f):
            i_f = ik
        if cap is None and learned_cap is None and soc_v_start - soc_v_f >= p.learn_capacity_min_drop \
                and consumed_mah > 0:
            learned_cap = consumed_mah / (soc_v_start - soc_v_f)
            notes.append(f"capacity learned at t = {tk:.1f} s: {consumed_mah:.0f} mAh used for a "
                         f"{100 * (soc_v_start - soc_v_f):.0f} % drop of the voltage SoC -> {learned_cap:.0f} mAh")
        c = cap or learned_cap
        if c:
            if not math.isfinite(soc_c):
                soc_c = soc_v_f if learned_cap is None else max(0.0, soc_v_start - consumed_mah / c)
            else:
                if i_ok and 0 < dt <= 5.0:
                    soc_c -= ik * dt / 3.6 / c
                soc_c += min(1.0, p.coulomb_pull_per_s * dt) * (soc_v_f - soc_c)
            soc_c = min(1.0, max(0.0, soc_c))
            out_soc[k] = soc_c
            now_loaded = math.isfinite(i_f) and i_f > load_a
            if now_loaded and not loaded:  # the flight load starts: from the current now, not the idle average
                i_f = ik if i_ok and ik > load_a else i_f
                rem_prev = math.nan
            loaded = now_loaded
            if loaded:
                target = soc_c * c / 1000.0 * 3600.0 / i_f
                # the last value minus the time passed, pulled toward the new target: no jumps
                rem = _lowpass(rem_prev - dt, target, dt, p.tau_s) if math.isfinite(rem_prev) else target
                out_rem[k] = rem
                rem_prev = rem
        else:
            out_soc[k] = soc_v_f
    if cap is None and learned_cap is None:
        notes.append("no capacity in the log and the voltage SoC did not fall far enough to learn one: "
                     "the SoC is the voltage estimate and no remaining time is given")
    steps = np.abs(np.diff(out_soc[np.isfinite(out_soc)]))
    # how far the remaining time moves beyond the time passed, between consecutive estimates
    kr = np.flatnonzero(np.isfinite(out_rem))
    cont = np.diff(kr) == 1
    rem_jump = np.abs(np.diff(out_rem[kr]) + np.diff(t[kr]))[cont] if kr.size > 1 else np.array([])
    fin_r = out_r[np.isfinite(out_r)]
    return {
        "t_s": t.tolist(), "r_ohm": out_r.tolist(), "r_cell_ohm": (out_r / cells).tolist(),
        "ocv_v": out_ocv.tolist(), "v_comp_v": out_vc.tolist(), "soc_voltage": out_socv.tolist(),
        "soc": out_soc.tolist(), "remaining_s": out_rem.tolist(),
        "r_final_ohm": float(fin_r[-1]) if fin_r.size else None,
        "r_cell_final_ohm": float(fin_r[-1] / cells) if fin_r.size else None,
        "capacity_mah": cap or learned_cap, "capacity_source": cap_src or ("learned" if learned_cap else ""),
        "rls_accepted": rls.accepted if rls else 0, "rls_rejected": rls.rejected if rls else 0,
        "max_soc_step": float(steps.max()) if steps.size else None,
        "max_remaining_jump_s": float(rem_jump.max()) if rem_jump.size else None,
        "flight_load_a": load_a if math.isfinite(load_a) else None,
        "cells": cells, "notes": notes,
    }
