"""Photovoltaic single-diode model, paper Section IV, Eq. (18)-(20).

Per cell (Figure 5):

    I_PV = I_SC - I_d - I_SH                                 (18)
    I_d  = I_0 (exp((v + I_PV R_s) / (n_i k_B T_c / q_e)) - 1)  (19)
    I_SH = (v + I_PV R_s) / R_SH                             (20)

where the paper's I_SC is the light-generated (photo) current, called
``iph_a`` here (it equals the terminal short-circuit current only when
R_s = 0).  The implicit equation is solved explicitly with the Lambert W
function (scipy.special.lambertw), evaluated in log space so it cannot
overflow for any voltage (0 to far beyond V_oc):

    I = (I_ph + I_0 - v G) / (1 + R_s G) - (a / R_s) W(theta),
    ln theta = ln(R_s I_0 / (a (1 + R_s G))) + (R_s (I_ph + I_0) + v) / (a (1 + R_s G)),

with a = n_i k_B T_c / q_e and G = 1 / R_SH (G = 0 allowed: R_SH = inf).

Array scaling: ``cells_series`` N_s cells in series, ``strings_parallel``
N_p strings: V = N_s v_cell, I = N_p I_cell (identical cells, no mismatch).

Junction temperature T_c and irradiance G_irr:
I_ph = I_ph,ref (G_irr/G_ref)(1 + alpha_Isc (T_c - T_ref)),
I_0 = I_0,ref (T_c/T_ref)^3 exp(q_e E_g / (n_i k_B) (1/T_ref - 1/T_c)),
R_s, R_SH constant.  For the Fig. 6 cell this gives dV_oc/dT of about
-1.8 mV/K per cell, the usual datasheet value of such back-contact Si cells.

Vehicle arrays: the vehicle's ``pv.efficiency`` is the paper's OVERALL eta
(irradiance to bus, Section IV), usually below the cell efficiency (incidence
on a curved hull, temperature, wiring, MPPT).  :func:`array_model` fits the
datasheet cell, wires it N_s x N_p, and then applies a current derate k so
that the array's maximum power at 1000 W/m^2 and 25 C equals
eta * 1000 W/m^2 * A_PV (= Vehicle.solar_power_w at the nominal irradiance).
The derate scales the current axis only: I_ph, I_0 -> k I_ph, k I_0 and
R_s, R_SH -> R_s/k, R_SH/k, which gives exactly I_k(V) = k I(V), so V_oc and
V_mp are unchanged (it acts like an effective irradiance or area factor).
See :func:`pv_derate_factor`.  The MPPT efficiency is thereby part of eta:
do not apply ``pv.mppt_efficiency`` again on top of array_model's power.

Pure functions; floats or numpy arrays; SI units (A, V, W, ohm, K, W/m^2).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.optimize import brentq, minimize_scalar
from scipy.special import lambertw

from flightsw.physics.rigid_body import rotation_inertial_to_body

__all__ = [
    "Q_E_C",
    "K_B_J_K",
    "SingleDiode",
    "fit_single_diode",
    "array_model",
    "pv_derate_factor",
    "pv_current_a",
    "pv_power_w",
    "iv_curve",
    "max_power_point",
    "open_circuit_voltage_v",
    "short_circuit_current_a",
    "cell_temperature_c",
    "incidence_factor",
    "diode_residual_a",
    "FIG6_CELL",
]

#: Electron charge q_e [C] and Boltzmann's constant k_B [J/K] (CODATA; the
#: paper rounds them to 1.602e-19 and 1.381e-23).
Q_E_C = 1.602176634e-19
K_B_J_K = 1.380649e-23
_ZERO_C_K = 273.15

#: The paper's Figure 6 cell: 125 mm x 125 mm monocrystalline, maximum power
#: point 0.58 V / 5.93 A (3.42 W as printed; 0.58 x 5.93 = 3.44 W).  I_sc and
#: V_oc are not in the paper: 6.28 A and 0.682 V are assumed from datasheets of
#: this 125 mm back-contact cell class (its 22.5 % refers to the 153 cm^2
#: pseudo-square wafer area: 3.44 W / (1000 W/m^2 x 0.01533 m^2) = 22.4 %).
FIG6_CELL = {"isc_a": 6.28, "voc_v": 0.682, "vmp_v": 0.58, "imp_a": 5.93,
             "area_m2": 0.125 * 0.125, "wafer_area_m2": 0.01533, "ideality": 1.2}


@dataclass(frozen=True)
class SingleDiode:
    """Single-diode parameters of ONE cell at the reference condition, plus wiring.

    iph_a: photo current I_ph at (irradiance_ref_w_m2, temp_ref_k) [A]
    (the paper's I_SC of Eq. 18); i0_a: dark saturation current I_0 [A];
    rs_ohm: series R_s [ohm] (>= 0); rsh_ohm: shunt R_SH [ohm] (> 0, inf allowed);
    ideality: n_i [-]; cells_series, strings_parallel: array wiring;
    temp_coeff_isc_per_k: relative I_ph temperature coefficient [1/K];
    eg_ev: band gap E_g [eV] (1.12 for Si).
    """

    iph_a: float
    i0_a: float
    rs_ohm: float
    rsh_ohm: float
    ideality: float
    cells_series: int = 1
    strings_parallel: int = 1
    temp_ref_k: float = 298.15
    irradiance_ref_w_m2: float = 1000.0
    temp_coeff_isc_per_k: float = 0.0005
    eg_ev: float = 1.12

    def __post_init__(self) -> None:
        checks = (
            ("iph_a", self.iph_a >= 0 and math.isfinite(self.iph_a)),
            ("i0_a", self.i0_a > 0 and math.isfinite(self.i0_a)),
            ("rs_ohm", self.rs_ohm >= 0 and math.isfinite(self.rs_ohm)),
            ("rsh_ohm", self.rsh_ohm > 0),
            ("ideality", 0 < self.ideality < 10),
            ("cells_series", int(self.cells_series) == self.cells_series and self.cells_series >= 1),
            ("strings_parallel", int(self.strings_parallel) == self.strings_parallel and self.strings_parallel >= 1),
            ("temp_ref_k", self.temp_ref_k > 0),
            ("irradiance_ref_w_m2", self.irradiance_ref_w_m2 > 0),
            ("eg_ev", self.eg_ev > 0),
        )
        for name, ok in checks:
            if not ok:
                raise ValueError(f"SingleDiode.{name}: invalid value {getattr(self, name)!r}")


# --- condition-dependent cell parameters -----------------------------------

def _cell_at(model: SingleDiode, irradiance_w_m2: Any, cell_temp_c: Any):
    """(iph, i0, a, rs, g) of one cell at irradiance [W/m^2] and junction temperature [C]."""
    t_k = np.asarray(cell_temp_c, dtype=float) + _ZERO_C_K
    if np.any(~np.isfinite(t_k)) or np.any(t_k <= 0):
        raise ValueError(f"cell_temp_c must be finite and above -273.15 C, got {cell_temp_c!r}")
    g_irr = np.asarray(irradiance_w_m2, dtype=float)
    if np.any(~np.isfinite(g_irr)):
        raise ValueError(f"irradiance_w_m2 must be finite, got {irradiance_w_m2!r}")
    g_irr = np.maximum(g_irr, 0.0)  # night / shadow: no photo current
    a = model.ideality * K_B_J_K * t_k / Q_E_C
    iph = model.iph_a * (g_irr / model.irradiance_ref_w_m2) * (1.0 + model.temp_coeff_isc_per_k * (t_k - model.temp_ref_k))
    iph = np.maximum(iph, 0.0)
    i0 = model.i0_a * (t_k / model.temp_ref_k) ** 3 * np.exp(
        Q_E_C * model.eg_ev / (model.ideality * K_B_J_K) * (1.0 / model.temp_ref_k - 1.0 / t_k)
    )
    g_sh = 0.0 if math.isinf(model.rsh_ohm) else 1.0 / model.rsh_ohm
    return iph, i0, a, model.rs_ohm, g_sh


def _lambertw_exp(x: np.ndarray) -> np.ndarray:
    """W(exp(x)) for real x without overflow (principal branch)."""
    x = np.asarray(x, dtype=float)
    out = np.empty_like(x)
    small = x < 600.0
    if np.any(small):
        out[small] = lambertw(np.exp(x[small])).real
    big = ~small
    if np.any(big):
        xb = x[big]
        w = xb - np.log(xb)  # asymptotic start; Newton on w + ln w = x converges in a few steps
        for _ in range(8):
            w = w - (w + np.log(w) - xb) * w / (w + 1.0)
        out[big] = w
    return out


def _cell_current(v_cell: Any, iph: Any, i0: Any, a: Any, rs: float, g_sh: float) -> np.ndarray:
    """Explicit Lambert-W solution of Eq. (18)-(20) for one cell [A]."""
    v = np.asarray(v_cell, dtype=float)
    if rs == 0.0:
        # Explicit; the exponent is capped so far beyond V_oc the (huge, negative)
        # current stays finite instead of overflowing to -inf.
        return iph - i0 * np.expm1(np.minimum(v / a, 700.0)) - v * g_sh
    d = 1.0 + rs * g_sh
    ln_theta = np.log(rs * i0 / (a * d)) + (rs * (iph + i0) + v) / (a * d)
    ln_theta, iph_b, i0_b, a_b, v_b = np.broadcast_arrays(ln_theta, iph, i0, a, v)
    w = _lambertw_exp(ln_theta.ravel()).reshape(ln_theta.shape)
    return (iph_b + i0_b - v_b * g_sh) / d - (a_b / rs) * w


def _cell_voc(iph: Any, i0: Any, a: Any, g_sh: float) -> np.ndarray:
    """Cell open-circuit voltage [V]: root of I_ph - I_0 expm1(V/a) - V G = 0.

    The left side is concave and decreasing, so Newton started from the G = 0
    value a ln(1 + I_ph/I_0) (where it is <= 0) decreases monotonically to the
    root without overshooting.
    """
    iph, i0, a = np.broadcast_arrays(np.asarray(iph, float), np.asarray(i0, float), np.asarray(a, float))
    v = a * np.log1p(iph / i0)
    if g_sh == 0.0:
        return v
    for _ in range(60):
        ex = np.exp(np.minimum(v / a, 700.0))
        f = iph - i0 * (ex - 1.0) - v * g_sh
        fp = -i0 / a * ex - g_sh
        step = f / fp
        v = np.maximum(v - step, 0.0)
        if np.all(np.abs(step) <= 1e-13 * np.maximum(1.0, np.abs(v))):
            break
    return v


def _out(x: Any) -> Any:
    a = np.asarray(x, dtype=float)
    return float(a) if a.ndim == 0 else a


def open_circuit_voltage_v(model: SingleDiode, *, irradiance_w_m2: Any = 1000.0, cell_temp_c: Any = 25.0) -> Any:
    """Array open-circuit voltage V_oc = N_s v_oc,cell [V] (Eq. 18-20 with I_PV = 0)."""
    iph, i0, a, _, g_sh = _cell_at(model, irradiance_w_m2, cell_temp_c)
    return _out(model.cells_series * _cell_voc(iph, i0, a, g_sh))


def short_circuit_current_a(model: SingleDiode, *, irradiance_w_m2: Any = 1000.0, cell_temp_c: Any = 25.0) -> Any:
    """Array short-circuit current I_sc = N_p I_cell(0) [A] (Eq. 18-20 at v = 0)."""
    iph, i0, a, rs, g_sh = _cell_at(model, irradiance_w_m2, cell_temp_c)
    return _out(model.strings_parallel * np.maximum(_cell_current(0.0, iph, i0, a, rs, g_sh), 0.0))


def pv_current_a(model: SingleDiode, voltage_v: Any, *, irradiance_w_m2: Any = 1000.0, cell_temp_c: Any = 25.0) -> Any:
    """Array current at terminal voltage V [A], Eq. (18)-(20), same shape as voltage_v.

    Never NaN; monotone decreasing in V; within [0, I_sc] for V in [0, V_oc]
    (clipped there to absorb rounding); negative beyond V_oc (reverse current,
    the physical diode; a blocking diode is the caller's choice).
    """
    v = np.asarray(voltage_v, dtype=float)
    if np.any(~np.isfinite(v)):
        raise ValueError("voltage_v must be finite")
    iph, i0, a, rs, g_sh = _cell_at(model, irradiance_w_m2, cell_temp_c)
    ns, np_ = model.cells_series, model.strings_parallel
    i = np_ * _cell_current(v / ns, iph, i0, a, rs, g_sh)
    voc = ns * _cell_voc(iph, i0, a, g_sh)
    isc = np_ * np.maximum(_cell_current(0.0, iph, i0, a, rs, g_sh), 0.0)
    inside = (v >= 0.0) & (v <= voc * (1.0 + 1e-9))  # rounding at V_oc must not leak below 0
    i = np.where(inside, np.clip(i, 0.0, isc), i)
    return _out(i)


def pv_power_w(model: SingleDiode, voltage_v: Any, *, irradiance_w_m2: Any = 1000.0, cell_temp_c: Any = 25.0) -> Any:
    """Array power P = V I_PV(V) [W]."""
    v = np.asarray(voltage_v, dtype=float)
    return _out(v * np.asarray(pv_current_a(model, v, irradiance_w_m2=irradiance_w_m2, cell_temp_c=cell_temp_c)))


def iv_curve(model: SingleDiode, *, irradiance_w_m2: float = 1000.0, cell_temp_c: float = 25.0, n: int = 200):
    """I-V and P-V curves from 0 to V_oc: (voltage_v, current_a, power_w), n points each."""
    if int(n) < 2:
        raise ValueError(f"n must be >= 2, got {n!r}")
    voc = float(open_circuit_voltage_v(model, irradiance_w_m2=irradiance_w_m2, cell_temp_c=cell_temp_c))
    v = np.linspace(0.0, voc, int(n))
    i = np.asarray(pv_current_a(model, v, irradiance_w_m2=irradiance_w_m2, cell_temp_c=cell_temp_c), dtype=float)
    return v, i, v * i


def max_power_point(model: SingleDiode, *, irradiance_w_m2: float = 1000.0, cell_temp_c: float = 25.0):
    """Maximum power point (vmp_v, imp_a, pmp_w) of the array (P = V I unimodal on [0, V_oc])."""
    voc = float(open_circuit_voltage_v(model, irradiance_w_m2=irradiance_w_m2, cell_temp_c=cell_temp_c))
    if voc <= 0.0:
        return 0.0, 0.0, 0.0

    def neg_p(v: float) -> float:
        return -v * float(pv_current_a(model, v, irradiance_w_m2=irradiance_w_m2, cell_temp_c=cell_temp_c))

    res = minimize_scalar(neg_p, bounds=(0.0, voc), method="bounded", options={"xatol": 1e-9 * voc})
    vmp = float(res.x)
    imp = float(pv_current_a(model, vmp, irradiance_w_m2=irradiance_w_m2, cell_temp_c=cell_temp_c))
    return vmp, imp, vmp * imp


def diode_residual_a(model: SingleDiode, voltage_v: Any, current_a: Any, *, irradiance_w_m2: Any = 1000.0,
                     cell_temp_c: Any = 25.0) -> Any:
    """Residual of Eq. (18)-(20) per string [A]: I_ph - I_d - I_SH - I (0 on the curve)."""
    iph, i0, a, rs, g_sh = _cell_at(model, irradiance_w_m2, cell_temp_c)
    v = np.asarray(voltage_v, dtype=float) / model.cells_series
    i = np.asarray(current_a, dtype=float) / model.strings_parallel
    vd = v + i * rs
    return _out(iph - i0 * np.expm1(vd / a) - vd * g_sh - i)


# --- parameter extraction ---------------------------------------------------

def _fit_given_a(isc: float, voc: float, vmp: float, imp: float, a: float):
    """(rs, g_sh, i0, iph) matching I(0)=Isc, I(Voc)=0, I(Vmp)=Imp, dP/dV(Vmp)=0, or None.

    With I_ph and I_0 eliminated, the MPP condition is linear in G = 1/R_sh,
    leaving one equation in R_s: dI/dV = -g/(1 + g R_s) = -Imp/Vmp at the MPP,
    g = I_0/a exp((Vmp + Imp R_s)/a) + G.  Exponentials are scaled by
    exp(-Voc/a) so they cannot overflow.
    """
    def parts(rs):
        vm = vmp + imp * rs
        den = -np.expm1((isc * rs - voc) / a)
        em = np.exp((vm - voc) / a)
        d = (1.0 - em) / den
        g_sh = (imp - isc * d) / ((voc - vm) - (voc - isc * rs) * d)
        i0em = (isc - (voc - isc * rs) * g_sh) * em / den  # I_0 exp(Vm'/a)
        g = i0em / a + g_sh
        return g / (1.0 + g * rs) - imp / vmp, g_sh

    rs_max = (voc - vmp) / imp
    grid = rs_max * np.linspace(0.0, 0.999, 4001)
    with np.errstate(all="ignore"):
        r, g_grid = parts(grid)
    for k in np.nonzero(np.diff(np.sign(r)) != 0)[0]:
        if not (np.isfinite(r[k]) and np.isfinite(r[k + 1])):
            continue
        rs = brentq(lambda x: float(parts(x)[0]), grid[k], grid[k + 1], xtol=1e-15, rtol=1e-13)
        _, g_sh = parts(rs)
        g_sh = float(g_sh)
        if g_sh < -1e-9:
            continue
        g_sh = max(g_sh, 0.0)
        den = -math.expm1((isc * rs - voc) / a)
        i0 = (isc - (voc - isc * rs) * g_sh) * math.exp(-voc / a) / den
        if not i0 > 0:
            continue
        # I_ph = I_0 expm1(Voc/a) + Voc G, written without exp(Voc/a).
        iph = (isc - (voc - isc * rs) * g_sh) * (-math.expm1(-voc / a)) / den + voc * g_sh
        return float(rs), g_sh, float(i0), float(iph)
    return None


@lru_cache(maxsize=256)
def _fit_cached(isc, voc, vmp, imp, ideality, temp_c):
    t_k = temp_c + _ZERO_C_K
    vt = K_B_J_K * t_k / Q_E_C
    if ideality is not None:
        sol = _fit_given_a(isc, voc, vmp, imp, ideality * vt)
        if sol is None:
            raise ValueError(
                f"datasheet point (Isc {isc} A, Voc {voc} V, Vmp {vmp} V, Imp {imp} A) has no physical "
                f"single-diode fit with ideality {ideality} (needs R_s >= 0, R_sh > 0): "
                "try a smaller ideality or ideality=None"
            )
        return (*sol, float(ideality))

    # ideality=None: the 4-parameter model (R_sh = inf); n_i is the fifth unknown.
    def resid_n(n):
        sol = _fit_rsh_inf(isc, voc, vmp, imp, n * vt)
        return np.nan if sol is None else sol[1]

    ns = np.geomspace(0.3, 10.0, 80)
    rs_ = np.array([resid_n(n) for n in ns])
    for k in range(len(ns) - 1):
        if np.isfinite(rs_[k]) and np.isfinite(rs_[k + 1]) and rs_[k] > 0 >= rs_[k + 1]:
            n_fit = brentq(resid_n, ns[k], ns[k + 1], xtol=1e-12, rtol=1e-12)
            rs, _ = _fit_rsh_inf(isc, voc, vmp, imp, n_fit * vt)
            a = n_fit * vt
            den = -math.expm1((isc * rs - voc) / a)
            i0 = isc * math.exp(-voc / a) / den
            iph = isc * (-math.expm1(-voc / a)) / den
            return float(rs), 0.0, float(i0), float(iph), float(n_fit)
    raise ValueError(
        f"datasheet point (Isc {isc} A, Voc {voc} V, Vmp {vmp} V, Imp {imp} A) has no single-diode fit "
        "with R_sh = inf and ideality in [0.3, 10]: give the ideality, or cells_series for a module"
    )


def _fit_rsh_inf(isc: float, voc: float, vmp: float, imp: float, a: float):
    """R_sh = inf fit for thermal voltage a: (rs, dP/dV-residual) or None.

    I(Vmp) = Imp fixes R_s (bracketed on [0, (Voc - Vmp)/Imp)); the residual is
    g/(1 + g R_s) - Imp/Vmp, zero when the MPP condition also holds.
    """
    def h(rs):
        vm = vmp + imp * rs
        return isc * (-math.expm1((vm - voc) / a)) / (-math.expm1((isc * rs - voc) / a)) - imp

    rs_max = (voc - vmp) / imp
    if not h(0.0) > 0:
        return None
    rs = brentq(h, 0.0, rs_max * (1 - 1e-12), xtol=1e-16, rtol=1e-14)
    vm = vmp + imp * rs
    g = isc * math.exp((vm - voc) / a) / (-math.expm1((isc * rs - voc) / a)) / a
    return rs, g / (1.0 + g * rs) - imp / vmp


def fit_single_diode(isc_a: float, voc_v: float, vmp_v: float, imp_a: float, *, ideality: float | None = None,
                     temp_c: float = 25.0, cells_series: int = 1) -> SingleDiode:
    """Extract Eq. (18)-(20) parameters of one cell from datasheet points [A, V].

    Conditions: I(0) = Isc, I(Voc) = 0, I(Vmp) = Imp and dP/dV = 0 at Vmp.
    With ``ideality`` given these fix I_ph, I_0, R_s, R_sh; with
    ``ideality=None`` R_sh is taken as infinite and n_i is fitted (the
    4-parameter model).  ``cells_series`` > 1 treats the points as those of a
    module of that many series cells (the returned model keeps the wiring).
    temp_c: cell temperature of the datasheet point [C] (STC: 25).
    Raises ValueError naming the problem when no physical fit exists.
    """
    vals = {"isc_a": isc_a, "voc_v": voc_v, "vmp_v": vmp_v, "imp_a": imp_a}
    for k, v in vals.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{k} must be a finite number > 0, got {v!r}")
    if not vmp_v < voc_v:
        raise ValueError(f"vmp_v ({vmp_v}) must be below voc_v ({voc_v})")
    if not imp_a < isc_a:
        raise ValueError(f"imp_a ({imp_a}) must be below isc_a ({isc_a})")
    if ideality is not None and not (0 < ideality < 10):
        raise ValueError(f"ideality must be in (0, 10), got {ideality!r}")
    ns = int(cells_series)
    if ns < 1:
        raise ValueError(f"cells_series must be >= 1, got {cells_series!r}")
    rs, g_sh, i0, iph, n = _fit_cached(float(isc_a), float(voc_v) / ns, float(vmp_v) / ns, float(imp_a),
                                       None if ideality is None else float(ideality), float(temp_c))
    return SingleDiode(iph_a=iph, i0_a=i0, rs_ohm=rs, rsh_ohm=math.inf if g_sh <= 0 else 1.0 / g_sh,
                       ideality=n, cells_series=ns, temp_ref_k=float(temp_c) + _ZERO_C_K)


def _scale_current(model: SingleDiode, k: float) -> SingleDiode:
    """Model with I(V) multiplied by k exactly (I_ph, I_0 x k; R_s, R_sh / k)."""
    return dataclasses.replace(model, iph_a=model.iph_a * k, i0_a=model.i0_a * k,
                               rs_ohm=model.rs_ohm / k, rsh_ohm=model.rsh_ohm / k)


def _array_nominal(pv: Any) -> SingleDiode:
    cell = fit_single_diode(pv.cell_isc_a, pv.cell_voc_v, pv.cell_vmp_v, pv.cell_imp_a, ideality=pv.ideality)
    return dataclasses.replace(cell, cells_series=int(pv.cells_series), strings_parallel=int(pv.strings_parallel),
                               temp_coeff_isc_per_k=float(pv.temp_coeff_isc_per_k))


def pv_derate_factor(vehicle: Any) -> float:
    """Current derate k = eta 1000 W/m^2 A_PV / P_mp,array(STC) [-] (see module docstring).

    P_mp,array(STC) is the fitted datasheet cell's maximum power times
    N_s N_p.  k < 1 when the overall eta is below the cells' own efficiency.
    """
    pv = vehicle.pv
    _, _, pmp = max_power_point(_array_nominal(pv), irradiance_w_m2=1000.0, cell_temp_c=25.0)
    return float(pv.efficiency * 1000.0 * pv.area_m2 / pmp)


def array_model(vehicle: Any, *, derate: bool = True) -> SingleDiode:
    """The vehicle's PV array: datasheet cell fit, N_s x N_p wiring and the eta derate.

    With ``derate`` (default) the maximum power at 1000 W/m^2, 25 C equals
    eta x 1000 W/m^2 x A_PV; ``derate=False`` gives the bare datasheet array.
    """
    model = _array_nominal(vehicle.pv)
    if derate:
        model = _scale_current(model, pv_derate_factor(vehicle))
    return model


# --- environment ------------------------------------------------------------

def cell_temperature_c(ambient_c: Any, irradiance_w_m2: Any, wind_speed_m_s: Any = 1.0) -> Any:
    """Junction temperature T_c [C] from ambient, irradiance and wind (not in the paper).

    Faiman's steady-state model T_c = T_a + G / (U_0 + U_1 w) with
    U_0 = 25 W/(m^2 K) and U_1 = 6.84 W s/(m^3 K) (typical for thin modules;
    on a moving airship w is the airspeed over the hull).
    """
    g = np.maximum(np.asarray(irradiance_w_m2, dtype=float), 0.0)
    w = np.maximum(np.asarray(wind_speed_m_s, dtype=float), 0.0)
    return _out(np.asarray(ambient_c, dtype=float) + g / (25.0 + 6.84 * w))


def incidence_factor(sun_elevation_rad: Any, sun_azimuth_rad: Any, roll_rad: Any, pitch_rad: Any, yaw_rad: Any) -> Any:
    """cos(angle of incidence) on a panel on the body's top face, clipped at 0 [-].

    Panel normal = body -z, rotated to NED with H_B^I (Section III angles);
    sun direction in NED: (cos el cos az, cos el sin az, -sin el), azimuth
    from north toward east.  0 when the sun is below the horizon or behind
    the panel.  Multiplies the irradiance seen by the cells.
    """
    h = rotation_inertial_to_body(roll_rad, pitch_rad, yaw_rad)
    normal = -h[..., 2, :]  # H_B^I (0, 0, -1) = -(row 2 of H_I^B)
    el = np.asarray(sun_elevation_rad, dtype=float)
    az = np.asarray(sun_azimuth_rad, dtype=float)
    sun = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)), axis=-1)
    c = np.sum(normal * sun, axis=-1)
    c = np.where(el > 0, np.clip(c, 0.0, 1.0), 0.0)
    return _out(c)
