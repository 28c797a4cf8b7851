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
from collections import deque
from dataclasses import asdict, dataclass, field
from itertools import islice
from typing import Any, Callable, Iterator, Mapping

from flightsw.records import Sample
# impossible values are masked and outputs become duty as the live link does (one policy): re-exported here
from flightsw.telemetry.assembler import PLAUSIBLE_RANGE, mask_absurd  # noqa: F401
from flightsw.telemetry.conventions import duty_from_outputs  # noqa: F401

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
        skipped: why -> how many were skipped (each key names its unit: records, rows, bytes);
            the counts are also in ``bad_messages``.
        clock_steps: one entry per clock step found (``LogClock``): ``at_s`` the log time where
            the new segment starts, ``step_s`` the jump of the log's own clock, ``spliced_gap_s``
            the gap left in log time.  ``segments`` = len + 1.
        timestamps_repaired: records kept whose own timestamp was out of line with their
            neighbours; they were placed between them (``LogClock``).
        masked_values: field -> values set to NaN as physically impossible (``PLAUSIBLE_RANGE``).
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
    skipped: dict[str, int] = field(default_factory=dict)
    clock_steps: list[dict[str, float]] = field(default_factory=list)
    timestamps_repaired: int = 0
    masked_values: dict[str, int] = field(default_factory=dict)

    @property
    def segments(self) -> int:
        """Pieces of continuous log clock: 1 + the clock steps found."""
        return 1 + len(self.clock_steps)

    def skip(self, why: str, n: int = 1) -> None:
        """Count ``n`` skipped records (or rows, bytes: ``why`` says which) in ``skipped`` and ``bad_messages``."""
        self.skipped[why] = self.skipped.get(why, 0) + n
        self.bad_messages += n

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
        d["segments"] = self.segments
        return d


def counted(rep: LogReport, s: Sample | None) -> Sample | None:
    """``s``, counted in the report (samples, first and last time)."""
    if s is not None:
        rep.samples += 1
        if rep.t_first_s is None:
            rep.t_first_s = s.t_s
        rep.t_last_s = s.t_s
    return s


class SampleMerger:
    """The log formats' face of the one :class:`~flightsw.telemetry.assembler.TelemetryAssembler`.

    DataFlash, ULog and CSV messages are not MAVLink, so their readers map each message to Sample
    fields themselves (``update(t_s, field, value, msg_type)``) and say when the flight battery
    reported (``trigger(t_s)``); freshness (``stale_after_s``), settling (``settle_s``: the PV
    channel logged right after the battery is in the same Sample), the rate (``min_interval_s``,
    0: every report), the masking of impossible values and gap Samples (``max_gap_s``: a log
    without a battery stream still replays what it has; 0 disables) are the assembler's, the same
    code the live link and the tlog reader run.  Here only the report's bookkeeping.
    """

    __slots__ = ("asm", "report", "source", "stale_after_s", "max_gap_s", "min_interval_s", "settle_s")

    def __init__(self, report: LogReport, source: str, *, stale_after_s: float = 2.0,
                 max_gap_s: float = 2.0, min_interval_s: float = 0.0, settle_s: float = 0.02) -> None:
        if not (stale_after_s > 0):
            raise ValueError(f"stale_after_s must be > 0, got {stale_after_s!r}")
        if not (max_gap_s >= 0 and min_interval_s >= 0 and settle_s >= 0):
            raise ValueError("max_gap_s, min_interval_s and settle_s must be >= 0")
        from flightsw.telemetry.assembler import TelemetryAssembler, TelemetryPolicy

        self.stale_after_s = float(stale_after_s)
        self.max_gap_s = float(max_gap_s)
        self.min_interval_s = float(min_interval_s)
        self.settle_s = float(settle_s)
        # the policy's interval is 0.95 / rate: a hair above it, so rounding never lengthens the interval asked for
        rate = 0.95 / self.min_interval_s * (1.0 + 1e-12) if self.min_interval_s > 0 else math.inf
        settle = self.settle_s if math.isinf(rate) else min(self.settle_s, 0.5 * self.min_interval_s)
        # log time never goes back (LogClock joins clock steps into one monotonic time): a row that does
        # is out of place and makes no Sample, where the live link would take a reboot
        self.asm = TelemetryAssembler(TelemetryPolicy(sample_rate_hz=rate, stale_after_s=self.stale_after_s,
                                                      settle_s=settle, max_gap_s=self.max_gap_s,
                                                      clock_back_s=math.inf), source=source)
        self.report = report
        self.source = source

    @property
    def last_emit_t_s(self) -> float | None:
        return self.asm.last_emit_t_s

    @property
    def pending_t_s(self) -> float | None:
        return self.asm.pending_t_s

    def update(self, t_s: float, name: str, value: Any, msg_type: str) -> None:
        """Record ``value`` of field ``name`` at ``t_s``; impossible values are masked to NaN and counted."""
        self.asm.set(t_s, name, value, msg_type)

    def forget(self, name: str) -> None:
        """Drop a field (its source said "unknown")."""
        self.asm.forget(name)

    def value(self, name: str) -> Any:
        return self.asm.value(name)

    def trigger(self, t_s: float) -> None:
        """Ask for a Sample at ``t_s`` (merged with messages up to ``t_s + settle_s``)."""
        self.asm.trigger(t_s)

    def _book(self, s: Sample | None) -> Sample | None:
        return counted(self.report, s)

    def poll(self, t_s: float) -> Sample | None:
        """Call before handling a message at ``t_s``: the pending Sample once settled, or a gap Sample."""
        return self._book(self.asm.poll(t_s))

    def flush(self) -> Sample | None:
        """The pending Sample at the end of the log, if any."""
        return self._book(self.asm.flush())

    def emit(self, t_s: float) -> Sample | None:
        """A Sample at ``t_s`` now (a row of a CSV log is one tick), or None when rate-limited or empty."""
        self.asm.trigger(t_s)
        return self._book(self.asm.flush())

    def finish(self) -> None:
        """Fill fields_present / fields_missing, sources, masked values and stale drops in the report."""
        report_from_assembler(self.report, self.asm)


class LogClock:
    """A log's own record times -> monotonic log time, keeping every record it can.

    Records are pushed in file order with their raw time (an integer or float in
    ``unit_s`` seconds; None for a record without one) and released ``lookahead``
    records later as ``(t_s, item)``, so each timestamp is judged against the
    record before it *and* the records after it:

    * in line with both: kept as it is;
    * out of line with both while its neighbours agree with each other (a flipped
      bit, a one-off glitch): a bad timestamp, not a bad record.  The record is kept
      and placed between its neighbours (``report.timestamps_repaired``).  One such
      record cannot hold the rest of the log hostage, in either direction;
    * a jump the following records confirm: forward by at most ``gap_limit_s``, a
      real gap (the link or the logger paused), kept as a gap; backward by more than
      ``back_tol_s`` or forward by more than ``gap_limit_s``, a clock step (an NTP step
      on a companion without a real-time clock, a reboot): a new *segment* starts.
      The recorder kept recording through a step, so the step is removed from log
      time: the new segment starts one typical record interval after the last record,
      each segment's samples are kept and log time stays monotonic, so the replay
      shows the vehicle's flight as one continuous timeline.  Each step is reported in
      ``report.clock_steps`` (where, how big, the gap left).

    ``origin``: "first" puts log time 0 at the first record (tlog); "raw" keeps the raw
    clock's own zero (autopilot boot time, a CSV's t_s).
    Consistency of two records ``j`` apart: ``-back_tol_s <= dt <= j * fwd_step`` with
    ``fwd_step = max(fwd_tol_s, 4 x`` the median recent interval ``)``.
    """

    __slots__ = ("report", "unit_s", "back_tol_s", "fwd_tol_s", "gap_limit_s", "lookahead", "origin",
                 "_q", "_ref", "_base_raw", "_base_t", "last_t", "_dts", "_fast_step_raw", "_fast_left", "_back_raw")

    def __init__(self, report: LogReport, *, unit_s: float = 1.0, back_tol_s: float = 0.0, fwd_tol_s: float = 5.0,
                 gap_limit_s: float = 3600.0, lookahead: int = 4, origin: str = "raw") -> None:
        if origin not in ("first", "raw"):
            raise ValueError(f"origin must be 'first' or 'raw', got {origin!r}")
        if not (unit_s > 0 and back_tol_s >= 0 and fwd_tol_s > 0 and gap_limit_s > 0 and lookahead >= 1):
            raise ValueError("LogClock: unit_s, fwd_tol_s, gap_limit_s > 0, back_tol_s >= 0, lookahead >= 1")
        self.report = report
        self.unit_s = float(unit_s)
        self.back_tol_s = float(back_tol_s)
        self.fwd_tol_s = float(fwd_tol_s)
        self.gap_limit_s = float(gap_limit_s)
        self.lookahead = int(lookahead)
        self.origin = origin
        self._q: deque = deque()
        self._ref = None          # raw time of the last record placed by its own timestamp
        self._base_raw = None     # the current segment: raw time base_raw is log time base_t
        self._base_t = 0.0
        self.last_t: float | None = None
        self._dts: deque = deque(maxlen=32)  # recent positive intervals [s]
        self._back_raw = self.back_tol_s / self.unit_s
        self._fast_step_raw = 0.0  # the forward step in raw units, refreshed every 32 records
        self._fast_left = 0

    def push(self, raw, item) -> list:
        """Queue one record; the records now decided, as (t_s, item)."""
        q = self._q
        q.append((raw, item))
        if len(q) <= self.lookahead:
            return []
        # the common case inline (as _decide): in line with the record before and the one after
        ref = self._ref
        if ref is not None and self._fast_left > 0:
            raw0 = q[0][0]
            nxt = q[1][0]
            if raw0 is not None and nxt is not None:
                back = -self._back_raw
                step = self._fast_step_raw
                if back <= raw0 - ref <= step and back <= nxt - raw0 <= step:
                    item = q.popleft()[1]
                    self._fast_left -= 1
                    return [(self._place(raw0), item)]
        return [self._decide()]

    def flush(self) -> list:
        """The records still queued at the end of the log."""
        out = []
        while self._q:
            out.append(self._decide())
        return out

    # -- internals
    def _step_s(self, fol) -> float:
        d = list(self._dts)
        if len(d) < 3:  # early in the log: the intervals between the records queued after this one
            d += [(b - a) * self.unit_s for (_, a), (_, b) in zip(fol, fol[1:]) if b >= a]
        if not d:
            return self.fwd_tol_s
        return max(self.fwd_tol_s, 4.0 * sorted(d)[len(d) // 2])

    def _ok(self, a, b, j: int, step: float) -> bool:
        dt = (b - a) * self.unit_s
        return -self.back_tol_s <= dt <= j * step

    def _map(self, raw) -> float:
        return self._base_t + (raw - self._base_raw) * self.unit_s

    def _place(self, raw) -> float:
        t = self._map(raw)
        last = self.last_t
        if last is None or t > last:
            if last is not None:
                self._dts.append(t - last)
            self.last_t = t
        self._ref = raw
        return t

    def _typical_dt(self) -> float:
        d = self._dts
        return sorted(d)[len(d) // 2] if d else 1e-3

    def _decide(self):
        q = self._q
        raw, item = q.popleft()
        if raw is None:
            return (self.last_t if self.last_t is not None else self._base_t), item
        ref = self._ref
        if ref is not None and q and self._fast_left > 0:
            # the common case, cheaply: in line with the record before and the one after
            nxt = q[0][0]
            back = -self._back_raw
            step = self._fast_step_raw
            if nxt is not None and back <= raw - ref <= step and back <= nxt - raw <= step:
                self._fast_left -= 1
                return self._place(raw), item
        return self._decide_slow(raw, item)

    def _decide_slow(self, raw, item):
        fol = [(j, r) for j, (r, _) in enumerate(islice(self._q, 0, None), start=1) if r is not None]
        step = self._step_s(fol)
        self._fast_step_raw = step / self.unit_s
        self._fast_left = 32
        ref = self._ref
        ok = self._ok
        n = len(fol)
        fc = n == 0 or sum(1 for j, r in fol if ok(raw, r, j, step)) * 2 > n
        if ref is None:
            if fc:
                if self._base_raw is None:
                    self._base_raw = raw
                    self._base_t = 0.0 if self.origin == "first" else raw * self.unit_s
                return self._place(raw), item
            # the first timestamp is out of line with the records after it: start from those
            j1, r1 = fol[0]
            gaps = [(b - a) * self.unit_s for (_, a), (_, b) in zip(fol, fol[1:]) if b > a]
            dt = sorted(gaps)[len(gaps) // 2] if gaps else 1e-3
            self._base_raw = r1
            self._base_t = j1 * dt if self.origin == "first" else r1 * self.unit_s
            self.report.timestamps_repaired += 1
            t = self._base_t - j1 * dt
            self.last_t = t
            return t, item
        rc = ok(ref, raw, 1, step)
        fr = n > 0 and sum(1 for j, r in fol if ok(ref, r, j + 1, step)) * 2 > n
        if (rc and fc) or (rc and not fr):
            return self._place(raw), item            # in line (or the last record before a jump)
        jump_s = (raw - ref) * self.unit_s
        if not rc and fc and n > 0 and not (fr and jump_s <= 0):
            if fr or 0 < jump_s <= self.gap_limit_s:
                return self._place(raw), item        # a long interval or a real gap: kept as a gap
            # a clock step: a new segment, one typical interval after the last record
            gap = self._typical_dt()
            t_new = (self.last_t if self.last_t is not None else 0.0) + gap
            self._base_raw = raw
            self._base_t = t_new
            self.report.clock_steps.append({"at_s": t_new, "step_s": jump_s, "spliced_gap_s": gap})
            return self._place(raw), item
        # a bad timestamp on its own: place the record between its neighbours
        self.report.timestamps_repaired += 1
        last = self.last_t if self.last_t is not None else self._base_t
        nxt = next((self._map(r) for j, r in fol if ok(ref, r, j + 1, step)), None)
        t = last if nxt is None or nxt <= last else 0.5 * (last + nxt)
        if t > last:
            self.last_t = t
        return t, item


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

    def flight_info(self):
        """What the log says about the flight (a :class:`~flightsw.adapters.logs.flightinfo.FlightInfo`) from
        the reader's own parse of the file, before ``samples()`` (which then reads that same parse), or None
        when this reader has none to share (:func:`~flightsw.adapters.logs.flightinfo.read_flight_info`
        reads the file itself)."""
        return None

    def _finish_fields(self) -> None:
        """Fill the report's fields_present / fields_missing (a reader with its own assembly overrides it)."""
        self.merger.finish()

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
            self._finish_fields()
            if not rep.stop_reason:
                rep.stop_reason = "end of file"
            if rep.samples == 0:
                rep.notes.append("no sample could be built from this file")
            if rep.clock_steps:
                rep.notes.append(f"{len(rep.clock_steps)} clock step(s) in the log's own clock: "
                                 f"{rep.segments} segments, each kept and joined in log time ("
                                 + ", ".join(f"{c['step_s']:+.6g} s at {c['at_s']:.3f} s"
                                             for c in rep.clock_steps[:5]) + ")")
            if rep.timestamps_repaired:
                rep.notes.append(f"{rep.timestamps_repaired} records with a timestamp out of line with their "
                                 "neighbours kept, placed between them")
            if rep.masked_values:
                rep.notes.append("physically impossible values masked to NaN: "
                                 + ", ".join(f"{k} {v}" for k, v in rep.masked_values.items()))

    def __iter__(self) -> Iterator[Sample]:
        return self.samples()


def report_from_assembler(rep: LogReport, asm: Any) -> None:
    """Copy what a :class:`~flightsw.telemetry.assembler.TelemetryAssembler` saw into the report."""
    rep.fields_present = [f for f in SAMPLE_FIELDS if f in asm.present]
    rep.fields_missing = {f: FIELD_CONSEQUENCE[f] for f in SAMPLE_FIELDS if f not in asm.present}
    for name, srcs in asm.sources.items():
        have = rep.sources.setdefault(name, [])
        have.extend(x for x in srcs if x not in have)
    for name, n in asm.masked.items():
        rep.masked_values[name] = rep.masked_values.get(name, 0) + n
    for name, n in asm.stale_drops.items():
        rep.stale_drops[name] = rep.stale_drops.get(name, 0) + n
    for bid in sorted(asm.no_current_ids):
        rep.notes.append(f"battery {bid} reports no current (PX4 sends -1 A): left out")
