"""Shared pieces of the log readers: the report and the sample merger.

A log holds many message streams at different rates (battery at 1-10 Hz,
attitude at 10-50 Hz, ESC telemetry, ...).  :class:`SampleMerger` keeps the
last known value of every :class:`~flightsw.records.Sample` field with the log
time it arrived, and builds a Sample on each *trigger* (a battery message).
Values older than ``stale_after_s`` are left out (``None``) rather than carried
forward indefinitely, and the report counts how often that happened.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Iterator, Mapping

from flightsw.records import Sample

#: Sample fields a log can provide (everything except t_s and source).
SAMPLE_FIELDS: tuple[str, ...] = (
    "battery_voltage_v",
    "battery_current_a",
    "battery_remaining_frac",
    "pv_current_a",
    "pv_voltage_v",
    "motor_duty",
    "rotor_speed_rad_s",
    "esc_current_a",
    "position_ned_m",
    "velocity_ned_m_s",
    "attitude_rpy_rad",
    "airspeed_m_s",
    "irradiance_w_m2",
)

#: What each missing field costs the replay; used in the report's wording.
FIELD_CONSEQUENCE: dict[str, str] = {
    "battery_voltage_v": "no bus voltage: power cannot be computed from the battery",
    "battery_current_a": "no battery current: the power balance I_b = I_a - I_PV is unobserved",
    "battery_remaining_frac": "no state of charge reported",
    "pv_current_a": "no PV channel: P_g / I_PV comes from the model only, not measured",
    "pv_voltage_v": "no PV voltage: MPPT operating point unobserved",
    "motor_duty": "no motor outputs: P_c cannot be split per motor from duty",
    "rotor_speed_rad_s": "no ESC rotor speed: P_c from Eq. (15) unavailable",
    "esc_current_a": "no ESC currents",
    "position_ned_m": "no local position",
    "velocity_ned_m_s": "no velocity: speed-dependent drag power and certified speed unavailable",
    "attitude_rpy_rad": "no attitude: PV incidence angle unknown",
    "airspeed_m_s": "no airspeed sensor (ground speed used instead when available)",
    "irradiance_w_m2": "no irradiance sensor",
}


class LogFormatError(ValueError):
    """The file is not a log this package can read; names the problem."""


@dataclass
class LogReport:
    """What a reader found in one log: fields present and missing, and where it stopped.

    Filled while the reader's iterator runs; final once it is exhausted.

    Attributes:
        path: the log file.
        format: "tlog", "dataflash", "ulog", "truth", "csv".
        clock: what ``t_s`` means ("tlog timestamp since first message",
            "autopilot boot time", ...).
        file_size_bytes / bytes_read: how far the reader got.
        messages_read: messages (or CSV rows) decoded, all types.
        bad_messages: undecodable records skipped (bad CRC, bad row, ...).
        message_counts: messages read per type.
        samples: Samples yielded.
        t_first_s / t_last_s: log time of the first / last Sample.
        fields_present: Sample fields that were non-None at least once.
        fields_missing: field -> why it is missing (never reported by the log).
        stale_drops: field -> how many Samples left it out because its last
            value was older than ``stale_after_s``.
        sources: field -> the log messages it was read from.
        complete: True when the reader reached a clean end of file.
        stopped_at: where reading ended ("byte 12345 of 20000", "line 17").
        stop_reason: why ("end of file", "truncated record", "corrupt ...").
        params: autopilot parameters found in the log (last value per name).
        autopilot: "px4", "ardupilot" or "" when the log does not say.
        notes: anything else worth telling the user.
    """

    path: str
    format: str
    clock: str = ""
    file_size_bytes: int = 0
    bytes_read: int = 0
    messages_read: int = 0
    bad_messages: int = 0
    message_counts: dict[str, int] = field(default_factory=dict)
    samples: int = 0
    t_first_s: float | None = None
    t_last_s: float | None = None
    fields_present: list[str] = field(default_factory=list)
    fields_missing: dict[str, str] = field(default_factory=dict)
    stale_drops: dict[str, int] = field(default_factory=dict)
    sources: dict[str, list[str]] = field(default_factory=dict)
    complete: bool = False
    stopped_at: str = ""
    stop_reason: str = ""
    params: dict[str, float] = field(default_factory=dict)
    autopilot: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        if self.t_first_s is None or self.t_last_s is None:
            return 0.0
        return self.t_last_s - self.t_first_s

    @property
    def readable(self) -> bool:
        """True when at least one Sample came out of the log."""
        return self.samples > 0

    def count(self, msg_type: str) -> None:
        self.messages_read += 1
        self.message_counts[msg_type] = self.message_counts.get(msg_type, 0) + 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["duration_s"] = self.duration_s
        return d


class SampleMerger:
    """Carry the last known value of each Sample field and build Samples on triggers.

    ``update(t_s, field, value, msg_type)`` records a value.  ``trigger(t_s)``
    asks for a Sample at ``t_s`` (a battery message); the Sample is built by
    ``poll(t)`` once a message later than ``t_s + settle_s`` arrives (or by
    ``flush()`` at the end), so the other messages of the same telemetry tick
    (the PV channel sent right after the main battery) are in it.  Values
    older than ``stale_after_s`` are left out (None) and counted in
    ``report.stale_drops``.  ``max_gap_s``: when no Sample was built for that
    long, ``poll`` builds one anyway (logs without a battery stream still
    replay what they have); 0 disables.  ``min_interval_s`` rate-limits.
    """

    __slots__ = ("_values", "_times", "stale_after_s", "max_gap_s", "report", "source",
                 "last_emit_t_s", "_present", "min_interval_s", "first_t_s", "settle_s", "pending_t_s")

    def __init__(self, report: LogReport, source: str, *, stale_after_s: float = 2.0,
                 max_gap_s: float = 2.0, min_interval_s: float = 0.0, settle_s: float = 0.02) -> None:
        if not (stale_after_s > 0):
            raise ValueError(f"stale_after_s must be > 0, got {stale_after_s!r}")
        if not (max_gap_s >= 0 and min_interval_s >= 0 and settle_s >= 0):
            raise ValueError("max_gap_s, min_interval_s and settle_s must be >= 0")
        self._values: dict[str, Any] = {}
        self._times: dict[str, float] = {}
        self._present: set[str] = set()
        self.stale_after_s = float(stale_after_s)
        self.max_gap_s = float(max_gap_s)
        self.min_interval_s = float(min_interval_s)
        self.settle_s = float(settle_s)
        self.report = report
        self.source = source
        self.last_emit_t_s: float | None = None
        self.first_t_s: float | None = None
        self.pending_t_s: float | None = None

    def update(self, t_s: float, name: str, value: Any, msg_type: str) -> None:
        if value is None:
            return
        if self.first_t_s is None:
            self.first_t_s = t_s
        self._values[name] = value
        self._times[name] = t_s
        if name not in self._present:
            self._present.add(name)
            self.report.sources.setdefault(name, [])
        src = self.report.sources[name]
        if msg_type not in src:
            src.append(msg_type)

    def forget(self, name: str) -> None:
        """Drop a field (its source said "unknown")."""
        self._values.pop(name, None)
        self._times.pop(name, None)

    def value(self, name: str) -> Any:
        return self._values.get(name)

    def trigger(self, t_s: float) -> None:
        """Ask for a Sample at ``t_s`` (merged with messages up to ``t_s + settle_s``)."""
        if self.pending_t_s is None:
            self.pending_t_s = t_s

    def poll(self, t_s: float) -> Sample | None:
        """Call before handling a message at ``t_s``: the pending Sample once settled, or a gap Sample."""
        p = self.pending_t_s
        if p is not None:
            if t_s - p > self.settle_s:
                self.pending_t_s = None
                return self.emit(p)
            return None
        if self.max_gap_s > 0:
            ref = self.last_emit_t_s if self.last_emit_t_s is not None else self.first_t_s
            if ref is not None and t_s - ref >= self.max_gap_s:
                return self.emit(t_s)
        return None

    def flush(self) -> Sample | None:
        """The pending Sample at the end of the log, if any."""
        p = self.pending_t_s
        if p is None:
            return None
        self.pending_t_s = None
        return self.emit(p)

    def emit(self, t_s: float) -> Sample | None:
        """A Sample at ``t_s`` from the fresh values, or None when rate-limited or empty."""
        last = self.last_emit_t_s
        if last is not None and (t_s - last < self.min_interval_s or t_s <= last):
            return None
        kw: dict[str, Any] = {}
        stale = self.stale_after_s
        for name, value in self._values.items():
            age = t_s - self._times[name]
            if age <= stale:
                kw[name] = value
            else:
                drops = self.report.stale_drops
                drops[name] = drops.get(name, 0) + 1
        if not kw:
            return None
        self.last_emit_t_s = t_s
        rep = self.report
        rep.samples += 1
        if rep.t_first_s is None:
            rep.t_first_s = t_s
        rep.t_last_s = t_s
        return Sample(t_s=t_s, source=self.source, **kw)

    def finish(self) -> None:
        """Fill fields_present / fields_missing in the report."""
        rep = self.report
        rep.fields_present = [f for f in SAMPLE_FIELDS if f in self._present]
        rep.fields_missing = {f: FIELD_CONSEQUENCE[f] for f in SAMPLE_FIELDS if f not in self._present}


def file_size(path: str | os.PathLike) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


ParamsCallback = Callable[[Mapping[str, float]], None]


class LogReader:
    """Base class: ``samples()`` iterates Samples in log time; ``report`` says what was found.

    Subclasses implement ``_iterate()``.  ``samples()`` never raises on bad
    data inside the file: it ends the iteration and records ``stop_reason``.
    ``on_params`` (optional) is called with new/changed autopilot parameters
    as they appear in the log, before the next Sample.
    """

    format = ""

    def __init__(self, path: str | os.PathLike, *, motor_count: int | None = None,
                 stale_after_s: float = 2.0, max_gap_s: float = 2.0, min_interval_s: float = 0.0,
                 settle_s: float = 0.02, on_params: ParamsCallback | None = None) -> None:
        self.path = os.fspath(path)
        if not os.path.exists(self.path):
            raise FileNotFoundError(f"log file not found: {self.path}")
        if motor_count is not None and motor_count < 1:
            raise ValueError(f"motor_count must be >= 1, got {motor_count}")
        self.motor_count = motor_count
        self.on_params = on_params
        self.report = LogReport(path=self.path, format=self.format, file_size_bytes=file_size(self.path))
        self.merger = SampleMerger(self.report, self.format, stale_after_s=stale_after_s,
                                   max_gap_s=max_gap_s, min_interval_s=min_interval_s, settle_s=settle_s)
        self._used = False

    def _iterate(self) -> Iterator[Sample]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _params(self, new: Mapping[str, float]) -> None:
        changed = {k: v for k, v in new.items() if self.report.params.get(k) != v}
        if not changed:
            return
        self.report.params.update(changed)
        if self.on_params is not None:
            self.on_params(changed)

    def samples(self) -> Iterator[Sample]:
        if self._used:
            raise RuntimeError("a LogReader iterates once; open the log again to re-read it")
        self._used = True
        rep = self.report
        try:
            yield from self._iterate()
        except GeneratorExit:
            rep.stop_reason = rep.stop_reason or "reading stopped by the caller"
            raise
        except LogFormatError as exc:
            rep.complete = False
            rep.stop_reason = str(exc)
            rep.stopped_at = rep.stopped_at or "at open"
        except Exception as exc:  # garbage mid-file must not escape: report it
            rep.complete = False
            rep.stop_reason = f"corrupt data: {type(exc).__name__}: {exc}"
            if not rep.stopped_at:
                rep.stopped_at = f"after {rep.messages_read} messages"
        finally:
            self.merger.finish()
            if not rep.stop_reason:
                rep.stop_reason = "end of file"
            if rep.samples == 0:
                rep.notes.append("no sample could be built from this file")

    def __iter__(self) -> Iterator[Sample]:
        return self.samples()


def duty_from_outputs(values: list[float], count: int | None) -> tuple[float, ...] | None:
    """Normalized motor outputs in [0, 1] from PWM [us] or normalized actuator values.

    PWM values (> 3) map 1000..2000 us to 0..1; normalized values in [-1, 1]
    are clipped to [0, 1] (motors do not run backwards on these vehicles).
    Channels reporting 0 / NaN beyond ``count`` are dropped.  With ``count``
    None, the leading run of active channels is used.
    """
    out: list[float] = []
    for v in values:
        if v is None or not math.isfinite(v):
            out.append(math.nan)
            continue
        if v > 3.0:
            d = (v - 1000.0) / 1000.0
        else:
            d = v
        out.append(min(1.0, max(0.0, d)))
    if count is None:
        n = 0
        for v in values:
            if v is None or not math.isfinite(v) or v == 0:
                break
            n += 1
        count = n
    if count <= 0:
        return None
    out = out[:count]
    if len(out) < count or all(math.isnan(x) for x in out):
        return None
    return tuple(out)
