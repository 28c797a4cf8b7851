"""Service configuration: one TOML file, validated at start.

Every error is a :class:`ConfigError` whose message starts with the dotted key
at fault (``connection.url: ...``), so an operator can fix the file from the
message alone.  Unknown keys are errors too: a misspelt safety limit must not
be silently ignored.

The defaults live in ``flightsw/config/default.toml`` (``flightsw config
--print-default``); a user file only needs the keys it changes.  The
``[estimator]``, ``[monitor]`` and ``[policy]`` tables are handed to the core's
frozen parameter dataclasses by field name and type (:func:`build_params`), so
this module does not depend on their exact fields.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from flightsw.records import finite_number
from flightsw.schema import Schema, SchemaError, show as _show

MODES = ("monitor", "advise", "active")
URL_SCHEMES = ("udpin://", "udpout://", "tcpin://", "tcpout://", "serial://", "udp://", "tcp://")


class ConfigError(SchemaError):
    """One or more configuration values are wrong; each line of the message starts with its dotted key.

    ``problems`` is the list of ``(key, problem)``; ``key`` is the first one's.  Validation
    collects every problem of a file before raising, so one run of ``config --check`` lists them all.
    """


@dataclass(frozen=True)
class ConnectionConfig:
    """MAVLink link through MAVSDK."""
    url: str = "udpin://127.0.0.1:14540"
    autopilot: str = "auto"             # auto | px4 | ardupilot
    system_wait_s: float = 30.0         # wait for the autopilot's first HEARTBEAT
    telemetry_rate_hz: float = 10.0     # rate asked for battery / position / attitude; samples at most this often
    param_timeout_s: float = 3.0        # one param get or set, including MAVSDK's own retries
    command_timeout_s: float = 5.0
    max_concurrent_calls: int = 2       # param / command calls in flight at once
    executor_workers: int = 16          # threads for MAVSDK's blocking calls
    heartbeat_timeout_s: float = 3.0    # link declared lost after this long without HEARTBEAT
    main_battery_id: int = 0            # BATTERY_STATUS id of the flight battery
    pv_battery_id: int = -1             # BATTERY_STATUS id reporting the PV/MPPT output (-1: none)
    pv_current_sign: float = 1.0        # multiply that instance's current to get "positive into the bus"
    n_motors: int = 0                   # 0: take the vehicle's rotor count
    mission_timeout_s: float = 20.0     # one whole mission upload or download (MAVSDK retries included)


@dataclass(frozen=True)
class CanConfig:
    """DroneCAN power sensors (MPPT, smart battery)."""
    channel: str = ""                   # "" = no CAN; "virtual:0", "socketcan:can0", "slcan:/dev/ttyACM0@1000000"
    node_id: int = 0                    # accept only this source node (0: any)
    stale_s: float = 3.0                # CAN values older than this are not used
    use_battery_info: bool = False      # also take battery V/I from BatteryInfo when MAVLink has none


@dataclass(frozen=True)
class ServiceConfig:
    mode: str = "monitor"               # monitor | advise | active
    vehicle: str = "brunel-quadrotor"   # shipped vehicle name or TOML path (overridden by --vehicle)
    restore_on_exit: bool = True        # put the saved originals back at clean shutdown
    status_line: bool = True
    status_interval_s: float = 1.0
    ground_report_interval_s: float = 1.0   # NAMED_VALUE_FLOAT period
    ground_reports: bool = True
    min_write_interval_s: float = 2.0   # never two retune transactions closer than this
    margin_period_s: float = 1.0        # OUQ margin at most this often (vehicle time); carried forward between
    command_speed: bool = True          # active: MAV_CMD_DO_CHANGE_SPEED to the new cap after verified speed writes
    speed_floor_m_s: float = 1.0        # never command a live speed below this [m/s]
    retime_mission: bool = False        # active: also re-time the vehicle's mission on LIMIT_SPEED


@dataclass(frozen=True)
class JournalConfig:
    path: str = "flightsw-journal.sqlite"
    synchronous: str = "FULL"           # FULL | NORMAL
    flush_interval_s: float = 1.0       # steps are committed in one transaction per interval


@dataclass(frozen=True)
class WriteConfig:
    """How a parameter write is verified."""
    verify_rel_tol: float = 1e-5        # read-back vs requested (float32 rounding on the autopilot)
    verify_abs_tol: float = 1e-6
    retries: int = 1                    # extra attempts of one write before the transaction rolls back
    allow_unlisted: bool = False        # write parameters that have no [bounds] entry


@dataclass(frozen=True)
class Bound:
    """Safety envelope of one autopilot parameter, in the autopilot's own unit."""
    min: float
    max: float
    max_step: float = math.inf          # largest change of one write
    max_frac: float = math.inf          # largest change relative to the saved original, |v/orig - 1|
    # Lowering is the safe direction, so max_step limits raises only (set from the parameter
    # table's safe_direction by flightsw.service.effective_bounds; see control.write_plan).
    step_limits_raise_only: bool = False

    def contains(self, value: float) -> bool:
        return self.min <= value <= self.max


@dataclass(frozen=True)
class Settings:
    connection: ConnectionConfig = ConnectionConfig()
    can: CanConfig = CanConfig()
    service: ServiceConfig = ServiceConfig()
    journal: JournalConfig = JournalConfig()
    write: WriteConfig = WriteConfig()
    estimator: Mapping[str, Any] = field(default_factory=dict)
    monitor: Mapping[str, Any] = field(default_factory=dict)
    policy: Mapping[str, Any] = field(default_factory=dict)
    endurance: Mapping[str, Any] = field(default_factory=dict)
    bounds: Mapping[str, Bound] = field(default_factory=dict)
    source: str = "<defaults>"

    def with_overrides(self, **sections: Mapping[str, Any]) -> "Settings":
        """Settings with some keys replaced, e.g. ``with_overrides(service={"mode": "active"})``."""
        out = self
        for sec, values in sections.items():
            cur = getattr(out, sec)
            if dataclasses.is_dataclass(cur):
                new = _build(type(cur), {**dataclasses.asdict(cur), **values}, sec)
            elif sec == "bounds":
                new = dict(cur)
                for n, b in values.items():
                    base = dataclasses.asdict(cur[n]) if n in cur else {}
                    new[n] = b if isinstance(b, Bound) else _check_type({**base, **b}, Bound, f"bounds.{n}")
            else:
                new = {**cur, **values}
            out = dataclasses.replace(out, **{sec: new})
        _validate(out)  # an override is held to the same limits as the file
        return out


# ---------------------------------------------------------------------------
# TOML -> frozen dataclass: the one schema mechanism (flightsw.schema)

def _check_type(value: Any, tp: Any, key: str) -> Any:
    """Coerce a TOML value to annotation ``tp`` or raise ConfigError naming ``key``."""
    return SCHEMA.coerce(value, tp, key)


def _build(cls: type, table: Mapping[str, Any], section: str) -> Any:
    """``cls(**table)`` with every key checked; one ConfigError listing all the bad keys."""
    return SCHEMA.build(cls, table, section)


def build_params(cls: type, table: Mapping[str, Any] | None, section: str) -> Any:
    """Build frozen dataclass ``cls`` from a TOML table by field name and annotated type."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    return _build(cls, table or {}, section)


# ---------------------------------------------------------------------------
# the core's parameter classes


def param_class(section: str) -> type:
    """The core dataclass for ``section`` (estimator | monitor | policy | endurance)."""
    if section == "estimator":
        from flightsw.estimation import EstimatorParams
        return EstimatorParams
    if section == "monitor":
        from flightsw.ouq import MonitorParams
        return MonitorParams
    if section == "policy":
        from flightsw.control.policy import PolicyParams
        return PolicyParams
    if section == "endurance":
        from flightsw.endurance.live import LiveEnduranceParams
        return LiveEnduranceParams
    raise ConfigError(section, "not a core section (estimator, monitor, policy, endurance)")


def core_params(settings: Settings, section: str) -> Any:
    """Instance of the core's parameter dataclass for ``section`` from the config table."""
    return build_params(param_class(section), getattr(settings, section), section)


# ---------------------------------------------------------------------------
# loading and validation


def default_text() -> str:
    return resources.files("flightsw").joinpath("config/default.toml").read_text()


def _deep_merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


#: Valid range of every numeric key of the dataclass sections: (low, high, low_exclusive), inclusive high.
#: Timeouts and rates are finite and bounded above, thread and call counts small: a value out of these
#: cannot switch a safety function off (an infinite heartbeat timeout never declares the link lost)
#: or exhaust the host (a huge executor_workers spawns threads until the kernel kills the process).
LIMITS: dict[str, tuple[float, float, bool]] = {
    "connection.system_wait_s": (0.0, 3600.0, True),
    "connection.telemetry_rate_hz": (0.0, 200.0, True),
    "connection.param_timeout_s": (0.0, 60.0, True),
    "connection.command_timeout_s": (0.0, 120.0, True),
    "connection.max_concurrent_calls": (1, 16, False),
    "connection.executor_workers": (5, 64, False),
    "connection.heartbeat_timeout_s": (0.0, 60.0, True),
    "connection.main_battery_id": (0, 255, False),
    "connection.pv_battery_id": (-1, 255, False),
    "connection.n_motors": (0, 32, False),
    "connection.mission_timeout_s": (0.0, 600.0, True),
    "can.node_id": (0, 127, False),
    "can.stale_s": (0.0, 60.0, True),
    "service.status_interval_s": (0.0, 3600.0, True),
    "service.ground_report_interval_s": (0.0, 3600.0, True),
    "service.min_write_interval_s": (0.0, 3600.0, False),
    "service.margin_period_s": (0.0, 60.0, False),
    "service.speed_floor_m_s": (0.0, 100.0, True),
    "journal.flush_interval_s": (0.0, 60.0, True),
    "write.verify_rel_tol": (0.0, 0.1, True),
    "write.verify_abs_tol": (0.0, 0.1, True),
    "write.retries": (0, 10, False),
}
#: Largest magnitude of a [bounds] min / max / max_step (autopilot units; WPNAV_SPEED's 2000 cm/s is the largest shipped).
BOUND_MAGNITUDE_MAX = 1e6
#: Largest [bounds] max_frac (a change of 100 x the original); inf = no limit.
BOUND_MAX_FRAC_MAX = 100.0


def _range_problem(v: float, lo: float, hi: float, lo_open: bool) -> str | None:
    """Why ``v`` is outside [lo, hi] (or (lo, hi] with ``lo_open``), or None."""
    if not finite_number(v):  # also an integer beyond float range
        return f"must be a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {_show(v)}"
    if (v <= lo if lo_open else v < lo) or v > hi:
        return f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {_show(v)}"
    return None


def _bound_problems(name: str, b: Bound, known: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Problems of one [bounds] entry; ``known``: the autopilots' own parameter specs by name."""
    out: list[tuple[str, str]] = []
    key = f"bounds.{name}"
    if not name or len(name) > 16 or not all(ch.isascii() and (ch.isalnum() or ch == "_") for ch in name):
        out.append((key, "a MAVLink parameter name: 1 to 16 characters A-Z, 0-9, _"))
    ok = True
    for f in ("min", "max"):
        v = getattr(b, f)
        if not (math.isfinite(v) and abs(v) <= BOUND_MAGNITUDE_MAX):
            out.append((f"{key}.{f}", f"must be finite with |{f}| <= {BOUND_MAGNITUDE_MAX:g}, got {v!r}"))
            ok = False
    if ok and b.min > b.max:
        out.append((key, f"need min <= max, got min={b.min} max={b.max}"))
        ok = False
    spec = known.get(name)
    if spec is None:
        out.append((key, f"{name} is not a parameter of the PX4 or ArduPilot table "
                         "(flightsw/control/autopilot_params.py); a bound for it would never apply"))
    elif ok:
        if spec.lo >= 0 and b.min < 0:
            out.append((f"{key}.min", f"must be >= 0 ({name} is never negative), got {b.min!r}"))
        elif b.max < spec.lo or b.min > spec.hi:
            out.append((key, f"[{b.min:g}, {b.max:g}] does not overlap the autopilot's range "
                             f"[{spec.lo:g}, {spec.hi:g}] {spec.unit}"))
    if not (b.max_step == math.inf or (b.max_step > 0 and b.max_step <= BOUND_MAGNITUDE_MAX)):
        out.append((f"{key}.max_step", f"must be in (0, {BOUND_MAGNITUDE_MAX:g}] (omit it for no limit), "
                                       f"got {b.max_step!r}"))
    if not (b.max_frac == math.inf or (b.max_frac > 0 and b.max_frac <= BOUND_MAX_FRAC_MAX)):
        out.append((f"{key}.max_frac", f"must be in (0, {BOUND_MAX_FRAC_MAX:g}] (omit it for no limit), "
                                       f"got {b.max_frac!r}"))
    return out


def _known_param_specs() -> dict[str, Any]:
    """The PX4 and ArduPilot parameter specs of the one parameter table, by name."""
    from flightsw.control.autopilot_params import table
    return {s.name: s for ap in ("px4", "ardupilot") for s in table(ap)}


def _mavsdk_url(url: str) -> str | None:
    if any(url.startswith(p) for p in URL_SCHEMES):
        return None
    return (f"{url!r} is not a MAVSDK URL (udpin://HOST:PORT, udpout://, tcpin://, tcpout://, "
            "serial:///dev/ttyX:BAUD)")


def _can_channel(channel: str) -> str | None:
    if not channel:
        return None  # no CAN
    from flightsw.adapters.can_bus import parse_channel  # local: python-can only when CAN is used
    try:
        parse_channel(channel)
    except ValueError as exc:
        return str(exc)
    return None


def _journal_path(path: str) -> str | None:
    if not path:
        return "must not be empty"
    return "must not contain a NUL character" if "\0" in path else None


def _limit(lo: float, hi: float, lo_open: bool):
    return lambda v: _range_problem(v, lo, hi, lo_open)


_SECTIONS = {"connection": ConnectionConfig, "can": CanConfig, "service": ServiceConfig,
             "journal": JournalConfig, "write": WriteConfig}

#: The rules of one key each, by section class and key: the LIMITS ranges and the choices.
CHECKS: dict[type, dict[str, Any]] = {
    cls: {key.split(".")[1]: _limit(*LIMITS[key]) for key in LIMITS if key.split(".")[0] == sec}
    for sec, cls in _SECTIONS.items()}
CHECKS[ConnectionConfig].update(
    url=_mavsdk_url,
    autopilot=lambda v: None if v in ("auto", "px4", "ardupilot") else f"must be auto, px4 or ardupilot, not {v!r}",
    pv_current_sign=lambda v: None if v in (1.0, -1.0) else "must be 1 or -1")
CHECKS[CanConfig]["channel"] = _can_channel
CHECKS[ServiceConfig]["mode"] = lambda v: None if v in MODES else f"must be one of {', '.join(MODES)}, not {v!r}"
CHECKS[JournalConfig].update(
    synchronous=lambda v: None if v.upper() in ("FULL", "NORMAL", "EXTRA") else f"must be FULL or NORMAL, not {v!r}",
    path=_journal_path)


def _connection_problems(c: ConnectionConfig):
    """The [connection] rules across keys."""
    if c.executor_workers < c.max_concurrent_calls + 4:
        yield "executor_workers", (f"must be >= max_concurrent_calls + 4 (= {c.max_concurrent_calls + 4}) so "
                                   "pending param calls cannot starve telemetry getters")
    if c.main_battery_id == c.pv_battery_id:
        yield "pv_battery_id", f"must differ from main_battery_id ({c.main_battery_id})"


#: The service config's schema: coercion by annotation, unknown keys refused, the one-key rules above
#: and the [connection] rules across keys, every problem at once.  [bounds] is checked by _validate
#: against the autopilots' parameter table.
SCHEMA = Schema(checks=CHECKS, invariants={ConnectionConfig: (_connection_problems,)}, error=ConfigError)


def _validate(s: Settings) -> None:
    """The [bounds] entries against the parameter table; one ConfigError listing all the problems."""
    out: list[tuple[str, str]] = []
    known = _known_param_specs() if s.bounds else {}
    for name, b in s.bounds.items():
        out.extend(_bound_problems(name, b, known))
    if out:
        raise ConfigError("", problems=out)


#: the core's parameter tables, by field name of their dataclass (param_class)
_CORE_SECTIONS = ("estimator", "monitor", "policy", "endurance")


def settings_from_mapping(data: Mapping[str, Any], *, source: str = "<mapping>",
                          check_core: bool = True) -> Settings:
    """Validate a parsed TOML document (merged over the defaults); one ConfigError lists every problem."""
    if not isinstance(data, Mapping):
        raise ConfigError("(top level)", f"expected a table, got {type(data).__name__}")
    merged = _deep_merge(tomllib.loads(default_text()), data)
    kw: dict[str, Any] = {"source": source}
    errors: list[ConfigError] = []
    for sec, value in merged.items():
        if sec not in _SECTIONS and sec not in _CORE_SECTIONS + ("bounds",):
            errors.append(ConfigError(str(sec) or '""', "unknown section (known: connection, can, service, journal, "
                                                "write, estimator, monitor, policy, endurance, bounds)"))
            continue
        if not isinstance(value, Mapping):
            errors.append(ConfigError(sec, "must be a table"))
            continue
        try:
            if sec in _SECTIONS:
                kw[sec] = _build(_SECTIONS[sec], value, sec)
            elif sec == "bounds":
                bounds, bad = {}, []
                for n, b in value.items():
                    try:
                        bounds[n] = _check_type(b, Bound, f"bounds.{n}")
                    except ConfigError as exc:
                        bad.append(exc)
                if bad:
                    raise ConfigError.combine(bad)
                kw["bounds"] = bounds
            else:
                kw[sec] = dict(value)
        except ConfigError as exc:
            errors.append(exc)  # the section's defaults stand in, so the others are still checked
    s = Settings(**kw)
    try:
        _validate(s)
    except ConfigError as exc:
        errors.append(exc)
    if check_core:
        for sec in _CORE_SECTIONS:
            if sec in kw:
                try:
                    core_params(s, sec)
                except ConfigError as exc:
                    errors.append(exc)
    if errors:
        raise ConfigError.combine(errors)
    return s


def load_settings(path: str | Path | None = None, *, check_core: bool = True) -> Settings:
    """Defaults, overridden by the TOML file at ``path`` when given."""
    if path is None:
        return settings_from_mapping({}, source="<defaults>", check_core=check_core)
    from flightsw.userfiles import UserFileError, load_document
    p = Path(path)
    try:
        data = load_document(p, "toml")
    except UserFileError as exc:
        raise ConfigError(str(p), str(exc)) from None
    return settings_from_mapping(data, source=str(p), check_core=check_core)
