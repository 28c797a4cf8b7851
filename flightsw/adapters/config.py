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

import collections.abc
import dataclasses
import importlib
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

MODES = ("monitor", "advise", "active")
URL_SCHEMES = ("udpin://", "udpout://", "tcpin://", "tcpout://", "serial://", "udp://", "tcp://")


class ConfigError(ValueError):
    """A configuration value is wrong; the message starts with its dotted key."""

    def __init__(self, key: str, problem: str):
        self.key = key
        super().__init__(f"{key}: {problem}")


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
    # Speed caps: lowering one is the safe direction, so max_step limits raises only
    # (set by the service for the autopilot's speed parameters; see control.policy).
    step_limits_raise_only: bool = False

    def clamp(self, value: float, *, current: float | None = None, original: float | None = None) -> float:
        v = min(max(float(value), self.min), self.max)
        if current is not None and math.isfinite(self.max_step):
            lo = -math.inf if self.step_limits_raise_only else current - self.max_step
            v = min(max(v, lo), current + self.max_step)
        if original is not None and math.isfinite(self.max_frac) and original != 0.0:
            lo, hi = sorted((original * (1 - self.max_frac), original * (1 + self.max_frac)))
            v = min(max(v, lo), hi)
        return min(max(v, self.min), self.max)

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
        return out


# ---------------------------------------------------------------------------
# generic TOML -> frozen dataclass


def _check_type(value: Any, tp: Any, key: str) -> Any:
    """Coerce a TOML value to annotation ``tp`` or raise ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(key, f"expected {tp}, got {value!r}")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(key, f"expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(value, float) and not value.is_integer()):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        v = float(value)
        if math.isnan(v):
            raise ConfigError(key, "NaN is not allowed")
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected an array, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(key, f"expected {len(args)} values, got {len(value)}")
            items = [_check_type(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            a = args[0] if args else Any
            items = [_check_type(v, a, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin in (dict, collections.abc.Mapping) or tp in (dict, Mapping, collections.abc.Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"expected a table, got {value!r}")
        args = typing.get_args(tp)
        vt = args[1] if len(args) == 2 else Any
        return {k: _check_type(v, vt, f"{key}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"expected a table, got {value!r}")
        return _build(tp, value, key)
    if isinstance(tp, type) and issubclass(tp, (int, float, str)):  # enums etc.
        try:
            return tp(value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(key, str(exc)) from None
    return value


def _build(cls: type, table: Mapping[str, Any], section: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    kwargs = {}
    for k, v in table.items():
        key = f"{section}.{k}" if section else k
        if k not in names:
            raise ConfigError(key, f"unknown key (known: {', '.join(names)})")
        kwargs[k] = _check_type(v, hints.get(k, Any), key)
    for f in dataclasses.fields(cls):
        if (f.init and f.name not in kwargs and f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING):
            raise ConfigError(f"{section}.{f.name}" if section else f.name, "required key is missing")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        # The dataclass' own validation: name the offending key when it says which.
        msg = str(exc)
        bad = next((n for n in names if n in msg), None)
        raise ConfigError(f"{section}.{bad}" if bad else section, msg) from None


def build_params(cls: type, table: Mapping[str, Any] | None, section: str) -> Any:
    """Build frozen dataclass ``cls`` from a TOML table by field name and annotated type."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    return _build(cls, table or {}, section)


# ---------------------------------------------------------------------------
# the core's parameter classes, found lazily (they are built concurrently)

_PARAM_CLASSES = {
    "estimator": ("EstimatorParams", ("flightsw.estimation", "flightsw.estimation.estimator",
                                      "flightsw.estimation.params")),
    "monitor": ("MonitorParams", ("flightsw.ouq", "flightsw.ouq.monitor", "flightsw.ouq.params")),
    "policy": ("PolicyParams", ("flightsw.control.policy", "flightsw.control", "flightsw.control.params")),
}


def param_class(section: str) -> type | None:
    """The core dataclass for ``section`` (estimator | monitor | policy), or None if not importable."""
    name, modules = _PARAM_CLASSES[section]
    for m in modules:
        try:
            mod = importlib.import_module(m)
        except ImportError:
            continue
        cls = getattr(mod, name, None)
        if cls is not None:
            return cls
    return None


def core_params(settings: Settings, section: str) -> Any:
    """Instance of the core's parameter dataclass for ``section`` from the config table."""
    cls = param_class(section)
    table = getattr(settings, section)
    if cls is None:
        if table:
            raise ConfigError(section, f"the core's {_PARAM_CLASSES[section][0]} is not available to check "
                                       f"these keys: {', '.join(table)}")
        return None
    return build_params(cls, table, section)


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


def _validate(s: Settings) -> None:
    c = s.connection
    if not any(c.url.startswith(p) for p in URL_SCHEMES):
        raise ConfigError("connection.url", f"{c.url!r} is not a MAVSDK URL (udpin://HOST:PORT, "
                                            "udpout://, tcpin://, tcpout://, serial:///dev/ttyX:BAUD)")
    if c.autopilot not in ("auto", "px4", "ardupilot"):
        raise ConfigError("connection.autopilot", f"must be auto, px4 or ardupilot, not {c.autopilot!r}")
    for k in ("system_wait_s", "telemetry_rate_hz", "param_timeout_s", "command_timeout_s",
              "heartbeat_timeout_s", "mission_timeout_s"):
        if not getattr(c, k) > 0:
            raise ConfigError(f"connection.{k}", f"must be > 0, got {getattr(c, k)}")
    if c.max_concurrent_calls < 1:
        raise ConfigError("connection.max_concurrent_calls", "must be >= 1")
    if c.executor_workers < c.max_concurrent_calls + 4:
        raise ConfigError("connection.executor_workers",
                          f"must be >= max_concurrent_calls + 4 (= {c.max_concurrent_calls + 4}) so "
                          "pending param calls cannot starve telemetry getters")
    if c.pv_current_sign not in (1.0, -1.0):
        raise ConfigError("connection.pv_current_sign", "must be 1 or -1")
    if s.can.channel:
        from flightsw.adapters.can_bus import parse_channel  # local: python-can only when CAN is used
        try:
            parse_channel(s.can.channel)
        except ValueError as exc:
            raise ConfigError("can.channel", str(exc)) from None
    if not 0 <= s.can.node_id <= 127:
        raise ConfigError("can.node_id", "must be in 0..127")
    if s.service.mode not in MODES:
        raise ConfigError("service.mode", f"must be one of {', '.join(MODES)}, not {s.service.mode!r}")
    if not (math.isfinite(s.service.margin_period_s) and s.service.margin_period_s >= 0):
        raise ConfigError("service.margin_period_s", "must be a finite number >= 0")
    for k in ("status_interval_s", "ground_report_interval_s"):
        if not getattr(s.service, k) > 0:
            raise ConfigError(f"service.{k}", "must be > 0")
    if not (math.isfinite(s.service.speed_floor_m_s) and s.service.speed_floor_m_s > 0):
        raise ConfigError("service.speed_floor_m_s", f"must be a finite number > 0, got {s.service.speed_floor_m_s}")
    if s.journal.synchronous.upper() not in ("FULL", "NORMAL", "EXTRA"):
        raise ConfigError("journal.synchronous", f"must be FULL or NORMAL, not {s.journal.synchronous!r}")
    if not s.journal.path:
        raise ConfigError("journal.path", "must not be empty")
    if s.write.retries < 0:
        raise ConfigError("write.retries", "must be >= 0")
    for name, b in s.bounds.items():
        if not (math.isfinite(b.min) and math.isfinite(b.max)) or b.min > b.max:
            raise ConfigError(f"bounds.{name}", f"need finite min <= max, got min={b.min} max={b.max}")
        if not b.max_step > 0:
            raise ConfigError(f"bounds.{name}.max_step", "must be > 0")
        if not b.max_frac > 0:
            raise ConfigError(f"bounds.{name}.max_frac", "must be > 0")
        if len(name) > 16:
            raise ConfigError(f"bounds.{name}", "MAVLink parameter names have at most 16 characters")


_SECTIONS = {"connection": ConnectionConfig, "can": CanConfig, "service": ServiceConfig,
             "journal": JournalConfig, "write": WriteConfig}


def settings_from_mapping(data: Mapping[str, Any], *, source: str = "<mapping>",
                          check_core: bool = True) -> Settings:
    """Validate a parsed TOML document (merged over the defaults)."""
    merged = _deep_merge(tomllib.loads(default_text()), data)
    kw: dict[str, Any] = {"source": source}
    for sec, value in merged.items():
        if sec in _SECTIONS:
            if not isinstance(value, Mapping):
                raise ConfigError(sec, "must be a table")
            kw[sec] = _build(_SECTIONS[sec], value, sec)
        elif sec in ("estimator", "monitor", "policy"):
            if not isinstance(value, Mapping):
                raise ConfigError(sec, "must be a table")
            kw[sec] = dict(value)
        elif sec == "bounds":
            if not isinstance(value, Mapping):
                raise ConfigError(sec, "must be a table")
            kw["bounds"] = {n: _check_type(b, Bound, f"bounds.{n}") for n, b in value.items()}
        else:
            raise ConfigError(sec, "unknown section (known: connection, can, service, journal, write, "
                                   "estimator, monitor, policy, bounds)")
    s = Settings(**kw)
    _validate(s)
    if check_core:
        for sec in ("estimator", "monitor", "policy"):
            core_params(s, sec)
    return s


def load_settings(path: str | Path | None = None, *, check_core: bool = True) -> Settings:
    """Defaults, overridden by the TOML file at ``path`` when given."""
    if path is None:
        return settings_from_mapping({}, source="<defaults>", check_core=check_core)
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(str(p), f"cannot read: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), f"not valid TOML: {exc}") from None
    return settings_from_mapping(data, source=str(p), check_core=check_core)
