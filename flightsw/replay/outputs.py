"""A replay's files: timeline.csv / timeline.parquet, summary.json / summary.md, the PNGs and report.html."""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Mapping

from flightsw.replay.run import COLUMNS, ReplayResult, _BOOL_COLUMNS, _STRING_COLUMNS
from flightsw.replay.summary import summary_markdown
from flightsw.telemetry.conventions import json_safe

# ---------------------------------------------------------------------------
# outputs


def write_timeline_csv(columns: Mapping[str, list], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        # a missing number is an empty cell (x != x only for NaN), column by column then written at once
        cols = [col if c in _STRING_COLUMNS or c in _BOOL_COLUMNS else ["" if x != x else x for x in col]
                for c, col in ((c, columns[c]) for c in COLUMNS)]
        w.writerows(zip(*cols))


def write_timeline_parquet(columns: Mapping[str, list], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for c in COLUMNS:
        if c in _STRING_COLUMNS:
            arrays[c] = pa.array(columns[c], type=pa.string())
        elif c in _BOOL_COLUMNS:
            arrays[c] = pa.array(columns[c], type=pa.bool_())
        else:
            arrays[c] = pa.array(columns[c], type=pa.float64())
    pq.write_table(pa.table(arrays), path)


def _json_default(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if dataclasses.is_dataclass(x):
        return dataclasses.asdict(x)
    return str(x)


def write_outputs(res: ReplayResult, out_dir: str | os.PathLike, *, plots: bool = True,
                  png: bool = False) -> dict[str, Path]:
    """Write the replay's files into ``out_dir``; returns name -> path.

    plots: the interactive report.html.  png: the static matplotlib figures for papers as well (they
    cost about 0.15 s each, most of a short log's replay: made only when asked, ``flightsw replay --png``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    files["timeline.csv"] = out / "timeline.csv"
    write_timeline_csv(res.columns, files["timeline.csv"])
    try:
        files["timeline.parquet"] = out / "timeline.parquet"
        write_timeline_parquet(res.columns, files["timeline.parquet"])
    except ImportError:
        files.pop("timeline.parquet")
        res.summary.setdefault("notes", []).append("timeline.parquet not written: pyarrow is not installed")
    if plots and png and res.columns["t_s"]:
        from flightsw.replay import plots as replay_plots

        try:
            files.update(replay_plots.write_plots(res, out))
        except Exception as exc:  # the summary is always written, plots or not
            res.summary.setdefault("notes", []).append(f"plots not written: {type(exc).__name__}: {exc}")
    elif plots and not res.columns["t_s"]:
        res.summary.setdefault("notes", []).append("no plots: no step was replayed")
    res.summary["files"] = sorted(files)
    files["summary.json"] = out / "summary.json"
    files["summary.json"].write_text(json.dumps(json_safe(res.summary), indent=2, default=_json_default) + "\n")
    files["summary.md"] = out / "summary.md"
    files["summary.md"].write_text(summary_markdown(res.summary))
    if plots and res.columns["t_s"]:
        # issue 18: the interactive, self-contained report (bokeh is a dependency: a missing one is an error)
        from flightsw.replay.report import write_report

        files["report.html"] = write_report(res, out / "report.html")
    return files


