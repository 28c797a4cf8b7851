"""Replay: the live pipeline over a flight log, in log time.

:func:`replay_log` reads a log (:mod:`flightsw.adapters.logs`) and feeds every
Sample to the same :class:`flightsw.pipeline.Pipeline` object the service
uses, so the timeline shows what the service would have estimated and decided
at each moment.  :func:`write_outputs` writes ``timeline.csv`` /
``timeline.parquet``, ``summary.json`` / ``summary.md``, PNG plots and one
``report.html``.  :func:`replay_many` replays many logs in a process pool or on
a Dask cluster and writes a fleet summary.

Fields a log lacks are reported (``fields_missing``, ``could_not_estimate``),
never invented.
"""
from __future__ import annotations

import csv
import dataclasses
import html
import json
import math
import os
import re
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from flightsw.adapters.logs import LogFormatError, LogReport, find_logs, open_log
from flightsw.records import Action, Step
from flightsw.telemetry.conventions import json_safe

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
    plots: write PNG plots and report.html.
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
    # the policy
    "action", "reason", "writes",
)
_STRING_COLUMNS = {"degraded_reason", "inputs_used", "margin_note", "action", "reason", "writes"}
_BOOL_COLUMNS = {"degraded", "margin_ok", "certified"}


def _f(x: Any) -> float:
    """float or NaN (None -> NaN) for numeric columns."""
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


def _resolve_vehicle(vehicle):
    from flightsw.vehicle import Vehicle, load_vehicle

    return vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)


def _log_info_and_vehicle(path: str, vehicle, opts: "ReplayOptions"):
    """(FlightInfo or None, Vehicle, vehicle note) for one log: the given vehicle, or the generic one
    built from what the log says when ``vehicle`` is None (issue 18)."""
    from flightsw.adapters.logs import detect_format
    from flightsw.adapters.logs.flightinfo import FlightInfo, read_flight_info
    from flightsw.replay_analysis import generic_vehicle

    try:
        info = read_flight_info(path, opts.fmt or detect_format(path))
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


def _attach_analysis(res: "ReplayResult", info, veh_note: dict) -> None:
    from flightsw.replay_analysis import analyze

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
    info, veh, veh_note = _log_info_and_vehicle(os.fspath(path), vehicle, opts)  # issue 18: vehicle optional
    if settings is None:
        from flightsw.adapters.config import load_settings
        settings = load_settings(config_path)
    t_wall = time.perf_counter()
    pending_params: dict[str, float] = {}
    state: dict[str, Any] = {"pipe": None}

    def on_params(changed: Mapping[str, float]) -> None:
        pipe = state["pipe"]
        if pipe is None:
            pending_params.update(changed)
        else:
            pipe.note_params(dict(changed))

    path = os.fspath(path)
    try:
        reader = open_log(path, fmt=opts.fmt, motor_count=veh.rotors.count, stale_after_s=opts.stale_after_s,
                          max_gap_s=opts.max_gap_s, min_interval_s=opts.min_interval_s, on_params=on_params,
                          pv_battery_id=opts.pv_battery_id)
    except (LogFormatError, OSError, ValueError) as exc:
        rep = LogReport(path=path, format=opts.fmt or "unknown")
        rep.stop_reason = f"cannot open: {exc}"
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
    columns = {c: [r[k] for r in rows] for k, c in enumerate(COLUMNS)}
    res = ReplayResult(path=path, report=reader.report, columns=columns, decisions=decisions,
                       step_errors=errors, step_error_samples=error_samples)
    _attach_analysis(res, info, veh_note)
    res.wall_s = time.perf_counter() - t_wall
    res.summary = summarize(res, opts)
    return res


# ---------------------------------------------------------------------------
# summary

_NUMBERS = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _percentiles(values: Sequence[float], ps=(5, 25, 50, 75, 95, 99)) -> dict[str, float | None]:
    vals = sorted(v for v in values if v is not None and math.isfinite(v))
    out: dict[str, float | None] = {}
    if not vals:
        return {f"p{p}": None for p in ps} | {"max": None, "mean": None}
    n = len(vals)
    for p in ps:
        x = (n - 1) * p / 100.0
        lo = int(math.floor(x))
        hi = min(lo + 1, n - 1)
        out[f"p{p}"] = vals[lo] + (vals[hi] - vals[lo]) * (x - lo)
    out["max"] = vals[-1]
    out["mean"] = sum(vals) / n
    return out


def _integrate(t: Sequence[float], y: Sequence[float], gap_s: float, cond=None) -> tuple[float | None, int]:
    """Forward-rectangle integral of y dt over sample intervals <= gap_s (None if y never finite)."""
    total = 0.0
    seen = False
    gaps = 0
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        if dt <= 0:
            continue
        if dt > gap_s:
            gaps += 1
            continue
        v = y[k]
        if v is None or not math.isfinite(v):
            continue
        if cond is not None:
            v = cond(v)
        seen = True
        total += v * dt
    return (total if seen else None), gaps


def _time_where(t: Sequence[float], pred: Iterable[bool], gap_s: float) -> float:
    total = 0.0
    for k, ok in enumerate(pred):
        if k + 1 >= len(t):
            break
        dt = t[k + 1] - t[k]
        if ok and 0 < dt <= gap_s:
            total += dt
    return total


def could_not_estimate(report: LogReport, columns: Mapping[str, list]) -> list[str]:
    """Plain statements of what this log could not support."""
    present = set(report.fields_present)
    out = []
    if "pv_current_a" not in present:
        out.append("measured PV current / P_g: the log has no PV channel; P_g and I_PV come from the "
                   "estimator's model and priors only")
    if not ({"motor_duty", "rotor_speed_rad_s", "esc_current_a"} & present):
        out.append("per-motor consumed power: the log has no motor outputs or ESC telemetry; P_c comes "
                   "from the battery current alone")
    if "battery_current_a" not in present:
        out.append("battery power: the log has no battery current")
    if "velocity_ned_m_s" not in present and "airspeed_m_s" not in present:
        out.append("speed: no velocity in the log; drag power and certified speed cannot be checked")
    if "attitude_rpy_rad" not in present:
        out.append("PV incidence: no attitude in the log")
    if not any(math.isfinite(x) for x in columns.get("certified_speed_m_s", [])):
        out.append("certified speed: not computed for any step")
    return out


def summarize(res: ReplayResult, opts: ReplayOptions) -> dict[str, Any]:
    """summary.json content (see module doc)."""
    c = res.columns
    t = c["t_s"]
    rep = res.report
    gap = opts.integration_gap_s
    n = len(t)
    to_wh = 1.0 / 3600.0
    e_c, gaps = _integrate(t, c["pc_w"], gap)
    e_g, _ = _integrate(t, c["pg_w"], gap)
    b_out, _ = _integrate(t, c["battery_power_w"], gap, lambda p: max(p, 0.0))
    b_in, _ = _integrate(t, c["battery_power_w"], gap, lambda p: max(-p, 0.0))
    pv_meas = [vb * ipv if math.isfinite(vb) and math.isfinite(ipv) else math.nan
               for vb, ipv in zip(c["battery_voltage_v"], c["pv_current_a"])]
    e_pv, _ = _integrate(t, pv_meas, gap)
    t_pnon = _time_where(t, (p > 1.0 for p in c["pnon"]), gap)
    t_bound = _time_where(t, (not ok for ok in c["margin_ok"]), gap)
    counts: dict[str, int] = {}
    for a in c["action"]:
        counts[a] = counts.get(a, 0) + 1
    degraded_reasons: dict[str, int] = {}
    for deg, why in zip(c["degraded"], c["degraded_reason"]):
        if deg:
            # "a; b (1-sigma 3.01 A)" -> count "a" and "b (...)": the numbers differ every step
            for part in (why or "unspecified").split(";"):
                key = _NUMBERS.sub("#", part.strip()) or "unspecified"
                degraded_reasons[key] = degraded_reasons.get(key, 0) + 1
    wall = res.wall_s
    duration = (t[-1] - t[0]) if n >= 2 else 0.0
    return {
        "log": rep.path,
        "format": rep.format,
        "readable": rep.samples > 0,
        "complete": rep.complete,
        "stop_reason": rep.stop_reason,
        "stopped_at": rep.stopped_at,
        "clock": rep.clock,
        "autopilot": rep.autopilot,
        "messages_read": rep.messages_read,
        "bad_messages": rep.bad_messages,
        "samples": rep.samples,
        "steps": n,
        "step_errors": res.step_errors,
        "step_error_samples": res.step_error_samples,
        "t_start_s": t[0] if n else None,
        "t_end_s": t[-1] if n else None,
        "duration_s": duration,
        "energy_consumed_wh": None if e_c is None else e_c * to_wh,
        "energy_generated_wh": None if e_g is None else e_g * to_wh,
        "energy_net_wh": None if (e_c is None or e_g is None) else (e_g - e_c) * to_wh,
        "battery_energy_out_wh": None if b_out is None else b_out * to_wh,
        "battery_energy_in_wh": None if b_in is None else b_in * to_wh,
        "measured_pv_energy_wh": None if e_pv is None else e_pv * to_wh,
        "integration_gaps": gaps,
        "time_pnon_above_1_s": t_pnon,
        "fraction_pnon_above_1": (t_pnon / duration) if duration > 0 else None,
        "time_bound_above_epsilon_s": t_bound,
        "ouq_upper_bound": _percentiles(c["upper_bound"]),
        "ouq_lower_bound": _percentiles(c["lower_bound"]),
        "epsilon": next((x for x in c["epsilon"] if math.isfinite(x)), None),
        "pnon": _percentiles(c["pnon"]),
        "degraded_steps": sum(1 for d in c["degraded"] if d),
        "degraded_reasons": degraded_reasons,
        "decisions": {
            "counts": counts,
            "acting": len(res.decisions),
            "list": res.decisions[: opts.max_decisions_listed],
            "truncated": len(res.decisions) > opts.max_decisions_listed,
        },
        "fields_present": list(rep.fields_present),
        "fields_missing": dict(rep.fields_missing),
        "could_not_estimate": could_not_estimate(rep, c),
        "field_sources": dict(rep.sources),
        "stale_drops": dict(rep.stale_drops),
        "params_in_log": len(rep.params),
        "writes_assumed_applied": opts.apply_writes,
        "skipped": dict(rep.skipped),
        "segments": rep.segments,
        "clock_steps": list(rep.clock_steps),
        "timestamps_repaired": rep.timestamps_repaired,
        "masked_values": dict(rep.masked_values),
        "notes": list(rep.notes),
        "wall_s": wall,
        "log_s_per_wall_s": (duration / wall) if wall > 0 else None,
        # issue 18: what the log measured and says, labelled apart from what flightsw estimates
        "vehicle": dict(res.vehicle),
        "measured": (res.analysis or {}).get("measured"),
        "battery_health": (res.analysis or {}).get("battery_health"),
        "flight": (res.analysis or {}).get("flight"),
        "modes": (res.analysis or {}).get("modes", []),
        "events": (res.analysis or {}).get("events", []),
        "analysis_error": (res.analysis or {}).get("error"),
    }


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "n/a"
        return f"{x:.{nd}g}" if abs(x) < 1e-3 or abs(x) >= 1e5 else f"{x:.{nd}f}"
    return str(x)


def _headline(s: Mapping[str, Any]) -> list[str]:
    from flightsw.replay_analysis import headline

    return headline(s) + ([f"vehicle: {s['vehicle']['why']}"] if (s.get("vehicle") or {}).get("why") else [])


def summary_markdown(s: Mapping[str, Any]) -> str:
    ub = s["ouq_upper_bound"]
    lines = [
        f"# Replay of `{os.path.basename(s['log'])}`",
        "",
        "## Headline: measured by the log, then estimated by flightsw",
        "",
        *[f"- {ln.strip()}" for ln in _headline(s)],
        "",
        f"- format: {s['format']} ({s['clock']}), autopilot: {s['autopilot'] or 'unknown'}",
        f"- read: {s['messages_read']} messages, {s['samples']} samples, {s['bad_messages']} bad records; "
        f"{'complete' if s['complete'] else 'INCOMPLETE'}: {s['stop_reason']} ({s['stopped_at']})",
        f"- kept what was good: skipped {', '.join(f'{v} {k}' for k, v in s.get('skipped', {}).items()) or 'nothing'}; "
        f"{s.get('timestamps_repaired', 0)} timestamps repaired, {s.get('segments', 1)} clock segment(s), "
        f"{sum(s.get('masked_values', {}).values())} impossible values masked",
        f"- duration: {_fmt(s['duration_s'])} s of log, replayed in {_fmt(s['wall_s'])} s "
        f"({_fmt(s['log_s_per_wall_s'])} log s per wall s)",
        f"- parameter writes {'assumed applied (active mode)' if s['writes_assumed_applied'] else 'not applied (monitor mode)'}; "
        f"{s['params_in_log']} autopilot parameters in the log",
        "",
        "## Energy",
        "",
        "| quantity | Wh |",
        "| --- | --- |",
        f"| consumed (estimated P_c) | {_fmt(s['energy_consumed_wh'])} |",
        f"| generated (estimated P_g) | {_fmt(s['energy_generated_wh'])} |",
        f"| net (P_g - P_c) | {_fmt(s['energy_net_wh'])} |",
        f"| battery out (measured V I > 0) | {_fmt(s['battery_energy_out_wh'])} |",
        f"| battery in (measured V I < 0) | {_fmt(s['battery_energy_in_wh'])} |",
        f"| PV into the bus (measured) | {_fmt(s['measured_pv_energy_wh'])} |",
        "",
        "## Self-power margin",
        "",
        f"- time with P_non > 1: {_fmt(s['time_pnon_above_1_s'])} s"
        f" ({_fmt(100 * s['fraction_pnon_above_1'] if s['fraction_pnon_above_1'] is not None else None)} %)",
        f"- time with the OUQ bound above epsilon = {_fmt(s['epsilon'])}: {_fmt(s['time_bound_above_epsilon_s'])} s",
        "",
        "| OUQ upper bound U(A) | p5 | p25 | p50 | p75 | p95 | p99 | max |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        "| | " + " | ".join(_fmt(ub.get(k)) for k in ("p5", "p25", "p50", "p75", "p95", "p99", "max")) + " |",
        "",
        "## Decisions",
        "",
        "counts: " + (", ".join(f"{k}: {v}" for k, v in sorted(s["decisions"]["counts"].items())) or "none"),
        "",
    ]
    acting = s["decisions"]["list"]
    if acting:
        lines += ["| t [s] | action | reason | writes |", "| --- | --- | --- | --- |"]
        for d in acting:
            w = ", ".join(f"{x['name']}={x['value']:g}" for x in d["writes"]) or "-"
            why = d["reason"] if len(d["reason"]) <= 240 else d["reason"][:237] + "..."
            lines.append(f"| {d['t_s']:.2f} | {d['action']} | {why.replace('|', '/')} | {w} |")
        if s["decisions"]["truncated"]:
            lines.append(f"| ... | | {s['decisions']['acting'] - len(acting)} more in summary counts | |")
    else:
        lines.append("The policy would not have acted on this log.")
    lines += ["", "## What the log lacks", ""]
    if s["fields_missing"]:
        lines += [f"- `{k}`: {v}" for k, v in s["fields_missing"].items()]
    else:
        lines.append("- nothing: every field was present")
    if s["could_not_estimate"]:
        lines += ["", "Could not estimate:", ""] + [f"- {x}" for x in s["could_not_estimate"]]
    if s["degraded_reasons"]:
        lines += ["", f"Degraded estimates in {s['degraded_steps']} of {s['steps']} steps:", ""]
        lines += [f"- {k}: {v}" for k, v in sorted(s["degraded_reasons"].items(), key=lambda kv: -kv[1])[:10]]
    if s["step_errors"]:
        lines += ["", f"Pipeline errors in {s['step_errors']} steps (skipped):", ""]
        lines += [f"- {x}" for x in s["step_error_samples"]]
    if s["notes"]:
        lines += ["", "Notes:", ""] + [f"- {x}" for x in s["notes"]]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# outputs


def write_timeline_csv(columns: Mapping[str, list], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        n = len(columns["t_s"])
        cols = [columns[c] for c in COLUMNS]
        for k in range(n):
            w.writerow([("" if (isinstance(col[k], float) and math.isnan(col[k])) else col[k]) for col in cols])


def write_timeline_parquet(columns: Mapping[str, list], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for c in COLUMNS:
        if c in _STRING_COLUMNS:
            arrays[c] = pa.array(columns[c], type=pa.string())
        elif c in _BOOL_COLUMNS:
            arrays[c] = pa.array(columns[c], type=pa.bool_())
        else:
            arrays[c] = pa.array(columns[c], type=pa.float64())
    pq.write_table(pa.table(arrays), path)


def _json_default(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if dataclasses.is_dataclass(x):
        return dataclasses.asdict(x)
    return str(x)


def write_outputs(res: ReplayResult, out_dir: str | os.PathLike, *, plots: bool = True) -> dict[str, Path]:
    """Write the replay's files into ``out_dir``; returns name -> path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    files["timeline.csv"] = out / "timeline.csv"
    write_timeline_csv(res.columns, files["timeline.csv"])
    try:
        files["timeline.parquet"] = out / "timeline.parquet"
        write_timeline_parquet(res.columns, files["timeline.parquet"])
    except ImportError:
        files.pop("timeline.parquet")
        res.summary.setdefault("notes", []).append("timeline.parquet not written: pyarrow is not installed")
    if plots and res.columns["t_s"]:
        from flightsw import replay_plots

        try:
            files.update(replay_plots.write_plots(res, out))
        except Exception as exc:  # the summary is always written, plots or not
            res.summary.setdefault("notes", []).append(f"plots not written: {type(exc).__name__}: {exc}")
    elif plots:
        res.summary.setdefault("notes", []).append("no plots: no step was replayed")
    res.summary["files"] = sorted(files)
    files["summary.json"] = out / "summary.json"
    files["summary.json"].write_text(json.dumps(json_safe(res.summary), indent=2, default=_json_default) + "\n")
    files["summary.md"] = out / "summary.md"
    files["summary.md"].write_text(summary_markdown(res.summary))
    if plots and res.columns["t_s"]:
        # issue 18: the interactive, self-contained report (bokeh is a dependency: a missing one is an error)
        from flightsw.replay_report import write_report

        files["report.html"] = write_report(res, out / "report.html")
    return files


def report_html(s: Mapping[str, Any], images: Sequence[str]) -> str:
    esc = html.escape
    rows = "".join(
        f"<tr><th>{esc(k)}</th><td>{esc(_fmt(s.get(k)))}</td></tr>"
        for k in ("duration_s", "energy_consumed_wh", "energy_generated_wh", "energy_net_wh",
                  "battery_energy_out_wh", "measured_pv_energy_wh", "time_pnon_above_1_s",
                  "time_bound_above_epsilon_s", "steps", "step_errors"))
    ub = s["ouq_upper_bound"]
    pct = "".join(f"<td>{esc(_fmt(ub.get(k)))}</td>" for k in ("p5", "p50", "p95", "p99", "max"))
    missing = "".join(f"<li><code>{esc(k)}</code>: {esc(v)}</li>" for k, v in s["fields_missing"].items()) \
        or "<li>nothing</li>"
    cne = "".join(f"<li>{esc(x)}</li>" for x in s["could_not_estimate"])
    decs = "".join(f"<tr><td>{d['t_s']:.2f}</td><td>{esc(d['action'])}</td><td>{esc(d['reason'])}</td>"
                   f"<td>{esc(', '.join(w['name'] + '=' + format(w['value'], 'g') for w in d['writes']))}</td></tr>"
                   for d in s["decisions"]["list"]) or "<tr><td colspan=4>no acting decision</td></tr>"
    imgs = "".join(f'<figure><img src="{esc(i)}" alt="{esc(i)}"><figcaption>{esc(i)}</figcaption></figure>'
                   for i in images)
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Replay: {esc(os.path.basename(s['log']))}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:left}} img{{max-width:100%}}</style></head>
<body><h1>Replay: {esc(os.path.basename(s['log']))}</h1>
<p>{esc(s['format'])} log, {esc(str(s['samples']))} samples; {'complete' if s['complete'] else 'INCOMPLETE'}:
{esc(s['stop_reason'])} ({esc(s['stopped_at'])})</p>
<table>{rows}</table>
<h2>OUQ upper bound on P[P_non &gt; 1]</h2><table><tr><th>p5</th><th>p50</th><th>p95</th><th>p99</th><th>max</th></tr>
<tr>{pct}</tr></table>
<h2>Plots</h2>{imgs}
<h2>Decisions</h2><table><tr><th>t [s]</th><th>action</th><th>reason</th><th>writes</th></tr>{decs}</table>
<h2>What the log lacks</h2><ul>{missing}</ul><ul>{cne}</ul>
</body></html>
"""


# ---------------------------------------------------------------------------
# one log to a directory (the unit of work of the fleet)


def replay_to_dir(path: str, vehicle: str | None, out_dir: str, config_path: str | None = None,
                  options: ReplayOptions | None = None) -> dict[str, Any]:
    """Replay ``path`` and write its outputs into ``out_dir``; returns the summary.

    Top-level and picklable: the process pool and Dask workers call it.
    Never raises for a bad log (the summary says what went wrong); an error in
    the replay machinery itself is returned as ``{"error": ...}``.
    """
    opts = options or ReplayOptions()
    try:
        res = replay_log(path, vehicle, options=opts, config_path=config_path)
        write_outputs(res, out_dir, plots=opts.plots and res.readable)
        summary = dict(res.summary)
        summary["out_dir"] = str(out_dir)
        return summary
    except Exception as exc:
        return {"log": str(path), "readable": False, "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=5), "out_dir": str(out_dir)}


# ---------------------------------------------------------------------------
# fleet


class Progress:
    """A one-line progress bar on stderr (a line per item when not a terminal)."""

    def __init__(self, total: int, stream=None, width: int = 30, label: str = "replay") -> None:
        self.total = max(total, 1)
        self.done = 0
        self.stream = stream or sys.stderr
        self.width = width
        self.label = label
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()

    def advance(self, name: str = "") -> None:
        self.done += 1
        frac = self.done / self.total
        fill = int(round(self.width * frac))
        el = time.perf_counter() - self.t0
        bar = f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {self.done}/{self.total} {el:5.1f}s {name}"
        if self.tty:
            self.stream.write("\r" + bar[:150].ljust(150))
            if self.done >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(bar + "\n")
        self.stream.flush()


def _out_dirs(paths: Sequence[Path], out_root: Path) -> list[Path]:
    """One output folder per log, named after the log (made unique)."""
    used: dict[str, int] = {}
    dirs = []
    for p in paths:
        base = p.stem + (p.suffix.replace(".", "_") if p.suffix else "")
        k = used.get(base, 0)
        used[base] = k + 1
        dirs.append(out_root / (base if k == 0 else f"{base}-{k}"))
    return dirs


def expand_logs(inputs: Iterable[str | os.PathLike]) -> list[Path]:
    """Files given, and the log files found under directories given (sorted)."""
    out: list[Path] = []
    for x in inputs:
        p = Path(x)
        out.extend(find_logs(p) if p.is_dir() else [p])
    return out


def replay_many(paths: Sequence[str | os.PathLike], vehicle: str | None, out_root: str | os.PathLike, *,
                jobs: int = 1, scheduler: str | None = None, config_path: str | None = None,
                options: ReplayOptions | None = None, progress: bool = True,
                vehicles: Sequence[str | None] | None = None, configs: Sequence[str | None] | None = None,
                skipped: Sequence[tuple[str, str]] = ()) -> dict[str, Any]:
    """Replay many logs in parallel and write the fleet summary into ``out_root``.

    jobs: worker processes (concurrent.futures); scheduler: a Dask scheduler
    address (``tcp://host:port``) to run the same :func:`replay_to_dir` there.
    The vehicle is passed as a name or path so workers load it themselves; None builds the generic
    one from each log.  vehicles / configs: one per log (a manifest), overriding vehicle / config_path.
    skipped: (file, why) of the files found that are not logs; listed in the fleet summary.
    """
    opts = options or ReplayOptions()
    logs = [Path(p) for p in paths]
    out = Path(out_root)
    out.mkdir(parents=True, exist_ok=True)
    dirs = _out_dirs(logs, out)
    bar = Progress(len(logs)) if progress else None
    t0 = time.perf_counter()
    results: list[dict[str, Any] | None] = [None] * len(logs)
    vs = list(vehicles) if vehicles is not None else [vehicle] * len(logs)
    cs = list(configs) if configs is not None else [config_path] * len(logs)
    args = [(str(p), v, str(d), c, opts) for p, d, v, c in zip(logs, dirs, vs, cs)]
    if scheduler:
        from dask.distributed import Client, as_completed

        with Client(scheduler, timeout="20s") as client:
            futs = [client.submit(replay_to_dir, *a, key=f"replay-{k}-{Path(a[0]).name}", pure=False)
                    for k, a in enumerate(args)]
            index = {f.key: k for k, f in enumerate(futs)}
            for fut in as_completed(futs):
                k = index[fut.key]
                try:
                    results[k] = fut.result()
                except Exception as exc:
                    results[k] = {"log": args[k][0], "readable": False, "error": f"{type(exc).__name__}: {exc}"}
                if bar:
                    bar.advance(logs[k].name)
    elif jobs <= 1 or len(logs) <= 1:
        for k, a in enumerate(args):
            results[k] = replay_to_dir(*a)
            if bar:
                bar.advance(logs[k].name)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed as cf_completed

        # spawn, not fork: the caller may have threads (a service, a test run) that fork would copy mid-lock
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(logs)), mp_context=ctx) as pool:
            futs = {pool.submit(replay_to_dir, *a): k for k, a in enumerate(args)}
            for fut in cf_completed(futs):
                k = futs[fut]
                try:
                    results[k] = fut.result()
                except Exception as exc:  # a worker died
                    results[k] = {"log": args[k][0], "readable": False, "error": f"{type(exc).__name__}: {exc}"}
                if bar:
                    bar.advance(logs[k].name)
    fleet = fleet_summary([r or {} for r in results], wall_s=time.perf_counter() - t0,
                          jobs=jobs, scheduler=scheduler)
    fleet["skipped_files"] = [{"file": f, "why": why} for f, why in skipped]
    write_fleet(fleet, out)
    return fleet


def fleet_summary(results: Sequence[Mapping[str, Any]], *, wall_s: float, jobs: int = 1,
                  scheduler: str | None = None) -> dict[str, Any]:
    def tot(key):
        vals = [r.get(key) for r in results if isinstance(r.get(key), (int, float))]
        return sum(vals) if vals else None

    readable = [r for r in results if r.get("readable")]
    counts: dict[str, int] = {}
    missing: dict[str, int] = {}
    for r in readable:
        for a, n in (r.get("decisions") or {}).get("counts", {}).items():
            counts[a] = counts.get(a, 0) + n
        for f in r.get("fields_missing") or {}:
            missing[f] = missing.get(f, 0) + 1
    p95 = [r["ouq_upper_bound"]["p95"] for r in readable
           if r.get("ouq_upper_bound") and r["ouq_upper_bound"].get("p95") is not None]
    from flightsw.replay_fleet import fleet_row

    rows = [fleet_row(r) for r in results]  # measured (from the log) first, then estimated (issue 18)
    meas = [x["measured_energy_wh"] for x in rows if isinstance(x["measured_energy_wh"], (int, float))]
    return {
        "logs": len(results),
        "readable_logs": len(readable),
        "unreadable_logs": [r.get("log") for r in results if not r.get("readable")],
        "incomplete_logs": [r.get("log") for r in readable if not r.get("complete")],
        "duration_s": tot("duration_s"),
        "measured_energy_wh": sum(meas) if meas else None,
        "energy_consumed_wh": tot("energy_consumed_wh"),
        "energy_generated_wh": tot("energy_generated_wh"),
        "time_pnon_above_1_s": tot("time_pnon_above_1_s"),
        "ouq_bound_p95": _percentiles(p95, ps=(50, 95)),
        "decisions": counts,
        "fields_missing_in_logs": missing,
        "wall_s": wall_s,
        "jobs": jobs,
        "scheduler": scheduler,
        "per_log": rows,
    }


def write_fleet(fleet: Mapping[str, Any], out: Path) -> None:
    from flightsw.replay_fleet import write_fleet_table

    (out / "fleet_summary.json").write_text(json.dumps(json_safe(dict(fleet)), indent=2, default=_json_default) + "\n")
    write_fleet_table(fleet["per_log"], out)
    from flightsw.replay_report import write_index

    write_index(fleet, out / "index.html")
    skipped = fleet.get("skipped_files") or []
    lines = [
        "# Fleet replay",
        "",
        f"- logs: {fleet['logs']} ({fleet['readable_logs']} readable), wall {_fmt(fleet['wall_s'])} s, "
        f"jobs {fleet['jobs']}{', scheduler ' + fleet['scheduler'] if fleet['scheduler'] else ''}",
        f"- files not replayed: {len(skipped)}" + "".join(f"\n  - {x['file']}: {x['why']}" for x in skipped),
        f"- log time: {_fmt(fleet['duration_s'])} s; **measured** battery energy {_fmt(fleet.get('measured_energy_wh'))} Wh; "
        f"estimated consumed {_fmt(fleet['energy_consumed_wh'])} Wh, generated {_fmt(fleet['energy_generated_wh'])} Wh; "
        f"estimated P_non > 1 for {_fmt(fleet['time_pnon_above_1_s'])} s",
        "- decisions: " + (", ".join(f"{k}: {v}" for k, v in sorted(fleet["decisions"].items())) or "none"),
        "",
        "| log | format | firmware | measured energy [Wh] | measured charge [mAh] | measured mean / peak power [W] "
        "| measured flight time [s] | measured min cell [V] | estimated consumed [Wh] | estimated R [mOhm/cell] "
        "| estimated U p95 | acting | stop |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in fleet["per_log"]:
        lines.append(f"| {os.path.basename(str(r['log']))} | {r['format']} | {r['firmware'] or 'n/a'} | "
                     f"{_fmt(r['measured_energy_wh'])} | {_fmt(r['measured_charge_mah'], 4)} | "
                     f"{_fmt(r['measured_mean_power_w'], 4)} / {_fmt(r['measured_peak_power_w'], 4)} | "
                     f"{_fmt(r['measured_flight_time_s'], 4)} | {_fmt(r['measured_min_cell_v'])} | "
                     f"{_fmt(r['estimated_energy_consumed_wh'])} | {_fmt(r['estimated_r_cell_mohm'])} | "
                     f"{_fmt(r['estimated_ouq_bound_p95'])} | {r['acting_decisions']} | {r['stop_reason']} |")
    (out / "fleet_summary.md").write_text("\n".join(lines) + "\n")
