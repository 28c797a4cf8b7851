"""The paper's force-PID gains <-> autopilot parameters, with hard bounds and step limits.

The paper's loop (Figure 7) is a force PID on position error: F = k_P e +
k_I int(e) + k_D de/dt.  PX4 and ArduPilot run a cascade: position P ->
velocity setpoint, velocity PID -> acceleration setpoint, F = m a_sp.
Expanding the cascade for a position reference r, e = r - x, v = dx/dt
and a reference change Delta r since the velocity integrator started:

    F = m VP (P e - v) + m VI int(P e - v) dt
      = m (VP P + VI) e + m VI P int(e) dt - m VP v - m VI Delta r

so, up to the constant -m VI Delta r that a step leaves in the integrator,

    k_P,F = m (VP P + VI),   k_I,F = m VI P,   k_D,F = m VP     (VD = 0)

and the inverse  VP = k_D/m,  P = (k_P + sqrt(k_P^2 - 4 k_D k_I)) / (2 k_D),
VI = k_I / (m P)  (the larger root: the smaller velocity integrator).  A real
cascade exists only when k_P^2 >= 4 k_D k_I; every Table 1 column satisfies it.  ArduPilot's PSC_* position controller has the same
structure (PSC_POSXY_P, PSC_VELXY_P/I/D; PSC_POSZ_P, PSC_VELZ_P/I), with gains
in cm-based but ratio units, so the numbers are the same; its speed and
acceleration limits are in cm/s and cm/s^2 (WPNAV_SPEED, WPNAV_ACCEL).

Hard bounds default to the autopilots' published parameter ranges (PX4
mc_pos_control_params.c @min/@max; ArduCopter parameter docs "Range"), except
MPC_XY_VEL_D_ACC whose published @min 0.1 is a UI hint that would forbid the
cascade's VD = 0 (PX4 does not enforce @min).  Configured bounds can only
narrow the published ones (see :meth:`ParamMap.with_limits`).

This is the one parameter table: the policy decides inside the narrowed table
(:func:`flightsw.pipeline_factory.pipeline_from_settings`), the live writer's
bounds are the same narrowed specs (``flightsw.service.effective_bounds``), every
value goes through :func:`flightsw.control.write_plan.plan_value`, and sim_hil's
emulated PX4 takes its published ranges from here (``sim_hil/params.py``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Mapping

from flightsw.control.write_plan import Limits, expected_after, plan_value

__all__ = [
    "ParamSpec", "ParamMap", "ParamError", "param_map", "force_pid_to_px4", "px4_to_force_pid",
    "force_pid_to_cascade", "cascade_to_force_pid", "known_parameter", "table",
]


class ParamError(ValueError):
    """A parameter name, value or bound is unusable; the message names it."""


@dataclass(frozen=True)
class ParamSpec:
    """One autopilot parameter.

    name: the autopilot's own spelling; unit: the autopilot's unit;
    lo, hi: hard bounds in that unit; max_step: largest change per write
    (absolute, autopilot unit); si_scale: autopilot value = SI value * si_scale
    (100 for cm/s); role: what it means to this layer (e.g. "xy.P", "speed.xy");
    resolution: the smallest meaningful change, in the autopilot unit (values
    are written as multiples of it, see :meth:`ParamMap.quantize`; 1 for an
    integer parameter).
    clamps: parameters the *firmware* lowers to this one's value whenever any
    parameter changes (PX4's position controller keeps ``MPC_XY_CRUISE`` and
    ``MPC_VEL_MANUAL`` <= ``MPC_XY_VEL_MAX``): a side effect a writer must
    order around (raise the cap first, lower it last) and check afterwards.
    safe_direction: "down" when lowering is the safe direction (speed caps: the
    step limit then applies to raises only), else "".
    max_frac: largest change relative to the saved original (config ``[bounds]``).
    """

    name: str
    unit: str
    lo: float
    hi: float
    max_step: float
    si_scale: float = 1.0
    role: str = ""
    is_int: bool = False
    resolution: float = 0.01
    clamps: tuple[str, ...] = ()
    safe_direction: str = ""
    max_frac: float = math.inf

    @property
    def param_type(self) -> str:
        """MAVLink parameter type (MAV_PARAM_TYPE_INT32 / _REAL32)."""
        return "INT32" if self.is_int else "REAL32"

    @property
    def limits(self) -> Limits:
        """The effective limits the write plan applies (:func:`~flightsw.control.write_plan.plan_value`)."""
        return Limits(self.lo, self.hi, self.max_step, self.max_frac, self.resolution, self.is_int,
                      self.safe_direction == "down")

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo <= self.hi):
            raise ParamError(f"{self.name}: bounds [{self.lo}, {self.hi}] are not a finite interval")
        if not (self.max_step > 0 and math.isfinite(self.max_step)):
            raise ParamError(f"{self.name}: max_step must be finite and > 0, got {self.max_step!r}")
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise ParamError(f"{self.name}: resolution must be finite and > 0, got {self.resolution!r}")
        if self.is_int and self.resolution < 1:
            raise ParamError(f"{self.name}: an integer parameter needs resolution >= 1, got {self.resolution!r}")
        if self.safe_direction not in ("", "down"):
            raise ParamError(f"{self.name}: safe_direction must be 'down' or '', got {self.safe_direction!r}")
        if not self.max_frac > 0:
            raise ParamError(f"{self.name}: max_frac must be > 0, got {self.max_frac!r}")


def _s(name, unit, lo, hi, step, role, scale=1.0, res=0.01, clamps=(), safe=""):
    return ParamSpec(name, unit, float(lo), float(hi), float(step), float(scale), role, resolution=float(res),
                     clamps=tuple(clamps), safe_direction=safe)


# Resolutions: PX4 shows these parameters with two decimals (@decimal 2), so
# 0.01 of the unit; ArduPilot's PSC_* gains take 0.001 (their documented
# increments are 0.001-0.1) and its cm/s, cm/s^2 limits 1 cm/s (1 cm/s^2).
# Roles: "<axis>.P" position gain, "<axis>.VP"/"VI"/"VD" velocity PID,
# "speed.xy" cruise limit, "speed.xy_max", "accel.xy", "speed.up", "speed.down".
# Safe direction "down": the horizontal speed caps (lowering one only slows the vehicle).
_PX4 = (
    _s("MPC_XY_P", "1/s", 0.0, 2.0, 0.25, "xy.P"),
    _s("MPC_XY_VEL_P_ACC", "1/s", 1.2, 5.0, 0.5, "xy.VP"),
    _s("MPC_XY_VEL_I_ACC", "1/s^2", 0.0, 60.0, 0.5, "xy.VI"),
    _s("MPC_XY_VEL_D_ACC", "1", 0.0, 2.0, 0.1, "xy.VD"),
    _s("MPC_Z_P", "1/s", 0.0, 1.5, 0.2, "z.P"),
    _s("MPC_Z_VEL_P_ACC", "1/s", 2.0, 15.0, 1.0, "z.VP"),
    _s("MPC_Z_VEL_I_ACC", "1/s^2", 0.2, 3.0, 0.3, "z.VI"),
    _s("MPC_Z_VEL_D_ACC", "1", 0.0, 2.0, 0.1, "z.VD"),
    _s("MPC_XY_VEL_MAX", "m/s", 0.0, 20.0, 2.0, "speed.xy_max", clamps=("MPC_XY_CRUISE", "MPC_VEL_MANUAL"),
       safe="down"),
    # @min 3 is a UI hint: PX4 itself clamps the cruise speed to MPC_XY_VEL_MAX, which may be lower
    _s("MPC_XY_CRUISE", "m/s", 0.0, 20.0, 2.0, "speed.xy", safe="down"),
    _s("MPC_VEL_MANUAL", "m/s", 0.0, 20.0, 2.0, "speed.manual", safe="down"),
    _s("MPC_ACC_HOR", "m/s^2", 2.0, 15.0, 1.0, "accel.xy"),
    _s("MPC_ACC_HOR_MAX", "m/s^2", 2.0, 15.0, 1.0, "accel.xy_max"),
    _s("MPC_Z_VEL_MAX_UP", "m/s", 0.5, 8.0, 0.5, "speed.up"),
    _s("MPC_Z_VEL_MAX_DN", "m/s", 0.5, 4.0, 0.5, "speed.down"),
    _s("MPC_ACC_UP_MAX", "m/s^2", 2.0, 15.0, 1.0, "accel.up"),
    _s("MPC_ACC_DOWN_MAX", "m/s^2", 2.0, 15.0, 1.0, "accel.down"),
)

_ARDUPILOT = (
    _s("PSC_POSXY_P", "1/s", 0.5, 2.0, 0.25, "xy.P", res=0.001),
    _s("PSC_VELXY_P", "1/s", 0.1, 6.0, 0.5, "xy.VP", res=0.001),
    _s("PSC_VELXY_I", "1/s^2", 0.0, 1.0, 0.1, "xy.VI", res=0.001),
    _s("PSC_VELXY_D", "1", 0.0, 1.0, 0.1, "xy.VD", res=0.001),
    _s("PSC_POSZ_P", "1/s", 1.0, 3.0, 0.25, "z.P", res=0.001),
    _s("PSC_VELZ_P", "1/s", 1.0, 8.0, 0.5, "z.VP", res=0.001),
    _s("PSC_VELZ_I", "1/s^2", 0.0, 1.0, 0.1, "z.VI", res=0.001),
    _s("PSC_VELZ_D", "1", 0.0, 1.0, 0.1, "z.VD", res=0.001),
    _s("PSC_ACCZ_P", "1", 0.2, 1.5, 0.1, "z.ACC_P", res=0.001),
    _s("PSC_ACCZ_I", "1", 0.0, 3.0, 0.2, "z.ACC_I", res=0.001),
    _s("WPNAV_SPEED", "cm/s", 20.0, 2000.0, 200.0, "speed.xy", 100.0, res=1.0, safe="down"),
    _s("WPNAV_ACCEL", "cm/s^2", 50.0, 500.0, 100.0, "accel.xy", 100.0, res=1.0),
    _s("WPNAV_SPEED_UP", "cm/s", 10.0, 1000.0, 50.0, "speed.up", 100.0, res=1.0),
    _s("WPNAV_SPEED_DN", "cm/s", 10.0, 500.0, 50.0, "speed.down", 100.0, res=1.0),
)

_TABLES: dict[str, tuple[ParamSpec, ...]] = {"px4": _PX4, "ardupilot": _ARDUPILOT}


def table(autopilot: str) -> tuple[ParamSpec, ...]:
    """The published parameter specs of "px4" or "ardupilot" (loaded once, immutable)."""
    try:
        return _TABLES[autopilot]
    except KeyError:
        raise ParamError(f"autopilot: must be one of {tuple(_TABLES)}, got {autopilot!r}") from None


def known_parameter(name: str) -> ParamSpec | None:
    """The table spec of ``name`` on either autopilot, or None (names do not overlap)."""
    for specs in _TABLES.values():
        for s in specs:
            if s.name == name:
                return s
    return None


def force_pid_to_cascade(kp_f: float, ki_f: float, kd_f: float, mass_kg: float) -> tuple[float, float, float]:
    """(P, VP, VI) of the position/velocity cascade for force-PID gains (VD = 0).

    kp_f [N/m], ki_f [N/(m s)], kd_f [N s/m] >= 0 with kd_f > 0; mass_kg > 0.
    """
    for name, val in (("kp_f", kp_f), ("ki_f", ki_f), ("kd_f", kd_f), ("mass_kg", mass_kg)):
        if not (isinstance(val, (int, float)) and math.isfinite(val)):
            raise ParamError(f"{name}: must be a finite number, got {val!r}")
    if mass_kg <= 0:
        raise ParamError(f"mass_kg: must be > 0, got {mass_kg!r}")
    if kp_f < 0 or ki_f < 0:
        raise ParamError(f"kp_f, ki_f: must be >= 0, got {kp_f!r}, {ki_f!r}")
    if kd_f <= 0:
        raise ParamError(f"kd_f: the cascade needs a velocity loop, k_D,F > 0 (got {kd_f!r})")
    disc = kp_f * kp_f - 4.0 * kd_f * ki_f
    if disc < 0:
        raise ParamError(f"no PX4 cascade gives k_P,F={kp_f!r}, k_I,F={ki_f!r}, k_D,F={kd_f!r}: "
                         "needs k_P,F^2 >= 4 k_D,F k_I,F")
    vp = kd_f / mass_kg
    p = (kp_f + math.sqrt(disc)) / (2.0 * kd_f)
    vi = ki_f / (mass_kg * p) if p > 0 else 0.0
    return p, vp, vi


def cascade_to_force_pid(p: float, vp: float, vi: float, mass_kg: float) -> tuple[float, float, float]:
    """(k_P,F, k_I,F, k_D,F) of a cascade (P, VP, VI) with VD = 0."""
    for name, val in (("P", p), ("VP", vp), ("VI", vi), ("mass_kg", mass_kg)):
        if not (isinstance(val, (int, float)) and math.isfinite(val)):
            raise ParamError(f"{name}: must be a finite number, got {val!r}")
    if mass_kg <= 0:
        raise ParamError(f"mass_kg: must be > 0, got {mass_kg!r}")
    return mass_kg * (vp * p + vi), mass_kg * vi * p, mass_kg * vp


class ParamMap:
    """Names, units, hard bounds and change limits of one autopilot's parameters.

    ``ParamMap("px4")`` / ``ParamMap("ardupilot")`` (or :func:`param_map`).
    Values are always in the autopilot's unit; ``si_*`` helpers convert.
    """

    AUTOPILOTS = ("px4", "ardupilot")

    def __init__(self, autopilot: str = "px4", specs: tuple[ParamSpec, ...] | None = None):
        ap = autopilot.lower()
        if ap not in self.AUTOPILOTS:
            raise ParamError(f"autopilot: must be one of {self.AUTOPILOTS}, got {autopilot!r}")
        self.autopilot = ap
        base = specs if specs is not None else table(ap)
        self._specs: dict[str, ParamSpec] = {s.name: s for s in base}
        self._by_role: dict[str, ParamSpec] = {s.role: s for s in base if s.role}

    # --- lookup -----------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._specs)

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise ParamError(f"{name}: not a known {self.autopilot} parameter "
                             f"(known: {', '.join(self._specs)})") from None

    def name_for(self, role: str) -> str:
        try:
            return self._by_role[role].name
        except KeyError:
            raise ParamError(f"{self.autopilot} has no parameter for role {role!r}") from None

    def has_role(self, role: str) -> bool:
        return role in self._by_role

    def bounds(self, name: str) -> tuple[float, float]:
        s = self.spec(name)
        return s.lo, s.hi

    def with_limits(self, bounds: Mapping[str, Any] | None = None,
                    max_step: Mapping[str, float] | None = None) -> "ParamMap":
        """A copy narrowed by configured bounds: the config's ``[bounds]`` (objects with
        ``min``, ``max`` and optionally ``max_step``, ``max_frac``) or ``(lo, hi)`` pairs.

        The bounds are intersected with the published ones and the step limit is the
        smaller of the two.  A name of the other autopilot is skipped (one config serves
        both); a name neither table knows is a :class:`ParamError` that names it."""
        specs = dict(self._specs)
        for name, b in (bounds or {}).items():
            if name not in specs:
                if known_parameter(name) is not None:
                    continue  # the other autopilot's parameter
                self.spec(name)  # raises, naming it
            s = specs[name]
            lo, hi = (b if isinstance(b, (tuple, list)) else (b.min, b.max))
            nlo, nhi = max(s.lo, float(lo)), min(s.hi, float(hi))
            if not nlo <= nhi:
                raise ParamError(f"{name}: configured bounds [{lo}, {hi}] do not overlap the published "
                                 f"bounds [{s.lo}, {s.hi}] {s.unit}")
            step = float(getattr(b, "max_step", math.inf))
            frac = float(getattr(b, "max_frac", math.inf))
            specs[name] = replace(s, lo=nlo, hi=nhi, max_step=min(s.max_step, step), max_frac=min(s.max_frac, frac))
        for name, step in (max_step or {}).items():
            s = specs.get(name) or self.spec(name)
            if not (step > 0 and math.isfinite(step)):
                raise ParamError(f"{name}: max_step must be finite and > 0, got {step!r}")
            specs[name] = replace(s, max_step=float(step))
        return ParamMap(self.autopilot, tuple(specs.values()))

    # --- units ------------------------------------------------------------

    def to_autopilot_units(self, name: str, si_value: float) -> float:
        return float(si_value) * self.spec(name).si_scale

    def to_si(self, name: str, value: float) -> float:
        return float(value) / self.spec(name).si_scale

    # --- bounded writes ---------------------------------------------------

    def clamp(self, name: str, value: float) -> float:
        """``value`` clamped into the hard bounds of ``name`` (autopilot unit)."""
        s = self.spec(name)
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ParamError(f"{name}: value must be a finite number, got {value!r}")
        return min(max(float(value), s.lo), s.hi)

    def plan(self, name: str, target: float, present: float | None = None,
             original: float | None = None) -> float:
        """The value the write plan makes of ``target`` (autopilot unit): bounds, step limit
        (raises only for a safe-direction-down parameter), change limit around the original,
        resolution (:func:`~flightsw.control.write_plan.plan_value`).  Raises
        :class:`ParamError` for an unknown name or a non-finite target."""
        s = self.spec(name)
        try:
            return plan_value(s.limits, target, present, original)
        except ValueError as exc:
            raise ParamError(f"{name}: {exc}") from None

    def resolution(self, name: str) -> float:
        """The smallest meaningful change of ``name`` (autopilot unit)."""
        return self.spec(name).resolution

    def expected_after(self, values: Mapping[str, float], present: Mapping[str, float]) -> dict[str, float]:
        """The values the vehicle holds after ``values`` are written, with the firmware's own
        side effects (:attr:`ParamSpec.clamps`); see :func:`~flightsw.control.write_plan.expected_after`."""
        return expected_after(values, present, self.firmware_clamps())

    def in_bounds(self, name: str, value: float) -> bool:
        lo, hi = self.bounds(name)
        return math.isfinite(value) and lo <= value <= hi

    # --- gains ------------------------------------------------------------

    def gain_names(self, axis: str = "xy") -> tuple[str, str, str, str]:
        """(P, VP, VI, VD) parameter names for ``axis`` ("xy" or "z")."""
        if axis not in ("xy", "z"):
            raise ParamError(f"axis: must be 'xy' or 'z', got {axis!r}")
        return tuple(self.name_for(f"{axis}.{k}") for k in ("P", "VP", "VI", "VD"))  # type: ignore[return-value]

    def gains_to_params(self, kp_f: float, ki_f: float, kd_f: float, mass_kg: float,
                        axis: str = "xy") -> dict[str, float]:
        """Force-PID gains -> {autopilot name: value} (unbounded; :meth:`plan` makes them writable)."""
        p, vp, vi = force_pid_to_cascade(kp_f, ki_f, kd_f, mass_kg)
        n_p, n_vp, n_vi, n_vd = self.gain_names(axis)
        return {n_p: p, n_vp: vp, n_vi: vi, n_vd: 0.0}

    def params_to_gains(self, params: Mapping[str, float], mass_kg: float,
                        axis: str = "xy") -> tuple[float, float, float]:
        """{autopilot name: value} -> (k_P,F, k_I,F, k_D,F); VD is ignored (the mapping assumes 0)."""
        n_p, n_vp, n_vi, _ = self.gain_names(axis)
        missing = [n for n in (n_p, n_vp, n_vi) if n not in params]
        if missing:
            raise ParamError(f"{', '.join(missing)}: needed to compute the force-PID gains")
        return cascade_to_force_pid(float(params[n_p]), float(params[n_vp]), float(params[n_vi]), mass_kg)

    # --- speed and acceleration limits -------------------------------------

    def firmware_clamps(self) -> dict[str, tuple[str, ...]]:
        """{cap: names the firmware lowers to it} (see :attr:`ParamSpec.clamps`)."""
        return {s.name: s.clamps for s in self._specs.values() if s.clamps}

    def speed_names(self) -> tuple[str, ...]:
        """Parameters that cap horizontal speed (PX4: cruise and max; ArduPilot: WPNAV_SPEED)."""
        return tuple(self.name_for(r) for r in ("speed.xy", "speed.xy_max") if self.has_role(r))

    def speed_params(self, speed_m_s: float) -> dict[str, float]:
        """{name: value in autopilot unit} that cap horizontal speed at ``speed_m_s``."""
        return {n: self.to_autopilot_units(n, speed_m_s) for n in self.speed_names()}

    def accel_params(self, accel_m_s2: float) -> dict[str, float]:
        """{name: value} for the horizontal acceleration limit (MPC_ACC_HOR / WPNAV_ACCEL)."""
        n = self.name_for("accel.xy")
        return {n: self.to_autopilot_units(n, accel_m_s2)}

    def speed_limit_m_s(self, current: Mapping[str, float]) -> float | None:
        """The effective horizontal speed cap [m/s] from present values, or None."""
        vals = [self.to_si(n, current[n]) for n in self.speed_names()
                if n in current and math.isfinite(current[n])]
        return min(vals) if vals else None


def param_map(autopilot: str = "px4") -> ParamMap:
    """The :class:`ParamMap` for "px4" or "ardupilot"."""
    return ParamMap(autopilot)


def force_pid_to_px4(kp_f: float, ki_f: float, kd_f: float, mass_kg: float,
                     axis: str = "xy") -> dict[str, float]:
    """Force-PID gains -> PX4 {MPC_XY_P, MPC_XY_VEL_P_ACC, MPC_XY_VEL_I_ACC, MPC_XY_VEL_D_ACC=0}
    (or the MPC_Z_* set for axis="z")."""
    return ParamMap("px4").gains_to_params(kp_f, ki_f, kd_f, mass_kg, axis)


def px4_to_force_pid(params: Mapping[str, float], mass_kg: float, axis: str = "xy") -> tuple[float, float, float]:
    """PX4 cascade parameters -> (k_P,F, k_I,F, k_D,F)."""
    return ParamMap("px4").params_to_gains(params, mass_kg, axis)
