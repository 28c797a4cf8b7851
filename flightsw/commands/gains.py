"""`flightsw gains`: Section VIII gain maps (Figs. 23-26), gain selection, Table 1 check."""
from __future__ import annotations

import argparse
import json
import sys

from flightsw.telemetry.conventions import json_safe
from pathlib import Path

HELP = "gain maps (Figs. 23-26), admissible gain selection, Table 1 check"


def _add_common(p: argparse.ArgumentParser, n_default: int) -> None:
    p.add_argument("--vehicle", default="section7-sphere", help="vehicle name or TOML path (default section7-sphere)")
    p.add_argument("--n", type=int, default=n_default, help=f"grid points per axis (default {n_default})")
    p.add_argument("--kp-max", type=float, default=1000.0, help="k_P,F range upper end [N/m]")
    p.add_argument("--kd-max", type=float, default=1000.0, help="k_D,F range upper end [N s/m]")
    p.add_argument("--ki", type=float, default=0.0, help="k_I,F held fixed over the map [N/(m s)]")
    p.add_argument("--reference", default="step", help="step, ramp1, ramp5, Z1..Z5 (default step)")
    p.add_argument("--t-end-s", type=float, default=20.0, help="simulated time [s]")
    p.add_argument("--force-limit-n", type=float, default=None, help="saturate |F| at this value [N]")
    p.add_argument("--power-mode", choices=("signed", "abs"), default="signed",
                   help="P_c = F v as in Eq. (6) (signed) or |F v|")
    p.add_argument("--json", action="store_true", help="print a JSON object")


def _add_bounds(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-overshoot-m", type=float, default=0.6, help="overshoot bound (unit step: x <= 1.6 m)")
    p.add_argument("--min-speed-m-s", type=float, default=1.0, help="max-speed lower bound [m/s]")
    p.add_argument("--max-speed-m-s", type=float, default=None)
    p.add_argument("--max-peak-time-s", type=float, default=None)
    p.add_argument("--max-rise-time-s", type=float, default=None)
    p.add_argument("--max-settling-time-s", type=float, default=None)
    p.add_argument("--max-pnon", type=float, default=1.0, help="self-powered bound on max P_non (default 1)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pg-w", type=float, default=None, help="available solar power P_g [W] (a PV estimate)")
    g.add_argument("--pg-interval", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                   help="P_g interval [W] (e.g. OUQ bounds); admissibility uses LO")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="gains_cmd", metavar="SUBCOMMAND")
    pm = sub.add_parser("map", help="write PNG heat maps of Figs. 23-26")
    _add_common(pm, 101)
    _add_bounds(pm)
    pm.add_argument("--out", default="gain_maps", help="output directory (default ./gain_maps)")
    ps = sub.add_parser("select", help="admissible gains and a recommended point")
    _add_common(ps, 101)
    _add_bounds(ps)
    ps.add_argument("--prefer", choices=("balanced", "margin", "fast"), default="balanced")
    ps.add_argument("--pnon-budget", type=float, default=0.5, help="P_non budget of the balanced choice")
    ps.add_argument("--list", type=int, default=0, help="also list up to N admissible (k_P, k_D) pairs")
    pt = sub.add_parser("table1", help="check Table 1 gains and k_P = k_D = 100 in this model")
    _add_common(pt, 101)
    _add_bounds(pt)


def _setup(args):
    from flightsw.control.closed_loop import PlantParams, SimConfig
    from flightsw.control.selection import PerformanceBounds
    from flightsw.vehicle import load_vehicle

    vehicle = load_vehicle(args.vehicle)
    plant = PlantParams.from_vehicle(vehicle, force_limit_n=args.force_limit_n)
    config = SimConfig(t_end_s=args.t_end_s, power_mode=args.power_mode)
    bounds = PerformanceBounds(
        max_pnon=args.max_pnon, max_overshoot_m=args.max_overshoot_m, min_speed_m_s=args.min_speed_m_s,
        max_speed_m_s=args.max_speed_m_s, max_peak_time_s=args.max_peak_time_s,
        max_rise_time_s=args.max_rise_time_s, max_settling_time_s=args.max_settling_time_s)
    return vehicle, plant, config, bounds


def _map(args, plant, config):
    from flightsw.control.gain_map import compute_gain_map

    return compute_gain_map(args.n, args.kp_max, args.kd_max, ki_f=args.ki, reference=args.reference,
                            plant=plant, config=config)


def render_maps(gmap, mask, out_dir: Path, *, pg_w: float | None = None,
                marks: tuple[tuple[str, float, float], ...] = ()) -> list[Path]:
    """Write one PNG per figure of :data:`flightsw.control.gain_map.FIGURES`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Patch
    from matplotlib.lines import Line2D

    from flightsw.control.gain_map import FIGURES, figure_field

    out_dir.mkdir(parents=True, exist_ok=True)
    pnon = gmap.pnon(pg_w)
    paths = []
    for fig_id, (title, metric, unit) in FIGURES.items():
        z = np.asarray(figure_field(gmap, fig_id, pg_w), dtype=float)
        fig, ax = plt.subplots(figsize=(7.0, 5.6), dpi=110)
        zm = np.ma.masked_invalid(z)
        if metric == "max_pnon":
            pos = zm[zm > 0]
            vmin = max(float(pos.min()) if pos.size else 1e-3, 1e-3)
            norm = LogNorm(vmin=vmin, vmax=max(float(zm.max()), vmin * 10))
            im = ax.pcolormesh(gmap.kp_f, gmap.kd_f, np.ma.masked_less_equal(zm, 0), norm=norm,
                               cmap="viridis", shading="nearest")
        else:
            im = ax.pcolormesh(gmap.kp_f, gmap.kd_f, zm, cmap="viridis", shading="nearest")
        ax.set_facecolor("0.8")  # masked (inf peak time: no overshoot)
        fig.colorbar(im, ax=ax, label=f"{metric} [{unit}]")
        if np.nanmin(pnon) <= 1 <= np.nanmax(pnon):
            ax.contour(gmap.kp_f, gmap.kd_f, pnon, levels=[1.0], colors="red", linewidths=1.8)
        if mask.any() and not mask.all():
            ax.contourf(gmap.kp_f, gmap.kd_f, mask.astype(float), levels=[0.5, 1.5], colors="none",
                        hatches=["//"])
            ax.contour(gmap.kp_f, gmap.kd_f, mask.astype(float), levels=[0.5], colors="white",
                       linewidths=1.2, linestyles="--")
        for label, kp, kd in marks:
            ax.plot([kp], [kd], marker="o", color="orange", markeredgecolor="black")
            ax.annotate(label, (kp, kd), textcoords="offset points", xytext=(6, 6), fontsize=8, color="black")
        ax.set_xlabel("k_P,F [N/m]")
        ax.set_ylabel("k_D,F [N s/m]")
        ax.set_title(f"{title}\nreference {gmap.reference}, k_I,F = {gmap.ki_f:g}", fontsize=10)
        handles = [Line2D([], [], color="red", lw=1.8, label="P_non = 1"),
                   Patch(facecolor="none", edgecolor="black", hatch="//", label="admissible")]
        if metric == "peak_time_s":
            handles.append(Patch(facecolor="0.8", label="no overshoot (no peak)"))
        ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.8)
        fig.tight_layout()
        path = out_dir / f"{fig_id}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def _run_map(args) -> int:
    from flightsw.control.selection import admissible_mask, select_gains

    _, plant, config, bounds = _setup(args)
    gmap = _map(args, plant, config)
    mask, crit = admissible_mask(gmap, bounds, pg_w=args.pg_w,
                                 pg_interval=tuple(args.pg_interval) if args.pg_interval else None)
    sel = select_gains(gmap, bounds, pg_w=args.pg_w,
                       pg_interval=tuple(args.pg_interval) if args.pg_interval else None)
    worst = sel.pg_worst_w
    marks = [("k_P=k_D=100", 100.0, 100.0), ("Table 1 step", 122.8, 150.8)]
    if sel.recommended:
        marks.append(("recommended", sel.recommended["kp_f"], sel.recommended["kd_f"]))
    paths = render_maps(gmap, mask, Path(args.out), pg_w=worst, marks=tuple(marks))
    pnon = gmap.pnon(worst)
    summary = {"out": str(args.out), "files": [str(p) for p in paths], "grid": [gmap.kd_f.size, gmap.kp_f.size],
               "reference": gmap.reference, "pg_w": worst, "self_powered_points": int((pnon <= bounds.max_pnon).sum()),
               "admissible_points": int(mask.sum()), "max_pnon_range": [float(pnon.min()), float(pnon.max())],
               "recommended": sel.recommended, "reason": sel.reason}
    if args.json:
        print(json.dumps(json_safe(summary), indent=2))
    else:
        for p in paths:
            print(f"wrote {p}")
        print(f"{summary['self_powered_points']} of {mask.size} points self-powered (P_non <= {bounds.max_pnon:g} "
              f"at P_g = {worst:.1f} W); {summary['admissible_points']} admissible")
        print(f"recommended: {sel.reason}")
    return 0


def _run_select(args) -> int:
    from flightsw.control.selection import select_gains

    _, plant, config, bounds = _setup(args)
    gmap = _map(args, plant, config)
    sel = select_gains(gmap, bounds, pg_w=args.pg_w,
                       pg_interval=tuple(args.pg_interval) if args.pg_interval else None,
                       prefer=args.prefer, pnon_budget=args.pnon_budget)
    if args.json:
        print(json.dumps(json_safe(sel.as_dict(max_points=args.list)), indent=2))
    else:
        print(f"admissible: {sel.count} of {sel.total} grid points "
              f"(P_g worst {sel.pg_worst_w:.1f} W, best {sel.pg_best_w:.1f} W)")
        print(f"failing per criterion: {sel.failing}")
        if sel.recommended:
            r = sel.recommended
            print(f"recommended k_P,F = {r['kp_f']:.1f}  k_I,F = {r['ki_f']:.2f}  k_D,F = {r['kd_f']:.1f}")
        print(f"reason: {sel.reason}")
        for kp, kd in sel.admissible_kp_kd[: args.list]:
            print(f"  {kp:8.1f} {kd:8.1f}")
    return 0 if sel.count else 1


def _run_table1(args) -> int:
    from flightsw.control.selection import check_table1

    _, plant, config, bounds = _setup(args)
    pg = args.pg_w if args.pg_w is not None else (args.pg_interval[0] if args.pg_interval else None)
    checks = check_table1(bounds, plant=plant, config=config, pg_w=pg)
    key = [c for c in checks if c.label.startswith(("Table 1 step", "Table 1 ramp", "Sec. VIII"))]
    ok = all(c.admissible for c in key)
    if args.json:
        print(json.dumps(json_safe({"ok": ok, "pg_w": pg or plant.pg_w, "checks": [c.as_dict() for c in checks]}),
                         indent=2))
    else:
        print(f"P_g = {pg or plant.pg_w:.1f} W; admissible = P_non <= {bounds.max_pnon:g} and overshoot <= "
              f"{bounds.max_overshoot_m} m; 'all' adds the other performance bounds")
        hdr = f"{'gains':28s} {'ref':6s} {'P_non':>7s} {'ovs_m':>6s} {'v_max':>6s} {'rise_s':>7s} {'settle_s':>8s} adm  all"
        print(hdr)
        for c in checks:
            m = c.metrics
            print(f"{c.label:28s} {c.reference:6s} {m['max_pnon']:7.3f} {m['overshoot_m']:6.3f} "
                  f"{m['max_speed_m_s']:6.2f} {m['rise_time_s']:7.3f} {m['settling_time_s']:8.2f} "
                  f"{'yes' if c.admissible else 'NO ':4s} {'yes' if c.meets_all else 'no'}"
                  + ("" if c.meets_all else "  (fails: " + ", ".join(k for k, v in c.criteria.items() if not v) + ")"))
        print("paper (Table 1, 2-D model): step/ramp rise 0.108 s, settling 1.53 s, overshoot 20 %; "
              "this 1-D model gives the numbers above")
        print("OK: Table 1 step/ramp gains and k_P = k_D = 100 are admissible" if ok else
              "FAIL: some of Table 1 step/ramp gains or k_P = k_D = 100 are not admissible")
    return 0 if ok else 1


def run(args) -> int:
    from flightsw.vehicle import VehicleError

    cmd = getattr(args, "gains_cmd", None)
    if cmd is None:
        print("usage: flightsw gains {map,select,table1} ... (see --help)", file=sys.stderr)
        return 2
    try:
        if cmd == "map":
            return _run_map(args)
        if cmd == "select":
            return _run_select(args)
        return _run_table1(args)
    except (ValueError, VehicleError) as exc:
        print(f"flightsw gains {cmd}: {exc}", file=sys.stderr)
        return 2
