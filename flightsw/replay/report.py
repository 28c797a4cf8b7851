"""One self-contained interactive HTML report per replayed log, and the fleet index page (issue 18).

Bokeh draws the time plots (zoom and pan linked across every plot: one shared time axis); all of
BokehJS is inlined (``bokeh.resources.INLINE``) so a report opens with no network.  Every time plot
carries the flight-mode bands and the event lines (arming, failsafe, battery warnings) of the log.
Axes are labelled in words with units.  P_non is on a log axis (0.01 to 1000: 0.1 and 50 both
read); the OUQ bounds are a band between the lower and the upper bound with epsilon drawn.  Generated
PV power is drawn only for a vehicle with PV (a non-solar vehicle generates nothing).  The GPS track
is a latitude / longitude plot (no map tiles: they would need the network).

Each line is decimated to at most MAX_POINTS rows keeping every run's minimum and maximum (no spike is
lost).  Bokeh builds the page of a given structure (which figures, which lines) once per process; each
later log of that structure fills its own texts and data into the serialised page (a season of logs
replayed in one process pays bokeh's model building once per structure, not once per log).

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

#: at most this many points per line: min/max-preserving decimation keeps every peak and dip of a longer
#: series (a zoomable report does not need 100k points per line, and stays a few MB for an hour of 50 Hz)
MAX_POINTS = 4000
MODE_COLORS = ("#e8f1fa", "#fdf0e0", "#e9f6e9", "#f6e8f4", "#f4f4dc", "#e6f4f4", "#f2e6e6", "#ececec")
EVENT_COLORS = {"arm": "#2ca02c", "disarm": "#7f7f7f", "failsafe": "#d62728", "battery": "#ff7f0e",
                "error": "#9467bd", "flight": "#1f77b4", "info": "#8c564b"}
PNON_RANGE = (0.01, 1000.0)
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")
#: the endurance fields of the pipeline's Step records, as the report plots them: column, label, colour
ENDURANCE = (("excess_time_s", "excess time (estimated)", "#1f77b4"),
             ("charge_margin_s", "charge margin (estimated)", "#2ca02c"))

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


def decimate(t: np.ndarray, *ys: np.ndarray, max_points: int = MAX_POINTS, sparse: bool = False):
    """At most about ``max_points`` rows of (t, *ys), keeping in each of ``max_points / 2`` equal runs of
    rows the one where the first series is lowest and the one where it is highest (min/max-preserving:
    every spike and dip of the series stays in the plot, at its time), plus the first and last rows.
    A run with a missing value keeps one (a gap in the log stays a gap in the line), except with
    ``sparse``: a column carried only on some rows, drawn through the rows that have it."""
    if ys and sparse:
        ok = np.isfinite(t) & np.isfinite(ys[0])
        if not ok.all():
            t, ys = t[ok], tuple(y[ok] for y in ys)
    n = t.size
    if n <= max_points:
        return (t, *ys)
    y = ys[0] if ys else t
    runs = max(1, max_points // 2 - 1)
    size = -(-n // runs)
    pad = runs * size - n
    yp = np.concatenate([y.astype(float, copy=False), np.full(pad, np.nan)]).reshape(runs, size)
    real = np.concatenate([np.ones(n, bool), np.zeros(pad, bool)]).reshape(runs, size)
    fin = np.isfinite(yp)
    base = np.arange(runs) * size
    has = fin.any(axis=1)
    lo = np.argmin(np.where(fin, yp, np.inf), axis=1) + base
    hi = np.argmax(np.where(fin, yp, -np.inf), axis=1) + base
    gap = ~fin & real
    has_gap = gap.any(axis=1)
    g = np.argmax(gap, axis=1) + base
    k = np.unique(np.concatenate([[0, n - 1], lo[has], hi[has], g[has_gap]]))
    return (t[k], *(y_[k] for y_ in ys))


def _col(c: Mapping[str, Sequence], key: str) -> np.ndarray:
    v = c.get(key)
    if v is None or len(v) == 0:
        return np.empty(0)
    try:
        return np.asarray(v, dtype=float)  # None -> NaN in a float array
    except (TypeError, ValueError):
        return np.asarray([np.nan if x is None else x for x in v], dtype=float)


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


def _bat_name(b) -> str:
    """A battery instance in words: a charging one (current mostly into it) is the PV / MPPT channel, whose
    'voltage' is the array's (it falls towards 0 V in shade), not a pack's."""
    return f"PV/MPPT channel {b.instance} (array)" if getattr(b, "charging", False) else f"battery {b.instance}"


def _chips(names_colors: Mapping[str, str]) -> str:
    return " ".join(f'<span class="chip" style="background:{c}">{_esc(n)}</span>' for n, c in names_colors.items())


# ---------------------------------------------------------------------------
# the page as a plan: figures and glyphs with their per-log texts and data apart from the structure.
# Bokeh builds a page of a given structure once per process (a few hundred models: 0.3-0.7 s); every
# later log of the same structure fills the texts and the data into that page's serialised form.

_TOKEN = "@@FSW{}@@"
#: the shared time axis' end in the page being built (replaced by each log's own)
_T_END = 9.87654321e+299


class _Fig:
    """One figure of the plan: its options, glyphs (method, source, style, legend text, hover) and notes."""

    def __init__(self, plan: "_Plan", title: str, ylabel: str, height: int, kind: str, opts: tuple) -> None:
        self.plan, self.kind, self.height, self.opts = plan, kind, height, opts
        self.title, self.ylabel = plan.text(title), plan.text(ylabel)
        self.glyphs: list[tuple] = []
        self.notes: list[int] = []

    def add(self, method: str, data: Mapping[str, Any], legend: str | None = None, hover: tuple = (),
            **style) -> None:
        sid = self.plan.source(data)
        self.glyphs.append((method, sid, tuple(sorted(style.items())),
                            None if legend is None else self.plan.text(legend), hover))

    def line(self, x, y, legend=None, **style) -> None:
        self.add("line", {"x": x, "y": y}, legend, **style)

    def note(self, text: str) -> None:
        """A sentence drawn inside a plot that has nothing to show, saying why."""
        self.notes.append(self.plan.text(text))

    def key(self) -> tuple:
        # an empty axis label is no label at all to bokeh (not a text to fill in): part of the structure
        return (self.kind, self.height, self.opts, len(self.notes), self.plan.texts[self.ylabel] == "",
                tuple((m, self.plan.source_key(sid), st, lg is not None, hv) for m, sid, st, lg, hv in self.glyphs))


class _Plan:
    """The report of one log: the figures, and the texts and data each log fills in."""

    def __init__(self) -> None:
        self.figs: list[_Fig] = []
        self.texts: list[str] = []
        self.data: list[dict[str, Any]] = []
        self.t_end = 1.0

    def text(self, s: str) -> int:
        self.texts.append(str(s))
        return len(self.texts) - 1

    def source(self, data: Mapping[str, Any]) -> int:
        self.data.append(dict(data))
        return len(self.data) - 1

    def source_key(self, sid: int) -> tuple:
        return tuple(sorted(self.data[sid]))

    def figure(self, title: str, ylabel: str, height: int = 260, kind: str = "time", **opts) -> _Fig:
        f = _Fig(self, title, ylabel, height, kind, tuple(sorted(opts.items())))
        self.figs.append(f)
        return f

    def key(self) -> tuple:
        return tuple(f.key() for f in self.figs)


def _compression_level() -> int:
    """bokeh's array compression level (``BOKEH_COMPRESSION_LEVEL``, 0-9, default 2), without importing bokeh."""
    try:
        return min(9, max(0, int(os.environ.get("BOKEH_COMPRESSION_LEVEL", "2"))))
    except ValueError:
        return 2


def _numeric(v) -> bool:
    """A numeric column (an array, or a list of numbers), not a list of strings."""
    return isinstance(v, np.ndarray) or (isinstance(v, (list, tuple)) and bool(v) and not isinstance(v[0], str))


def _encode_column(v) -> str:
    """One column as BokehJS reads it in a page: a float64 ndarray (base64, as bokeh itself writes it) or a
    list of strings."""
    import json

    if _numeric(v):
        import base64
        import gzip

        a = np.ascontiguousarray(np.asarray(v, dtype="<f8"))
        # as bokeh's Buffer.to_base64: gzip at BOKEH_COMPRESSION_LEVEL (default 2), mtime 1
        b64 = base64.b64encode(gzip.compress(a.tobytes(), mtime=1, compresslevel=_compression_level())).decode()
        return ('{"type":"ndarray","array":{"type":"bytes","data":"%s"},"shape":[%d],"dtype":"float64",'
                '"order":"little"}' % (b64, a.size))
    return json.dumps([str(x) for x in v])


def _build_page(plan: _Plan, title: str, parts: Mapping[str, str] | None = None):
    """Bokeh's page for ``plan``'s structure with tokens where the texts, data and time end go: the page as
    literal pieces and the holes between them (kind, index, in the embedded JSON or not).  With ``parts``
    (title, header, footer) the page of this one plan, everything filled by bokeh itself (the reference the
    tests hold the filled pages to)."""
    import re

    from bokeh.core.templates import FILE
    from bokeh.embed import file_html
    from bokeh.layouts import column
    from bokeh.models import ColumnDataSource, DataRange1d, HoverTool, Label, LabelSet, Range1d
    from bokeh.plotting import figure
    from bokeh.resources import INLINE

    if parts is None:
        T = lambda k: _TOKEN.format(f"T{k}")  # noqa: E731
        sources = [ColumnDataSource({c: [_TOKEN.format(f"D{sid}_{c}")] for c in d}) for sid, d in enumerate(plan.data)]
        x_range = Range1d(0.0, _T_END)
        page_parts = {k: _TOKEN.format(k.upper()) for k in ("title", "header", "footer")}
    else:
        T = lambda k: plan.texts[k]  # noqa: E731
        sources = [ColumnDataSource({c: (np.asarray(v, dtype=float) if _numeric(v) else [str(x) for x in v])
                                     for c, v in d.items()}) for d in plan.data]
        x_range = Range1d(0.0, float(plan.t_end))
        page_parts = dict(parts)
    items = []
    for pf in plan.figs:
        ylabel = T(pf.ylabel) if plan.texts[pf.ylabel] else ""
        opts = dict(pf.opts)
        yr = opts.pop("y_range", None)
        kw = {}
        if yr == "start0":
            kw["y_range"] = DataRange1d(start=0)
        elif yr is not None:
            kw["y_range"] = Range1d(*yr)
        if opts.pop("y_log", False):
            kw["y_axis_type"] = "log"
        y_visible = opts.pop("y_visible", True)
        if pf.kind == "time":
            f = figure(title=T(pf.title), x_range=x_range, height=pf.height, sizing_mode="stretch_width",
                       tools="xpan,xwheel_zoom,box_zoom,reset,save", x_axis_label="time since the start of the log [s]",
                       y_axis_label=ylabel, **kw)
            f.add_tools(HoverTool(tooltips=[("time [s]", "$x{0.0}"), (ylabel, "$y{0.000}")]))
        else:  # the track: its own axes, equal scales
            f = figure(title=T(pf.title), height=pf.height, sizing_mode="stretch_width", match_aspect=True,
                       tools="pan,wheel_zoom,box_zoom,reset,save", x_axis_label=opts.pop("x_label", ""),
                       y_axis_label=ylabel, **kw)
        if not y_visible:
            f.yaxis.visible = False
        legends = False
        for method, sid, style, legend, hover in pf.glyphs:
            st = dict(style)
            src = sources[sid]
            if method == "labels":
                f.add_layout(LabelSet(x="x", y="y", text="text", source=src, **st))
                continue
            if legend is not None:
                st["legend_label"] = T(legend)
                legends = True
            if method == "line":
                r = f.line("x", "y", source=src, **st)
            elif method == "varea":
                r = f.varea("x", "y1", "y2", source=src, **st)
            elif method == "vstrip":
                r = f.vstrip(x0="x0", x1="x1", source=src, fill_color="color", **st)
            elif method == "vspan":
                r = f.vspan(x="x", source=src, line_color="color", **st)
            elif method == "quad":
                r = f.quad(left="a", right="b", source=src, fill_color="color", **st)
            elif method == "scatter":
                r = f.scatter("x", "y", source=src, **({"color": "color"} if "color" in plan.data[sid] else {}), **st)
            else:
                raise ValueError(method)
            if hover:
                f.add_tools(HoverTool(renderers=[r], tooltips=list(hover)))
        for k in pf.notes:
            f.add_layout(Label(x=12, y=12, x_units="screen", y_units="screen", text=T(k), text_font_size="13px",
                               text_color="#a00", background_fill_color="white", background_fill_alpha=0.85))
        if pf.kind == "time":
            if not legends:  # an empty legend still takes its width: every plot's time axis lines up
                f.line([], [], legend_label="(nothing drawn)")
            f.legend.click_policy = "hide"
            f.legend.label_width = 190  # one legend width on every plot: the linked time axes line up
            f.legend.label_text_font_size = "12px"
            f.add_layout(f.legend[0], "right")
        items.append(f)
    # bokeh's document validation (a tenth of the build) only for the reference page: the kept pages are
    # held to it by the tests and checked in a real browser
    saved = os.environ.get("BOKEH_VALIDATE_DOC")
    if parts is None:
        os.environ["BOKEH_VALIDATE_DOC"] = "false"
    try:
        page = file_html(column(*items, sizing_mode="stretch_width"), resources=INLINE, title=page_parts["title"],
                         template=_page_template(),
                         template_variables={"base": FILE, "probe": _PROBE, "header": page_parts["header"],
                                             "footer": page_parts["footer"]})
    finally:
        if parts is None:
            if saved is None:
                os.environ.pop("BOKEH_VALIDATE_DOC", None)
            else:
                os.environ["BOKEH_VALIDATE_DOC"] = saved
    if parts is not None:
        return page
    js = re.search(r'<script type="application/json"[^>]*>', page)
    js_a = js.end() if js else -1
    js_b = page.find("</script>", js_a) if js else -1
    hole = re.compile(r'\["@@FSWD(\d+)_(\w+)@@"\]|@@FSW(T\d+|TITLE|HEADER|FOOTER)@@|' + re.escape(repr(_T_END)))
    pieces: list = []
    last = 0
    for m in hole.finditer(page):
        pieces.append(page[last:m.start()].encode("utf-8"))
        in_json = js_a <= m.start() < js_b
        if m.group(1) is not None:
            pieces.append(("D", (int(m.group(1)), m.group(2)), in_json))
        elif m.group(3) is not None:
            g = m.group(3)
            pieces.append(("T", int(g[1:]), in_json) if g[0] == "T" and g[1:].isdigit() else (g, None, in_json))
        else:
            pieces.append(("N", None, in_json))
        last = m.end()
    pieces.append(page[last:].encode("utf-8"))
    return pieces


#: built pages by plan structure (a season of logs has a handful of structures); also kept on disk
#: (:func:`page_cache_dir`) so that a new process does not build them again
_PAGES: dict[tuple, list] = {}
_PAGES_MAX = 32


def _fill(pieces: list, plan: _Plan, title: str, header: str, footer: str) -> bytes:
    """The page's UTF-8 bytes: the literal pieces (kept encoded: BokehJS is most of the page) and each hole
    filled with this log's own text, data or time end."""
    import json

    def jtext(s: str) -> str:
        return html.escape(json.dumps(s)[1:-1], quote=False)

    out = []
    for p in pieces:
        if isinstance(p, bytes):
            out.append(p)
            continue
        kind, idx, in_json = p
        if kind == "D":
            enc = _encode_column(plan.data[idx[0]][idx[1]])
            out.append(html.escape(enc, quote=False) if in_json else enc)
        elif kind == "T":
            out.append(jtext(plan.texts[idx]) if in_json else html.escape(plan.texts[idx]))
        elif kind == "N":
            out.append(repr(float(plan.t_end)))
        elif kind == "TITLE":
            out.append(jtext(title) if in_json else html.escape(title))
        elif kind == "HEADER":
            out.append(header)
        else:
            out.append(footer)
        out[-1] = out[-1].encode("utf-8")
    return b"".join(out)


def _decoration(plan: _Plan, modes: Sequence[Mapping], events: Sequence[Mapping], t0: float, t_end: float):
    """The flight-mode bands and the event lines, one data source each shared by every time plot."""
    color = _mode_colors(modes)
    spans = _mode_spans(modes, t0, t_end)
    bands = plan.source({"x0": [a for a, _, _ in spans], "x1": [b for _, b, _ in spans],
                         "color": [color[n] for _, _, n in spans]}) if spans else None
    lines = plan.source({"x": [e["t_s"] - t0 for e in events],
                         "color": [EVENT_COLORS.get(e["kind"], "#333") for e in events]}) if events else None
    return bands, lines


def _decorate(f: _Fig, deco) -> None:
    bands, lines = deco
    if bands is not None:
        f.glyphs.append(("vstrip", bands, (("fill_alpha", 0.6), ("level", "underlay"), ("line_alpha", 0)), None, ()))
    if lines is not None:
        f.glyphs.append(("vspan", lines, (("line_dash", "dashed"), ("line_width", 1)), None, ()))


def _timeline_strip(f: _Fig, modes: Sequence[Mapping], events: Sequence[Mapping], t0: float, t_end: float) -> None:
    """The flight timeline plot: each mode named in its band, each event a hoverable marker with its text."""
    spans = _mode_spans(modes, t0, t_end)
    if spans:
        color = _mode_colors(modes)
        f.add("quad", {"a": [x for x, _, _ in spans], "b": [y for _, y, _ in spans], "mode": [n for _, _, n in spans],
                       "color": [color[n] for _, _, n in spans]}, "flight mode (hover)",
              hover=(("mode", "@mode"), ("from [s]", "@a{0.0}"), ("to [s]", "@b{0.0}")),
              bottom=0.5, top=1.0, fill_alpha=0.9, line_color="#999")
        # names only in bands wide enough to hold them (the rest: hover); two rows for neighbours
        wide = [(x, n) for x, y, n in spans if (y - x) >= 0.04 * max(t_end, 1e-3)]
        if wide:
            f.add("labels", {"x": [x for x, _ in wide], "y": [0.8 if k % 2 == 0 else 0.58 for k in range(len(wide))],
                             "text": [" " + n for _, n in wide]}, text_font_size="11px", text_color="#222")
    if events:
        kinds = [e["kind"] for e in events]
        f.add("scatter", {"x": [e["t_s"] - t0 for e in events], "y": [0.2 + 0.1 * (k % 2) for k in range(len(events))],
                          "kind": kinds, "text": [e["text"] for e in events],
                          "color": [EVENT_COLORS.get(k, "#333") for k in kinds]}, "event (hover)",
              hover=(("time [s]", "@x{0.0}"), ("event", "@kind: @text")), size=11, marker="inverted_triangle")
    else:
        f.note("no events in the log")


def _track_plot(plan: _Plan, track: Mapping[str, Sequence[float]], t0: float) -> None:
    """The GPS track in metres east / north of the first fix (flat earth: one Earth radius, the project's),
    equal scales; latitude, longitude, altitude and time on hover.  No map tiles: they need the network."""
    from flightsw.telemetry.conventions import EARTH_RADIUS_M

    lat_all = np.asarray(track["lat_deg"], float)
    lon_all = np.asarray(track["lon_deg"], float)
    north_all = np.radians(lat_all - lat_all[0]) * EARTH_RADIUS_M
    east_all = np.radians(lon_all - lon_all[0]) * EARTH_RADIUS_M * math.cos(math.radians(float(lat_all[0])))
    # decimated by the distance from the first fix: the far turns of the track are kept
    _, _, east, north, lat, lon, tt, alt = decimate(
        np.arange(lat_all.size, dtype=float), np.hypot(east_all, north_all), east_all, north_all, lat_all, lon_all,
        np.asarray(track["t_s"], float) - t0, np.asarray(track["alt_m"], float))
    lat0, lon0 = float(lat_all[0]), float(lon_all[0])
    where = f"{abs(lat0):.6f} deg {'N' if lat0 >= 0 else 'S'}, {abs(lon0):.6f} deg {'E' if lon0 >= 0 else 'W'}"
    f = plan.figure(f"GPS track from the first fix ({where}; no map: the report needs no network)",
                    "north of the first fix [m]", height=460, kind="track", x_label="east of the first fix [m]")
    f.line(east, north, "track", color="#1f77b4")
    f.add("scatter", {"x": east, "y": north, "lat": lat, "lon": lon, "t": tt, "alt": alt},
          hover=(("time [s]", "@t{0.0}"), ("latitude [deg]", "@lat{0.000000}"), ("longitude [deg]", "@lon{0.000000}"),
                 ("altitude [m]", "@alt{0.0}")), size=3, color="#1f77b4")
    f.add("scatter", {"x": east[:1], "y": north[:1]}, "start", size=11, color="#2ca02c")
    f.add("scatter", {"x": east[-1:], "y": north[-1:]}, "end", size=11, color="#d62728")


def _estimate_band(f, t, mean, sd, symbol: str, label: str, color: str) -> None:
    """An estimate's line with its +- 1 sigma band (decimated together), when it has finite values."""
    if t.size and np.isfinite(mean).any():
        tt, y, s = decimate(t, mean, sd)
        f.add("varea", {"x": tt, "y1": y - s, "y2": y + s}, f"{symbol} +- 1 sigma (est.)", fill_color=color,
              fill_alpha=0.2)
        f.line(tt, y, label, color=color)


def report_plan(res) -> tuple[_Plan, dict]:
    """The report of one ReplayResult as a plan (figures, texts, decimated data), and the page's parts."""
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
    plan = _Plan()
    plan.t_end = max(t_end, 1e-3)
    deco = _decoration(plan, modes, events, t0, t_end)

    def fig(title: str, ylabel: str, height: int = 260, **kw) -> _Fig:
        f = plan.figure(title, ylabel, height, **kw)
        _decorate(f, deco)
        return f

    # 0. the flight timeline: modes named, events hoverable
    f = fig("Flight timeline: flight modes (bands, on every plot) and events (dashed lines, on every plot; "
            "hover the triangles)", "", height=130, y_range=(0, 1), y_visible=False)
    _timeline_strip(f, modes, events, t0, t_end)
    if not modes:
        f.note("the log records no flight mode")
    # 1. battery voltage: measured, and sag-compensated (estimated)
    f = fig("Battery voltage: measured by the log, and sag-compensated V + R I (estimated)", "battery voltage [V]")
    for k, b in enumerate(bats):
        tb, vb = decimate(np.asarray(b.t_s, float) - t0, np.asarray(b.voltage_v, float))
        f.line(tb, vb, f"{_bat_name(b)} measured", color=PALETTE[k % 4])
    for k, h in enumerate(health):
        th, vc = decimate(np.asarray(h["t_s"], float) - t0, np.asarray(h["v_comp_v"], float))
        f.line(th, vc, f"battery {h['instance']} sag-comp. (est.)", color=PALETTE[k % 4], line_dash="dotted")
    if not bats:
        f.note("the log has no battery voltage")
    # 2. power: measured V I per battery; estimated consumed P_c
    f = fig("Power: V I per battery measured by the log, and consumed power P_c estimated by flightsw", "power [W]")
    for k, b in enumerate(bats):
        tb, pb = decimate(np.asarray(b.t_s, float) - t0, np.asarray(b.voltage_v, float) * np.asarray(b.current_a, float))
        f.line(tb, pb, f"{_bat_name(b)} V I (measured)", color=PALETTE[k % 4])
    _estimate_band(f, t, _col(c, "pc_w"), _col(c, "pc_std_w"), "P_c", "P_c (estimated)", "#ff7f0e")
    if has_pv:
        _estimate_band(f, t, _col(c, "pg_w"), _col(c, "pg_std_w"), "P_g", "generated P_g (est.)", "#2ca02c")
    # 3. P_non on a log axis
    f = fig("Self-power ratio P_non = P_c / P_g (estimated by flightsw; above the red line at 1: not self-powered)",
            "P_non [-] (log scale)", y_log=True, y_range=PNON_RANGE)
    pn = _col(c, "pnon")
    f.line([0.0, t_end], [1.0, 1.0], "P_non = 1 (break-even)", color="#d62728", line_width=1.5)
    if has_pv and t.size and (~np.isnan(pn) & (pn > 0)).any():
        shown = np.where(~np.isnan(pn) & (pn > 0), np.clip(pn, PNON_RANGE[0], PNON_RANGE[1]), np.nan)  # inf: top
        tt, y = decimate(t, shown)
        f.line(tt, y, "P_non (est., clipped to the axis)", color="#1f77b4")
    elif not has_pv:
        f.note("no PV on this vehicle: P_g = 0, so P_non = P_c / P_g is infinite throughout (nothing to draw)")
    else:
        f.note("P_non was not estimated on this log")
    # 4. OUQ band
    f = fig("OUQ bounds on P[P_non > 1] (estimated by flightsw): shaded band from the lower bound L to the upper "
            "bound U; dotted red: epsilon", "probability [-]", y_range=(-0.02, 1.02))
    ub, lb = _col(c, "upper_bound"), _col(c, "lower_bound")
    if t.size and np.isfinite(ub).any() and has_pv:
        tt, u, lo = decimate(t, ub, lb)
        f.add("varea", {"x": tt, "y1": np.where(np.isfinite(lo), lo, 0.0), "y2": u}, "[L, U] band",
              fill_color="#9467bd", fill_alpha=0.35)
        f.line(tt, u, "U (upper bound)", color="#6a3d9a", line_width=1.5)
        f.line(tt, lo, "L (lower bound)", color="#6a3d9a", line_dash="dashed")
    elif not has_pv:
        f.note("no PV on this vehicle: never self-powered, U = L = 1 by definition (nothing to bound)")
    else:
        f.note("the OUQ bounds were not computed on this log")
    eps = s.get("epsilon")
    if isinstance(eps, (int, float)) and math.isfinite(eps):
        f.line([0.0, t_end], [eps, eps], f"epsilon = {eps:g}", color="#d62728", line_dash="dotted", line_width=1.5)
    # 5. endurance (issue 18): the pipeline's excess time / charge margin and night certificate, when it gave them
    endu = {k: _col(c, k) for k in ("excess_time_s", "charge_margin_s", "night_certificate_u")}
    if t.size and any(v.size == t.size and np.isfinite(v).any() for k, v in endu.items() if k != "night_certificate_u"):
        f = fig("Endurance margins (estimated by flightsw): excess time and charge margin from the present estimate "
                "and state of charge", "margin [h]")
        f.line([0.0, t_end], [0.0, 0.0], "0 (no margin)", color="#555", line_dash="dashed")
        for key, label, color in ENDURANCE:
            v = endu[key]
            if v.size == t.size and np.isfinite(v).any():
                tt, y = decimate(t, v / 3600.0, sparse=True)
                f.line(tt, y, label, color=color, line_width=1.5)
    nc = endu["night_certificate_u"]
    if t.size and nc.size == t.size and np.isfinite(nc).any():
        f = fig("Night certificate (estimated by flightsw): U = sup P[lowest state of charge < reserve] through the "
                "coming night", "probability [-]", y_range=(-0.02, 1.02))
        tt, y = decimate(t, nc, sparse=True)
        f.line(tt, y, "night certificate U (est.)", color="#6a3d9a", line_width=1.5)
    # 6. battery health
    if health:
        f = fig("Internal resistance per cell (estimated: recursive least squares on V and I, as PX4's battery library)",
                "resistance [mOhm per cell]")
        for k, h in enumerate(health):
            th, r = decimate(np.asarray(h["t_s"], float) - t0, np.asarray(h["r_cell_ohm"], float) * 1e3)
            f.line(th, r, f"battery {h['instance']} (est.)", color=PALETTE[k % 4])
        f = fig("State of charge: flightsw's estimate (coulomb counted, leaning on the sag-compensated voltage) and "
                "the autopilot's own", "state of charge [%]", y_range=(-2, 102))
        for k, h in enumerate(health):
            th, soc, socv = decimate(np.asarray(h["t_s"], float) - t0, np.asarray(h["soc"], float) * 100,
                                     np.asarray(h["soc_voltage"], float) * 100)
            f.line(th, soc, f"battery {h['instance']} SoC (est.)", color=PALETTE[k % 4], line_width=2)
            f.line(th, socv, f"battery {h['instance']} from voltage (est.)", color=PALETTE[k % 4], line_dash="dotted")
        rep = _col(c, "battery_remaining_frac")
        if t.size and rep.size == t.size and np.isfinite(rep).any():
            tt, y = decimate(t, rep * 100, sparse=True)
            f.line(tt, y, "autopilot's own (logged)", color="#555", line_dash="dashdot")
        f = fig("Remaining flight time at the present load (estimated; given only while the pack carries a flight "
                "load and its capacity is known)", "remaining time [min]", y_range="start0")
        any_rem = False
        for k, h in enumerate(health):
            rem = np.asarray(h["remaining_s"], float)
            if np.isfinite(rem).any():
                any_rem = True
                th, y = decimate(np.asarray(h["t_s"], float) - t0, rem / 60.0)
                f.line(th, y, f"battery {h['instance']} (est.)", color=PALETTE[k % 4])
        if not any_rem:
            f.line([], [], "(none)")
            f.note("no remaining time: " + "; ".join(n for h in health for n in h.get("notes", [])
                                                      if "remaining" in n or "capacity" in n)[:160])
    track = a.get("track") or {}
    if track.get("t_s"):
        _track_plot(plan, track, t0)
    parts = {"title": f"Replay: {os.path.basename(str(s.get('log')))}", "header": _report_header(s, a, modes, t0),
             "footer": _report_footer(s, track)}
    return plan, parts


def report_html_direct(res) -> str:
    """The same report built by bokeh from scratch for this log alone (no page kept or filled): slower, the
    reference :func:`report_html`'s filled pages are held to."""
    plan, parts = report_plan(res)
    return _build_page(plan, parts["title"], parts)


def page_cache_dir() -> Path | None:
    """Where built pages are kept between processes: ``$FLIGHTSW_CACHE_DIR/report-pages`` (an empty
    FLIGHTSW_CACHE_DIR: no disk cache), else ``$XDG_CACHE_HOME`` or ``~/.cache`` / flightsw/report-pages."""
    env = os.environ.get("FLIGHTSW_CACHE_DIR")
    if env is not None:
        return Path(env) / "report-pages" if env else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "flightsw" / "report-pages"


_CODE_TAG: list[str] = []


def _page_file(key: tuple) -> Path | None:
    """The disk cache file of a page structure: named by the structure, this module's source and bokeh's
    version (a changed report or bokeh builds its pages again)."""
    import hashlib
    from importlib.metadata import PackageNotFoundError, version

    d = page_cache_dir()
    if d is None:
        return None
    if not _CODE_TAG:
        try:
            bk = version("bokeh")
        except PackageNotFoundError:
            bk = "?"
        _CODE_TAG.append(hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:16] + "-bokeh" + bk)
    h = hashlib.sha256(repr((key, _CODE_TAG[0], _compression_level())).encode()).hexdigest()[:32]
    return d / f"{h}.pickle"


def _page_pieces(plan: _Plan, title: str) -> list:
    """The built page of ``plan``'s structure: from this process' pages, the disk cache, or bokeh (kept in both)."""
    import pickle

    key = plan.key()
    pieces = _PAGES.get(key)
    if pieces is not None:
        return pieces
    f = _page_file(key)
    if f is not None:
        try:
            with open(f, "rb") as fh:
                pieces = pickle.load(fh)
        except Exception:  # missing, unreadable or from another version: built again
            pieces = None
    if pieces is None:
        pieces = _build_page(plan, title)
        if f is not None:
            try:
                f.parent.mkdir(parents=True, exist_ok=True)
                tmp = f.with_suffix(f".{os.getpid()}.tmp")
                with open(tmp, "wb") as fh:
                    pickle.dump(pieces, fh, protocol=pickle.HIGHEST_PROTOCOL)
                os.replace(tmp, f)
            except OSError:
                pass  # a read-only home: the page is built in each process
    if len(_PAGES) >= _PAGES_MAX:
        _PAGES.pop(next(iter(_PAGES)))
    _PAGES[key] = pieces
    return pieces


def report_bytes(res) -> bytes:
    """:func:`report_html` as the page's UTF-8 bytes (what :func:`write_report` writes)."""
    plan, parts = report_plan(res)
    return _fill(_page_pieces(plan, parts["title"]), plan, parts["title"], parts["header"], parts["footer"])


def report_html(res) -> str:
    """The interactive report of one ReplayResult (with its summary and analysis).

    The page of a plan's structure is built by bokeh once and kept (``_PAGES``, and on disk in
    :func:`page_cache_dir`); a later log of the same structure (the same figures and lines; its own texts,
    data and time axis) fills it in."""
    return report_bytes(res).decode("utf-8")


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
    return (no_track + (f"<h2>Static figures (PNG, for papers)</h2>{imgs}" if pngs else
                        "<p><b>Static figures (PNG, for papers):</b> not written for this report; "
                        "<code>flightsw replay --png</code> writes them beside it.</p>")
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
    path.write_bytes(report_bytes(res))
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
