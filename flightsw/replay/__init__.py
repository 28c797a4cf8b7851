"""Replay: the live pipeline over flight logs, in log time, and what a flight-log analyst reads.

:func:`replay_log` reads a log (:mod:`flightsw.adapters.logs`) and feeds every Sample to the same
:class:`flightsw.pipeline.Pipeline` object the service uses, so the timeline shows what the service
would have estimated and decided at each moment.  Fields a log lacks are reported
(``fields_missing``, ``could_not_estimate``), never invented.

* :mod:`~flightsw.replay.run`: one log through the pipeline (:class:`ReplayOptions`, :class:`ReplayResult`, the columns);
* :mod:`~flightsw.replay.summary`: integrals, percentiles, summary.json / summary.md;
* :mod:`~flightsw.replay.analysis`: measured figures first, battery health, the generic vehicle from the log;
* :mod:`~flightsw.replay.outputs`: timeline.csv / .parquet, summary files, PNGs (:mod:`~flightsw.replay.plots`)
  and the interactive report.html (:mod:`~flightsw.replay.report`);
* :mod:`~flightsw.replay.fleet`: many logs (process pool or Dask), the fleet summary and index;
  :mod:`~flightsw.replay.fleet_table`: inputs, manifest, the fleet table (CSV, Parquet);
* :mod:`~flightsw.replay.audit`: a recorded flight replayed against its journal, step by step.
"""
from flightsw.replay.fleet import Progress, expand_logs, fleet_summary, replay_many, replay_to_dir, write_fleet
from flightsw.replay.outputs import write_outputs, write_timeline_csv, write_timeline_parquet
from flightsw.replay.run import COLUMNS, ReplayOptions, ReplayResult, replay_log, step_row
from flightsw.replay.summary import could_not_estimate, summarize, summary_markdown

__all__ = ["COLUMNS", "Progress", "ReplayOptions", "ReplayResult", "could_not_estimate", "expand_logs",
           "fleet_summary", "replay_log", "replay_many", "replay_to_dir", "step_row", "summarize",
           "summary_markdown", "write_fleet", "write_outputs", "write_timeline_csv", "write_timeline_parquet"]
