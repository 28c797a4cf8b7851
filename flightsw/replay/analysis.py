"""Replay as a flight-log analysis: what the log measured first, then what flightsw estimates.

* :func:`generic_vehicle` builds the non-solar generic multirotor from what a log says (rotor count,
  battery cells and capacity) when no vehicle file is given, and says what it assumed.
* :func:`analyze` gathers, for one replay, the measured figures per battery
  (:mod:`flightsw.analysis.measured`), the battery health over the flight
  (:mod:`flightsw.analysis.battery_health`), the flight timeline and the track.
* :func:`headline` is the few lines every replay prints: measured first, each figure labelled.
"""
from __future__ import annotations

import functools
import math
from typing import Any, Mapping, Sequence

from flightsw.adapters.logs.flightinfo import FlightInfo
from flightsw.analysis.battery_health import battery_health
from flightsw.analysis.measured import battery_measured, bus_power, flight_time

GENERIC = "generic-multirotor"


@functools.lru_cache(maxsize=1)
def _generic_base():
    """The shipped generic multirotor (a frozen Vehicle: loaded once per process)."""
    from flightsw.vehicle import load_vehicle

    return load_vehicle(GENERIC)


def generic_vehicle(info: FlightInfo):
    """(Vehicle, what was taken from the log / assumed): generic-multirotor with the log's rotor count,
    cells and capacity where the log says them."""
    from flightsw.vehicle import with_overrides

    base = _generic_base()
    over: dict[str, Any] = {}
    said = []
    if info.rotor_count:
        over["rotors.count"] = int(info.rotor_count)
        said.append(f"{info.rotor_count} rotors ({info.sources.get('rotor_count', 'the log')})")
    else:
        said.append(f"{base.rotors.count} rotors (assumed: the log does not say)")
    if info.cells:
        over["battery.cells_series"] = int(info.cells)
        said.append(f"{info.cells}S battery ({info.sources.get('cells', 'the log')})")
    else:
        said.append(f"{base.battery.cells_series}S battery (assumed)")
    if info.capacity_mah:
        over["battery.capacity_ah"] = float(info.capacity_mah) / 1000.0
        said.append(f"{info.capacity_mah:.0f} mAh ({info.sources.get('capacity_mah', 'the log')})")
    veh = with_overrides(base, **over) if over else base
    why = ("no vehicle file given: replayed with the non-solar generic multirotor (no PV, wide model "
           "tolerances) built from the log: " + ", ".join(said))
    return veh, why


def analyze(info: FlightInfo, columns: Mapping[str, Sequence], *, gap_s: float = 30.0) -> dict[str, Any]:
    """Measured figures, battery health, timeline and track of one replay (JSON-ready, plus series)."""
    bats = []
    series = []
    health = []
    pv_wh = 0.0
    have_pv = False
    for b in sorted(info.batteries, key=lambda b: b.instance):
        if len(b.t_s) < 2:
            continue
        m = battery_measured(b.instance, b.t_s, b.voltage_v, b.current_a, cells=b.cells,
                             reported_mah=b.reported_mah, reported_wh=b.reported_wh,
                             min_cell_v_reported=b.min_cell_v_reported, charging=b.charging, gap_s=gap_s)
        bats.append(m.to_dict())
        if b.charging:
            have_pv = True
            pv_wh += -(m.energy_wh or 0.0)
            continue
        series.append((b.t_s, b.voltage_v, b.current_a))
        if b.cells and any(math.isfinite(x) for x in b.current_a):
            h = battery_health(b.t_s, b.voltage_v, b.current_a, cells=b.cells, capacity_mah=b.capacity_mah)
            h["instance"] = b.instance
            health.append(h)
    bus = [x for x in bats if not x["charging"]]
    t_bus, p_bus = bus_power(series)
    fin_p = [p for p in p_bus.tolist() if math.isfinite(p)]
    energy = sum(x["energy_wh"] for x in bus if x["energy_wh"] is not None) if bus else None
    charge = sum(x["charge_mah"] for x in bus if x["charge_mah"] is not None) if bus else None
    dur = max((x["duration_s"] for x in bus), default=0.0)
    main_i = series[0][2] if series else None
    ft, ft_src = flight_time(info.events, series[0][0] if series else columns.get("t_s", []), main_i)
    cells_v = [x["min_cell_v"] for x in bus if x["min_cell_v"] is not None]
    measured = {
        "source": "the log's own battery voltage and current (trapezoidal integral of V I over its sample "
                  f"times, intervals over {gap_s:g} s skipped)",
        "batteries": bats,
        "energy_wh": energy,
        "charge_mah": charge,
        "mean_power_w": (energy * 3600.0 / dur) if (energy is not None and dur > 0) else None,
        "peak_power_w": max(fin_p) if fin_p else None,
        "flight_time_s": ft,
        "flight_time_source": ft_src,
        "min_cell_v": min(cells_v) if cells_v else None,
        "pv_energy_wh": pv_wh if have_pv else None,
        "log_duration_s": dur,
    }
    health_summary = []
    for h in health:
        soc = [x for x in h["soc"] if math.isfinite(x)]
        rem = [x for x in h["remaining_s"] if math.isfinite(x)]
        health_summary.append({
            "instance": h["instance"], "r_cell_final_ohm": h["r_cell_final_ohm"], "r_final_ohm": h["r_final_ohm"],
            "soc_start": soc[0] if soc else None, "soc_end": soc[-1] if soc else None,
            "remaining_end_s": rem[-1] if rem else None, "capacity_mah": h["capacity_mah"],
            "capacity_source": h["capacity_source"], "max_soc_step": h["max_soc_step"],
            "max_remaining_jump_s": h["max_remaining_jump_s"], "flight_load_a": h["flight_load_a"],
            "rls_accepted": h["rls_accepted"], "rls_rejected": h["rls_rejected"], "notes": h["notes"],
        })
    return {
        "measured": measured,
        "battery_health": health_summary,
        "health_series": health,
        "flight": info.to_dict(),
        "modes": [{"t_s": t, "mode": m} for t, m in info.modes],
        "events": list(info.events),
        "track": info.track,
    }


def _f(x: Any, fmt: str = ".2f", unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:{fmt}}{unit}"


def headline(s: Mapping[str, Any]) -> list[str]:
    """The replay's headline lines: the log and vehicle, MEASURED, then ESTIMATED (labelled)."""
    fl = s.get("flight") or {}
    m = s.get("measured") or {}
    veh = s.get("vehicle") or {}
    lines = []
    fw = fl.get("firmware") or "firmware not in the log"
    what = ", ".join(x for x in (fl.get("vehicle_type"), (f"{fl['rotor_count']} rotors" if fl.get("rotor_count")
                                                          else "rotor count not in the log"),
                                  (f"{fl['cells']}S" if fl.get("cells") else "")) if x)
    lines.append(f"{fw}{' on ' + fl['board'] if fl.get('board') else ''}; {what}")
    bats = m.get("batteries") or []
    if bats:
        per = "; ".join(
            f"battery {b['instance']}{' (charging: PV/MPPT)' if b['charging'] else ''}: {_f(b['energy_wh'])} Wh, "
            f"{_f(b['charge_mah'], '.0f')} mAh" + (f" (autopilot's own count {_f(b['reported_mah'], '.0f')} mAh)"
                                                   if b.get("reported_mah") is not None else "")
            for b in bats)
        lines.append(f"  measured: {_f(m.get('energy_wh'))} Wh, {_f(m.get('charge_mah'), '.0f')} mAh; mean power "
                     f"{_f(m.get('mean_power_w'), '.0f')} W, peak {_f(m.get('peak_power_w'), '.0f')} W; flight time "
                     f"{_f(m.get('flight_time_s'), '.0f')} s ({m.get('flight_time_source', '')}); min cell "
                     f"{_f(m.get('min_cell_v'), '.3f')} V")
        lines.append(f"  measured per battery: {per}")
    else:
        lines.append("  measured: the log has no battery voltage and current: no energy measured")
    hs = s.get("battery_health") or []
    for h in hs:
        lines.append(f"  estimated battery {h['instance']} health: R {_f((h['r_cell_final_ohm'] or 0) * 1e3, '.1f')} "
                     f"mOhm/cell (RLS), SoC {_f(100 * h['soc_start'] if h['soc_start'] is not None else None, '.0f')}"
                     f" -> {_f(100 * h['soc_end'] if h['soc_end'] is not None else None, '.0f')} %, remaining "
                     f"{_f(h['remaining_end_s'] / 60 if h['remaining_end_s'] is not None else None, '.1f')} min when the flight load ended")
    ub = (s.get("ouq_upper_bound") or {}).get("p95")
    if veh.get("has_pv") is False:  # P_non is infinite and U = L = 1 by definition: nothing to report
        margin = "no PV on this vehicle: generated P_g 0 Wh, never self-powered (P_non infinite, OUQ U = L = 1)"
    else:
        margin = (f"generated P_g {_f(s.get('energy_generated_wh'))} Wh; P_non > 1 for "
                  f"{_f(s.get('time_pnon_above_1_s'), '.1f')} s; OUQ bound U p95 {_f(ub, '.3f')}")
    lines.append(f"  estimated by flightsw ({veh.get('name', '?')}{', generic: built from the log' if veh.get('generic') else ''}): "
                 f"consumed P_c {_f(s.get('energy_consumed_wh'))} Wh, {margin}")
    modes = s.get("modes") or []
    ev = s.get("events") or []
    if modes or ev:
        kinds: dict[str, int] = {}
        for e in ev:
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
        lines.append("  timeline: modes " + (" -> ".join(x["mode"] for x in modes[:8]) or "none")
                     + ("..." if len(modes) > 8 else "") + "; events " + (", ".join(f"{k} {v}" for k, v in
                                                                                   sorted(kinds.items())) or "none"))
    return lines
