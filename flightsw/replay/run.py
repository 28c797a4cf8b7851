"""One log through the live pipeline, in log time: :func:`replay_log` and the timeline columns."""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

from flightsw.adapters.logs import LogFormatError, LogReport, open_log
from flightsw.records import Action, Step
from flightsw.replay.summary import summarize

# ---------------------------------------------------------------------------
# options and results


@dataclass(frozen=True)
class ReplayOptions:
    """How to read and report one log.

    fmt: log format or None to detect.  autopilot: "auto" (from the log,
    "px4" when it does not say), "px4" or "ardupilot".  stale_after_s /
    max_gap_s / min_interval_s: see :class:`~flightsw.adapters.logs.SampleMerger`.
    pv_battery_id: BATTERY_STATUS id of the PV/MPPT channel in a tlog.
    integration_gap_s: energy is not integrated across sample gaps longer than this.
    plots: write report.html.  png: also the static PNG figures (for papers; off by default: they cost
        more than the rest of a short log's replay).
    apply_writes: the pipeline believes each decision's writes took effect as
        the live writer leaves them (planned values and the firmware's own side
        effects: ``PipelineConfig.assume_writes_applied``), as the service learns
        from the read-back in active mode, so later decisions start from them.
        False replays monitor mode: the log's own parameter values stay in force.
    """

    fmt: str | None = None
    autopilot: str = "auto"
    stale_after_s: float = 2.0
    max_gap_s: float = 2.0
    min_interval_s: float = 0.0
    pv_battery_id: int = 1
    integration_gap_s: float = 5.0
    plots: bool = True
    png: bool = False
    max_decisions_listed: int = 200
    apply_writes: bool = True


#: timeline columns, in order
COLUMNS: tuple[str, ...] = (
    "t_s",
    # what the log said
    "battery_voltage_v", "battery_current_a", "battery_remaining_frac", "battery_power_w",
    "pv_current_a", "pv_voltage_v", "ground_speed_m_s", "airspeed_m_s", "irradiance_w_m2",
    "motor_duty_mean", "rotor_speed_mean_rad_s", "esc_current_sum_a", "roll_rad", "pitch_rad", "yaw_rad",
    # what the estimator made of it
    "ipv_a", "ipv_std_a", "ipv_lo_a", "ipv_hi_a", "pg_w", "pg_std_w", "pg_lo_w", "pg_hi_w",
    "pc_w", "pc_std_w", "pc_lo_w", "pc_hi_w", "pnon", "pnon_std", "bus_voltage_v",
    "degraded", "degraded_reason", "inputs_used",
    # the OUQ margin
    "upper_bound", "lower_bound", "epsilon", "pnon_sup", "margin_ok", "certified_speed_m_s", "certified",
    "margin_note",
    # the endurance margins (Step.excess_time_s, charge_margin_s, night_certificate_u; NaN when not given)
    "excess_time_s", "charge_margin_s", "night_certificate_u",
    # the policy
    "action", "reason", "writes",
)
_STRING_COLUMNS = {"degraded_reason", "inputs_used", "margin_note", "action", "reason", "writes"}
_BOOL_COLUMNS = {"degraded", "margin_ok", "certified"}


def _f(x: Any) -> float:
    """float or NaN (None -> NaN) for numeric columns."""
    if x.__class__ is float:
        return x
    if x is None:
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _mean(v) -> float:
    if not v:
        return math.nan
    vals = [x for x in v if x is not None and math.isfinite(x)]
    return sum(vals) / len(vals) if vals else math.nan


def step_row(step: Step) -> tuple:
    """One timeline row (in COLUMNS order) from a pipeline Step."""
    s, e, m, d = step.sample, step.estimate, step.margin, step.decision
    v, i = s.battery_voltage_v, s.battery_current_a
    att = s.attitude_rpy_rad or (None, None, None)
    esc = s.esc_current_a
    writes = ";".join(f"{w.name}={w.value:g}" for w in d.writes) if d.writes else ""
    return (
        s.t_s,
        _f(v), _f(i), _f(s.battery_remaining_frac), _f(v * i) if v is not None and i is not None else math.nan,
        _f(s.pv_current_a), _f(s.pv_voltage_v), _f(s.ground_speed_m_s), _f(s.airspeed_m_s), _f(s.irradiance_w_m2),
        _mean(s.motor_duty), _mean(s.rotor_speed_rad_s), _f(sum(esc)) if esc else math.nan,
        _f(att[0]), _f(att[1]), _f(att[2]),
        _f(e.ipv_a), _f(e.ipv_std_a), _f(e.ipv_bounds_a[0]), _f(e.ipv_bounds_a[1]),
        _f(e.pg_w), _f(e.pg_std_w), _f(e.pg_bounds_w[0]), _f(e.pg_bounds_w[1]),
        _f(e.pc_w), _f(e.pc_std_w), _f(e.pc_bounds_w[0]), _f(e.pc_bounds_w[1]),
        _f(e.pnon), _f(e.pnon_std), _f(e.bus_voltage_v),
        bool(e.degraded), e.degraded_reason or "", ",".join(e.inputs_used),
        _f(m.upper_bound), _f(m.lower_bound), _f(m.epsilon), _f(m.pnon_sup), bool(m.ok),
        _f(m.certified_speed_m_s), bool(m.certified), m.note or "",
        _f(getattr(step, "excess_time_s", math.nan)), _f(getattr(step, "charge_margin_s", math.nan)),
        _f(getattr(step, "night_certificate_u", math.nan)),
        d.action.value if isinstance(d.action, Action) else str(d.action), d.reason or "", writes,
    )


@dataclass
class ReplayResult:
    """One replayed log: the reader's report, the timeline and the summary."""

    path: str
    report: LogReport
    columns: dict[str, list]
    decisions: list[dict]
    step_errors: int = 0
    step_error_samples: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)
    #: issue 18: what the log says (flightinfo.FlightInfo), the analysis (replay_analysis.analyze), the vehicle used
    info: Any = None
    analysis: dict[str, Any] = field(default_factory=dict)
    vehicle: dict[str, Any] = field(default_factory=dict)

    @property
    def readable(self) -> bool:
        return self.report.samples > 0


# ---------------------------------------------------------------------------
# the pipeline


#: service settings by config file (path, mtime, size): a season of logs replayed in one process loads
#: its config once, not once per log (a changed file is loaded again)
_SETTINGS: dict[tuple, Any] = {}


def _settings(config_path):
    from flightsw.adapters.config import load_settings

    if config_path is None:
        key: tuple = (None,)
    else:
        try:
            st = os.stat(config_path)
            key = (os.path.abspath(os.fspath(config_path)), st.st_mtime_ns, st.st_size)
        except OSError:
            return load_settings(config_path)  # its own error says why
    s = _SETTINGS.get(key)
    if s is None:
        s = _SETTINGS[key] = load_settings(config_path)
    return s


def _resolve_vehicle(vehicle):
    from flightsw.vehicle import Vehicle, load_vehicle

    return vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)


def _log_info_and_vehicle(path: str, vehicle, opts: "ReplayOptions", reader=None, read: bool = True):
    """(FlightInfo or None, Vehicle, vehicle note) for one log: the given vehicle, or the generic one
    built from what the log says when ``vehicle`` is None (issue 18).  The flight information comes
    from ``reader``'s own parse of the file when it shares one (the file is parsed once), else from a
    pass of its own."""
    from flightsw.adapters.logs import detect_format
    from flightsw.adapters.logs.flightinfo import FlightInfo, read_flight_info
    from flightsw.replay.analysis import generic_vehicle

    info = None
    try:
        info = reader.flight_info() if reader is not None else None
    except Exception as exc:  # the replay goes on without it, as read_flight_info does
        info = FlightInfo(format=reader.format)
        info.notes.append(f"flight information not read: {type(exc).__name__}: {exc}")
    if info is None and read and (reader is None or not _shares_parse(reader)):
        try:
            info = read_flight_info(path, opts.fmt or detect_format(path), pv_battery_id=opts.pv_battery_id)
        except (LogFormatError, OSError, ValueError):
            info = None  # the reader says why the file cannot be read
    if vehicle is None:
        veh, why = generic_vehicle(info or FlightInfo())
        note = {"name": veh.name, "generic": True, "why": why}
    else:
        veh = _resolve_vehicle(vehicle)
        note = {"name": veh.name, "generic": False, "why": f"vehicle file {vehicle if isinstance(vehicle, str) else veh.name}"}
    note.update(has_pv=bool(veh.has_pv), rotor_count=veh.rotors.count, cells=veh.battery.cells_series)
    return info, veh, note


def _shares_parse(reader) -> bool:
    """True when ``reader`` gives the flight information from its own parse (its flight_info is its own)."""
    from flightsw.adapters.logs import LogReader

    return type(reader).flight_info is not LogReader.flight_info


def _attach_analysis(res: "ReplayResult", info, veh_note: dict) -> None:
    from flightsw.replay.analysis import analyze

    res.vehicle = veh_note
    res.info = info
    if info is not None:
        try:
            res.analysis = analyze(info, res.columns)
        except Exception as exc:  # the replay stands without it; say why
            res.analysis = {"error": f"analysis failed: {type(exc).__name__}: {exc}"}


def replay_log(path: str | os.PathLike, vehicle, settings=None, *, options: ReplayOptions | None = None,
               config_path: str | os.PathLike | None = None) -> ReplayResult:
    """Run the pipeline over one log in log time.

    vehicle: a Vehicle, or a shipped name / TOML path.  settings: the service
    :class:`~flightsw.adapters.config.Settings` the flight ran with, or None to
    load ``config_path`` (the defaults without one); the pipeline is built from
    them by the one factory (:func:`flightsw.pipeline_factory.pipeline_from_settings`)
    with the autopilot the log names (options.autopilot), so [estimator],
    [monitor], [policy], [bounds] and service.margin_period_s are the live ones.
    With ``options.apply_writes`` the pipeline believes each decision's writes
    took effect as the live writer would leave them (``assume_writes_applied``).
    Never raises on a bad log: an unreadable file gives a result with
    ``readable`` False and the reason in ``report.stop_reason``.
    """
    from flightsw.pipeline_factory import pipeline_from_settings

    opts = options or ReplayOptions()
    path = os.fspath(path)
    if settings is None:
        settings = _settings(config_path)
    t_wall = time.perf_counter()
    pending_params: dict[str, float] = {}
    state: dict[str, Any] = {"pipe": None}

    def on_params(changed: Mapping[str, float]) -> None:
        pipe = state["pipe"]
        if pipe is None:
            pending_params.update(changed)
        else:
            pipe.note_params(dict(changed))

    def _open(motor_count):
        return open_log(path, fmt=opts.fmt, motor_count=motor_count, stale_after_s=opts.stale_after_s,
                        max_gap_s=opts.max_gap_s, min_interval_s=opts.min_interval_s, on_params=on_params,
                        pv_battery_id=opts.pv_battery_id)

    # a reader that parses the file once for the samples and the flight information is opened first (the
    # rotor count it reads then sizes the generic vehicle: the reader reads motor outputs at iteration)
    reader = None
    error = None
    try:
        reader = _open(None)
    except (LogFormatError, OSError, ValueError) as exc:
        error = exc
    shared = reader is not None and _shares_parse(reader)
    # a reader that collects the flight information in its own pass (tlog) does so when the vehicle is
    # given: without one, the generic vehicle is built from that information before the pass
    deferred = reader is not None and not shared and vehicle is not None and hasattr(reader, "collect_flight_info")
    info, veh, veh_note = _log_info_and_vehicle(path, vehicle, opts, reader if shared else None, read=not deferred)
    if reader is not None:
        if shared:
            reader.motor_count = veh.rotors.count
        else:
            reader = _open(veh.rotors.count)  # nothing parsed yet: opened again with the vehicle's rotors
            if deferred:
                reader.collect_flight_info()
    if reader is None:
        rep = LogReport(path=path, format=opts.fmt or "unknown")
        rep.stop_reason = f"cannot open: {error}"
        res = ReplayResult(path=path, report=rep, columns={c: [] for c in COLUMNS}, decisions=[])
        res.vehicle = veh_note
        res.wall_s = time.perf_counter() - t_wall
        res.summary = summarize(res, opts)
        return res

    rows: list[tuple] = []
    decisions: list[dict] = []
    errors = 0
    error_samples: list[str] = []
    for sample in reader.samples():
        pipe = state["pipe"]
        if pipe is None:
            # built at the first sample: by then the log has said which autopilot it is
            ap = opts.autopilot if opts.autopilot != "auto" else (reader.report.autopilot or "px4")
            pipe = state["pipe"] = pipeline_from_settings(settings, veh, ap, assume_writes_applied=opts.apply_writes)
            if pending_params:
                pipe.note_params(dict(pending_params))
                pending_params.clear()
        try:
            step = pipe.step(sample)
            rows.append(step_row(step))
        except Exception as exc:  # one bad step must not end the replay
            errors += 1
            if len(error_samples) < 5:
                error_samples.append(f"t_s={sample.t_s:.3f}: {type(exc).__name__}: {exc}")
            continue
        d = step.decision
        if d.action is not Action.NONE:
            decisions.append({
                "t_s": d.t_s, "action": d.action.value, "reason": d.reason,
                "writes": [{"name": w.name, "value": w.value, "previous": w.previous, "unit": w.unit}
                           for w in d.writes],
            })
    columns = dict(zip(COLUMNS, map(list, zip(*rows)))) if rows else {c: [] for c in COLUMNS}
    res = ReplayResult(path=path, report=reader.report, columns=columns, decisions=decisions,
                       step_errors=errors, step_error_samples=error_samples)
    if deferred:
        info = reader.collected_flight_info()
    _attach_analysis(res, info, veh_note)
    res.wall_s = time.perf_counter() - t_wall
    res.summary = summarize(res, opts)
    return res
