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
function isPlot(o){var c=o&&o.constructor; while(c){if(c.__name__==='Plot'){return true;} c=Object.getPrototypeOf(c);} return false;}
function probe(){
  if(!window.Bokeh){h.setAttribute('data-bokeh-docs', 'none'); return;}  // a page without plots (the index)
  var docs=(window.Bokeh&&window.Bokeh.documents)?window.Bokeh.documents:[];
  h.setAttribute('data-bokeh-docs', String(docs.length));
  if(docs.length===0||!docs.every(function(d){return d.is_idle;})){setTimeout(probe,50); return;}
  var models=0, drawn=0;
  docs.forEach(function(d){d.all_models.forEach(function(m){if(isPlot(m)){models++;}});});
  for(var v of window.Bokeh.index.query(function(v){return isPlot(v.model);})){
    var r=v.el.getBoundingClientRect(); if(v.has_finished()&&r.width>0&&r.height>0){drawn++;}}
  h.setAttribute('data-bokeh-plots', String(models)); h.setAttribute('data-bokeh-plots-drawn', String(drawn));
  h.setAttribute('data-bokeh-idle', '1');}
window.addEventListener('load', function(){setTimeout(probe,0);});})();
</script>"""


def _thin(t: np.ndarray, *ys: np.ndarray, sparse: bool = False):
    """At most MAX_POINTS samples.  A missing value breaks the line (a gap in the log stays a gap), except
    with ``sparse``: a column carried only on some rows, drawn through the rows that have it."""
    if ys and sparse:
        ok = np.isfinite(t) & np.isfinite(ys[0])
        if not ok.all():
            t, ys = t[ok], tuple(y[ok] for y in ys)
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


def _mode_colors(modes: Sequence[Mapping]) -> dict[str, str]:
    names = sorted({m["mode"] for m in modes})
    return {n: MODE_COLORS[k % len(MODE_COLORS)] for k, n in enumerate(names)}


def _mode_spans(modes: Sequence[Mapping], t0: float, t_end: float) -> list[tuple[float, float, str]]:
    return [(m["t_s"] - t0, (modes[k + 1]["t_s"] - t0) if k + 1 < len(modes) else t_end, m["mode"])
            for k, m in enumerate(modes)]


def _decoration_sources(modes: Sequence[Mapping], events: Sequence[Mapping], t0: float, t_end: float):
    """One data source for the mode bands and one for the event lines, shared by every time plot (a few
    models in the page instead of one annotation per band per plot: the page builds several times faster)."""
    from bokeh.models import ColumnDataSource

    color = _mode_colors(modes)
    spans = _mode_spans(modes, t0, t_end)
    bands = ColumnDataSource({"x0": [a for a, _, _ in spans], "x1": [b for _, b, _ in spans],
                              "color": [color[n] for _, _, n in spans]})
    lines = ColumnDataSource({"x": [e["t_s"] - t0 for e in events],
                              "color": [EVENT_COLORS.get(e["kind"], "#333") for e in events]})
    return bands, lines


def _decorate(fig, sources) -> None:
    """Flight-mode bands and event lines on one time plot."""
    bands, lines = sources
    if bands.data["x0"]:
        fig.vstrip(x0="x0", x1="x1", source=bands, fill_color="color", fill_alpha=0.6, line_alpha=0, level="underlay")
    if lines.data["x"]:
        fig.vspan(x="x", source=lines, line_color="color", line_dash="dashed", line_width=1)


def _timeline_strip(fig, modes: Sequence[Mapping], events: Sequence[Mapping], t0: float, t_end: float) -> None:
    """The flight timeline plot: each mode named in its band, each event a hoverable marker with its text."""
    from bokeh.models import ColumnDataSource, HoverTool, LabelSet

    spans = _mode_spans(modes, t0, t_end)
    if spans:
        color = _mode_colors(modes)
        band = ColumnDataSource({"a": [x for x, _, _ in spans], "b": [y for _, y, _ in spans],
                                 "mode": [n for _, _, n in spans], "color": [color[n] for _, _, n in spans]})
        r = fig.quad(left="a", right="b", bottom=0.5, top=1.0, source=band, fill_color="color", fill_alpha=0.9,
                     line_color="#999", legend_label="flight mode (hover)")
        fig.add_tools(HoverTool(renderers=[r], tooltips=[("mode", "@mode"), ("from [s]", "@a{0.0}"),
                                                         ("to [s]", "@b{0.0}")]))
        # names only in bands wide enough to hold them (the rest: hover); two rows for neighbours
        wide = [(x, n) for x, y, n in spans if (y - x) >= 0.04 * max(t_end, 1e-3)]
        src = ColumnDataSource({"x": [x for x, _ in wide], "y": [0.8 if k % 2 == 0 else 0.58 for k in range(len(wide))],
                                "text": [" " + n for _, n in wide]})
        fig.add_layout(LabelSet(x="x", y="y", text="text", source=src, text_font_size="11px", text_color="#222"))
    if events:
        kinds = [e["kind"] for e in events]
        src = ColumnDataSource({"t": [e["t_s"] - t0 for e in events], "y": [0.2 + 0.1 * (k % 2) for k in range(len(events))],
                                "kind": kinds, "text": [e["text"] for e in events],
                                "color": [EVENT_COLORS.get(k, "#333") for k in kinds]})
        r = fig.scatter("t", "y", source=src, size=11, color="color", marker="inverted_triangle",
                        legend_label="event (hover)")
        fig.add_tools(HoverTool(renderers=[r], tooltips=[("time [s]", "@t{0.0}"), ("event", "@kind: @text")]))
    else:
        from bokeh.models import Label

        fig.add_layout(Label(x=5, y=5, x_units="screen", y_units="screen", text="no events in the log",
                             text_font_size="11px", text_color="#555"))


def _note(fig, text: str) -> None:
    """A sentence drawn inside a plot that has nothing to show, saying why."""
    from bokeh.models import Label

    fig.add_layout(Label(x=12, y=12, x_units="screen", y_units="screen", text=text, text_font_size="13px",
                         text_color="#a00", background_fill_color="white", background_fill_alpha=0.85))


def _chips(names_colors: Mapping[str, str]) -> str:
    return " ".join(f'<span class="chip" style="background:{c}">{_esc(n)}</span>' for n, c in names_colors.items())


def _track_plot(track: Mapping[str, Sequence[float]], t0: float):
    """The GPS track in metres east / north of the first fix (flat earth: one Earth radius, the project's),
    equal scales; latitude, longitude, altitude and time on hover.  No map tiles: they need the network."""
    from bokeh.models import ColumnDataSource, HoverTool
    from bokeh.plotting import figure

    from flightsw.telemetry.conventions import EARTH_RADIUS_M

    tt, lat, lon, alt = _thin(np.asarray(track["t_s"], float) - t0, np.asarray(track["lat_deg"], float),
                              np.asarray(track["lon_deg"], float), np.asarray(track["alt_m"], float))
    north = np.radians(lat - lat[0]) * EARTH_RADIUS_M
    east = np.radians(lon - lon[0]) * EARTH_RADIUS_M * math.cos(math.radians(float(lat[0])))
    where = f"{abs(lat[0]):.6f} deg {'N' if lat[0] >= 0 else 'S'}, {abs(lon[0]):.6f} deg {'E' if lon[0] >= 0 else 'W'}"
    tr = figure(title=f"GPS track from the first fix ({where}; no map: the report needs no network)", height=460, sizing_mode="stretch_width", match_aspect=True,
                tools="pan,wheel_zoom,box_zoom,reset,save", x_axis_label="east of the first fix [m]",
                y_axis_label="north of the first fix [m]")
    src = ColumnDataSource({"e": east, "n": north, "lat": lat, "lon": lon, "t": tt, "alt": alt})
    tr.line("e", "n", source=src, color="#1f77b4", legend_label="track")
    r = tr.scatter("e", "n", source=src, size=3, color="#1f77b4")
    tr.add_tools(HoverTool(renderers=[r], tooltips=[("time [s]", "@t{0.0}"), ("latitude [deg]", "@lat{0.000000}"),
                                                    ("longitude [deg]", "@lon{0.000000}"),
                                                    ("altitude [m]", "@alt{0.0}")]))
    tr.scatter([east[0]], [north[0]], size=11, color="#2ca02c", legend_label="start")
    tr.scatter([east[-1]], [north[-1]], size=11, color="#d62728", legend_label="end")
    return tr


def report_html(res) -> str:
    """The interactive report of one ReplayResult (with its summary and analysis)."""
    from bokeh.core.templates import FILE
    from bokeh.embed import file_html
    from bokeh.layouts import column
    from bokeh.models import DataRange1d, HoverTool, Range1d
    from bokeh.plotting import figure
    from bokeh.resources import INLINE

    s = res.summary
    a = res.analysis or {}
    c = res.columns
    t_abs = _col(c, "t_s")
    health = a.get("health_series") or []
    info = res.info
    bats = list(info.batteries) if info is not None else []
    has_pv = bool((s.get("vehicle") or {}).get("has_pv", True))
    starts = [x for x in [t_abs[0] if t_abs.size else None] + [b.t_s[0] for b in bats if b.t_s] if x is not None]
    t0 = min(starts) if starts else 0.0
    ends = [x for x in [t_abs[-1] if t_abs.size else None] + [b.t_s[-1] for b in bats if b.t_s] if x is not None]
    t_end = (max(ends) - t0) if ends else 1.0
    modes = a.get("modes") or []
    events = a.get("events") or []
    t = t_abs - t0
    x_range = Range1d(0.0, max(t_end, 1e-3))
    decoration = _decoration_sources(modes, events, t0, t_end)
    figs = []

    def fig(title: str, ylabel: str, height: int = 260, **kw):
        f = figure(title=title, x_range=x_range, height=height, sizing_mode="stretch_width",
                   tools="xpan,xwheel_zoom,box_zoom,reset,save", x_axis_label="time since the start of the log [s]",
                   y_axis_label=ylabel, **kw)
        f.add_tools(HoverTool(tooltips=[("time [s]", "$x{0.0}"), (ylabel, "$y{0.000}")]))
        _decorate(f, decoration)
        figs.append(f)
        return f

    # 0. the flight timeline: modes named, events hoverable
    f = fig("Flight timeline: flight modes (bands, on every plot) and events (dashed lines, on every plot; "
            "hover the triangles)", "", height=130, y_range=Range1d(0, 1))
    f.yaxis.visible = False
    _timeline_strip(f, modes, events, t0, t_end)
    if not modes:
        _note(f, "the log records no flight mode")
    # 1. battery voltage: measured, and sag-compensated (estimated)
    f = fig("Battery voltage: measured by the log, and sag-compensated V + R I (estimated)", "battery voltage [V]")
    palette = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")
    for k, b in enumerate(bats):
        tb, vb = _thin(np.asarray(b.t_s, float) - t0, np.asarray(b.voltage_v, float))
        f.line(tb, vb, color=palette[k % 4], legend_label=f"battery {b.instance} measured")
    for k, h in enumerate(health):
        th, vc = _thin(np.asarray(h["t_s"], float) - t0, np.asarray(h["v_comp_v"], float))
        f.line(th, vc, color=palette[k % 4], line_dash="dotted", legend_label=f"battery {h['instance']} sag-comp. (est.)")
    if not bats:
        _note(f, "the log has no battery voltage")
    # 2. power: measured V I per battery; estimated consumed P_c
    f = fig("Power: V I per battery measured by the log, and consumed power P_c estimated by flightsw", "power [W]")
    for k, b in enumerate(bats):
        tb, pb = _thin(np.asarray(b.t_s, float) - t0, np.asarray(b.voltage_v, float) * np.asarray(b.current_a, float))
        f.line(tb, pb, color=palette[k % 4], legend_label=f"battery {b.instance} V I (measured)")
    pc, pcs = _col(c, "pc_w"), _col(c, "pc_std_w")
    if t.size and np.isfinite(pc).any():
        tt, y, sd = _thin(t, pc, pcs)
        f.varea(tt, y - sd, y + sd, fill_color="#ff7f0e", fill_alpha=0.2, legend_label="P_c +- 1 sigma (est.)")
        f.line(tt, y, color="#ff7f0e", legend_label="P_c (estimated)")
    if has_pv:
        pg, pgs = _col(c, "pg_w"), _col(c, "pg_std_w")
        if np.isfinite(pg).any():
            tt, y, sd = _thin(t, pg, pgs)
            f.varea(tt, y - sd, y + sd, fill_color="#2ca02c", fill_alpha=0.2, legend_label="P_g +- 1 sigma (est.)")
            f.line(tt, y, color="#2ca02c", legend_label="generated P_g (est.)")
    # 3. P_non on a log axis
    f = fig("Self-power ratio P_non = P_c / P_g (estimated by flightsw; above the red line at 1: not self-powered)",
            "P_non [-] (log scale)", y_axis_type="log", y_range=Range1d(*PNON_RANGE))
    pn = _col(c, "pnon")
    f.line([0.0, t_end], [1.0, 1.0], color="#d62728", line_width=1.5, legend_label="P_non = 1 (break-even)")
    if has_pv and t.size and (~np.isnan(pn) & (pn > 0)).any():
        shown = np.where(~np.isnan(pn) & (pn > 0), np.clip(pn, PNON_RANGE[0], PNON_RANGE[1]), np.nan)  # inf: top
        tt, y = _thin(t, shown)
        f.line(tt, y, color="#1f77b4", legend_label="P_non (est., clipped to the axis)")
    elif not has_pv:
        _note(f, "no PV on this vehicle: P_g = 0, so P_non = P_c / P_g is infinite throughout (nothing to draw)")
    else:
        _note(f, "P_non was not estimated on this log")
    # 4. OUQ band
    f = fig("OUQ bounds on P[P_non > 1] (estimated by flightsw): shaded band from the lower bound L to the upper "
            "bound U; dotted red: epsilon", "probability [-]", y_range=Range1d(-0.02, 1.02))
    ub, lb = _col(c, "upper_bound"), _col(c, "lower_bound")
    if t.size and np.isfinite(ub).any() and has_pv:
        tt, u, l = _thin(t, ub, lb)
        f.varea(tt, np.where(np.isfinite(l), l, 0.0), u, fill_color="#9467bd", fill_alpha=0.35,
                legend_label="[L, U] band")
        f.line(tt, u, color="#6a3d9a", line_width=1.5, legend_label="U (upper bound)")
        f.line(tt, l, color="#6a3d9a", line_dash="dashed", legend_label="L (lower bound)")
    elif not has_pv:
        _note(f, "no PV on this vehicle: never self-powered, U = L = 1 by definition (nothing to bound)")
    else:
        _note(f, "the OUQ bounds were not computed on this log")
    eps = s.get("epsilon")
    if isinstance(eps, (int, float)) and math.isfinite(eps):
        f.line([0.0, t_end], [eps, eps], color="#d62728", line_dash="dotted", line_width=1.5,
               legend_label=f"epsilon = {eps:g}")
    # 5. battery health
    if health:
        f = fig("Internal resistance per cell (estimated: recursive least squares on V and I, as PX4's battery library)",
                "resistance [mOhm per cell]")
        for k, h in enumerate(health):
            th, r = _thin(np.asarray(h["t_s"], float) - t0, np.asarray(h["r_cell_ohm"], float) * 1e3)
            f.line(th, r, color=palette[k % 4], legend_label=f"battery {h['instance']} (est.)")
        f = fig("State of charge: flightsw's estimate (coulomb counted, leaning on the sag-compensated voltage) and "
                "the autopilot's own", "state of charge [%]", y_range=Range1d(-2, 102))
        for k, h in enumerate(health):
            th, soc, socv = _thin(np.asarray(h["t_s"], float) - t0, np.asarray(h["soc"], float) * 100,
                                  np.asarray(h["soc_voltage"], float) * 100)
            f.line(th, soc, color=palette[k % 4], line_width=2, legend_label=f"battery {h['instance']} SoC (est.)")
            f.line(th, socv, color=palette[k % 4], line_dash="dotted",
                   legend_label=f"battery {h['instance']} from voltage (est.)")
        rep = _col(c, "battery_remaining_frac")
        if t.size and np.isfinite(rep).any():
            tt, y = _thin(t, rep * 100, sparse=True)
            f.line(tt, y, color="#555", line_dash="dashdot", legend_label="autopilot's own (logged)")
        f = fig("Remaining flight time at the present load (estimated; given only while the pack carries a flight "
                "load and its capacity is known)", "remaining time [min]", y_range=DataRange1d(start=0))
        any_rem = False
        for k, h in enumerate(health):
            rem = np.asarray(h["remaining_s"], float)
            if np.isfinite(rem).any():
                any_rem = True
                th, y = _thin(np.asarray(h["t_s"], float) - t0, rem / 60.0)
                f.line(th, y, color=palette[k % 4], legend_label=f"battery {h['instance']} (est.)")
        if not any_rem:
            f.line([], [], legend_label="(none)")
            _note(f, "no remaining time: " + "; ".join(n for h in health for n in h.get("notes", [])
                                                          if "remaining" in n or "capacity" in n)[:160])
    for f in figs:
        if not f.legend:  # an empty legend still takes its width: every plot's time axis lines up
            f.line([], [], legend_label="(nothing drawn)")
        if f.legend:
            f.legend.click_policy = "hide"
            f.legend.label_width = 190  # one legend width on every plot: the linked time axes line up
            f.legend.label_text_font_size = "12px"
            f.add_layout(f.legend[0], "right")
        else:
            f.min_border_right = 0
    items = list(figs)
    track = a.get("track") or {}
    if track.get("t_s"):
        items.append(_track_plot(track, t0))
    return file_html(column(*items, sizing_mode="stretch_width"), resources=INLINE,
                     title=f"Replay: {os.path.basename(str(s.get('log')))}", template=_page_template(),
                     template_variables={"base": FILE, "probe": _PROBE, "header": _report_header(s, a, modes, t0),
                                         "footer": _report_footer(s, track)})


def _page_template():
    """Bokeh's own page with the error probe first in <head> and the header above the plots (a string
    replace on the page would hit the inlined BokehJS, which itself contains '<body>')."""
    from bokeh.core.templates import get_env

    return get_env().from_string(
        '{% extends base %}'
        '{% block preamble %}{{ probe }}{% endblock %}'
        '{% block contents %}<div class="report-header">{{ header }}</div>{{ super() }}'
        '<div class="report-footer">{{ footer }}</div>{% endblock %}')


def _report_footer(s: Mapping[str, Any], track: Mapping[str, Any]) -> str:
    pngs = [f for f in s.get("files") or [] if f.endswith(".png")]
    no_track = "" if track.get("t_s") else "<p><b>GPS track:</b> not drawn: the log has no position with a 3D fix.</p>"
    imgs = "".join(f'<figure><img src="{_esc(p)}" alt="{_esc(p)}" style="max-width:100%"><figcaption>{_esc(p)}'
                   f'</figcaption></figure>' for p in pngs)
    return (no_track + (f"<h2>Static figures (PNG, for papers)</h2>{imgs}" if pngs else "")
            + "<h2>Notes</h2><ul>" + "".join(f"<li>{_esc(n)}</li>" for n in s.get("notes") or []) + "</ul>")


def _report_header(s: Mapping[str, Any], a: Mapping[str, Any], modes, t0: float) -> str:
    from flightsw.replay.analysis import headline

    m = s.get("measured") or {}
    rows_m = "".join(
        f"<tr><td>battery {b['instance']}{' (charging)' if b['charging'] else ''}</td><td>{_fmt(b['energy_wh'])}</td>"
        f"<td>{_fmt(b['charge_mah'], '.0f')}</td><td>{_fmt(b['reported_mah'], '.0f')}</td>"
        f"<td>{_fmt(b['mean_power_w'], '.0f')}</td><td>{_fmt(b['peak_power_w'], '.0f')}</td>"
        f"<td>{_fmt(b['min_cell_v'], '.3f')} ({_esc(b['min_cell_v_source'])})</td></tr>"
        for b in m.get("batteries") or [])
    rows_h = "".join(
        f"<tr><td>battery {h['instance']}</td><td>{_fmt((h['r_cell_final_ohm'] or 0) * 1e3, '.1f')}</td>"
        f"<td>{_fmt(100 * h['soc_start'] if h['soc_start'] is not None else None, '.0f')} &rarr; "
        f"{_fmt(100 * h['soc_end'] if h['soc_end'] is not None else None, '.0f')}</td>"
        f"<td>{_fmt(h['remaining_end_s'] / 60 if h['remaining_end_s'] is not None else None, '.1f')}</td>"
        f"<td>{_fmt(h['capacity_mah'], '.0f')} ({_esc(h['capacity_source'] or 'unknown')})</td></tr>"
        for h in s.get("battery_health") or [])
    lines = "".join(f"<li>{_esc(x.strip())}</li>" for x in headline(s))
    evs = a.get("events") or []
    ev = "".join(f"<tr><td>{e['t_s'] - t0:.1f}</td><td>{e['t_s']:.1f}</td>"
                 f"<td>{_esc(e['kind'])}</td><td>{_esc(e['text'])}</td></tr>" for e in evs[:200])
    kinds = {k: EVENT_COLORS.get(k, "#333") for k in sorted({e["kind"] for e in evs})}
    ev_key = " ".join(f'<span class="chip" style="border-color:{col};color:{col}">- - {_esc(k)}</span>'
                      for k, col in kinds.items())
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
<h2 class="e">Estimated by flightsw: battery health</h2>
<table><tr><th>battery</th><th>internal resistance at the end [mOhm per cell]</th><th>state of charge [%]</th>
<th>remaining flight time when the flight load ended [min]</th><th>capacity [mAh]</th></tr>{rows_h or '<tr><td colspan="5">not estimated (no cell count or no current in the log)</td></tr>'}</table>
<p>Flight modes (bands on every time plot): {_chips(_mode_colors(modes)) or 'none in the log'}.
Events (dashed lines on every time plot; hover the triangles on the timeline): {ev_key or 'none in the log'}.</p>
<details><summary>Events ({len(evs)})</summary><table><tr><th>time since the start of the log [s]</th>
<th>log clock [s]</th><th>kind</th><th>what</th></tr>{ev}</table></details>
<h2 class="e">Over the flight (drag to zoom, wheel to zoom in time; the time axes are linked)</h2>
"""


def write_report(res, path: Path) -> Path:
    path.write_text(report_html(res), encoding="utf-8")
    return path


#: the fleet index's column headings, in words and units (the CSV/Parquet keep the key names)
INDEX_LABELS = {
    "log": "log (opens its report)", "format": "format", "firmware": "firmware", "vehicle_type": "vehicle type",
    "rotor_count": "rotors", "cells": "cells",
    "measured_energy_wh": "energy [Wh]", "measured_charge_mah": "charge [mAh]",
    "measured_mean_power_w": "mean power [W]", "measured_peak_power_w": "peak power [W]",
    "measured_flight_time_s": "flight time [s]", "measured_min_cell_v": "lowest cell [V]",
    "measured_batteries": "batteries",
    "estimated_energy_consumed_wh": "consumed P_c [Wh]", "estimated_energy_generated_wh": "generated P_g [Wh]",
    "estimated_r_cell_mohm": "internal R [mOhm/cell]", "estimated_soc_end": "SoC at the end [%]",
    "estimated_time_pnon_above_1_s": "P_non > 1 [s]", "estimated_ouq_bound_p95": "OUQ U p95 [-]",
    "acting_decisions": "acting decisions", "vehicle_used": "vehicle", "vehicle_generic": "generic vehicle",
    "vehicle_has_pv": "PV on the vehicle",
    "duration_s": "log length [s]", "samples": "samples", "readable": "readable", "complete": "complete",
    "stop_reason": "stop reason",
}
_INDEX_FMT = {"estimated_soc_end": ".0f", "measured_charge_mah": ".0f", "measured_mean_power_w": ".0f", "measured_peak_power_w": ".0f",
              "measured_flight_time_s": ".0f", "measured_min_cell_v": ".3f", "estimated_r_cell_mohm": ".1f",
              "estimated_time_pnon_above_1_s": ".0f", "estimated_ouq_bound_p95": ".3f", "duration_s": ".0f"}


def _group(k: str) -> str:
    return "measured" if k.startswith("measured_") else "estimated" if k.startswith("estimated_") else "log"


def write_index(fleet: Mapping[str, Any], path: Path) -> Path:
    """The fleet index: every log with its headline numbers, linking its report; a click on a heading sorts
    (again: the other way), and ``index.html#sort=<column key>`` or ``#sort=-<key>`` opens it sorted."""
    from flightsw.replay.fleet_table import FLEET_COLUMNS

    cols = [k for k in FLEET_COLUMNS if k not in ("out_dir", "report", "wall_s")]
    base = path.parent

    #: by definition on a vehicle without PV (P_g = 0, P_non infinite, U = L = 1): said, not shown as figures
    no_pv_cols = ("estimated_energy_generated_wh", "estimated_time_pnon_above_1_s", "estimated_ouq_bound_p95")

    def cell(r, k):
        v = r.get(k)
        if k in no_pv_cols and r.get("vehicle_has_pv") is False:
            return '<td data-v="" title="a vehicle without PV generates nothing and is never self-powered">no PV</td>'
        if k == "estimated_soc_end" and isinstance(v, (int, float)):
            v = 100.0 * v
        if k == "log":
            name = _esc(os.path.basename(str(v)))
            rep = r.get("report")
            if rep:
                return f'<td data-v="{name}"><a href="{_esc(os.path.relpath(rep, base))}">{name}</a></td>'
            return f'<td data-v="{name}">{name} (no report)</td>'
        if isinstance(v, bool):
            return f'<td data-v="{int(v)}">{"yes" if v else "no"}</td>'
        if isinstance(v, float):
            fin = math.isfinite(v)
            return (f'<td class="num" data-v="{v if fin else ""}">'
                    f'{_fmt(v, _INDEX_FMT.get(k, ".3g" if abs(v) < 1e-2 and v else ".2f"))}</td>')
        if isinstance(v, int):
            return f'<td class="num" data-v="{v}">{v}</td>'
        return f'<td data-v="{_esc("" if v is None else v)}">{_esc("" if v is None else v)}</td>'

    groups: list[tuple[str, int]] = []
    for k in cols:
        g = _group(k)
        if groups and groups[-1][0] == g:
            groups[-1] = (g, groups[-1][1] + 1)
        else:
            groups.append((g, 1))
    gtitle = {"log": "the log", "measured": "MEASURED by the log", "estimated": "ESTIMATED by flightsw"}
    ghead = "".join(f'<th colspan="{n}" class="g {g}">{gtitle[g]}</th>' for g, n in groups)
    head = "".join(f'<th class="{_group(c)}" data-key="{_esc(c)}" onclick="sortBy({k})" title="{_esc(c)}: click to sort">'
                   f'{_esc(INDEX_LABELS.get(c, c.replace("_", " ")))}<span class="arrow"></span></th>'
                   for k, c in enumerate(cols))
    body = "".join("<tr>" + "".join(cell(r, k) for k in cols) + "</tr>" for r in fleet.get("per_log") or [])
    skipped = "".join(f"<li>{_esc(x['file'])}: {_esc(x['why'])}</li>" for x in fleet.get("skipped_files") or [])
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>Fleet replay</title>{_PROBE}
<style>body{{font-family:sans-serif;margin:1em 2em}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:2px 6px}} th{{cursor:pointer;background:#f4f4f4}} td.num{{text-align:right}}
th.measured{{background:#e3edf7}} th.estimated{{background:#f7eddf}} th.g{{cursor:default}} .wrap{{overflow-x:auto}}
.arrow{{color:#555;padding-left:3px}} td:first-child{{white-space:nowrap}}</style></head><body>
<h1>Fleet replay: {fleet.get('readable_logs')} of {fleet.get('logs')} logs read</h1>
<p>Measured battery energy over the fleet: <b>{_fmt(fleet.get('measured_energy_wh'))} Wh</b> (from the logs' own V and I);
estimated consumed: {_fmt(fleet.get('energy_consumed_wh'))} Wh (flightsw's P_c). Click a log to open its report;
click a column heading to sort (again for the other way).</p>
<div class="wrap"><table id="fleet"><thead><tr>{ghead}</tr><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>
<h2>Files not replayed</h2><ul>{skipped or '<li>none</li>'}</ul>
<script>
var dir = {{}};
function sortBy(k, descending) {{
  var tb = document.querySelector('#fleet tbody');
  var rows = Array.prototype.slice.call(tb.rows);
  dir[k] = (descending === undefined) ? !dir[k] : !descending;
  rows.sort(function(a, b) {{
    var x = a.cells[k].getAttribute('data-v'), y = b.cells[k].getAttribute('data-v');
    if (x === '' && y !== '') {{ return 1; }}
    if (y === '' && x !== '') {{ return -1; }}
    var fx = parseFloat(x), fy = parseFloat(y);
    var c = (!isNaN(fx) && !isNaN(fy)) ? fx - fy : String(x).localeCompare(String(y));
    return dir[k] ? c : -c;
  }});
  rows.forEach(function(r) {{ tb.appendChild(r); }});
  var hs = document.querySelectorAll('#fleet thead tr:last-child th');
  for (var i = 0; i < hs.length; i++) {{
    hs[i].querySelector('.arrow').textContent = (i === k) ? (dir[k] ? '\\u25b2' : '\\u25bc') : '';
  }}
  document.documentElement.setAttribute('data-sorted-by', hs[k].getAttribute('data-key') + (dir[k] ? '' : ' descending'));
}}
(function() {{
  var m = /sort=(-?)([A-Za-z0-9_]+)/.exec(location.hash);
  if (!m) {{ return; }}
  var hs = document.querySelectorAll('#fleet thead tr:last-child th');
  for (var i = 0; i < hs.length; i++) {{
    if (hs[i].getAttribute('data-key') === m[2]) {{ sortBy(i, m[1] === '-'); }}
  }}
}})();
</script></body></html>
"""
    path.write_text(page, encoding="utf-8")
    return path
