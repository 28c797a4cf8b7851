"""``flightsw endurance --vehicle V --lat L --lon L --date D [--days N] [--profile station:W|cruise:V] [--json] [--plot DIR]``:
perpetual-flight margins over days and nights and the OUQ certificate U = sup P[min SoC < reserve] (issue 17)."""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys

from flightsw.telemetry.conventions import json_safe  # the one way non-finite numbers go to JSON

HELP = "day/night energy margins (excess time, charge margin, min SoC) and the OUQ perpetual-flight certificate"


def _triple(text: str):
    parts = [p for p in text.split(",") if p.strip()]
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected LOWER,UPPER[,MEAN], got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers LOWER,UPPER[,MEAN], got {text!r}") from None
    return tuple(vals)


def _steps(text: str):
    try:
        lat_step, day_step = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT_STEP_DEG,DAY_STEP, got {text!r}") from None
    if not (0 < lat_step <= 140 and 1 <= day_step <= 366 and day_step == int(day_step)):
        raise argparse.ArgumentTypeError(f"expected 0 < LAT_STEP_DEG <= 140 and a whole DAY_STEP in 1..366, got {text!r}")
    return lat_step, int(day_step)


def map_grid(lat_step: float, day_step: int, n_days: int = 365) -> tuple[list[float], list[int]]:
    """Latitudes -70..70 deg (0 included) and days of the year 1, 1 + step, ... of the map."""
    k = int(70.0 // lat_step)
    return [i * lat_step for i in range(-k, k + 1)], list(range(1, n_days + 1, day_step))


def write_map(out_dir, grid, *, vehicle: str, profile: str) -> str:
    """The latitude x day-of-year map as a PNG: colour the rigorous upper end of U, hatched where
    perpetual flight is certified (U <= epsilon)."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    lat, doy = np.array(grid["lat_deg"]), np.array(grid["day_of_year"])
    u = np.array(grid["upper_bound_max"], dtype=float)
    ok = np.array(grid["certified_perpetual"], dtype=float)
    fig, ax = plt.subplots(figsize=(9, 5))
    m = ax.pcolormesh(doy, lat, u, shading="nearest", cmap="RdYlGn_r", vmin=0.0, vmax=1.0)
    if ok.any() and not ok.all() and len(lat) > 1 and len(doy) > 1:
        ax.contour(doy, lat, ok, levels=[0.5], colors="k", linewidths=1.5)
    dd, ll = np.meshgrid(doy, lat)
    ax.scatter(dd[ok > 0], ll[ok > 0], c="k", s=8, marker="o")
    fig.colorbar(m, ax=ax, label="rigorous upper end of U = sup P[min SoC < reserve]")
    ax.set_xlabel("day of the year (start of the horizon)")
    ax.set_ylabel("latitude [deg]")
    ax.set_title(f"{vehicle}, {profile}: perpetual flight certified (U <= {grid['epsilon']:g}) at the dots")
    p = d / "map.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return str(p)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicle", default="section7-sphere", help="shipped vehicle name or TOML file")
    parser.add_argument("--lat", type=float, default=51.5, help="latitude [deg], north + (default Brunel 51.5)")
    parser.add_argument("--lon", type=float, default=-0.47, help="longitude [deg], east + (default -0.47)")
    parser.add_argument("--date", default="2025-06-21", help="start date YYYY-MM-DD")
    parser.add_argument("--days", type=float, default=3.0, help="horizon [days] (default 3)")
    parser.add_argument("--step", type=float, default=600.0, help="time step [s] (default 600)")
    parser.add_argument("--start-hour", type=float, default=12.0, help="local solar hour of the start (default 12)")
    parser.add_argument("--profile", default="station:2", help="station:WIND_M_S or cruise:SPEED_M_S (default station:2)")
    parser.add_argument("--night-airspeed", type=float, default=-1.0, help="airspeed by night [m/s] (default: as by day)")
    parser.add_argument("--initial-soc", type=float, default=1.0, help="state of charge at the start [0-1]")
    parser.add_argument("--reserve", type=float, default=0.2, help="reserve state of charge [0-1] (default 0.2)")
    parser.add_argument("--clearness", type=_triple, default=(0.3, 1.0, 0.75),
                        help="uncertain clearness LOWER,UPPER[,MEAN] (default 0.3,1.0,0.75)")
    parser.add_argument("--consumption", type=_triple, default=(0.9, 1.2),
                        help="uncertain consumption factor LOWER,UPPER[,MEAN] (default 0.9,1.2)")
    parser.add_argument("--eta", type=_triple, default=None,
                        help="uncertain overall PV efficiency LOWER,UPPER[,MEAN] (default vehicle eta -10 %%/+10 %%)")
    parser.add_argument("--battery", type=_triple, default=None,
                        help="uncertain battery energy [Wh] LOWER,UPPER[,MEAN] (default nominal -5 %%/+0 %%)")
    parser.add_argument("--epsilon", type=float, default=0.0, help="admissible P[min SoC < reserve] (default 0)")
    parser.add_argument("--inverse", choices=("speed", "dates", "both", "none"), default="speed",
                        help="inverse question: largest airspeed, date window, both or none (default speed)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", metavar="DIR", default=None,
                        help="write SoC-with-OUQ-band, power and latitude x day-of-year map plots to DIR")
    parser.add_argument("--map-step", type=_steps, default=(10.0, 14),
                        help="map grid with --plot: LAT_STEP_DEG,DAY_STEP (default 10,14; latitudes -70..70)")


def _fail(msg: str) -> int:
    print(f"flightsw endurance: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from flightsw.endurance.certificate import Uncertainty, certify, date_window, largest_airspeed
    from flightsw.endurance.model import EnduranceError, simulate, spec_from_vehicle
    from flightsw.vehicle import VehicleError, load_vehicle

    try:
        date = _dt.date.fromisoformat(args.date)
    except ValueError:
        return _fail(f"--date: expected YYYY-MM-DD, got {args.date!r}")
    kind, _, val = args.profile.partition(":")
    try:
        speed = float(val)
    except ValueError:
        speed = float("nan")
    if kind not in ("station", "cruise") or not math.isfinite(speed):
        return _fail(f"--profile: expected station:WIND_M_S or cruise:SPEED_M_S, got {args.profile!r}")
    if not 0.0 <= args.epsilon <= 1.0:
        return _fail(f"--epsilon: must be in [0, 1], got {args.epsilon!r}")
    try:
        vehicle = load_vehicle(args.vehicle)
        spec = spec_from_vehicle(vehicle, lat_deg=args.lat, lon_deg=args.lon, date=date, days=args.days,
                                 step_s=args.step, start_solar_hour=args.start_hour, profile=kind,
                                 airspeed_m_s=speed, night_airspeed_m_s=args.night_airspeed,
                                 initial_soc=args.initial_soc, reserve_soc=args.reserve)
        unc = {"clearness": Uncertainty(*args.clearness), "consumption_factor": Uncertainty(*args.consumption),
               "eta": Uncertainty(*(args.eta or (0.9 * spec.eta, 1.1 * spec.eta))),
               "battery_wh": Uncertainty(*(args.battery or (0.95 * spec.battery_wh, spec.battery_wh)))}
        nominal = {k: (u.mean if u.mean is not None else 0.5 * (u.lower + u.upper)) for k, u in unc.items()}
        spec = spec.replace(**nominal).validated()
        result = simulate(spec)
        cert = certify(spec, unc, epsilon=args.epsilon)
        inv_speed = largest_airspeed(spec, unc, epsilon=args.epsilon) if args.inverse in ("speed", "both") else None
        window = date_window(spec, unc, epsilon=args.epsilon) if args.inverse in ("dates", "both") else None
    except (EnduranceError, VehicleError) as exc:
        return _fail(str(exc))
    out = {"vehicle": vehicle.name, "site": {"lat_deg": args.lat, "lon_deg": args.lon, "date": date.isoformat(),
                                              "days": args.days, "step_s": args.step},
           "profile": {"kind": kind, "airspeed_m_s": speed, "night_airspeed_m_s": spec.night_speed},
           "nominal": result.to_dict(), "certificate": cert.to_dict(),
           "uncertain": {k: {"bounds": [u.lower, u.upper], "mean": u.mean} for k, u in unc.items()},
           "largest_airspeed": inv_speed.to_dict() if inv_speed else None, "date_window": window}
    if args.plot:
        from flightsw.endurance.certificate import perpetual_map
        from flightsw.endurance_plots import write_plots
        out["plots"] = write_plots(args.plot, spec, result, cert)
        lats, doys = map_grid(*args.map_step)
        try:
            grid = perpetual_map(spec, unc, lats_deg=lats, days_of_year=doys, epsilon=args.epsilon)
        except EnduranceError as exc:
            return _fail(str(exc))
        out["map"] = grid
        out["plots"].append(write_map(args.plot, grid, vehicle=vehicle.name, profile=args.profile))
    if args.json:
        print(json.dumps(json_safe(out), indent=2))
        return 0
    n = out["nominal"]
    what = "station keeping against" if kind == "station" else "cruise at"
    print(f"{vehicle.name} at {args.lat:g}, {args.lon:g} from {date} for {args.days:g} days, {what} {speed:g} m/s")
    print(f"nominal: min SoC {n['min_soc']:.3f} at +{n['min_soc_at_h']:.1f} h (reserve {spec.reserve_soc:g}); "
          f"excess time {n['excess_time_h'] if n['excess_time_h'] is None else format(n['excess_time_h'], '.2f')} h; "
          f"charge margin {n['charge_margin_h'] if n['charge_margin_h'] is None else format(n['charge_margin_h'], '.2f')} h; "
          f"24 h balance {'closes' if n['balance_closes_24h'] else 'does not close'}; "
          f"{'perpetual' if n['perpetual'] else 'NOT perpetual'}")
    r = cert.result
    print(f"U = sup P[min SoC < reserve] = {r.upper_bound:.6f} (rigorous <= {r.upper_bound_max:.6f}); "
          f"L = {r.lower_bound:.6f} (rigorous >= {r.lower_bound_min:.6f}); bracket width {r.tolerance:.2g}")
    for note in r.notes:
        if "budget" in note or "optimistic" in note:
            print(f"  note: {note}")
    print(f"certificate (U <= {args.epsilon:g}): {'HOLDS' if cert.holds else 'fails'}")
    for name, pts in r.upper_scenario.points.items():
        w = r.upper_scenario.weights[name]
        print(f"  extremal {name}: " + ", ".join(f"{x:.6g} (w {wi:.4f})" for x, wi in zip(pts, w)))
    if inv_speed is not None:
        v = "none" if inv_speed.value is None else f"{inv_speed.value:.3f} m/s"
        print(f"largest {'wind' if kind == 'station' else 'cruise speed'} with U <= {args.epsilon:g}: {v} "
              f"({'rigorous' if inv_speed.certified else 'numerical'}; {inv_speed.note})")
    if window is not None:
        print(f"date window with U <= {args.epsilon:g}: {window}")
    if args.plot:
        print("plots: " + ", ".join(out["plots"]))
    return 0
