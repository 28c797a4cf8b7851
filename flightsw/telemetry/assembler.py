"""MAVLink message fields -> :class:`~flightsw.records.Sample`, one policy for live and replay.

:class:`TelemetryAssembler` is fed every message as ``update(t_s, name, fields)``: ``t_s`` is the
sample clock of the caller (the vehicle's boot time on the live link, log time in a replay),
``name`` the MAVLink message name and ``fields`` its fields, either a mapping (MAVSDK
mavlink_direct's ``fields_json`` decoded, ``msg.to_dict()``) or a pymavlink message object.
It keeps the last value of each Sample field with the time it arrived and says when a Sample
is due.  No clock, socket or thread inside: the same messages at the same times give the same
Samples, which is what lets a replay reproduce the live service.

The policy (:class:`TelemetryPolicy`), in one place:

* rate: a report of the flight battery (its BATTERY_STATUS, or SYS_STATUS), the power
  measurement every estimate needs, asks for a Sample at its time ``t`` once ``0.95 /
  sample_rate_hz`` of sample time has passed since the last Sample (or the clock went back more
  than ``clock_back_s``: a reboot).  The Sample is made when the first message later than
  ``t + settle_s`` arrives (or at :meth:`~TelemetryAssembler.flush`), so the messages of the same
  telemetry tick (the PV instance sent right after the flight battery) are in it;
* freshness: a field whose last value is older than ``stale_after_s`` is left out (None); the
  per-motor ESC values must all be fresh;
* battery ids: ``main_battery_id`` is the flight battery; ``pv_battery_id`` (-1: none) the PV /
  MPPT, whose current becomes ``pv_current_a = pv_current_sign x current``
  (:mod:`flightsw.telemetry.conventions`); SYS_STATUS gives the flight battery's voltage and
  current too, its state of charge only while no BATTERY_STATUS of it was seen;
* duty: :func:`~flightsw.telemetry.conventions.duty_from_outputs` (one PWM threshold);
* place and date: ``lat_deg`` / ``lon_deg`` from GLOBAL_POSITION_INT (degE7; 0/0 is ArduPilot's
  "no position yet": unknown), else from a GPS_RAW_INT with a 3D fix (``fix_type >= 3``) while no
  GLOBAL_POSITION_INT position is fresh; ``time_utc_s`` from SYSTEM_TIME ``time_unix_usec`` (0:
  unknown, the autopilot has no UTC yet) carried forward on the sample clock: at a Sample at ``t``
  it is ``time_unix + (t - t_of_that_SYSTEM_TIME)``.  Each is stale like every other field.  A UTC
  that jumps (GPS time arriving after a boot without a real-time clock) is simply the new value;
  a latitude outside +-90, a longitude outside +-180 or a UTC before 2000 or after 2100 is masked;
* impossible values (:data:`PLAUSIBLE_RANGE`) are masked to NaN and counted, never passed on.
"""
from __future__ import annotations

import collections.abc as _abc
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from flightsw.records import Sample
from flightsw.telemetry import conventions as cv

#: Physically possible range of each field for any vehicle this software flies, in its SI unit.
#: A value outside it (or +-inf) is a corrupt record or a broken sensor, never a reading: it is
#: masked to NaN (so the estimator counts it as bad data) and counted.  The vehicle-specific
#: plausibility check is the pipeline's.
PLAUSIBLE_RANGE: dict[str, tuple[float, float]] = {
    "battery_voltage_v": (-1.0, 1000.0),        # V
    "battery_current_a": (-10000.0, 10000.0),   # A
    "battery_remaining_frac": (0.0, 1.0),
    "pv_current_a": (-1000.0, 1000.0),          # A
    "pv_voltage_v": (-1.0, 1000.0),             # V
    "motor_duty": (-1.0, 1.5),
    "rotor_speed_rad_s": (-1.0e5, 1.0e5),       # rad/s (about 1e6 rpm)
    "esc_current_a": (-1000.0, 1000.0),         # A
    "position_ned_m": (-1.0e7, 1.0e7),          # m (local frame; more than the Earth's radius is absurd)
    "velocity_ned_m_s": (-1000.0, 1000.0),      # m/s
    "attitude_rpy_rad": (-7.0, 7.0),            # rad (Euler angles lie in [-pi, 2 pi])
    "airspeed_m_s": (-1000.0, 1000.0),          # m/s
    "irradiance_w_m2": (-100.0, 10000.0),       # W/m^2 (the solar constant is 1361)
    "lat_deg": (-90.0, 90.0),                   # deg
    "lon_deg": (-180.0, 180.0),                 # deg
    "time_utc_s": (946684800.0, 4133980799.999999),  # s since 1970: years 2000 to 2100
}


_RANGE_GET = PLAUSIBLE_RANGE.get


def mask_absurd(name: str, value: Any) -> tuple[Any, int]:
    """(value with every element outside ``PLAUSIBLE_RANGE[name]`` or infinite set to NaN, how many).

    NaN stays NaN and is not counted (the source already said "bad"); None passes through.
    """
    rng = PLAUSIBLE_RANGE.get(name)
    if rng is None or value is None:
        return value, 0
    lo, hi = rng
    if isinstance(value, tuple):
        for x in value:
            if not (lo <= x <= hi):
                break
        else:
            return value, 0
        bad = sum(1 for x in value if not (lo <= x <= hi) and x == x)
        return tuple(x if lo <= x <= hi else math.nan for x in value), bad
    if lo <= value <= hi or value != value:
        return value, 0
    return math.nan, 1


#: NAMED_VALUE_FLOAT name -> (Sample field, scale).  Names are at most 10 chars.
DEFAULT_NAMED_VALUES: dict[str, tuple[str, float]] = {
    "PV_I": ("pv_current_a", 1.0),
    "PV_CURR": ("pv_current_a", 1.0),
    "IPV": ("pv_current_a", 1.0),
    "PV_V": ("pv_voltage_v", 1.0),
    "PV_VOLT": ("pv_voltage_v", 1.0),
    "VPV": ("pv_voltage_v", 1.0),
    "IRRAD": ("irradiance_w_m2", 1.0),
    "IRR": ("irradiance_w_m2", 1.0),
    "PV_IRR": ("irradiance_w_m2", 1.0),
    "AIRSPEED": ("airspeed_m_s", 1.0),
}

#: MAV_AUTOPILOT -> the names used here
MAV_AUTOPILOT = {3: "ardupilot", 12: "px4"}


@dataclass(frozen=True)
class TelemetryPolicy:
    """How messages become Samples; the live link and the readers take the same one.

    sample_rate_hz: at most this many Samples per second of sample time (the service's
        ``connection.telemetry_rate_hz``).
    stale_after_s: a field older than this is left out of a Sample [s of sample time].
    main_battery_id / pv_battery_id / pv_current_sign: BATTERY_STATUS ids of the flight battery
        and of the PV/MPPT (-1: none) and the sign that makes the latter's current "into the bus".
    n_motors: motors to read from actuator outputs and ESC telemetry (None: inferred from them).
    clock_back_s: the sample clock going back more than this is a new time base (reboot).
    named_values: NAMED_VALUE_FLOAT name -> (Sample field, scale).
    can_stale_s / can_battery: the CAN power readings (``CAN_MPPT``, ``CAN_BATTERY`` below): the
        MPPT's current and array voltage replace MAVLink's PV values while fresh; BatteryInfo is
        used only with ``can_battery`` and only when no MAVLink battery voltage is fresh.
    """

    sample_rate_hz: float = 10.0
    stale_after_s: float = 2.0
    main_battery_id: int = cv.MAIN_BATTERY_ID
    pv_battery_id: int = cv.PV_BATTERY_ID
    pv_current_sign: float = cv.PV_CURRENT_SIGN
    n_motors: int | None = None
    clock_back_s: float = 1.0
    settle_s: float = 0.02
    max_gap_s: float = 0.0            # logs without a battery stream: a Sample anyway after this long (0: never)
    can_stale_s: float = 3.0          # a CAN power reading older than this is not used [s of sample time]
    can_battery: bool = False         # take battery V/I/SoC from CAN BatteryInfo when MAVLink has none
    named_values: Mapping[str, tuple[str, float]] = field(default_factory=lambda: dict(DEFAULT_NAMED_VALUES))

    def __post_init__(self) -> None:
        if not (isinstance(self.sample_rate_hz, (int, float)) and self.sample_rate_hz > 0):
            raise ValueError(f"sample_rate_hz must be > 0, got {self.sample_rate_hz!r}")
        if not (isinstance(self.stale_after_s, (int, float)) and self.stale_after_s > 0):
            raise ValueError(f"stale_after_s must be > 0, got {self.stale_after_s!r}")
        if self.pv_current_sign not in (1.0, -1.0):
            raise ValueError(f"pv_current_sign must be 1 or -1, got {self.pv_current_sign!r}")
        if not (isinstance(self.settle_s, (int, float)) and 0 <= self.settle_s
                and (self.settle_s < self.min_interval_s or math.isinf(self.sample_rate_hz))):
            raise ValueError(f"settle_s must be in [0, {self.min_interval_s:g}) s, got {self.settle_s!r}")
        if not (isinstance(self.max_gap_s, (int, float)) and self.max_gap_s >= 0):
            raise ValueError(f"max_gap_s must be >= 0, got {self.max_gap_s!r}")
        if self.n_motors is not None and self.n_motors < 1:
            raise ValueError(f"n_motors must be >= 1, got {self.n_motors!r}")
        if self.pv_battery_id >= 0 and self.pv_battery_id == self.main_battery_id:
            raise ValueError(f"pv_battery_id must differ from main_battery_id ({self.main_battery_id})")

    @property
    def min_interval_s(self) -> float:
        """Samples are at least this far apart (5 % under the period: a jittery stream still makes the rate)."""
        return 0.95 / self.sample_rate_hz

    @classmethod
    def from_connection(cls, connection: Any, *, n_motors: int | None = None, **overrides: Any) -> "TelemetryPolicy":
        """The policy of a service config's ``[connection]`` table (``flightsw.adapters.config``)."""
        kw: dict[str, Any] = {"sample_rate_hz": float(connection.telemetry_rate_hz),
                              "main_battery_id": int(connection.main_battery_id),
                              "pv_battery_id": int(connection.pv_battery_id),
                              "pv_current_sign": float(connection.pv_current_sign), "n_motors": n_motors}
        kw.update(overrides)
        return cls(**kw)


def _get(fields: Any, key: str, default: Any = None) -> Any:
    # collections.abc.Mapping itself: typing.Mapping's isinstance goes through typing's wrapper to it, at
    # several times the cost (a tlog replay called this 16,000 times)
    if fields.__class__ is dict or isinstance(fields, _abc.Mapping):
        return fields.get(key, default)
    return getattr(fields, key, default)


def _text(x: Any) -> str:
    if isinstance(x, (bytes, bytearray)):
        x = bytes(x).decode("ascii", "replace")
    return str(x or "").split("\x00", 1)[0]


def _i(x: Any, default: int = 0) -> int:
    """An integer field; ``default`` when missing or not a finite number."""
    v = cv._num(x)
    return int(v) if v is not None and math.isfinite(v) else default


def _f(x: Any) -> float:
    """A float field; NaN when missing or not a number (kept: bad data stays visible)."""
    v = cv._num(x)
    return math.nan if v is None else v


class TelemetryAssembler:
    """The last value of every Sample field, from MAVLink messages; Samples on the policy's schedule.

    ``feed(t_s, name, fields)`` applies one message and returns the Sample that became ready
    before it (or None); ``poll`` + ``update`` are its two halves, for a caller that must compute
    the time between them (the live link reads the vehicle's clock from the message).  ``sources``, ``present``, ``masked`` and ``stale_drops``
    say what was seen, for a reader's report.
    """

    def __init__(self, policy: TelemetryPolicy | None = None, *, source: str = "mavlink") -> None:
        self.policy = policy or TelemetryPolicy()
        self.source = source
        self.autopilot = ""                    # from HEARTBEAT (px4 / ardupilot), or set by the caller
        self.servo_channels: list[int] | None = None   # SERVO_OUTPUT_RAW channel of motor k (ArduPilot)
        self.servo_enabled = True              # False: ignore SERVO_OUTPUT_RAW (motor order not known yet)
        self._values: dict[str, Any] = {}
        self._times: dict[str, float] = {}
        self._esc_w: dict[int, tuple[float, float]] = {}   # motor -> (rad/s, t)
        self._esc_i: dict[int, tuple[float, float]] = {}   # motor -> (A, t)
        self._esc_n: int | None = None
        self._have_main_battery = False
        self.pending_t_s: float | None = None
        self.armed: bool | None = None
        self.landed: bool | None = None
        self.last_emit_t_s: float | None = None
        self.samples = 0
        self.sources: dict[str, list[str]] = {}
        self.present: set[str] = set()
        self.masked: dict[str, int] = {}
        self.stale_drops: dict[str, int] = {}
        self.no_current_ids: set[int] = set()  # battery ids seen without a current sensor
        self._can: dict[str, tuple[Any, float]] = {}   # "pv" / "battery" -> (fields, t)
        self.first_t_s: float | None = None    # time of the first value (gap Samples count from it)
        self._gpi_t: float | None = None       # last GLOBAL_POSITION_INT with a position
        self._pos_src = ""                     # message type of the lat/lon held

    # ------------------------------------------------------------ state
    def set(self, t_s: float, name: str, value: Any, msg_type: str) -> None:
        """One Sample field from a message of type ``msg_type`` at ``t_s`` (the log readers whose
        messages are not MAVLink map their fields here); impossible values masked and counted."""
        self._set(t_s, name, value, msg_type)

    def trigger(self, t_s: float) -> None:
        """A flight-battery report at ``t_s`` from a reader's own field mapping (see :meth:`set`)."""
        self._trigger(t_s)

    def _set(self, t_s: float, name: str, value: Any, msg_type: str) -> None:
        if value is None:
            return
        if self.first_t_s is None:
            self.first_t_s = t_s
        rng = _RANGE_GET(name)
        if rng is not None and not (value.__class__ is float and rng[0] <= value <= rng[1]):
            value, bad = mask_absurd(name, value)  # a float in range (the common case) passes as it is
            if bad:
                self.masked[name] = self.masked.get(name, 0) + bad
        self._values[name] = value
        self._times[name] = t_s
        if name not in self.present:
            self.present.add(name)
            self.sources[name] = []
        src = self.sources[name]
        if msg_type not in src:
            src.append(msg_type)

    def forget(self, name: str) -> None:
        """Drop a field (its source said "unknown")."""
        self._values.pop(name, None)
        self._times.pop(name, None)

    def rebase(self) -> None:
        """The sample clock changed its time base (the first vehicle time after local time): drop
        what was stamped on the old base, the pending Sample and the rate timer, so no Sample
        carries a time of the old base and no value looks fresh or stale by a meaningless age."""
        self._values.clear()
        self._times.clear()
        self._esc_w.clear()
        self._esc_i.clear()
        self._can.clear()
        self._gpi_t, self._pos_src = None, ""
        self.pending_t_s = None
        self.last_emit_t_s = None

    def value(self, name: str) -> Any:
        return self._values.get(name)

    # ------------------------------------------------------------ messages
    def update(self, t_s: float, name: str, fields: Any) -> None:
        """Apply message ``name`` with ``fields`` received at sample time ``t_s``."""
        h = _HANDLERS.get(name)
        if h is not None:
            h(self, t_s, fields)

    def _heartbeat(self, t: float, f: Any) -> None:
        base = _i(_get(f, "base_mode"))
        self.armed = bool(base & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
        ap = MAV_AUTOPILOT.get(_i(_get(f, "autopilot")))
        if ap and not self.autopilot:
            self.autopilot = ap

    def _ext_sys_state(self, t: float, f: Any) -> None:
        state = _i(_get(f, "landed_state"))
        # MAV_LANDED_STATE: 1 on ground, 2 in air, 3 taking off, 4 landing; 0 undefined
        self.landed = None if state == 0 else state == 1

    def _battery_status(self, t: float, f: Any) -> None:
        pol = self.policy
        bid = _i(_get(f, "id"), -2)
        src = "BATTERY_STATUS" if bid == pol.main_battery_id else f"BATTERY_STATUS[id={bid}]"
        if bid != pol.main_battery_id and bid != pol.pv_battery_id:
            return
        volt = cv.voltage_from_cells(_get(f, "voltages", ()) or (), _get(f, "voltages_ext", ()) or ())
        raw_ca = cv._num(_get(f, "current_battery"))
        cur = cv.current_from_ca(raw_ca, self.autopilot)
        if cur is None and raw_ca is not None and raw_ca != -1:
            self.no_current_ids.add(bid)
        if bid == pol.main_battery_id:
            self._have_main_battery = True
            self._trigger(t)
            self._set(t, "battery_voltage_v", volt, src)
            if cur is None:
                self.forget("battery_current_a")
            else:
                self._set(t, "battery_current_a", cur, src)
            self._set(t, "battery_remaining_frac", cv.remaining_from_pct(_get(f, "battery_remaining")), src)
        else:
            self._set(t, "pv_voltage_v", volt, src)
            if cur is None:
                self.forget("pv_current_a")
            else:
                self._set(t, "pv_current_a", cv.pv_current_from_battery(cur, pol.pv_current_sign), src)

    def _sys_status(self, t: float, f: Any) -> None:
        self._trigger(t)
        mv = cv._num(_get(f, "voltage_battery"))
        if mv is not None and mv not in (cv.UINT16_MAX, 0):
            self._set(t, "battery_voltage_v", mv / 1000.0, "SYS_STATUS")
        cur = cv.current_from_ca(_get(f, "current_battery"), self.autopilot)
        if cur is not None:
            self._set(t, "battery_current_a", cur, "SYS_STATUS")
        if not self._have_main_battery:  # BATTERY_STATUS says it better once seen
            self._set(t, "battery_remaining_frac", cv.remaining_from_pct(_get(f, "battery_remaining")), "SYS_STATUS")

    def _attitude(self, t: float, f: Any) -> None:
        self._set(t, "attitude_rpy_rad", (_f(_get(f, "roll")), _f(_get(f, "pitch")), _f(_get(f, "yaw"))), "ATTITUDE")

    def _local_position(self, t: float, f: Any) -> None:
        self._set(t, "position_ned_m", (_f(_get(f, "x")), _f(_get(f, "y")), _f(_get(f, "z"))), "LOCAL_POSITION_NED")
        self._set(t, "velocity_ned_m_s", (_f(_get(f, "vx")), _f(_get(f, "vy")), _f(_get(f, "vz"))),
                  "LOCAL_POSITION_NED")

    def _servo_output_raw(self, t: float, f: Any) -> None:
        if not self.servo_enabled or _i(_get(f, "port")) != 0:
            return
        chans = self.servo_channels
        if chans is not None:
            vals = [_get(f, f"servo{c + 1}_raw", 0) for c in chans]
            count = len(chans)
        else:
            vals = [_get(f, f"servo{i}_raw", 0) for i in range(1, 17)]
            count = self.policy.n_motors
        self._set(t, "motor_duty", cv.duty_from_outputs(vals, count), "SERVO_OUTPUT_RAW")

    def _actuator_output_status(self, t: float, f: Any) -> None:
        vals = list(_get(f, "actuator", ()) or ())
        active = _i(_get(f, "active"))
        n = min(active, len(vals)) if active else None
        self._set(t, "motor_duty", cv.duty_from_outputs(vals, self.policy.n_motors or n), "ACTUATOR_OUTPUT_STATUS")

    def _esc_status(self, t: float, f: Any) -> None:
        base = _i(_get(f, "index"))
        rpm = list(_get(f, "rpm", ()) or ())
        cur = list(_get(f, "current", ()) or ())
        n = self.policy.n_motors
        if n is None:
            if base == 0:  # no motor count given: the ESCs reporting in the first block
                self._esc_n = sum(1 for r in rpm if r != 0) or len(rpm)
            n = self._esc_n
        if n is None:
            return
        for k, r in enumerate(rpm):
            m = base + k
            if m < n:
                self._esc_w[m] = (cv.rpm_to_rad_s(r), t)
                if k < len(cur):
                    self._esc_i[m] = (_f(cur[k]), t)
        self.present.add("rotor_speed_rad_s")
        self.present.add("esc_current_a")
        for name in ("rotor_speed_rad_s", "esc_current_a"):
            src = self.sources.setdefault(name, [])
            if "ESC_STATUS" not in src:
                src.append("ESC_STATUS")

    def _named_value_float(self, t: float, f: Any) -> None:
        name = _text(_get(f, "name", "")).strip().upper()
        hit = self.policy.named_values.get(name)
        v = cv._num(_get(f, "value"))
        if hit is not None and v is not None and math.isfinite(v):
            self._set(t, hit[0], v * hit[1], f"NAMED_VALUE_FLOAT[{name}]")

    def _position(self, t: float, lat_e7: Any, lon_e7: Any, src: str) -> bool:
        """lat/lon [degE7] from ``src``; False (nothing set) when unknown (missing, or 0/0)."""
        lat, lon = cv._num(lat_e7), cv._num(lon_e7)
        if lat is None or lon is None or (lat == 0 and lon == 0):
            return False
        self._set(t, "lat_deg", lat * 1e-7, src)
        self._set(t, "lon_deg", lon * 1e-7, src)
        self._pos_src = src
        return True

    def _forget_position(self, src: str) -> None:
        if self._pos_src == src:
            self.forget("lat_deg")
            self.forget("lon_deg")
            self._pos_src = ""

    def _global_position_int(self, t: float, f: Any) -> None:
        if self._position(t, _get(f, "lat"), _get(f, "lon"), "GLOBAL_POSITION_INT"):
            self._gpi_t = t
        else:
            self._gpi_t = None
            self._forget_position("GLOBAL_POSITION_INT")

    def _gps_raw_int(self, t: float, f: Any) -> None:
        gpi = self._gpi_t
        if gpi is not None and t - gpi <= self.policy.stale_after_s:
            return                      # the estimator's position is the better one while fresh
        if _i(_get(f, "fix_type")) < 3 or not self._position(t, _get(f, "lat"), _get(f, "lon"), "GPS_RAW_INT"):
            self._forget_position("GPS_RAW_INT")

    def _system_time(self, t: float, f: Any) -> None:
        us = cv._num(_get(f, "time_unix_usec"))
        if us is None or us == 0:
            self.forget("time_utc_s")   # no UTC on the autopilot (yet)
            return
        self._set(t, "time_utc_s", us * 1e-6, "SYSTEM_TIME")

    # ------------------------------------------------------------ samples
    def _trigger(self, t_s: float) -> None:
        """A flight-battery report at ``t_s``: ask for a Sample there, if the rate allows."""
        if self.pending_t_s is not None:
            return
        last = self.last_emit_t_s
        if last is not None:
            dt = t_s - last
            # at the rate, and never a second Sample at the same time (a clock going back far is a reboot)
            if not ((dt >= self.policy.min_interval_s and dt > 0.0) or dt < -self.policy.clock_back_s):
                return
        self.pending_t_s = t_s

    def poll(self, t_s: float) -> Sample | None:
        """Call before applying a message at ``t_s``: the pending Sample, once its tick has settled."""
        p = self.pending_t_s
        if p is None:
            gap = self.policy.max_gap_s
            ref = self.last_emit_t_s if self.last_emit_t_s is not None else self.first_t_s
            if gap > 0.0 and ref is not None and t_s - ref >= gap:
                return self.sample(t_s)   # a log without battery reports still replays what it has
            return None
        if not (t_s - p > self.policy.settle_s or t_s < p):
            return None
        self.pending_t_s = None
        return self.sample(p)

    def flush(self) -> Sample | None:
        """The pending Sample at the end of the stream, if any."""
        p = self.pending_t_s
        if p is None:
            return None
        self.pending_t_s = None
        return self.sample(p)

    def _esc_tuple(self, store: dict[int, tuple[float, float]], t_s: float) -> tuple[float, ...] | None:
        n = self.policy.n_motors or self._esc_n
        if not n or len(store) < n:
            return None
        stale = self.policy.stale_after_s
        vals = []
        for m in range(n):
            v = store.get(m)
            if v is None or t_s - v[1] > stale:
                return None
            vals.append(v[0])
        return tuple(vals)

    def sample(self, t_s: float) -> Sample | None:
        """The Sample at ``t_s`` from the fresh values (marks it emitted); None when nothing is fresh."""
        kw: dict[str, Any] = {}
        stale = self.policy.stale_after_s
        for name, value in self._values.items():
            age = t_s - self._times[name]
            if age <= stale:
                # the UTC of the sample, not of its message: carried forward on the sample clock
                kw[name] = value + age if name == "time_utc_s" else value
            else:
                self.stale_drops[name] = self.stale_drops.get(name, 0) + 1
        w = self._esc_tuple(self._esc_w, t_s)
        if w is not None:
            kw["rotor_speed_rad_s"], _ = mask_absurd("rotor_speed_rad_s", w)
            i = self._esc_tuple(self._esc_i, t_s)
            if i is not None:
                kw["esc_current_a"], _ = mask_absurd("esc_current_a", i)
        self._merge_can(t_s, kw)
        if not kw:
            return None
        self.last_emit_t_s = t_s
        self.samples += 1
        return Sample(t_s=t_s, source=self.source, armed=self.armed, landed=self.landed, **kw)

    def _can_mppt(self, t: float, f: Any) -> None:
        """A DroneCAN ``mppt.Stream`` reading (decoded by the CAN adapter): ``pv_current_a`` [A into the
        bus] and ``array_voltage_v`` [V]."""
        i = _f(_get(f, "pv_current_a"))
        if math.isfinite(i):
            self._can["pv"] = ((i, _f(_get(f, "array_voltage_v"))), t)
            for name in ("pv_current_a", "pv_voltage_v"):
                if name not in self.present:
                    self.present.add(name)
                    self.sources[name] = []
                if "CAN mppt.Stream" not in self.sources[name]:
                    self.sources[name].append("CAN mppt.Stream")

    def _can_battery(self, t: float, f: Any) -> None:
        """A DroneCAN ``BatteryInfo`` reading: ``voltage_v``, ``current_a`` (discharge > 0), ``remaining_frac``."""
        v = _f(_get(f, "voltage_v"))
        if math.isfinite(v):
            rem = _get(f, "remaining_frac")
            self._can["battery"] = ((v, _f(_get(f, "current_a")), None if rem is None else _f(rem)), t)

    def _merge_can(self, t_s: float, kw: dict[str, Any]) -> None:
        """CAN readings into the Sample's fields, by the policy (the MPPT is the better PV sensor)."""
        stale = self.policy.can_stale_s
        pv = self._can.get("pv")
        if pv is not None and t_s - pv[1] <= stale:
            (i, v), _ = pv
            kw["pv_current_a"] = i
            if math.isfinite(v):
                kw["pv_voltage_v"] = v
        b = self._can.get("battery")
        if self.policy.can_battery and "battery_voltage_v" not in kw and b is not None and t_s - b[1] <= stale:
            (v, i, rem), _ = b
            kw["battery_voltage_v"], kw["battery_current_a"] = v, i
            kw["battery_remaining_frac"] = rem

    def feed(self, t_s: float, name: str, fields: Any) -> Sample | None:
        """Apply one message at ``t_s``; the Sample that became ready before it, if any."""
        s = self.poll(t_s)
        self.update(t_s, name, fields)
        return s


_HANDLERS = {
    "HEARTBEAT": TelemetryAssembler._heartbeat,
    "EXTENDED_SYS_STATE": TelemetryAssembler._ext_sys_state,
    "BATTERY_STATUS": TelemetryAssembler._battery_status,
    "SYS_STATUS": TelemetryAssembler._sys_status,
    "ATTITUDE": TelemetryAssembler._attitude,
    "LOCAL_POSITION_NED": TelemetryAssembler._local_position,
    "SERVO_OUTPUT_RAW": TelemetryAssembler._servo_output_raw,
    "ACTUATOR_OUTPUT_STATUS": TelemetryAssembler._actuator_output_status,
    "ESC_STATUS": TelemetryAssembler._esc_status,
    "NAMED_VALUE_FLOAT": TelemetryAssembler._named_value_float,
    "GLOBAL_POSITION_INT": TelemetryAssembler._global_position_int,
    "GPS_RAW_INT": TelemetryAssembler._gps_raw_int,
    "SYSTEM_TIME": TelemetryAssembler._system_time,
    # not MAVLink: the CAN power readings, fed by the live link and the audit replay at their arrival
    "CAN_MPPT": TelemetryAssembler._can_mppt,
    "CAN_BATTERY": TelemetryAssembler._can_battery,
}
#: the MAVLink messages the assembler reads
MESSAGES = frozenset(n for n in _HANDLERS if not n.startswith("CAN_"))
