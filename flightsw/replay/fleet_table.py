"""Fleet replay inputs and table (issue 18): every file accounted for, a manifest, CSV and Parquet.

* :func:`scan_inputs` turns the command line's files and folders into the logs to replay and the
  files that are not (each with the reason), so a folder replay never says "4 of 4" with 5 files there.
* :func:`load_manifest` reads a fleet manifest: which vehicle and config each log (path or glob)
  was flown with.  TOML::

      [[log]]
      path = "flights/quad/*.ulg"        # relative to the manifest
      vehicle = "generic-multirotor"     # shipped name or TOML path; omit: built from the log
      config = "quad-service.toml"       # optional service config

  or CSV with the columns ``path,vehicle,config``.
* :func:`fleet_row` is one log's row of the fleet table, measured figures first;
  :func:`write_fleet_table` writes it as ``fleet.csv`` and ``fleet.parquet``.
"""
from __future__ import annotations

import csv
import glob
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence


@dataclass(frozen=True)
class ManifestEntry:
    path: Path
    vehicle: str | None
    config: str | None


class ManifestError(ValueError):
    """A manifest that cannot be used; names the file and the entry."""


def scan_inputs(inputs: Iterable[str | os.PathLike]) -> tuple[list[Path], list[tuple[str, str]]]:
    """(log files to replay, [(file, why it is not replayed)]).

    Files given by name are always replayed (the reader says what is wrong with them).  In a folder
    every regular file is looked at: a file whose content is no known log format is listed with the
    reason, never dropped silently.
    """
    from flightsw.adapters.logs import LogFormatError, detect_format

    logs: list[Path] = []
    skipped: list[tuple[str, str]] = []
    for x in inputs:
        p = Path(x)
        if not p.is_dir():
            logs.append(p)
            continue
        for f in sorted(q for q in p.rglob("*") if not q.is_dir()):
            if any(part.startswith(".") for part in f.relative_to(p).parts):
                continue  # hidden files and folders (.git, editor swap files)
            if not f.is_file():
                skipped.append((str(f), "not a regular file (a FIFO, socket or device)"))
                continue
            try:
                detect_format(f)
            except LogFormatError as exc:
                skipped.append((str(f), str(exc).split(": ", 1)[-1]))
                continue
            logs.append(f)
    return logs, skipped


def load_manifest(path: str | os.PathLike) -> list[ManifestEntry]:
    """The manifest's entries with globs expanded (relative to the manifest's folder)."""
    from flightsw.userfiles import UserFileError, load_document

    p = Path(path)
    base = p.parent
    rows: list[Mapping[str, Any]]
    if p.suffix.lower() == ".csv":
        with open(p, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if rows and "path" not in rows[0]:
            raise ManifestError(f"{p}: CSV manifest needs a 'path' column (path,vehicle,config)")
    else:
        try:
            data = load_document(p, "toml")
        except UserFileError as exc:
            raise ManifestError(f"{p}: {exc}") from None
        rows = data.get("log") or []
        if not isinstance(rows, list):
            raise ManifestError(f"{p}: [[log]] must be an array of tables")
    out: list[ManifestEntry] = []
    for k, r in enumerate(rows, start=1):
        if not isinstance(r, Mapping) or not r.get("path"):
            raise ManifestError(f"{p}: entry {k} has no path")
        pat = str(r["path"])
        full = pat if os.path.isabs(pat) else str(base / pat)
        hits = sorted(glob.glob(full, recursive=True)) if any(c in pat for c in "*?[") else [full]
        if not hits:
            raise ManifestError(f"{p}: entry {k}: {pat!r} matches no file")
        veh = (r.get("vehicle") or None)
        cfg = (r.get("config") or None)
        if veh and not os.path.isabs(veh) and (base / veh).exists():
            veh = str(base / veh)
        if cfg and not os.path.isabs(cfg):
            cfg = str(base / cfg)
        for h in hits:
            out.append(ManifestEntry(Path(h), veh, cfg))
    return out


#: fleet table columns: measured (from the log) first, then estimated (flightsw), then bookkeeping
FLEET_COLUMNS = (
    "log", "format", "firmware", "vehicle_type", "rotor_count", "cells",
    "measured_energy_wh", "measured_charge_mah", "measured_mean_power_w", "measured_peak_power_w",
    "measured_flight_time_s", "measured_min_cell_v", "measured_batteries",
    "estimated_energy_consumed_wh", "estimated_energy_generated_wh", "estimated_r_cell_mohm",
    "estimated_soc_end", "estimated_time_pnon_above_1_s", "estimated_ouq_bound_p95", "acting_decisions",
    "vehicle_used", "vehicle_generic", "vehicle_has_pv", "duration_s", "samples", "readable", "complete", "stop_reason",
    "report", "out_dir", "wall_s",
)


def fleet_row(r: Mapping[str, Any]) -> dict[str, Any]:
    """One summary (replay_to_dir's) as a fleet-table row (FLEET_COLUMNS)."""
    m = r.get("measured") or {}
    fl = r.get("flight") or {}
    hs = r.get("battery_health") or []
    ub = r.get("ouq_upper_bound") or {}
    veh = r.get("vehicle") or {}
    h0 = hs[0] if hs else {}
    out_dir = r.get("out_dir")
    report = os.path.join(out_dir, "report.html") if out_dir and os.path.exists(os.path.join(out_dir, "report.html")) \
        else None
    return {
        "log": r.get("log"), "format": r.get("format"), "firmware": fl.get("firmware"),
        "vehicle_type": fl.get("vehicle_type"), "rotor_count": fl.get("rotor_count"), "cells": fl.get("cells"),
        "measured_energy_wh": m.get("energy_wh"), "measured_charge_mah": m.get("charge_mah"),
        "measured_mean_power_w": m.get("mean_power_w"), "measured_peak_power_w": m.get("peak_power_w"),
        "measured_flight_time_s": m.get("flight_time_s"), "measured_min_cell_v": m.get("min_cell_v"),
        "measured_batteries": len(m.get("batteries") or []),
        "estimated_energy_consumed_wh": r.get("energy_consumed_wh"),
        "estimated_energy_generated_wh": r.get("energy_generated_wh"),
        "estimated_r_cell_mohm": (h0["r_cell_final_ohm"] * 1e3) if h0.get("r_cell_final_ohm") is not None else None,
        "estimated_soc_end": h0.get("soc_end"),
        "estimated_time_pnon_above_1_s": r.get("time_pnon_above_1_s"),
        "estimated_ouq_bound_p95": ub.get("p95"),
        "acting_decisions": (r.get("decisions") or {}).get("acting"),
        "vehicle_used": veh.get("name"), "vehicle_generic": veh.get("generic"), "vehicle_has_pv": veh.get("has_pv"),
        "duration_s": r.get("duration_s"), "samples": r.get("samples"), "readable": bool(r.get("readable")),
        "complete": r.get("complete"), "stop_reason": r.get("stop_reason") or r.get("error"),
        "report": report, "out_dir": out_dir, "wall_s": r.get("wall_s"),
    }


def _cell(v: Any) -> Any:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return v


def write_fleet_table(rows: Sequence[Mapping[str, Any]], out: Path) -> dict[str, Path]:
    """fleet.csv and fleet.parquet (typed columns) in ``out``; returns name -> path."""
    files = {"fleet.csv": out / "fleet.csv"}
    with open(files["fleet.csv"], "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(FLEET_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: _cell(r.get(k)) for k in FLEET_COLUMNS})
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for k in FLEET_COLUMNS:
        vals = [r.get(k) for r in rows]
        kinds = {type(v) for v in vals if v is not None}
        if kinds <= {bool}:
            typ = pa.bool_()
        elif kinds <= {int}:
            typ = pa.int64()
        elif kinds <= {int, float}:
            typ = pa.float64()
            vals = [None if v is None or not math.isfinite(float(v)) else float(v) for v in vals]
        else:
            typ = pa.string()
            vals = [None if v is None else str(v) for v in vals]
        arrays[k] = pa.array(vals, type=typ)
    files["fleet.parquet"] = out / "fleet.parquet"
    pq.write_table(pa.table(arrays), files["fleet.parquet"])
    return files
