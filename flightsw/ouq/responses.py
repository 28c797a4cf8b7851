"""Response library for OUQ: P_non(X) = P_c / P_g built on the physics layer (Sections V-VIII).

Every response takes keyword arguments (floats or numpy arrays that broadcast)
and returns ``P_non`` as an array.  Besides the function, a :class:`Response`
carries what the bound solver can exploit:

* ``monotone_signs(ranges)``: the sign of dP_non/dx for each argument over a
  box of argument ranges (+1, -1, or 0 when not monotone / unknown).  A
  monotone response makes the failure set {P_non > 1} an upper or lower set
  in each input, so each per-input subproblem is solved exactly from the
  threshold crossings (no grid).
* ``solve_for(name, target, kw)``: closed-form root of P_non = target in one
  argument (NaN when there is none), used to place support points exactly on
  the threshold curve; without it the solver brackets the root numerically.

Library:
``steady_flight``   (0.5 rho cd area v^3 + mass accel v + avionics) / (eta irradiance pv_area)  (Section VI)
``pv_current``      pc_w / (bus_voltage_v ipv_a)        (P_g = V I_PV, Eq. 16 / 28)
``power_ratio``     pc_w / pg_w
``power_balance``   (pc_other_w + 0.5 rho cd area v^3 + mass accel v) / pg_w  (the onboard monitor's model)
``trajectory_peak_power``  max_t |F v| + avionics over eta G A_PV for a PID step response (Section VIII)
"""
from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

try:  # the physics helper's Section VI module, when present
    from flightsw.physics.envelope import drag_power_w as _physics_drag_power_w
except ImportError:  # pragma: no cover - depends on build order
    _physics_drag_power_w = None

Ranges = Mapping[str, tuple[float, float]]


def drag_power_w(speed_m_s, *, rho_kg_m3, cd, area_m2):
    """Drag power 1/2 rho Cd A v^3 [W] (Section VI; Eq. 1 and 6 at constant speed)."""
    if _physics_drag_power_w is not None:
        try:
            return np.asarray(_physics_drag_power_w(speed_m_s, rho_kg_m3=rho_kg_m3, cd=cd, area_m2=area_m2),
                              dtype=float)
        except Exception:  # noqa: BLE001 - fall back to the formula if its signature differs
            pass
    v = np.asarray(speed_m_s, dtype=float)
    return 0.5 * rho_kg_m3 * cd * area_m2 * v**3


@dataclass(frozen=True)
class Response:
    """A named response P_non(**arguments) with optional structure the solver can use."""

    name: str
    func: Callable[..., Any]
    arguments: tuple[str, ...] | None = None
    defaults: Mapping[str, float] = field(default_factory=dict)
    signs: Callable[[Ranges], Mapping[str, int]] | Mapping[str, int] | None = None
    solver: Callable[[str, float, Mapping[str, Any]], Any] | None = None
    description: str = ""
    vectorized: bool = True
    #: optional ``check(constants, input_names) -> [(argument, why), ...]``: problems a problem's
    #: constants or inputs would cause (a zero time step, unbounded work), found before solving
    check: Callable[[Mapping[str, float], tuple[str, ...]], list[tuple[str, str]]] | None = None

    def __call__(self, kw: Mapping[str, Any]) -> np.ndarray:
        args = dict(self.defaults)
        args.update(kw)
        if self.arguments is not None:
            args = {k: args[k] for k in self.arguments}
        if self.vectorized:
            return np.asarray(self.func(**args), dtype=float)
        keys = list(args)
        arrays = np.broadcast_arrays(*[np.asarray(args[k], dtype=float) for k in keys])
        out = np.empty(arrays[0].shape if arrays else (), dtype=float)
        for idx in np.ndindex(out.shape):
            out[idx] = float(self.func(**{k: float(a[idx]) for k, a in zip(keys, arrays)}))
        return out

    def monotone_signs(self, ranges: Ranges) -> dict[str, int]:
        if self.signs is None:
            return {}
        if callable(self.signs):
            return dict(self.signs(ranges))
        return dict(self.signs)

    def solve_for(self, name: str, target: float, kw: Mapping[str, Any]) -> np.ndarray | None:
        """Root of P_non = target in argument ``name`` with the others in ``kw`` (None: not available)."""
        if self.solver is None:
            return None
        args = dict(self.defaults)
        args.update(kw)
        return self.solver(name, target, args)


def response_from_callable(func: Callable[..., Any], *, name: str | None = None,
                           arguments: tuple[str, ...] | None = None,
                           monotone: Mapping[str, int] | None = None,
                           vectorized: bool = True) -> Response:
    """Wrap any user callable ``func(**kw) -> P_non``; ``monotone`` declares argument signs if known.

    ``vectorized=False`` evaluates point by point (slow, but any Python function works).
    """
    defaults: dict[str, float] = {}
    if arguments is None:
        try:
            params = inspect.signature(func).parameters.values()
        except (TypeError, ValueError):
            params = []
        if params and not any(p.kind == p.VAR_KEYWORD for p in params):
            arguments = tuple(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))
            defaults = {p.name: p.default for p in params
                        if p.default is not p.empty and isinstance(p.default, (int, float))}
    return Response(name=name or getattr(func, "__name__", "callable"), func=func, arguments=arguments,
                    defaults=defaults, signs=dict(monotone) if monotone else None, vectorized=vectorized,
                    description=(func.__doc__ or "").strip().splitlines()[0] if func.__doc__ else "")


# --- steady flight (Section VI) ----------------------------------------------

_SF_ARGS = ("rho_kg_m3", "cd", "area_m2", "v_m_s", "mass_kg", "accel_m_s2", "avionics_w",
            "eta", "irradiance_w_m2", "pv_area_m2")


def steady_flight(*, rho_kg_m3, cd, area_m2, v_m_s, mass_kg, accel_m_s2, avionics_w, eta,
                  irradiance_w_m2, pv_area_m2):
    """P_non = (1/2 rho Cd A v^3 + m a v + P_avionics) / (eta G A_PV)  (Section VI, Fig. 11).

    P_c = drag power + acceleration power (Eq. 1 and 6 along the flight path) + avionics;
    P_g = eta G A_PV (Section VI, P_g = 1000 eta A_PV at 1 kW/m^2).
    """
    pc = drag_power_w(v_m_s, rho_kg_m3=rho_kg_m3, cd=cd, area_m2=area_m2) \
        + np.asarray(mass_kg) * accel_m_s2 * np.asarray(v_m_s) + avionics_w
    pg = np.asarray(eta) * irradiance_w_m2 * pv_area_m2
    with np.errstate(divide="ignore", invalid="ignore"):
        out = pc / pg
    return np.where(pg > 0, out, np.inf)


def _sf_signs(r: Ranges) -> dict[str, int]:
    def lo(k): return r.get(k, (0.0, 0.0))[0]
    def hi(k): return r.get(k, (0.0, 0.0))[1]
    s = {"rho_kg_m3": 1, "cd": 1, "area_m2": 1, "avionics_w": 1}
    if lo("v_m_s") >= 0 and lo("mass_kg") >= 0:
        s["accel_m_s2"] = 1
    if lo("v_m_s") >= 0 and lo("accel_m_s2") >= 0:
        s["mass_kg"] = 1
    elif lo("v_m_s") >= 0 and hi("accel_m_s2") <= 0:
        s["mass_kg"] = -1
    if lo("v_m_s") >= 0 and lo("accel_m_s2") >= 0 and lo("mass_kg") >= 0:
        s["v_m_s"] = 1
    # the consumption is non-negative when accel >= 0: then more P_g never raises P_non
    pc_nonneg = lo("accel_m_s2") >= 0 and lo("v_m_s") >= 0 and lo("avionics_w") >= 0 and lo("mass_kg") >= 0
    if pc_nonneg and lo("eta") >= 0 and lo("irradiance_w_m2") >= 0 and lo("pv_area_m2") >= 0:
        s.update({"eta": -1, "irradiance_w_m2": -1, "pv_area_m2": -1})
    return s


def _sf_solve(name: str, t: float, a: Mapping[str, Any]):
    """Root of P_non = t in one argument; the argument's own value in ``a`` is not used."""
    a = dict(a)
    a[name] = 1.0   # placeholder: each branch below leaves the solved-for factor out
    v = np.asarray(a["v_m_s"], dtype=float)
    half = 0.5 * np.asarray(a["rho_kg_m3"]) * a["cd"] * a["area_m2"]
    drag = half * v**3
    acc = np.asarray(a["mass_kg"]) * a["accel_m_s2"] * v
    pg = np.asarray(a["eta"]) * a["irradiance_w_m2"] * a["pv_area_m2"]
    with np.errstate(divide="ignore", invalid="ignore"):
        if name in ("eta", "irradiance_w_m2", "pv_area_m2"):
            return (drag + acc + a["avionics_w"]) / (t * pg)     # P_g is linear in each factor
        if name == "avionics_w":
            return t * pg - drag - acc
        if name in ("mass_kg", "accel_m_s2"):
            return (t * pg - drag - a["avionics_w"]) / acc      # acc computed with the factor = 1
        if name in ("rho_kg_m3", "cd", "area_m2"):
            return (t * pg - acc - a["avionics_w"]) / drag
        if name == "v_m_s":
            # depressed cubic v^3 + p v + q = 0; one real root when p >= 0 (Cardano)
            p = np.asarray(a["mass_kg"]) * a["accel_m_s2"] / half
            q = (np.asarray(a["avionics_w"]) - t * pg) / half
            p, q = np.broadcast_arrays(np.asarray(p, float), np.asarray(q, float))
            s = np.sqrt(np.maximum((q / 2) ** 2 + (p / 3) ** 3, 0.0))
            root = np.cbrt(-q / 2 + s) + np.cbrt(-q / 2 - s)
            return np.where(p >= 0, root, np.nan)
    return None


# --- power forms --------------------------------------------------------------

def pv_current(*, pc_w, bus_voltage_v, ipv_a):
    """P_non = P_c / (V I_PV): consumption over the PV power delivered to the bus (Eq. 16, 28)."""
    pg = np.asarray(bus_voltage_v) * ipv_a
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(pg > 0, np.asarray(pc_w) / pg, np.inf)


def _pv_signs(r: Ranges) -> dict[str, int]:
    if r.get("pc_w", (0, 0))[0] >= 0:
        return {"pc_w": 1, "bus_voltage_v": -1, "ipv_a": -1}
    return {"pc_w": 1}


def _pv_solve(name: str, t: float, a: Mapping[str, Any]):
    with np.errstate(divide="ignore", invalid="ignore"):
        if name == "pc_w":
            return t * np.asarray(a["bus_voltage_v"]) * a["ipv_a"]
        if name == "bus_voltage_v":
            return np.asarray(a["pc_w"]) / (t * np.asarray(a["ipv_a"]))
        if name == "ipv_a":
            return np.asarray(a["pc_w"]) / (t * np.asarray(a["bus_voltage_v"]))
    return None


def power_ratio(*, pc_w, pg_w):
    """P_non = P_c / P_g (Section V)."""
    pg = np.asarray(pg_w, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(pg > 0, np.asarray(pc_w) / pg, np.inf)


def _pr_signs(r: Ranges) -> dict[str, int]:
    return {"pc_w": 1, "pg_w": -1} if r.get("pc_w", (0, 0))[0] >= 0 else {"pc_w": 1}


def _pr_solve(name: str, t: float, a: Mapping[str, Any]):
    with np.errstate(divide="ignore", invalid="ignore"):
        if name == "pc_w":
            return t * np.asarray(a["pg_w"], dtype=float)
        if name == "pg_w":
            return np.asarray(a["pc_w"], dtype=float) / t
    return None


def power_balance(*, pc_other_w, pg_w, v_m_s, rho_kg_m3, cd, area_m2, mass_kg=0.0, accel_m_s2=0.0):
    """P_non(v) = (P_other + 1/2 rho Cd A v^3 + m a v) / P_g  (Section VI with a measured P_c).

    P_other is the speed-independent part of the measured consumption (avionics,
    hover, losses): the onboard monitor infers it from P_c at the present speed
    and predicts P_non at any other cruise speed v.
    """
    pc = np.asarray(pc_other_w) + drag_power_w(v_m_s, rho_kg_m3=rho_kg_m3, cd=cd, area_m2=area_m2) \
        + np.asarray(mass_kg) * accel_m_s2 * np.asarray(v_m_s)
    pg = np.asarray(pg_w, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(pg > 0, pc / pg, np.inf)


def _pb_signs(r: Ranges) -> dict[str, int]:
    def lo(k): return r.get(k, (0.0, 0.0))[0]
    s = {"pc_other_w": 1, "rho_kg_m3": 1, "cd": 1, "area_m2": 1}
    if lo("v_m_s") >= 0 and lo("accel_m_s2") >= 0 and lo("mass_kg") >= 0:
        s.update({"v_m_s": 1, "accel_m_s2": 1, "mass_kg": 1})
        if lo("pc_other_w") >= 0:
            s["pg_w"] = -1
    return s


def _pb_solve(name: str, t: float, a: Mapping[str, Any]):
    drag = drag_power_w(a["v_m_s"], rho_kg_m3=a["rho_kg_m3"], cd=a["cd"], area_m2=a["area_m2"])
    acc = np.asarray(a.get("mass_kg", 0.0)) * a.get("accel_m_s2", 0.0) * np.asarray(a["v_m_s"])
    if name == "pg_w":
        return (np.asarray(a["pc_other_w"]) + drag + acc) / t
    if name == "pc_other_w":
        return t * np.asarray(a["pg_w"], dtype=float) - drag - acc
    return None


# --- trajectory peak power (Sections VII-VIII) --------------------------------

def trajectory_peak_power(*, kp_f, kd_f, ki_f=0.0, mass_kg=11.3, step_m=1.0, rho_kg_m3=1.2, cd=1.0,
                          area_m2=4.909, eta=0.10, irradiance_w_m2=1000.0, pv_area_m2=4.909,
                          avionics_w=0.0, t_end_s=10.0, dt_s=0.005):
    """Peak P_non over a closed-loop step response of a neutrally buoyant vehicle (Section VIII).

    One-dimensional dynamics (Eq. 1 with B = m g): m x'' = F - 1/2 rho Cd A x'|x'|, PID force
    F = kP e + kI int(e) - kD x' (derivative on the measurement: no kick at the step), e = step - x.
    P_c(t) = |F x'| (Eq. 6, no regeneration) + avionics; P_g = eta G A_PV.  Returns max_t P_c / P_g.
    The defaults are the Section VII sphere (m = 11.3 kg, r = 1.25 m, eta = 10 %).
    Semi-implicit Euler at dt_s, vectorized over broadcast arguments.
    """
    b = np.broadcast_arrays(*[np.asarray(x, dtype=float) for x in
                              (kp_f, kd_f, ki_f, mass_kg, step_m, rho_kg_m3, cd, area_m2, eta,
                               irradiance_w_m2, pv_area_m2, avionics_w)])
    kp, kd, ki, m, step, rho, cdv, area, et, irr, apv, av = b
    x = np.zeros_like(kp)
    v = np.zeros_like(kp)
    integ = np.zeros_like(kp)
    peak = np.zeros_like(kp)
    drag_k = 0.5 * rho * cdv * area
    n = int(round(float(t_end_s) / float(dt_s)))
    for _ in range(n):
        e = step - x
        integ = integ + e * dt_s
        force = kp * e + ki * integ - kd * v
        v = v + dt_s * (force - drag_k * v * np.abs(v)) / m
        x = x + dt_s * v
        peak = np.maximum(peak, np.abs(force * v))
    pg = et * irr * apv
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(pg > 0, (peak + av) / pg, np.inf)


#: Most integration steps (t_end_s / dt_s) trajectory_peak_power may take per evaluation: the solver
#: evaluates it many times (the shipped default, 2,000 steps, solves a one-input problem in about 2 s;
#: 100,000 steps took 2.5 min), so 20,000 keeps ``flightsw ouq`` under about half a minute.
MAX_TRAJECTORY_STEPS = 20_000


def _trajectory_check(constants: Mapping[str, float], inputs: tuple[str, ...]) -> list[tuple[str, str]]:
    """t_end_s and dt_s fixed, positive and finite, at most MAX_TRAJECTORY_STEPS steps."""
    out = [(k, "must be a constant, not an uncertain input (it sets the number of integration steps)")
           for k in ("t_end_s", "dt_s") if k in inputs]
    if out:
        return out
    t_end, dt = float(constants.get("t_end_s", 10.0)), float(constants.get("dt_s", 0.005))
    if not (math.isfinite(dt) and dt > 0):
        return [("dt_s", f"must be a finite time step > 0 [s], got {dt!r}")]
    if not (math.isfinite(t_end) and t_end > 0):
        return [("t_end_s", f"must be a finite duration > 0 [s], got {t_end!r}")]
    if t_end / dt > MAX_TRAJECTORY_STEPS:
        return [("t_end_s", f"t_end_s / dt_s = {t_end / dt:.3g} integration steps, more than the "
                            f"{MAX_TRAJECTORY_STEPS} allowed per evaluation (shorten t_end_s or raise dt_s)")]
    return []


RESPONSES: dict[str, Response] = {
    "steady_flight": Response("steady_flight", steady_flight, _SF_ARGS, {}, _sf_signs, _sf_solve,
                              "(0.5 rho cd area v^3 + mass accel v + avionics) / (eta irradiance pv_area)"),
    "pv_current": Response("pv_current", pv_current, ("pc_w", "bus_voltage_v", "ipv_a"), {}, _pv_signs,
                           _pv_solve, "pc_w / (bus_voltage_v ipv_a)"),
    "power_ratio": Response("power_ratio", power_ratio, ("pc_w", "pg_w"), {}, _pr_signs, _pr_solve,
                            "pc_w / pg_w"),
    "power_balance": Response("power_balance", power_balance,
                              ("pc_other_w", "pg_w", "v_m_s", "rho_kg_m3", "cd", "area_m2", "mass_kg",
                               "accel_m_s2"), {"mass_kg": 0.0, "accel_m_s2": 0.0}, _pb_signs, _pb_solve,
                              "(pc_other_w + 0.5 rho cd area v^3 + mass accel v) / pg_w"),
    "trajectory_peak_power": Response(
        "trajectory_peak_power", trajectory_peak_power,
        ("kp_f", "kd_f", "ki_f", "mass_kg", "step_m", "rho_kg_m3", "cd", "area_m2", "eta",
         "irradiance_w_m2", "pv_area_m2", "avionics_w", "t_end_s", "dt_s"),
        {"ki_f": 0.0, "mass_kg": 11.3, "step_m": 1.0, "rho_kg_m3": 1.2, "cd": 1.0, "area_m2": 4.909,
         "eta": 0.10, "irradiance_w_m2": 1000.0, "pv_area_m2": 4.909, "avionics_w": 0.0,
         "t_end_s": 10.0, "dt_s": 0.005},
        None, None, "max_t (|F v| + avionics) / (eta G A_PV), PID step response", check=_trajectory_check),
}

# --- infinite endurance (issue 17): min SoC over days and nights vs the reserve ---------------------
# Imported last: the module needs Response above; it imports pvlib only when first evaluated.
from flightsw.endurance.response import ENDURANCE_SOC_DEFICIT  # noqa: E402

RESPONSES[ENDURANCE_SOC_DEFICIT.name] = ENDURANCE_SOC_DEFICIT
