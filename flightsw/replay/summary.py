"""What a replay found, as numbers and text: integrals, percentiles, what the log lacks (summary.json / summary.md)."""
from __future__ import annotations

import math
import os
import re
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Sequence

from flightsw.adapters.logs import LogReport

if TYPE_CHECKING:  # annotations only: run imports this module
    from flightsw.replay.run import ReplayOptions, ReplayResult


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
        "endurance": endurance_summary(c),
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


def endurance_summary(c: Mapping[str, list]) -> dict[str, Any] | None:
    """The live endurance numbers along the log (issue 17): min, last and where the minimum was, from the
    timeline columns ``excess_time_s``, ``charge_margin_s``, ``night_certificate_u`` (the Step's fields);
    None when the timeline does not carry them."""
    if "excess_time_s" not in c:
        return None
    t = c["t_s"]
    out: dict[str, Any] = {}
    for key, worst in (("excess_time_s", min), ("charge_margin_s", min), ("night_certificate_u", max)):
        col = c.get(key) or []
        pts = [(v, tt) for v, tt in zip(col, t) if v is not None and isinstance(v, (int, float)) and math.isfinite(v)]
        if not pts:
            out[key] = {"worst": None, "worst_at_s": None, "last": None, "evaluated_steps": 0}
            continue
        v_w, t_w = worst(pts, key=lambda p: p[0])
        out[key] = {"worst": v_w, "worst_at_s": t_w, "last": pts[-1][0], "evaluated_steps": len(pts)}
    return out


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "n/a"
        return f"{x:.{nd}g}" if abs(x) < 1e-3 or abs(x) >= 1e5 else f"{x:.{nd}f}"
    return str(x)


def _headline(s: Mapping[str, Any]) -> list[str]:
    from flightsw.replay.analysis import headline

    return headline(s) + ([f"vehicle: {s['vehicle']['why']}"] if (s.get("vehicle") or {}).get("why") else [])


def _endurance_lines(e: Mapping[str, Any] | None) -> list[str]:
    """The endurance section of summary.md (worst = min for the margins, max for U)."""
    if e is None:
        return []
    h = 1.0 / 3600.0

    def hours(x):
        return None if x is None else x * h
    ex, cm, nu = e["excess_time_s"], e["charge_margin_s"], e["night_certificate_u"]
    return ["## Endurance (live, from the estimate and the state of charge)", "",
            "| quantity | worst | at t [s] | last |", "| --- | --- | --- | --- |",
            f"| excess time [h] (min) | {_fmt(hours(ex['worst']))} | {_fmt(ex['worst_at_s'])} | {_fmt(hours(ex['last']))} |",
            f"| charge margin [h] (min) | {_fmt(hours(cm['worst']))} | {_fmt(cm['worst_at_s'])} | {_fmt(hours(cm['last']))} |",
            f"| night certificate U (max) | {_fmt(nu['worst'])} | {_fmt(nu['worst_at_s'])} | {_fmt(nu['last'])} |",
            ""]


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
        *_endurance_lines(s.get("endurance")),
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
