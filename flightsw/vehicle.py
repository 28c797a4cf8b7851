"""Vehicle description: hull, PV array, motors, rotors, battery (SI units).

A vehicle is a TOML file (``flightsw/vehicles/*.toml`` ships the paper's
vehicles).  Every value the paper does not give is marked ``# assumed`` in
the file.  :func:`load_vehicle` takes a shipped name or a path and refuses a
malformed or physically impossible file with a :class:`VehicleError` that
lists every problem of the file, each with its key (checked by
:mod:`flightsw.schema`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from flightsw import schema
from flightsw.schema import SchemaError

#: Air density the paper's Section VI numbers imply [kg/m^3] (derived in
#: ``flightsw.physics.envelope``: 7.9, 5.07, 16.82 and 21.19 m/s all give 1.20).
PAPER_AIR_DENSITY_KG_M3 = 1.2
#: Standard gravity [m/s^2].
GRAVITY_M_S2 = 9.80665


class VehicleError(SchemaError):
    """A vehicle file is malformed or physically impossible; one ``file: key.path: problem`` line each."""


@dataclass(frozen=True)
class Hull:
    """Buoyancy hull geometry.

    shape: "cuboid", "ellipsoid" or "sphere".
    length_m (L), width_m, height_m.  Cuboid (Section VI, a x b x L): width_m is
    the paper's a (PV on the a x L top face), height_m its b, frontal area a*b,
    so the paper's L/b is length_m / height_m.  Ellipsoid (Section VI): width_m
    is b, height_m is D; frontal area pi b D / 4, projected PV area pi b L / 4.
    """

    shape: str
    length_m: float
    width_m: float
    height_m: float
    frontal_area_m2: float
    drag_coefficient: float
    volume_m3: float = 0.0


@dataclass(frozen=True)
class PVArray:
    """PV array: overall system efficiency plus a single-diode cell model.

    area_m2: total PV cell area A_PV.
    efficiency: the paper's overall eta (irradiance to bus, Section IV).  It
        already includes incidence, temperature, wiring and MPPT losses:
        ``flightsw.physics.pv.array_model`` derates the fitted array so its
        maximum power at 1000 W/m^2, 25 C is eta * 1000 * area_m2.
    cell_*: datasheet point of one cell at STC (1000 W/m^2, 25 C), used to fit
        the single-diode model of Eq. (18)-(20); cell_area_m2 its area.
    cells_series, strings_parallel: array wiring.
    ideality: diode ideality n_i of the fit (1 to 2, Section IV).
    mppt_efficiency: DC/DC efficiency of the MPPT between array and bus
        (informative: part of eta, not applied again by the physics layer).
    """

    area_m2: float
    efficiency: float
    cell_isc_a: float = 6.28
    cell_voc_v: float = 0.682
    cell_vmp_v: float = 0.58
    cell_imp_a: float = 5.93
    cell_area_m2: float = 0.015625
    cells_series: int = 36
    strings_parallel: int = 1
    ideality: float = 1.2
    mppt_efficiency: float = 0.95
    temp_coeff_isc_per_k: float = 0.0005
    temp_coeff_voc_v_per_k: float = -0.0021


@dataclass(frozen=True)
class Motor:
    """Brushless DC motor and propeller (Eq. 8-17), per rotor.

    kt_nm_a: torque constant K_t [N m/A];  ke_v_s_rad: K_e [V s/rad].
    resistance_ohm: R_a; inductance_h: L_a; rotor_inertia_kg_m2: J_m.
    prop_damping_nm_s_rad: b_p of Eq. (8) (linear aero damping).
    prop_drag_nm_s2_rad2: quadratic propeller torque coefficient.
    thrust_constant_n_s2_rad2: k of Eq. (5), f = k w^2.
    max_speed_rad_s: rotor speed limit.
    """

    kt_nm_a: float
    ke_v_s_rad: float
    resistance_ohm: float
    inductance_h: float
    rotor_inertia_kg_m2: float
    prop_damping_nm_s_rad: float
    prop_drag_nm_s2_rad2: float
    thrust_constant_n_s2_rad2: float
    max_speed_rad_s: float
    esc_efficiency: float = 0.95


@dataclass(frozen=True)
class Rotors:
    """Rotor layout: count, arm length l_i [m] and thrust directions.

    tilt_deg: per-rotor thrust tilt from body -z toward body +x [deg]
    (Section III's alpha_i); a 2-rotor longitudinal vehicle uses one vertical
    and one horizontal rotor (tilt 0 and 90).
    """

    count: int
    arm_length_m: float
    tilt_deg: tuple[float, ...] = ()


@dataclass(frozen=True)
class Battery:
    """Battery pack: series cells, capacity, internal resistance."""

    cells_series: int
    capacity_ah: float
    internal_resistance_ohm: float
    cell_voltage_full_v: float = 4.2
    cell_voltage_empty_v: float = 3.3


@dataclass(frozen=True)
class Uncertainty:
    """How far the real vehicle may differ from this file: relative half-widths [-].

    Each value is the half-width of the interval the real parameter lies in, as a
    fraction of the file's value (0.1 = +-10 %), e.g. what a real build differs
    from its datasheets by.  Used by the power estimator's priors on its
    motor-model scale and additive load (Eq. 12-16), and by ``bench/estimation.py
    --mismatch-seeds`` to draw plants that are not the estimator's own model.
    The defaults are the widths real builds show when a value is assumed:
    motor constants K_t, K_e +-10 %, winding resistance R_a +-50 %, ESC
    efficiency +-8 %, propeller coefficients (b_p, c, k of Eq. 5, 8-9) +-15 %,
    avionics power +-50 %, PV efficiency eta +-10 %.
    """

    kt_nm_a: float = 0.10
    ke_v_s_rad: float = 0.10
    resistance_ohm: float = 0.50
    esc_efficiency: float = 0.08
    prop_damping_nm_s_rad: float = 0.15
    prop_drag_nm_s2_rad2: float = 0.15
    thrust_constant_n_s2_rad2: float = 0.15
    avionics_power_w: float = 0.50
    pv_efficiency: float = 0.10
    # Learned from real logs by ``flightsw calibrate`` (defaults: not calibrated).  The
    # estimator starts its motor-model scale s and additive load a there, and uses the
    # residual, not the tolerances above, for what the data cannot reveal.
    motor_current_scale: float = 1.0       # s of I_L = I_av + a + s I_m (Eq. 12-15) [-]
    motor_current_scale_std: float = 0.0   # its one-sigma; 0 = not calibrated [-]
    load_offset_w: float = 0.0             # a V: load the model does not see [W]
    load_offset_std_w: float = 0.0         # its one-sigma [W]
    model_residual_a: float = 0.0          # RMS model residual after calibration [A]
    backemf_gain: float = 0.0              # k of I_L = ... + s I_m + k B: a back-EMF constant error [-]
    backemf_gain_std: float = 0.0          # its one-sigma; 0 = not learned [-]
    scale_backemf_correlation: float = 0.0   # correlation of s and k as learned [-]
    backemf_learned_mean_a: float = 0.0    # mean back-EMF current B it was learned at [A]
    backemf_learned_std_a: float = 0.0     # ... and its standard deviation then [A]
    calibrated_from: tuple[str, ...] = ()  # the logs it was learned from

    @property
    def calibrated(self) -> bool:
        """True when the file carries a learned scale (``motor_current_scale_std > 0``)."""
        return self.motor_current_scale_std > 0.0


#: [uncertainty] keys that are relative half-widths (the rest: the calibration learned from logs).
UNCERTAINTY_HALF_WIDTHS = ("kt_nm_a", "ke_v_s_rad", "resistance_ohm", "esc_efficiency", "prop_damping_nm_s_rad",
                           "prop_drag_nm_s2_rad2", "thrust_constant_n_s2_rad2", "avionics_power_w", "pv_efficiency")


#: The PV array of a vehicle without one (``pv.area_m2 = 0`` or no ``[pv]`` table): P_g = 0.
NO_PV = PVArray(area_m2=0.0, efficiency=1.0, strings_parallel=0, cells_series=0)


@dataclass(frozen=True)
class Vehicle:
    """A complete vehicle.  mass_kg includes added (virtual) mass (Section III).

    A vehicle without PV (``pv.area_m2 = 0``, or no ``[pv]`` table) is valid:
    :attr:`has_pv` is False, P_g = 0 and the array's I_SC is 0.
    """

    name: str
    description: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    buoyancy_fraction: float
    avionics_power_w: float
    hull: Hull
    pv: PVArray
    motor: Motor
    rotors: Rotors
    battery: Battery
    air_density_kg_m3: float = PAPER_AIR_DENSITY_KG_M3
    irradiance_w_m2: float = 1000.0
    assumed: tuple[str, ...] = field(default=())
    uncertainty: Uncertainty = field(default_factory=Uncertainty)

    @property
    def has_pv(self) -> bool:
        """True when the vehicle carries a PV array (``pv.area_m2 > 0``)."""
        return self.pv.area_m2 > 0.0

    @property
    def solar_power_w(self) -> float:
        """P_g = eta * G * A_PV at the vehicle's nominal irradiance [W] (Section VI); 0 without PV."""
        return self.pv.efficiency * self.irradiance_w_m2 * self.pv.area_m2

    @property
    def pv_isc_array_a(self) -> float:
        """Array short-circuit current at STC [A]; 0 for a vehicle without PV."""
        if not self.has_pv:
            return 0.0
        return self.pv.cell_isc_a * self.pv.strings_parallel

    @property
    def battery_nominal_v(self) -> float:
        """Nominal pack voltage [V] (3.7 V per Li-ion cell)."""
        return 3.7 * self.battery.cells_series


# --- loading ---------------------------------------------------------------
# A vehicle file has the shape of Vehicle itself; flightsw.schema checks it (every problem at once).

_POSITIVE = {
    "mass_kg", "length_m", "width_m", "height_m", "frontal_area_m2", "drag_coefficient",
    "cell_isc_a", "cell_voc_v", "cell_vmp_v", "cell_imp_a", "cell_area_m2",
    "kt_nm_a", "ke_v_s_rad", "resistance_ohm", "rotor_inertia_kg_m2",
    "thrust_constant_n_s2_rad2", "max_speed_rad_s", "arm_length_m", "capacity_ah",
    "internal_resistance_ohm", "air_density_kg_m3", "ideality", "cells_series",
    "strings_parallel", "count", "cell_voltage_full_v", "cell_voltage_empty_v",
}
_NONNEGATIVE = {
    "inductance_h", "prop_damping_nm_s_rad", "prop_drag_nm_s2_rad2", "avionics_power_w",
    "irradiance_w_m2", "buoyancy_fraction", "volume_m3", "area_m2",
}
#: [uncertainty] values: relative half-widths, each in [0, _UNCERTAINTY_MAX] (10 = +-1000 %).
_UNCERTAINTY_MAX = 10.0
_FRACTION = {"efficiency", "mppt_efficiency", "esc_efficiency"}
#: Largest magnitude of any number in a vehicle file (SI units; the shipped files stay below 1e4).
MAX_MAGNITUDE = 1e6
#: Upper limits tighter than MAX_MAGNITUDE: rotor and cell counts, irradiance [W/m^2], air density
#: [kg/m^3], temperature coefficients [1/K, V/K], thrust tilt [deg], buoyancy (1.5: no plausible hull).
_UPPER = {"count": 64, "cells_series": 100_000, "strings_parallel": 100_000, "irradiance_w_m2": 2000.0,
          "air_density_kg_m3": 10.0, "ideality": 2.0, "cell_voltage_full_v": 10.0, "cell_voltage_empty_v": 10.0,
          "buoyancy_fraction": 1.5}
_MAGNITUDE_LIMIT = {"temp_coeff_isc_per_k": 0.1, "temp_coeff_voc_v_per_k": 0.1, "tilt_deg": 360.0}


def _magnitude(limit: float):
    def check(v: float) -> str | None:
        return None if abs(v) <= limit else f"magnitude must be at most {limit:g}, got {v!r}"
    return check


def _rules(name: str) -> tuple:
    """The checks of a vehicle number by its field name (the same name means the same rule)."""
    out: list = []
    if name in _MAGNITUDE_LIMIT:
        out.append(schema.each(_magnitude(_MAGNITUDE_LIMIT[name])) if name == "tilt_deg"
                   else _magnitude(_MAGNITUDE_LIMIT[name]))
    if name in _POSITIVE:
        out.append(schema.in_range(0.0, lo_open=True))
    if name in _NONNEGATIVE:
        out.append(schema.in_range(0.0))
    if name in _FRACTION:
        out.append(schema.in_range(0.0, 1.0, lo_open=True))
    if name in _UPPER:
        out.append(schema.in_range(hi=_UPPER[name]))
    return tuple(out)


def _positive_each(v: tuple[float, ...]) -> str | None:
    return None if min(v) > 0 else "needs three positive principal moments [kg m^2]"


def _uncertainty_rules() -> dict:
    half = schema.in_range(0.0, _UNCERTAINTY_MAX, note=" (a relative half-width)")
    rules: dict = {k: half for k in UNCERTAINTY_HALF_WIDTHS}
    # beyond +-100 % the ESC efficiency's interval reaches below 0
    rules["esc_efficiency"] = schema.in_range(0.0, 1.0, note=" (a relative half-width)")
    rules["motor_current_scale"] = schema.in_range(0.0, _UNCERTAINTY_MAX, lo_open=True)
    for k in ("motor_current_scale_std", "load_offset_std_w", "model_residual_a", "backemf_gain_std",
              "backemf_learned_std_a"):
        rules[k] = schema.in_range(0.0)
    rules["backemf_gain"] = schema.in_range(-_UNCERTAINTY_MAX, _UNCERTAINTY_MAX)
    rules["backemf_learned_mean_a"] = schema.in_range(-1.0e6, 1.0e6)
    rules["scale_backemf_correlation"] = schema.in_range(-1.0, 1.0)
    return rules


def _battery_problems(b: Battery):
    if b.cell_voltage_empty_v >= b.cell_voltage_full_v:
        yield "cell_voltage_empty_v", "must be below battery.cell_voltage_full_v"


def _rotors_problems(r: Rotors):
    if r.tilt_deg and len(r.tilt_deg) != r.count:
        yield "tilt_deg", f"needs {r.count} entries, one per rotor"


def _pv_problems(pv: PVArray):
    """The PV array's datasheet point and wiring are physical (only for a vehicle with PV)."""
    if pv.area_m2 == 0.0:
        return
    if pv.cell_vmp_v >= pv.cell_voc_v:
        yield "cell_vmp_v", "must be below pv.cell_voc_v"
    if pv.cell_imp_a >= pv.cell_isc_a:
        yield "cell_imp_a", "must be below pv.cell_isc_a"
    cell_eff = pv.cell_vmp_v * pv.cell_imp_a / (1000.0 * pv.cell_area_m2)
    if cell_eff > 0.5:
        yield "cell_area_m2", f"cell efficiency {cell_eff:.0%} at 1000 W/m^2 is not physical (check the cell area)"
    elif pv.efficiency > cell_eff + 1e-9:
        yield "efficiency", f"overall eta {pv.efficiency:.3f} exceeds the cells' own efficiency {cell_eff:.3f}"
    cells_area = pv.cells_series * pv.strings_parallel * pv.cell_area_m2
    if cells_area > 1.01 * pv.area_m2:
        yield "area_m2", (f"{pv.cells_series} x {pv.strings_parallel} cells cover {cells_area:.3f} m^2, "
                          f"more than pv.area_m2 = {pv.area_m2}")
    if pv.cell_vmp_v < pv.cell_voc_v and pv.cell_imp_a < pv.cell_isc_a:
        from flightsw.physics.pv import fit_single_diode  # lazy: scipy only when a file is loaded
        try:
            fit_single_diode(pv.cell_isc_a, pv.cell_voc_v, pv.cell_vmp_v, pv.cell_imp_a, ideality=pv.ideality)
        except ValueError as exc:
            yield "ideality", f"the pv.cell_* datasheet point cannot be fitted: {exc}"


def _vehicle_problems(v: Vehicle):
    # The rotors must be able to hold the weight the hull does not carry.
    net_weight_n = max(0.0, (1.0 - v.buoyancy_fraction) * v.mass_kg * GRAVITY_M_S2)
    max_thrust_n = v.rotors.count * v.motor.thrust_constant_n_s2_rad2 * v.motor.max_speed_rad_s**2
    if net_weight_n > max_thrust_n:
        yield "buoyancy_fraction", f"rotors give {max_thrust_n:.1f} N but {net_weight_n:.1f} N of weight is not buoyed"


def _checks(cls: type, **extra: Any) -> dict:
    """The per-field checks of one vehicle class: the rules by field name, then ``extra``."""
    return {**{f.name: _rules(f.name) for f in fields(cls) if _rules(f.name)}, **extra}


SCHEMA = schema.Schema(
    checks={Vehicle: _checks(Vehicle, inertia_kg_m2=_positive_each),
            Hull: _checks(Hull, shape=schema.one_of("cuboid", "ellipsoid", "sphere")),
            PVArray: _checks(PVArray), Motor: _checks(Motor), Rotors: _checks(Rotors), Battery: _checks(Battery),
            Uncertainty: _uncertainty_rules()},
    invariants={PVArray: (_pv_problems,), Rotors: (_rotors_problems,), Battery: (_battery_problems,),
                Vehicle: (_vehicle_problems,)},
    numbers=schema.finite(MAX_MAGNITUDE),
    defaults={Vehicle: {"pv": NO_PV}},  # no [pv] table: a vehicle without PV
    error=VehicleError,
)


def vehicle_from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> Vehicle:
    """Build and validate a :class:`Vehicle` from a parsed TOML mapping; VehicleError lists every problem."""
    if not isinstance(data, Mapping):
        raise VehicleError(f"expected a table, got {type(data).__name__}", source=source)
    v = SCHEMA.build(Vehicle, data, source=source)
    return dataclasses.replace(v, pv=NO_PV) if v.pv.area_m2 == 0.0 else v


SHIPPED = ("brunel-quadrotor", "brunel-octorotor", "brunel-trirotor", "section7-sphere")
#: Shipped vehicles without PV (ordinary multirotors, e.g. for replaying their logs).
NON_SOLAR = ("generic-multirotor",)


def shipped_vehicle_path(name: str) -> Path:
    """Path of a shipped vehicle file by name (see :data:`SHIPPED`)."""
    return Path(str(resources.files("flightsw") / "vehicles" / f"{name}.toml"))


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    """Load a shipped vehicle by name or a TOML vehicle file by path."""
    p = Path(name_or_path)
    if not p.suffix and str(name_or_path) in SHIPPED + NON_SOLAR:
        p = shipped_vehicle_path(str(name_or_path))
    if not p.exists():
        raise VehicleError(
            f"{name_or_path}: no such vehicle file (shipped vehicles: {', '.join(SHIPPED + NON_SOLAR)})"
        )
    from flightsw.userfiles import UserFileError, load_document
    try:
        data = load_document(p, "toml")
    except UserFileError as exc:
        raise VehicleError(str(exc), source=str(p)) from None
    return vehicle_from_dict(data, source=str(p))


def with_overrides(v: Vehicle, **changes: Any) -> Vehicle:
    """A copy of ``v`` with dotted-key overrides, e.g. ``{"pv.efficiency": 0.2}``."""
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in changes.items():
        if "." in key:
            sec, sub = key.split(".", 1)
            nested.setdefault(sec, {})[sub] = value
        else:
            top[key] = value
    for sec, vals in nested.items():
        part = getattr(v, sec)
        assert is_dataclass(part)
        top[sec] = dataclasses.replace(part, **vals)
    return dataclasses.replace(v, **top)
