"""Parameter store of the emulated PX4 autopilot (names exactly as PX4 spells them).

The MAVLink endpoint serves this list (PARAM_VALUE with ``param_index`` =
position in :meth:`ParamStore.names`); the autopilot emulation reads the
values every control step, so a change takes effect at the next step, as on a
real autopilot.

Ranges: the parameters flightsw writes take their published range from
flightsw's one parameter table (``flightsw.control.autopilot_params``; PX4's
@min/@max), so the simulator and the companion agree on what PX4 publishes.
Like real PX4, a value outside a published range is stored (PX4 only warns:
the paper's force-PID gains, Table 1, map to velocity gains beyond PX4's GUI
ranges) and counted in :attr:`ParamStore.outside_published`; a negative value
for a parameter whose published range is non-negative is refused.  The other
parameters' ranges are the simulator's own.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping

REAL32 = "REAL32"
INT32 = "INT32"


class ParamError(ValueError):
    """Unknown parameter name or a value outside its range (message names both)."""


@dataclass
class ParamSpec:
    """One parameter: PX4 name, MAVLink type, range, default, unit, description."""

    name: str
    default: float
    min_value: float
    max_value: float
    param_type: str = REAL32  # "REAL32" or "INT32" (MAV_PARAM_TYPE_REAL32 / _INT32)
    unit: str = ""
    description: str = ""
    value: float = math.nan
    published: bool = False   # min/max are PX4's published range (flightsw's table): stored outside it

    def __post_init__(self) -> None:
        if math.isnan(self.value):
            self.value = self.default


def _r(name: str, default: float, lo: float, hi: float, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, float(default), float(lo), float(hi), REAL32, unit, desc)


def _i(name: str, default: int, lo: int, hi: int, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, float(default), float(lo), float(hi), INT32, unit, desc)


def default_specs() -> list[ParamSpec]:
    """The parameter list with PX4 default values (v1.14 multicopter); published ranges from
    flightsw's parameter table where it has the name."""
    from flightsw.control.autopilot_params import table
    published = {p.name: p for p in table("px4")}
    out = []
    for s in _own_specs():
        p = published.get(s.name)
        if p is not None:
            s.min_value, s.max_value, s.published = p.lo, p.hi, True
            s.param_type = p.param_type
        out.append(s)
    return out


def _own_specs() -> list[ParamSpec]:
    return [
        # --- position / velocity cascade (mc_pos_control) ---------------------
        # ranges of the names in flightsw's table are replaced by its published ones (default_specs)
        _r("MPC_XY_P", 0.95, 0.0, 20.0, "1/s", "Horizontal position P gain: v_sp = MPC_XY_P * e"),
        _r("MPC_Z_P", 1.0, 0.0, 20.0, "1/s", "Vertical position P gain"),
        _r("MPC_XY_VEL_P_ACC", 1.8, 0.0, 100.0, "1/s", "Horizontal velocity P: a_sp = VP (v_sp - v)"),
        _r("MPC_XY_VEL_I_ACC", 0.4, 0.0, 100.0, "1/s^2", "Horizontal velocity I gain"),
        _r("MPC_XY_VEL_D_ACC", 0.2, 0.0, 100.0, "-", "Horizontal velocity D gain on measured acceleration"),
        _r("MPC_Z_VEL_P_ACC", 4.0, 0.0, 100.0, "1/s", "Vertical velocity P gain"),
        _r("MPC_Z_VEL_I_ACC", 2.0, 0.0, 100.0, "1/s^2", "Vertical velocity I gain"),
        _r("MPC_Z_VEL_D_ACC", 0.0, 0.0, 100.0, "-", "Vertical velocity D gain on measured acceleration"),
        _r("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "Maximum horizontal velocity (all modes)"),
        _r("MPC_XY_CRUISE", 5.0, 0.0, 20.0, "m/s", "Default horizontal cruise speed in missions"),
        _r("MPC_VEL_MANUAL", 10.0, 0.0, 20.0, "m/s", "Maximum horizontal velocity setpoint in position mode"),
        _r("MPC_ACC_HOR", 3.0, 0.1, 100.0, "m/s^2", "Horizontal acceleration limit in auto modes"),
        _r("MPC_ACC_HOR_MAX", 5.0, 0.1, 100.0, "m/s^2", "Maximum horizontal acceleration (velocity controller output)"),
        _r("MPC_Z_VEL_MAX_UP", 3.0, 0.1, 20.0, "m/s", "Maximum vertical ascent velocity"),
        _r("MPC_Z_VEL_MAX_DN", 1.5, 0.1, 20.0, "m/s", "Maximum vertical descent velocity"),
        _r("MPC_ACC_UP_MAX", 4.0, 0.1, 100.0, "m/s^2", "Maximum upward acceleration"),
        _r("MPC_ACC_DOWN_MAX", 3.0, 0.1, 100.0, "m/s^2", "Maximum downward acceleration"),
        _r("MPC_TILTMAX_AIR", 45.0, 0.0, 89.0, "deg", "Maximum tilt angle in air"),
        _r("MPC_THR_HOVER", 0.0, 0.0, 0.8, "-", "Hover thrust (0 for a neutrally buoyant hull; the sim feeds forward the unbuoyed weight)"),
        _r("MPC_TKO_SPEED", 1.5, 0.1, 5.0, "m/s", "Takeoff climb rate"),
        _r("MPC_LAND_SPEED", 0.7, 0.1, 5.0, "m/s", "Landing descend rate"),
        _r("MPC_LAND_ALT1", 10.0, 0.0, 122.0, "m", "Altitude to start slowing down on landing"),
        _r("MPC_YAWRAUTO_MAX", 45.0, 0.0, 360.0, "deg/s", "Maximum yaw rate in auto modes"),
        _r("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0, "m", "Takeoff altitude above home"),
        _r("NAV_ACC_RAD", 2.0, 0.05, 200.0, "m", "Mission acceptance radius (PX4 default 10; 2 suits a slow airship)"),
        _r("NAV_MC_ALT_RAD", 0.8, 0.05, 200.0, "m", "Mission altitude acceptance radius"),
        _r("RTL_RETURN_ALT", 30.0, 0.0, 150.0, "m", "RTL return altitude"),
        # --- attitude / rate (mc_att_control, mc_rate_control) ------------------
        _r("MC_ROLL_P", 6.5, 0.0, 50.0, "1/s", "Roll angle P: rate_sp = MC_ROLL_P * e"),
        _r("MC_PITCH_P", 6.5, 0.0, 50.0, "1/s", "Pitch angle P"),
        _r("MC_YAW_P", 2.8, 0.0, 50.0, "1/s", "Yaw angle P"),
        _r("MC_ROLLRATE_P", 6.0, 0.0, 200.0, "1/s", "Roll rate P (sim: angular acceleration per rate error, times inertia)"),
        _r("MC_ROLLRATE_I", 0.5, 0.0, 200.0, "1/s^2", "Roll rate I"),
        _r("MC_ROLLRATE_D", 0.0, 0.0, 10.0, "-", "Roll rate D"),
        _r("MC_PITCHRATE_P", 6.0, 0.0, 200.0, "1/s", "Pitch rate P (sim: angular acceleration per rate error, times inertia)"),
        _r("MC_PITCHRATE_I", 0.5, 0.0, 200.0, "1/s^2", "Pitch rate I"),
        _r("MC_PITCHRATE_D", 0.0, 0.0, 10.0, "-", "Pitch rate D"),
        _r("MC_YAWRATE_P", 4.0, 0.0, 200.0, "1/s", "Yaw rate P (sim: angular acceleration per rate error, times inertia)"),
        _r("MC_YAWRATE_I", 0.3, 0.0, 200.0, "1/s^2", "Yaw rate I"),
        _r("MC_YAWRATE_D", 0.0, 0.0, 10.0, "-", "Yaw rate D"),
        _r("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Maximum roll rate"),
        _r("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Maximum pitch rate"),
        _r("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "Maximum yaw rate"),
        # --- commander / failsafe ---------------------------------------------
        _r("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s", "Auto-disarm after landing (-1 off)"),
        _r("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "Offboard setpoint loss timeout"),
        _i("COM_OBL_RC_ACT", 0, 0, 7, "", "Offboard loss action (0 position/hold)"),
        _i("COM_RC_IN_MODE", 4, 0, 4, "", "RC input mode (4 = no RC checks, as in SITL)"),
        _i("NAV_RCL_ACT", 0, 0, 6, "", "RC loss failsafe action (0 disabled)"),
        _i("NAV_DLL_ACT", 0, 0, 6, "", "Data link loss failsafe action (0 disabled)"),
        _i("COM_ARM_WO_GPS", 1, 0, 2, "", "Allow arming without GPS"),
        _i("CBRK_SUPPLY_CHK", 894281, 0, 894281, "", "Supply check circuit breaker"),
        # --- battery (battery library, module.yaml) ----------------------------
        _i("BAT1_SOURCE", 0, -1, 2, "", "Battery 1 monitoring source (0 power module)"),
        _i("BAT1_N_CELLS", 12, 1, 50, "", "Battery 1 number of series cells"),
        _r("BAT1_CAPACITY", 10000.0, -1.0, 100000.0, "mAh", "Battery 1 capacity"),
        _r("BAT1_V_CHARGED", 4.2, 0.0, 5.0, "V", "Battery 1 full cell voltage"),
        _r("BAT1_V_EMPTY", 3.3, 0.0, 5.0, "V", "Battery 1 empty cell voltage"),
        _r("BAT1_V_LOAD_DROP", 0.1, 0.0, 0.5, "V", "Battery 1 voltage drop per cell on full throttle"),
        _r("BAT1_R_INTERNAL", 0.03, -1.0, 0.2, "Ohm", "Battery 1 internal resistance (-1 estimated)"),
        _r("BAT1_A_PER_V", 36.367515, 0.0, 1000.0, "A/V", "Battery 1 current scaling"),
        _r("BAT1_V_DIV", 18.1, 0.0, 100.0, "-", "Battery 1 voltage divider"),
        _r("BAT_LOW_THR", 0.15, 0.12, 0.5, "-", "Low battery threshold"),
        _r("BAT_CRIT_THR", 0.07, 0.05, 0.5, "-", "Critical battery threshold"),
        _r("BAT_EMERGEN_THR", 0.05, 0.03, 0.5, "-", "Emergency battery threshold"),
        _r("BAT_AVRG_CURRENT", 15.0, 0.0, 500.0, "A", "Expected average battery current"),
        _i("BAT2_SOURCE", -1, -1, 2, "", "Battery 2 source (-1 disabled; the sim reports PV/MPPT as instance 2)"),
        # --- system ------------------------------------------------------------
        _i("MAV_SYS_ID", 1, 1, 250, "", "MAVLink system ID"),
        _i("MAV_COMP_ID", 1, 1, 250, "", "MAVLink component ID"),
        _i("MAV_TYPE", 2, 0, 30, "", "MAVLink vehicle type (2 quadrotor; the sim's multirotor airship)"),
        _i("SYS_AUTOSTART", 10016, 0, 9999999, "", "Airframe autostart id"),
        _i("SYS_HITL", 0, -1, 2, "", "HITL mode"),
    ]


class ParamStore:
    """name -> value with PX4 metadata; ``set`` validates range and type.

    ``version`` increases on every accepted change so readers can cache.
    """

    def __init__(self, specs: Iterable[ParamSpec] | None = None) -> None:
        self._specs: dict[str, ParamSpec] = {}
        for s in specs if specs is not None else default_specs():
            self._specs[s.name] = s
        self._order = list(self._specs)
        self.values: dict[str, float] = {n: s.value for n, s in self._specs.items()}
        self.version = 0
        self.outside_published: dict[str, float] = {}   # values stored outside PX4's published range
        # PX4's own side effects (flightsw's parameter table says which): names changed by the last set()
        from flightsw.control.autopilot_params import ParamMap
        self._clamps = {c: tuple(d for d in ds if d in self._specs)
                        for c, ds in ParamMap("px4").firmware_clamps().items() if c in self._specs}
        self.last_side_effects: list[str] = []

    # -- lookup --------------------------------------------------------------
    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __len__(self) -> int:
        return len(self._order)

    def names(self) -> list[str]:
        """Parameter names in served order (``param_index`` = position)."""
        return list(self._order)

    def index(self, name: str) -> int:
        return self._order.index(self._key(name))

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._order):
            raise ParamError(f"param_index {index}: out of range 0..{len(self._order) - 1}")
        return self._order[index]

    def spec(self, name: str) -> ParamSpec:
        return self._specs[self._key(name)]

    def get(self, name: str) -> float:
        return self.values[self._key(name)]

    def param_type(self, name: str) -> str:
        return self.spec(name).param_type

    def as_dict(self) -> dict[str, float]:
        return dict(self.values)

    def _key(self, name: str) -> str:
        if name not in self._specs:
            raise ParamError(f"{name}: unknown parameter")
        return name

    # -- change ----------------------------------------------------------------
    def check(self, name: str, value: float) -> float:
        """The value as stored (int-rounded for INT32), or ParamError naming the problem."""
        s = self.spec(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParamError(f"{name}: value must be a finite number, got {value!r}")
        v = float(value)
        if s.param_type == INT32:
            if abs(v - round(v)) > 1e-6:
                raise ParamError(f"{name}: INT32 parameter needs an integer, got {value!r}")
            v = float(round(v))
        if s.published and (s.min_value >= 0 > v):
            raise ParamError(f"{name}: {v:g} is negative; PX4 publishes [{s.min_value:g}, {s.max_value:g}] "
                             f"{s.unit}".rstrip())
        if not s.published and not s.min_value <= v <= s.max_value:
            raise ParamError(f"{name}: {v:g} outside [{s.min_value:g}, {s.max_value:g}] {s.unit}".rstrip())
        return v

    def set(self, name: str, value: float) -> float:
        """Set and return the stored value; ParamError when unknown or out of range."""
        v = self.check(name, value)
        s = self._specs[name]
        if s.published and not s.min_value <= v <= s.max_value:
            self.outside_published[name] = v   # stored, as PX4 does (it only warns)
        else:
            self.outside_published.pop(name, None)
        self.last_side_effects = []
        if self.values[name] != v:
            self.values[name] = v
            self._specs[name].value = v
            self.version += 1
        for cap, deps in self._clamps.items():   # as PX4 does on any parameter update
            for d in deps:
                if self.values[d] > self.values[cap]:
                    self.values[d] = self._specs[d].value = self.values[cap]
                    self.version += 1
                    self.last_side_effects.append(d)
        return v

    def update(self, mapping: Mapping[str, float]) -> None:
        """Set several at once; all are validated before any is applied."""
        checked = {k: self.check(k, v) for k, v in mapping.items()}
        for k, v in checked.items():
            self.set(k, v)

    def reset(self, name: str | None = None) -> None:
        for n in [name] if name else self._order:
            self.set(n, self._specs[n].default)
