"""One self-contained interactive HTML report per replayed log, and the fleet index page (issue 18).

Bokeh draws the time plots (zoom and pan linked across every plot: one shared time axis); all of
BokehJS is inlined (``bokeh.resources.INLINE``) so a report opens with no network.  Every time plot
carries the flight-mode bands and the event lines (arming, failsafe, battery warnings) of the log.
Axes are labelled in words with units.  P_non is on a log axis (0.01 to 1000: 0.1 and 50 both
read); the OUQ bounds are a band between the lower and the upper bound with epsilon drawn.  Generated
PV power is drawn only for a vehicle with PV (a non-solar vehicle generates nothing).  The GPS track
is a latitude / longitude plot (no map tiles: they would need the network).

The page records its own script errors and whether BokehJS rendered (``data-js-errors`` and
``data-bokeh-docs`` on ``<html>``), so a headless browser test can read both from the DOM.
"""
from __future__ import annotations

import html
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

#: at most this many points per line (a report stays a few MB for an hour of 50 Hz data)
MAX_POINTS = 5000
MODE_COLORS = ("#e8f1fa", "#fdf0e0", "#e9f6e9", "#f6e8f4", "#f4f4dc", "#e6f4f4", "#f2e6e6", "#ececec")
EVENT_COLORS = {"arm": "#2ca02c", "disarm": "#7f7f7f", "failsafe": "#d62728", "battery": "#ff7f0e",
                "error": "#9467bd", "flight": "#1f77b4", "info": "#8c564b"}
PNON_RANGE = (0.01, 1000.0)

_PROBE = """<script>
(function(){var h=document.documentElement;var errs=[];
function put(){h.setAttribute('data-js-errors', String(errs.length)); h.setAttribute('data-js-error-text', errs.join(' | '));}
window.addEventListener('error', function(e){errs.push(String(e.message||e)); put();});
window.addEventListener('unhandledrejection', function(e){errs.push('unhandled rejection: '+String(e.reason)); put();});
put();
function probe(){var n=(window.Bokeh&&window.Bokeh.documents)?window.Bokeh.documents.length:0;
h.setAttribute('data-bokeh-docs', String(n)); if(n===0){setTimeout(probe,50);}}
window.addEventListener('load', function(){setTimeout(probe,0);});})();
</script>"""


def _thin(t: np.ndarray, *ys: np.ndarray):
    if t.size <= MAX_POINTS:
        return (t, *ys)
    k = np.linspace(0, t.size - 1, MAX_POINTS).astype(int)
    return (t[k], *(y[k] for y in ys))


def _col(c: Mapping[str, Sequence], key: str) -> np.ndarray:
    return np.asarray([np.nan if x is None else x for x in c.get(key, [])], dtype=float)


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _fmt(x: Any, fmt: str = ".2f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:{fmt}}" if isinstance(x, (int, float)) else str(x)


def _decorate(fig, modes: Sequence[Mapping], events: Sequence[Mapping], t0: float, t_end: float) -> None:
    """Flight-mode bands and event lines on one time plot."""
    from bokeh.models import BoxAnnotation, Span

    names = sorted({m["mode"] for m in modes})
    color = {n: MODE_COLORS[k % len(MODE_COLORS)] for k, n in enumerate(names)}
    for k, m in enumerate(modes):
        a = m["t_s"] - t0
        b = (modes[k + 1]["t_s"] - t0) if k + 1 < len(modes) else t_end
        fig.add_layout(BoxAnnotation(left=a, right=b, fill_color=color[m["mode"]], fill_alpha=0.6, level="underlay"))
    for e in events:
        fig.add_layout(Span(location=e["t_s"] - t0, dimension="height", line_color=EVENT_COLORS.get(e["kind"], "#333"),
                            line_dash="dashed", line_width=1))


def _event_markers(fig, events: Sequence[Mapping], t0: float, y: float) -> None:
    """Hoverable markers naming each event (on the first plot only: the lines are on every plot)."""
    from bokeh.models import ColumnDataSource, HoverTool

    if not events:
        return
    src = ColumnDataSource({"t": [e["t_s"] - t0 for e in events], "y": [y] * len(events),
                            "text": [f"{e['kind']}: {e['text']}" for e in events],
                            "color": [EVENT_COLORS.get(e["kind"], "#333") for e in events]})
    r = fig.scatter("t", "y", source=src, size=9, color="color", marker="inverted_triangle", legend_label="events")
    fig.add_tools(HoverTool(renderers=[r], tooltips=[("t [s]", "@t{0.0}"), ("event", "@text")]))


def _mode_legend(modes: Sequence[Mapping]) -> str:
    names = sorted({m["mode"] for m in modes})
    color = {n: MODE_COLORS[k % len(MODE_COLORS)] for k, n in enumerate(names)}
    return " ".join(f'<span class="chip" style="background:{color[n]}">{_esc(n)}</span>' for n in names)


def report_html(res) -> str:
    """The interactive report of one ReplayResult (with its summary and analysis)."""
    from bokeh.embed import file_html
    from bokeh.layouts import column
    from bokeh.models import Range1d, Span
    from bokeh.plotting import figure
    from bokeh.resources import INLINE

    s = res.summary
    a = res.analysis or {}
    c = res.columns
    t_abs = _col(c, "t_s")
    health = a.get("health_series") or []
    info = res.info
    bats = list(info.batteries) if info is not None else []
    starts = [x for x in [t_abs[0] if t_abs.size else None] + [b.t_s[0] for b in bats if b.t_s] if x is not None]
    t0 = min(starts) if starts else 0.0
    ends = [x for x in [t_abs[-1] if t_abs.size else None] + [b.t_s[-1] for b in bats if b.t_s] if x is not None]
    t_end = (max(ends) - t0) if ends else 1.0
    modes = a.get("modes") or []
    events = a.get("events") or []
    t = t_abs - t0
    x_range = Range1d(0.0, max(t_end, 1e-3))
    tools = "xpan,xwheel_zoom,box_zoom,reset,save,hover"
    figs = []

    def fig(title: str, ylabel: str, **kw):
        f = figure(title=title, x_range=x_range, height=260, sizing_mode="stretch_width", tools=tools,
                   x_axis_label="time since the start of the log [s]", y_axis_label=ylabel, **kw)
        _decorate(f, modes, events, t0, t_end)
        figs.append(f)
        return f

    # 1. battery voltage: measured, and sag-compensated (estimated)
    f = fig("Battery voltage: measured, and sag-compensated V + R I (estimated)", "voltage [V]")
    palette = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")
    for k, b in enumerate(bats):
        tb, vb = _thin(np.asarray(b.t_s, float) - t0, np.asarray(b.voltage_v, float))
        f.line(tb, vb, color=palette[k % 4], legend_label=f"battery {b.instance} measured")
    for k, h in enumerate(health):
        th, vc = _thin(np.asarray(h["t_s"], float) - t0, np.asarray(h["v_comp_v"], float))
        f.line(th, vc, color=palette[k % 4], line_dash="dotted", legend_label=f"battery {h['instance']} sag-compensated")
    _event_markers(f, events, t0, float(np.nanmax([np.nanmax(b.voltage_v) for b in bats])) if bats and any(
        np.isfinite(b.voltage_v).any() for b in bats) else 0.0)
    f.legend.click_policy = "hide"
    # 2. power: measured V I per battery; estimated consumed P_c
    f = fig("Power: measured V I per battery, and consumed power P_c (estimated by flightsw)", "power [W]")
    for k, b in enumerate(bats):
        tb, pb = _thin(np.asarray(b.t_s, float) - t0, np.asarray(b.voltage_v, float) * np.asarray(b.current_a, float))
        f.line(tb, pb, color=palette[k % 4], legend_label=f"battery {b.instance} measured V I")
    pc, pcs = _col(c, "pc_w"), _col(c, "pc_std_w")
    if t.size and np.isfinite(pc).any():
        tt, y, sd = _thin(t, pc, pcs)
        f.varea(tt, y - sd, y + sd, fill_color="#ff7f0e", fill_alpha=0.2, legend_label="P_c +- 1 sigma (estimated)")
        f.line(tt, y, color="#ff7f0e", legend_label="P_c (estimated)")
    if (s.get("vehicle") or {}).get("has_pv"):
        pg, pgs = _col(c, "pg_w"), _col(c, "pg_std_w")
        if np.isfinite(pg).any():
            tt, y, sd = _thin(t, pg, pgs)
            f.varea(tt, y - sd, y + sd, fill_color="#2ca02c", fill_alpha=0.2, legend_label="P_g +- 1 sigma (estimated)")
            f.line(tt, y, color="#2ca02c", legend_label="generated P_g (estimated)")
    f.legend.click_policy = "hide"
    # 3. P_non on a log axis
    f = fig("Self-power ratio P_non = P_c / P_g (estimated; above 1: not self-powered)", "P_non [-] (log scale)",
            y_axis_type="log", y_range=Range1d(*PNON_RANGE))
    pn = _col(c, "pnon")
    if t.size:
        shown = np.where(np.isfinite(pn) & (pn > 0), np.clip(pn, PNON_RANGE[0], PNON_RANGE[1]), np.nan)
        tt, y = _thin(t, shown)
        f.line(tt, y, color="#1f77b4", legend_label="P_non (clipped to the axis)")
    f.add_layout(Span(location=1.0, dimension="width", line_color="#d62728", line_width=1.5))
    if not np.isfinite(pn).any() or not (s.get("vehicle") or {}).get("has_pv", True):
        f.title.text += " - no PV on this vehicle: P_g = 0, P_non is not finite"
    # 4. OUQ band
    f = fig("OUQ bounds on P[P_non > 1] (estimated): band from lower bound L to upper bound U", "probability [-]",
            y_range=Range1d(-0.02, 1.02))
    ub, lb = _col(c, "upper_bound"), _col(c, "lower_bound")
    if t.size and np.isfinite(ub).any():
        tt, u, l = _thin(t, ub, lb)
        f.varea(tt, np.where(np.isfinite(l), l, 0.0), u, fill_color="#9467bd", fill_alpha=0.35,
                legend_label="[L, U] band")
        f.line(tt, u, color="#9467bd", legend_label="U (upper bound)")
        f.line(tt, l, color="#9467bd", line_dash="dashed", legend_label="L (lower bound)")
    eps = s.get("epsilon")
    if isinstance(eps, (int, float)) and math.isfinite(eps):
        f.add_layout(Span(location=eps, dimension="width", line_color="#d62728", line_dash="dotted"))
    # 5. battery health
    if health:
        f = fig("Internal resistance per cell (estimated, recursive least squares on V and I)", "resistance [mOhm per cell]")
        for k, h in enumerate(health):
            th, r = _thin(np.asarray(h["t_s"], float) - t0, np.asarray(h["r_cell_ohm"], float) * 1e3)
            f.line(th, r, color=palette[k % 4], legend_label=f"battery {h['instance']}")
        f = fig("State of charge (estimated)", "state of charge [%]", y_range=Range1d(-2, 102))
        for k, h in enumerate(health):
            th, soc, socv = _thin(np.asarray(h["t_s"], float) - t0, np.asarray(h["soc"], float) * 100,
                                  np.asarray(h["soc_voltage"], float) * 100)
            f.line(th, soc, color=palette[k % 4], legend_label=f"battery {h['instance']} SoC")
            f.line(th, socv, color=palette[k % 4], line_dash="dotted", legend_label=f"battery {h['instance']} from voltage")
        if any(np.isfinite(np.asarray(h["remaining_s"], float)).any() for h in health):
            f = fig("Remaining flight time at the present load (estimated)", "remaining time [min]")
            for k, h in enumerate(health):
                th, rem = _thin(np.asarray(h["t_s"], float) - t0, np.asarray(h["remaining_s"], float) / 60.0)
                f.line(th, rem, color=palette[k % 4], legend_label=f"battery {h['instance']}")
    items = list(figs)
    track = a.get("track") or {}
    if track.get("t_s"):
        from bokeh.models import ColumnDataSource, HoverTool

        tr = figure(title="GPS track (latitude / longitude, no map: the report needs no network)",
                    height=420, sizing_mode="stretch_width", match_aspect=True, tools="pan,wheel_zoom,box_zoom,reset,save",
                    x_axis_label="longitude [deg]", y_axis_label="latitude [deg]")
        tt, lat, lon, alt = _thin(np.asarray(track["t_s"], float) - t0, np.asarray(track["lat_deg"], float),
                                  np.asarray(track["lon_deg"], float), np.asarray(track["alt_m"], float))
        src = ColumnDataSource({"lon": lon, "lat": lat, "t": tt, "alt": alt})
        tr.line("lon", "lat", source=src, color="#1f77b4")
        r = tr.scatter("lon", "lat", source=src, size=3, color="#1f77b4")
        tr.add_tools(HoverTool(renderers=[r], tooltips=[("t [s]", "@t{0.0}"), ("altitude [m]", "@alt{0.0}")]))
        tr.scatter([lon[0]], [lat[0]], size=10, color="#2ca02c", legend_label="start")
        tr.scatter([lon[-1]], [lat[-1]], size=10, color="#d62728", legend_label="end")
        items.append(tr)
    body = file_html(column(*items, sizing_mode="stretch_width"), resources=INLINE,
                     title=f"Replay: {os.path.basename(str(s.get('log')))}")
    head = _report_header(s, a, modes)
    body = body.replace("<head>", "<head>\n" + _PROBE, 1)
    return body.replace("<body>", "<body>\n" + head, 1)


def _report_header(s: Mapping[str, Any], a: Mapping[str, Any], modes) -> str:
    from flightsw.replay_analysis import headline

    m = s.get("measured") or {}
    rows_m = "".join(
        f"<tr><td>battery {b['instance']}{' (charging)' if b['charging'] else ''}</td><td>{_fmt(b['energy_wh'])}</td>"
        f"<td>{_fmt(b['charge_mah'], '.0f')}</td><td>{_fmt(b['reported_mah'], '.0f')}</td>"
        f"<td>{_fmt(b['mean_power_w'], '.0f')}</td><td>{_fmt(b['peak_power_w'], '.0f')}</td>"
        f"<td>{_fmt(b['min_cell_v'], '.3f')} ({_esc(b['min_cell_v_source'])})</td></tr>"
        for b in m.get("batteries") or [])
    lines = "".join(f"<li>{_esc(x.strip())}</li>" for x in headline(s))
    ev = "".join(f"<tr><td>{e['t_s']:.1f}</td>"
                 f"<td>{_esc(e['kind'])}</td><td>{_esc(e['text'])}</td></tr>" for e in (a.get("events") or [])[:200])
    veh = s.get("vehicle") or {}
    return f"""<style>body{{font-family:sans-serif;margin:1em 2em}} table{{border-collapse:collapse;margin:.5em 0}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:left}} .chip{{padding:1px 6px;margin:0 2px;border:1px solid #bbb}}
.m{{color:#1f4e79}} .e{{color:#7a4a00}}</style>
<h1>Replay: {_esc(os.path.basename(str(s.get('log'))))}</h1>
<ul>{lines}</ul>
<p>Vehicle: {_esc(veh.get('why', ''))}</p>
<h2 class="m">Measured by the log</h2>
<table><tr><th>battery</th><th>energy [Wh]</th><th>charge [mAh]</th><th>autopilot's own count [mAh]</th>
<th>mean power [W]</th><th>peak power [W]</th><th>lowest cell voltage [V]</th></tr>{rows_m}</table>
<p class="m">Flight time {_fmt(m.get('flight_time_s'), '.0f')} s ({_esc(m.get('flight_time_source', ''))}); {_esc(m.get('source', ''))}.</p>
<p>Flight modes (bands on every time plot): {_mode_legend(modes) or 'none in the log'}.
Events: dashed lines on every time plot, hover the triangles on the first plot.</p>
<details><summary>Events ({len(a.get('events') or [])})</summary><table><tr><th>t [s] (log clock)</th><th>kind</th><th>what</th></tr>{ev}</table></details>
<h2 class="e">Over the flight (drag to zoom, the time axes are linked)</h2>
"""


def write_report(res, path: Path) -> Path:
    path.write_text(report_html(res), encoding="utf-8")
    return path


def write_index(fleet: Mapping[str, Any], path: Path) -> Path:
    """The fleet index: every log with its headline numbers, linking its report; columns sort on click."""
    from flightsw.replay_fleet import FLEET_COLUMNS

    cols = [k for k in FLEET_COLUMNS if k not in ("out_dir", "report", "wall_s")]
    base = path.parent

    def cell(r, k):
        v = r.get(k)
        if k == "log":
            name = _esc(os.path.basename(str(v)))
            rep = r.get("report")
            if rep:
                return f'<td data-v="{name}"><a href="{_esc(os.path.relpath(rep, base))}">{name}</a></td>'
            return f'<td data-v="{name}">{name}</td>'
        if isinstance(v, float):
            return f'<td data-v="{v if math.isfinite(v) else ""}">{_fmt(v, ".3g") if abs(v) < 1e-3 else _fmt(v)}</td>'
        return f'<td data-v="{_esc("" if v is None else v)}">{_esc("" if v is None else v)}</td>'

    head = "".join(f'<th onclick="sortBy({k})" title="click to sort">{_esc(c.replace("_", " "))}</th>'
                   for k, c in enumerate(cols))
    body = "".join("<tr>" + "".join(cell(r, k) for k in cols) + "</tr>" for r in fleet.get("per_log") or [])
    skipped = "".join(f"<li>{_esc(x['file'])}: {_esc(x['why'])}</li>" for x in fleet.get("skipped_files") or [])
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>Fleet replay</title>{_PROBE}
<style>body{{font-family:sans-serif;margin:1em 2em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 6px}} th{{cursor:pointer;background:#f4f4f4}}</style></head><body>
<h1>Fleet replay: {fleet.get('readable_logs')} of {fleet.get('logs')} logs read</h1>
<p>Measured battery energy over the fleet: {_fmt(fleet.get('measured_energy_wh'))} Wh (from the logs' own V and I);
estimated consumed: {_fmt(fleet.get('energy_consumed_wh'))} Wh (flightsw's P_c). Columns named measured_ come
from the log, estimated_ from flightsw.</p>
<table id="fleet"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>
<h2>Files not replayed</h2><ul>{skipped or '<li>none</li>'}</ul>
<script>
var dir = {{}};
function sortBy(k) {{
  var tb = document.querySelector('#fleet tbody');
  var rows = Array.prototype.slice.call(tb.rows);
  dir[k] = !dir[k];
  rows.sort(function(a, b) {{
    var x = a.cells[k].getAttribute('data-v'), y = b.cells[k].getAttribute('data-v');
    var fx = parseFloat(x), fy = parseFloat(y);
    var c = (!isNaN(fx) && !isNaN(fy)) ? fx - fy : String(x).localeCompare(String(y));
    return dir[k] ? c : -c;
  }});
  rows.forEach(function(r) {{ tb.appendChild(r); }});
}}
document.documentElement.setAttribute('data-bokeh-docs', 'none');
</script></body></html>
"""
    path.write_text(page, encoding="utf-8")
    return path
