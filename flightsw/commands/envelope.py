"""``flightsw envelope``: solar-powered speed and acceleration bound (paper Section VI).

    flightsw envelope --vehicle NAME_OR_FILE [--eta X] [--irradiance W_M2]
                      [--cd X] [--pv-area M2] [--json] [--plot DIR]

Prints the solar-powered speed (Eq. 28/29, P_c = P_g) and the Figure 11
velocity/acceleration bound.  ``--json`` prints one JSON object whose keys
name their units; ``--plot DIR`` writes Figures 8-11 as PNG files.
Exit codes: 0 ok, 2 bad vehicle file or bad option (message names the key).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

HELP = "solar-powered speed and acceleration bound of a vehicle (paper Section VI, Figs. 8-11)"

#: eta values (fractions) of the reference plots; the paper studies 1 % to 40 %.
PLOT_ETAS = (0.01, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicle", required=True, metavar="NAME_OR_FILE",
                        help="shipped vehicle name (brunel-quadrotor, ...) or a TOML vehicle file")
    parser.add_argument("--eta", type=float, help="overall PV system efficiency as a fraction (0.2 = 20 %%)")
    parser.add_argument("--irradiance", type=float, metavar="W_M2", help="solar irradiance [W/m^2] (default: vehicle's, 1000)")
    parser.add_argument("--cd", type=float, help="drag coefficient C_d (default: the vehicle hull's)")
    parser.add_argument("--pv-area", type=float, metavar="M2", help="PV cell area A_PV [m^2] (default: the vehicle's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object (keys carry units)")
    parser.add_argument("--plot", metavar="DIR", help="write fig08..fig11 PNG files into DIR")


def _fail(msg: str) -> int:
    print(f"flightsw envelope: error: {msg}", file=sys.stderr)
    return 2


def _check_option(name: str, value: float | None, *, allow_zero: bool = False, upper: float | None = None) -> None:
    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    if upper is not None and value > upper:
        raise ValueError(f"{name} must be <= {upper} (a fraction: 20 % is 0.2), got {value!r}")


def run(args: argparse.Namespace) -> int:
    from flightsw.physics.envelope import vehicle_envelope
    from flightsw.vehicle import VehicleError, load_vehicle

    try:
        vehicle = load_vehicle(args.vehicle)
    except VehicleError as exc:
        return _fail(str(exc))
    try:
        _check_option("--eta", args.eta, upper=1.0)
        _check_option("--irradiance", args.irradiance, allow_zero=True)
        _check_option("--cd", args.cd)
        _check_option("--pv-area", args.pv_area)
        env = vehicle_envelope(vehicle, eta=args.eta, irradiance_w_m2=args.irradiance, cd=args.cd,
                               pv_area_m2=args.pv_area)
    except ValueError as exc:
        return _fail(str(exc))

    if args.plot:
        try:
            env["plots"] = write_plots(vehicle, env, Path(args.plot))
        except OSError as exc:
            return _fail(f"--plot {args.plot}: {exc}")

    if args.json:
        print(json.dumps(env, indent=2, sort_keys=False))
    else:
        print(_text(env))
    return 0


def _text(env: dict[str, Any]) -> str:
    lines = [
        f"vehicle            {env['vehicle']} ({env['shape']})",
        f"eta                {env['eta'] * 100:.2f} %   irradiance {env['irradiance_w_m2']:.0f} W/m^2",
        f"PV area            {env['pv_area_m2']:.4f} m^2   P_g = {env['pg_w']:.2f} W",
        f"drag               C_d {env['drag_coefficient']:g}, frontal area {env['frontal_area_m2']:.4f} m^2, "
        f"rho {env['air_density_kg_m3']:.3f} kg/m^3",
        f"{env['aspect_ratio_name']:<19}{env['aspect_ratio']:.4f}   updated {env['updated_aspect_ratio']:.4f} "
        f"(plot C_dmax {env['plot_cd_max']:g})",
        f"solar speed        {env['solar_speed_m_s']:.3f} m/s   (with {env['avionics_power_w']:.1f} W avionics: "
        f"{env['solar_speed_with_avionics_m_s']:.3f} m/s)",
        f"full top coverage  {env['full_coverage_solar_speed_m_s']:.3f} m/s (whole top face, C_dmax {env['plot_cd_max']:g})",
        "acceleration bound (Fig. 11, P_c = 1/2 rho C_d A v^3 + m a v = P_g):",
    ]
    for row in env["acceleration_bound"]:
        lines.append(f"  v {row['speed_m_s']:7.3f} m/s   a_max {row['accel_m_s2']:9.4f} m/s^2")
    for p in env.get("plots", []):
        lines.append(f"wrote {p}")
    return "\n".join(lines)


def write_plots(vehicle: Any, env: dict[str, Any], out_dir: Path) -> list[str]:
    """Figures 8-11 as PNGs in out_dir (matplotlib Agg); returns the file paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from flightsw.physics.envelope import (
        acceleration_bound_m_s2,
        cuboid_solar_speed_m_s,
        ellipsoid_solar_speed_m_s,
    )

    out_dir.mkdir(parents=True, exist_ok=True)
    rho = env["air_density_kg_m3"]
    g_irr = env["irradiance_w_m2"] or 1000.0
    files: list[str] = []

    def ratio_plot(fname, fn, ratios, xlabel, title, cd_max, marks):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for eta in PLOT_ETAS:
            ax.plot(ratios, fn(eta, ratios, rho_kg_m3=rho, irradiance_w_m2=g_irr, cd_max=cd_max),
                    label=f"eta = {eta * 100:g} %")
        for x, y, label in marks:
            ax.plot([x], [y], "ko")
            ax.annotate(label, (x, y), textcoords="offset points", xytext=(6, -12), fontsize=8)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("solar-powered speed [m/s]")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        path = out_dir / fname
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(str(path))

    mine = (env["updated_aspect_ratio"], env["plot_solar_speed_m_s"], f"{env['vehicle']} {env['plot_solar_speed_m_s']:.2f} m/s")
    is_cuboid = env["shape"] == "cuboid"
    lb = np.linspace(0.0, 10.0, 401)
    marks8 = [(3.0, cuboid_solar_speed_m_s(0.2, 3.0, rho_kg_m3=rho, irradiance_w_m2=g_irr), "paper: L/b 3, 20 %")]
    if is_cuboid:
        marks8.append(mine)
    ratio_plot("fig08_cuboid_solar_speed.png", cuboid_solar_speed_m_s, lb, "L/b (or (L/b)_updated)",
               f"Fig. 8: cuboid, C_dmax = 2, rho = {rho:g} kg/m^3", 2.0, marks8)
    ld = np.linspace(0.0, 5.0, 401)
    marks9 = [(1.5625, ellipsoid_solar_speed_m_s(0.05, 1.5625, rho_kg_m3=rho, irradiance_w_m2=g_irr), "paper: L/D 1.5625, 5 %")]
    if not is_cuboid and mine[0] <= 5.0:
        marks9.append(mine)
    ratio_plot("fig09_ellipsoid_solar_speed.png", ellipsoid_solar_speed_m_s, ld, "L/D (or (L/D)_updated)",
               f"Fig. 9: ellipsoid, C_dmax = 1, rho = {rho:g} kg/m^3", 1.0, marks9)
    ld100 = np.linspace(0.0, 100.0, 801)
    marks10 = [(57.1, ellipsoid_solar_speed_m_s(e, 57.1, rho_kg_m3=rho, irradiance_w_m2=g_irr), f"paper: 57.1, {e * 100:g} %")
               for e in (0.05, 0.10)]
    if not is_cuboid and mine[0] > 5.0:
        marks10.append(mine)
    ratio_plot("fig10_ellipsoid_solar_speed_wide.png", ellipsoid_solar_speed_m_s, ld100, "(L/D)_updated",
               f"Fig. 10: ellipsoid up to L/D = 100, rho = {rho:g} kg/m^3", 1.0, marks10)

    # Fig. 11: a_max(v) for the vehicle at several eta.
    fig, ax = plt.subplots(figsize=(7, 4.5))
    area, cd, mass = env["frontal_area_m2"], env["drag_coefficient"], env["mass_kg"]
    etas = sorted({env["eta"], *(e for e in (0.05, 0.10, 0.20, 0.30) if e != env["eta"])})
    v_top = 0.0
    for eta in etas:
        pg = eta * g_irr * env["pv_area_m2"]
        v_max = (pg / (0.5 * rho * cd * area)) ** (1 / 3)
        v_top = max(v_top, v_max)
        v = np.linspace(v_max * 0.02, v_max, 300)
        a = acceleration_bound_m_s2(v, pg_w=pg, rho_kg_m3=rho, cd=cd, area_m2=area, mass_kg=mass)
        ax.plot(v, a, label=f"eta = {eta * 100:g} %" + (" (vehicle)" if eta == env["eta"] else ""),
                lw=2.2 if eta == env["eta"] else 1.2)
    # Linear axes as in the paper; a -> inf as v -> 0, so cap the view where the
    # vehicle's own curve is at 15 % of its solar-powered speed.
    v15 = 0.15 * env["solar_speed_m_s"]
    a_cap = float(acceleration_bound_m_s2(v15, pg_w=env["pg_w"], rho_kg_m3=rho, cd=cd, area_m2=area, mass_kg=mass)) if v15 > 0 else 1.0
    ax.set_xlim(0, v_top * 1.05)
    ax.set_ylim(0, max(a_cap, 1e-3))
    ax.set_xlabel("upper bound of airspeed v [m/s]")
    ax.set_ylabel("upper bound of acceleration a [m/s^2]")
    ax.set_title(f"Fig. 11: {env['vehicle']}, m = {mass:g} kg, C_d = {cd:g}, A = {area:.3g} m^2")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out_dir / "fig11_acceleration_bound.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(str(path))
    return files
