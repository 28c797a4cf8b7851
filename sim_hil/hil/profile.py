"""HIL profiles: how a shipped vehicle is presented to a real flight controller.

A profile (``params/<vehicle>.hil.toml``) says which plant the firmware flies and how its outputs
reach the rotors; the firmware parameter files beside it (``<vehicle>.ardupilot.parm``,
``<vehicle>.px4.params``, both ``NAME VALUE`` per line, ``#`` comments) set the frame, the motor
order and the values a buoyant vehicle needs (hover thrust, low thrust limits, gains for its
inertia and its small net weight).

``[plant]``
  ``buoyancy_fraction``: B / (m g) for the HIL flight.  The shipped files say 1.0 (neutral); a
  multirotor firmware cannot descend a neutral vehicle with one-way ESCs, so HIL flies it
  lift-assisted, just heavier than air (0.8: 20 % of the weight on the rotors).
  ``rotor_count`` / ``arm_length_m``: the rotor layout flown (``+``: rotor 0 ahead, then clockwise
  seen from above, :func:`flightsw.physics.rigid_body.rigid_body_params`); the Section VII sphere's two
  "equivalent motors" (lift + pusher, no attitude actuation) cannot be flown by a multirotor
  controller, so its HIL form is a ``+`` quad of the same hull, mass, inertia, PV and battery.
  ``thrust_scale``: per-rotor thrust (and propeller torque) constant factor for that layout.
  ``esc``: "duty": the plant's ESCs are open-loop, the firmware's output is the PWM duty
  they apply (hobby ESCs on a throttle signal; steady thrust about duty^2 x f_max, so the firmware's
  thrust model is quadratic: PX4 THR_MDL_FAC 1, ArduPilot MOT_THST_EXPO 1), and the duty flightsw
  reads from the firmware's outputs is the plant's; "speed" (default): ESCs that close a rotor-speed
  loop on a thrust command (thrust linear in the output: THR_MDL_FAC 0, MOT_THST_EXPO 0; the output
  is then not the duty the ESC applies, and a duty flightsw reads from the firmware is not the plant's).
``[motors]``
  ``ardupilot``: plant rotor driven by SERVO1, SERVO2, ... (ArduCopter motor numbers of the frame);
  ``px4``: plant rotor driven by HIL_ACTUATOR_CONTROLS.controls[0], [1], ...
  Actuator outputs u_i in 0..1 drive plant rotor i: its ESC's duty (``esc = "duty"``) or a thrust
  command u_i * f_max (``esc = "speed"``).
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from flightsw.vehicle import Rotors, Vehicle, load_vehicle

PARAMS_PACKAGE = "sim_hil.hil.params"
FIRMWARES = ("ardupilot", "px4")


@dataclass(frozen=True)
class HilProfile:
    vehicle: Vehicle               # the vehicle as flown in HIL (layout, buoyancy applied)
    source_vehicle: Vehicle        # the shipped vehicle file
    motor_map: dict[str, tuple[int, ...]]  # firmware -> plant rotor of each output
    notes: str = ""
    esc_mode: str = "speed"        # sim_hil.plant.PlantConfig.esc_mode of the flown plant

    def rotor_for_output(self, firmware: str) -> tuple[int, ...]:
        return self.motor_map[firmware]

    def param_path(self, firmware: str) -> Path:
        ext = {"ardupilot": "ardupilot.parm", "px4": "px4.params"}[firmware]
        return params_dir() / f"{self.source_vehicle.name}.{ext}"

    def firmware_params(self, firmware: str) -> dict[str, float]:
        return read_param_file(self.param_path(firmware))


def params_dir() -> Path:
    return Path(str(resources.files(PARAMS_PACKAGE)))


def shipped_profiles() -> tuple[str, ...]:
    return tuple(sorted(p.name[: -len(".hil.toml")] for p in params_dir().glob("*.hil.toml")))


def read_param_file(path: str | Path) -> dict[str, float]:
    """``NAME VALUE`` (or ``NAME,VALUE``) per line, ``#`` comments; errors name the line."""
    out: dict[str, float] = {}
    for n, raw in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{n}: expected NAME VALUE, got {raw!r}")
        try:
            v = float(parts[1])
        except ValueError:
            raise ValueError(f"{path}:{n}: {parts[1]!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"{path}:{n}: {parts[0]} must be finite")
        out[parts[0]] = v
    return out


def load_profile(vehicle: str | Vehicle) -> HilProfile:
    """The HIL profile of a shipped vehicle (or of a vehicle whose name has a profile file)."""
    v = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
    path = params_dir() / f"{v.name}.hil.toml"
    if not path.exists():
        raise ValueError(f"no HIL profile for vehicle {v.name!r} (have: {', '.join(shipped_profiles())})")
    d = tomllib.loads(path.read_text(encoding="utf-8"))
    plant = d.get("plant", {})
    bf = float(plant.get("buoyancy_fraction", v.buoyancy_fraction))
    if not 0.0 <= bf < 1.0:
        raise ValueError(f"{path}: plant.buoyancy_fraction must be in [0, 1) for a multirotor firmware, got {bf}")
    n = int(plant.get("rotor_count", v.rotors.count))
    arm = float(plant.get("arm_length_m", v.rotors.arm_length_m))
    scale = float(plant.get("thrust_scale", 1.0))
    if not (n >= 4 and arm > 0 and scale > 0):
        raise ValueError(f"{path}: need rotor_count >= 4, arm_length_m > 0, thrust_scale > 0")
    esc = str(plant.get("esc", "speed"))
    if esc not in ("duty", "speed"):
        raise ValueError(f"{path}: plant.esc must be 'duty' or 'speed', got {esc!r}")
    motor = dataclasses.replace(v.motor, thrust_constant_n_s2_rad2=v.motor.thrust_constant_n_s2_rad2 * scale,
                                prop_drag_nm_s2_rad2=v.motor.prop_drag_nm_s2_rad2 * scale)
    flown = dataclasses.replace(v, buoyancy_fraction=bf, rotors=Rotors(n, arm, ()), motor=motor)
    mm = {}
    for fw in FIRMWARES:
        m = tuple(int(i) for i in d.get("motors", {}).get(fw, range(n)))
        if sorted(m) != list(range(n)):
            raise ValueError(f"{path}: motors.{fw} must be a permutation of 0..{n - 1}, got {list(m)}")
        mm[fw] = m
    return HilProfile(flown, v, mm, str(d.get("notes", "")), esc)
