"""Many logs: one log to a directory (the unit of work), a process pool or a Dask cluster, progress, the fleet summary."""
from __future__ import annotations

import json
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from flightsw.adapters.logs import find_logs
from flightsw.replay.outputs import _json_default, write_outputs
from flightsw.replay.run import ReplayOptions, replay_log
from flightsw.replay.summary import _fmt, _percentiles
from flightsw.telemetry.conventions import json_safe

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
        write_outputs(res, out_dir, plots=opts.plots and res.readable, png=opts.png)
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
    from flightsw.replay.fleet_table import fleet_row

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
    from flightsw.replay.fleet_table import write_fleet_table

    (out / "fleet_summary.json").write_text(json.dumps(json_safe(dict(fleet)), indent=2, default=_json_default) + "\n")
    write_fleet_table(fleet["per_log"], out)
    from flightsw.replay.report import write_index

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
