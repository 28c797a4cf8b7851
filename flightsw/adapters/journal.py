"""Decision journal: one SQLite file (WAL) holding what the service saw and did.

Tables (every row carries ``t_s`` = vehicle time [s] and ``wall_s`` = Unix time [s]):

* ``samples``, ``estimates``, ``margins``, ``decisions``: one row each per
  pipeline step, keyed by ``step_id``; the full record is kept as JSON next to
  a few columns worth querying directly.
* ``endurance``: per step too, the Step's live endurance numbers (issue 17):
  ``excess_time_s``, ``charge_margin_s``, ``night_certificate_u`` (NULL where
  NaN: not computed, no PV).  A journal written before it has no such table;
  :meth:`JournalReader.steps` then gives None for them.
* ``param_writes``: every parameter write: value before, value requested,
  value read back, the acknowledgement / verification result and the retune
  transaction it belongs to.
* ``originals``: the autopilot's values saved before the first change (first
  save wins, so a restarted service never overwrites the true originals with
  its own retuned values); ``restored_wall_s`` is set once they are put back.
* ``events``: free text (start, stop, rollback, link loss, reboot, ...).

Crash safety: WAL with ``synchronous=FULL`` by default and one transaction
per batch of records, so after a crash or ``kill -9`` the file opens
consistent and holds every batch that was committed (SQLite's atomic commit).
Steps are buffered and committed together by :meth:`Journal.flush`, on the
journal's own writer thread when :meth:`Journal.start_writer` runs it (so a slow
disk never stalls the event loop); parameter writes, originals and events commit
at once on the caller's thread because they matter for safety: when the call
returns, the record is on disk (acknowledged).  One lock orders both.
"""
from __future__ import annotations

import functools
import json
import math
import logging
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from flightsw.telemetry.conventions import json_safe
from flightsw.records import Step

SCHEMA_VERSION = 1
#: steps kept for a retry while the disk refuses them (about 3 h at 10 Hz); older ones are dropped and counted
MAX_PENDING_STEPS = 100_000

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS samples (
    step_id INTEGER PRIMARY KEY, t_s REAL, wall_s REAL,
    battery_voltage_v REAL, battery_current_a REAL, pv_current_a REAL,
    ground_speed_m_s REAL, source TEXT, json TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS estimates (
    step_id INTEGER PRIMARY KEY, t_s REAL, ipv_a REAL, ipv_std_a REAL,
    pg_w REAL, pc_w REAL, pnon REAL, pnon_std REAL, degraded INTEGER,
    json TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS margins (
    step_id INTEGER PRIMARY KEY, t_s REAL, upper_bound REAL, lower_bound REAL,
    epsilon REAL, pnon_sup REAL, ok INTEGER, certified_speed_m_s REAL,
    json TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS endurance (
    step_id INTEGER PRIMARY KEY, t_s REAL, excess_time_s REAL, charge_margin_s REAL,
    night_certificate_u REAL);
CREATE TABLE IF NOT EXISTS decisions (
    step_id INTEGER PRIMARY KEY, t_s REAL, action TEXT, reason TEXT,
    mode TEXT, executed INTEGER, json TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS param_writes (
    id INTEGER PRIMARY KEY AUTOINCREMENT, txn_id TEXT, t_s REAL, wall_s REAL,
    name TEXT NOT NULL, before REAL, requested REAL, after REAL,
    ok INTEGER NOT NULL, result TEXT, kind TEXT);
CREATE TABLE IF NOT EXISTS originals (
    name TEXT PRIMARY KEY, value REAL NOT NULL, saved_wall_s REAL,
    session TEXT, restored_wall_s REAL);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT, t_s REAL, wall_s REAL,
    kind TEXT NOT NULL, text TEXT);
"""

_STEP_TABLES = ("samples", "estimates", "margins", "decisions")


class JournalError(RuntimeError):
    """The journal file cannot be opened or is not a flightsw journal."""


def _dumps(obj: Any) -> str:
    return json.dumps(json_safe(obj), separators=(",", ":"))


def _num(x: Any) -> float | None:
    try:
        return float(x) if x is not None else None
    except (TypeError, ValueError):
        return None


def _locked(method):
    """Run a Journal method under the journal's lock (the writer thread shares the connection)."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return run


def _connect(path: Path, synchronous: str) -> sqlite3.Connection:
    try:
        # the writer thread and the caller share it, one at a time under Journal._lock
        con = sqlite3.connect(str(path), timeout=5.0, isolation_level=None, check_same_thread=False)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute(f"PRAGMA synchronous={synchronous}")
        con.execute("PRAGMA busy_timeout=5000")
    except sqlite3.DatabaseError as exc:
        raise JournalError(f"{path}: cannot open journal: {exc}") from exc
    return con


class Journal:
    """Writer.  Thread-safe: every method holds one lock; steps may be flushed by the
    writer thread (:meth:`start_writer`) while the event loop records safety rows.

    ``synchronous``: "FULL" (default, durable on power loss) or "NORMAL"
    (durable on process crash / kill -9; the last commits may be lost on
    power loss).
    """

    def __init__(self, path: str | Path, *, synchronous: str = "FULL", session: str | None = None):
        if synchronous.upper() not in ("FULL", "NORMAL", "EXTRA"):
            raise JournalError(f"journal.synchronous: must be FULL, NORMAL or EXTRA, not {synchronous!r}")
        self.path = Path(path)
        if self.path.parent and not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._con = _connect(self.path, synchronous.upper())
        try:
            self._con.executescript(_SCHEMA)
            self._con.execute(
                "INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            row = self._con.execute("SELECT COALESCE(MAX(step_id), 0) FROM samples").fetchone()
        except sqlite3.DatabaseError as exc:
            # a damaged file is evidence: never write over it; `flightsw journal` says what it still holds
            self._con.close()
            raise JournalError(f"{path}: damaged journal ({exc}); move it aside (`flightsw journal {path}` "
                               "lists what it still holds) and start again") from exc
        self._next_step = int(row[0]) + 1
        self.session = session or time.strftime("%Y%m%dT%H%M%S")
        self._pending: list[tuple[int, Step, str, bool, float]] = []
        self._lock = threading.RLock()
        self._writer: threading.Thread | None = None
        self._writer_stop = threading.Event()
        self.flush_errors = 0       # failed batch commits (the batch is kept and retried)
        self.dropped_steps = 0      # steps dropped because the disk refused them for too long
        self.last_error = ""

    # ---- steps (batched) -------------------------------------------------
    def record_step(self, step: Step, *, mode: str = "", executed: bool = False,
                    wall_s: float | None = None) -> int:
        """Buffer one pipeline step; returns its step id.  Committed by :meth:`flush`."""
        with self._lock:
            sid = self._next_step
            self._next_step += 1
            self._pending.append((sid, step, mode, executed, time.time() if wall_s is None else wall_s))
            return sid

    @property
    def pending(self) -> int:
        return len(self._pending)

    def flush(self) -> int:
        """Commit every buffered step in one transaction; returns how many.  On failure the
        batch stays buffered for the next flush (bounded by MAX_PENDING_STEPS) and the error is raised."""
        with self._lock:
            if not self._pending:
                return 0
            batch, self._pending = self._pending, []
            try:
                return self._commit(batch)
            except BaseException as exc:
                self.flush_errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                keep = batch + self._pending
                if len(keep) > MAX_PENDING_STEPS:
                    self.dropped_steps += len(keep) - MAX_PENDING_STEPS
                    keep = keep[-MAX_PENDING_STEPS:]
                self._pending = keep
                raise

    def start_writer(self, interval_s: float) -> None:
        """Flush buffered steps every ``interval_s`` on a writer thread (until :meth:`close`)."""
        if not (interval_s > 0 and math.isfinite(interval_s)):
            raise JournalError(f"journal flush interval: must be a positive number of seconds, not {interval_s!r}")
        if self._writer is not None:
            return
        self._writer_stop.clear()
        self._writer = threading.Thread(target=self._write_loop, args=(float(interval_s),),
                                        name="flightsw-journal", daemon=True)
        self._writer.start()

    def _write_loop(self, interval_s: float) -> None:
        while not self._writer_stop.wait(interval_s):
            try:
                self.flush()
            except Exception as exc:   # a full disk must not stop the flight software; retried next time
                log.error("journal flush failed (%d steps kept for retry): %s", self.pending, exc)

    def stop_writer(self) -> None:
        w, self._writer = self._writer, None
        if w is not None:
            self._writer_stop.set()
            w.join(timeout=30.0)

    def _commit(self, batch: list[tuple[int, Step, str, bool, float]]) -> int:
        s_rows, e_rows, m_rows, d_rows, n_rows = [], [], [], [], []
        for sid, st, mode, executed, wall in batch:
            s, e, m, d = st.sample, st.estimate, st.margin, st.decision
            s_rows.append((sid, s.t_s, wall, _num(s.battery_voltage_v), _num(s.battery_current_a),
                           _num(s.pv_current_a), _num(s.ground_speed_m_s), s.source, _dumps(s)))
            e_rows.append((sid, e.t_s, _num(e.ipv_a), _num(e.ipv_std_a), _num(e.pg_w), _num(e.pc_w),
                           _num(e.pnon), _num(e.pnon_std), int(bool(e.degraded)), _dumps(e)))
            m_rows.append((sid, m.t_s, _num(m.upper_bound), _num(m.lower_bound), _num(m.epsilon),
                           _num(m.pnon_sup), int(bool(m.ok)), _num(m.certified_speed_m_s), _dumps(m)))
            d_rows.append((sid, d.t_s, getattr(d.action, "value", str(d.action)), d.reason, mode,
                           int(executed), _dumps(d)))
            n_rows.append((sid, s.t_s, _num(st.excess_time_s), _num(st.charge_margin_s),
                           _num(st.night_certificate_u)))
        con = self._con
        try:
            con.execute("BEGIN")
            con.executemany("INSERT INTO samples VALUES (?,?,?,?,?,?,?,?,?)", s_rows)
            con.executemany("INSERT INTO estimates VALUES (?,?,?,?,?,?,?,?,?,?)", e_rows)
            con.executemany("INSERT INTO margins VALUES (?,?,?,?,?,?,?,?,?)", m_rows)
            con.executemany("INSERT INTO decisions VALUES (?,?,?,?,?,?,?)", d_rows)
            con.executemany("INSERT INTO endurance VALUES (?,?,?,?,?)", n_rows)
            con.execute("COMMIT")
        except BaseException:
            if con.in_transaction:
                con.execute("ROLLBACK")
            raise
        return len(batch)

    # ---- safety records (committed at once) --------------------------------
    @_locked
    def record_param_write(self, name: str, *, before: float | None, requested: float | None,
                           after: float | None, ok: bool, result: str, txn_id: str = "",
                           kind: str = "write", t_s: float | None = None) -> None:
        """One parameter write (kind: write | rollback | restore)."""
        self._con.execute(
            "INSERT INTO param_writes(txn_id, t_s, wall_s, name, before, requested, after, ok, result, kind)"
            " VALUES (?,?,?,?,?,?,?,?,?,?)",
            (txn_id, t_s, time.time(), name, _num(before), _num(requested), _num(after), int(ok), result, kind))

    @_locked
    def save_originals(self, values: Mapping[str, float]) -> dict[str, float]:
        """Save originals not already held (first save wins); returns what is stored now."""
        con = self._con
        con.execute("BEGIN")
        try:
            # A value restored earlier is a finished episode: a new save replaces it.
            for name, value in values.items():
                con.execute("DELETE FROM originals WHERE name=? AND restored_wall_s IS NOT NULL", (name,))
                con.execute("INSERT OR IGNORE INTO originals(name, value, saved_wall_s, session) VALUES (?,?,?,?)",
                            (name, float(value), time.time(), self.session))
            con.execute("COMMIT")
        except BaseException:
            if con.in_transaction:
                con.execute("ROLLBACK")
            raise
        return self.originals()

    @_locked
    def originals(self) -> dict[str, float]:
        """Saved originals that have not been restored yet."""
        return dict(self._con.execute(
            "SELECT name, value FROM originals WHERE restored_wall_s IS NULL ORDER BY name").fetchall())

    @_locked
    def speed_commanded(self) -> bool:
        """A live speed (MAV_CMD_DO_CHANGE_SPEED, event ``speed_command``) was accepted since the
        unrestored originals were saved: restoring the parameters alone would leave it in force."""
        row = self._con.execute("SELECT MIN(saved_wall_s) FROM originals WHERE restored_wall_s IS NULL").fetchone()
        if row is None or row[0] is None:
            return False
        return self._con.execute("SELECT 1 FROM events WHERE kind = 'speed_command' AND wall_s >= ? LIMIT 1",
                                 (row[0],)).fetchone() is not None

    @_locked
    def mark_restored(self, names: Iterable[str]) -> None:
        now = time.time()
        self._con.execute("BEGIN")
        self._con.executemany("UPDATE originals SET restored_wall_s=? WHERE name=? AND restored_wall_s IS NULL",
                              [(now, n) for n in names])
        self._con.execute("COMMIT")

    @_locked
    def set_meta(self, key: str, value: str) -> None:
        """A run-level fact (e.g. the recorded .tlog and its time origin, for the audit replay)."""
        self._con.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, str(value)))

    @_locked
    def event(self, kind: str, text: str = "", *, t_s: float | None = None) -> None:
        self._con.execute("INSERT INTO events(t_s, wall_s, kind, text) VALUES (?,?,?,?)",
                          (t_s, time.time(), kind, text))

    def close(self) -> None:
        self.stop_writer()
        with self._lock:
            try:
                self.flush()
            finally:
                self._con.close()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _expected_columns() -> dict[str, list[str]]:
    """Column names of every table of the schema (from an in-memory copy of it)."""
    con = sqlite3.connect(":memory:")
    try:
        con.executescript(_SCHEMA)
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
                  if not r[0].startswith("sqlite_")]
        return {t: [r[1] for r in con.execute(f"PRAGMA table_info({t})")] for t in tables}
    finally:
        con.close()


def _ok_row(row: Any, json_col: bool) -> None:
    """Raise ValueError when a fetched row's JSON record does not parse."""
    if json_col and row is not None:
        json.loads(row["json"] if isinstance(row, sqlite3.Row) else row[-1])


class JournalReader:
    """Read-only view of a journal file (safe while a writer is running)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise JournalError(f"{self.path}: no such journal file")
        if not self.path.is_file():  # a directory, FIFO or device: SQLite would fail obscurely or block
            raise JournalError(f"{self.path}: not a journal file (a directory or special file)")
        try:
            self._con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=5.0)
            self._con.row_factory = sqlite3.Row
            tables = {r[0] for r in self._con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except sqlite3.DatabaseError as exc:
            raise JournalError(f"{self.path}: not a SQLite journal: {exc}") from exc
        missing = {"samples", "param_writes", "originals", "events"} - tables
        if missing:
            raise JournalError(f"{self.path}: not a flightsw journal (missing tables {sorted(missing)})")
        self._has_endurance = "endurance" in tables

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` ("ok" when consistent)."""
        return str(self._con.execute("PRAGMA integrity_check").fetchone()[0])

    def counts(self) -> dict[str, int]:
        out = {}
        for t in (*_STEP_TABLES, "param_writes", "originals", "events"):
            out[t] = int(self._con.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0])
        return out

    def steps(self, tail: int | None = None) -> list[dict[str, Any]]:
        """Joined step rows, oldest first (the last ``tail`` when given)."""
        q = ("SELECT s.step_id, s.t_s, s.wall_s, s.battery_voltage_v, s.battery_current_a, s.pv_current_a,"
             " s.ground_speed_m_s, e.ipv_a, e.ipv_std_a, e.pg_w, e.pc_w, e.pnon, e.pnon_std, e.degraded,"
             " m.upper_bound, m.lower_bound, m.epsilon, m.pnon_sup, m.ok, m.certified_speed_m_s,"
             " d.action, d.reason, d.mode, d.executed, d.json AS decision_json,"
             + (" n.excess_time_s, n.charge_margin_s, n.night_certificate_u" if self._has_endurance else
                " NULL AS excess_time_s, NULL AS charge_margin_s, NULL AS night_certificate_u")
             + " FROM samples s JOIN estimates e USING(step_id) JOIN margins m USING(step_id)"
             " JOIN decisions d USING(step_id)"
             + (" LEFT JOIN endurance n USING(step_id)" if self._has_endurance else ""))
        if tail is not None:
            q = f"SELECT * FROM ({q} ORDER BY s.step_id DESC LIMIT {int(tail)}) ORDER BY step_id"
        else:
            q += " ORDER BY s.step_id"
        rows = []
        for r in self._con.execute(q):
            d = dict(r)
            d["writes"] = json.loads(d.pop("decision_json")).get("writes", [])
            rows.append(d)
        return rows

    def step_json(self, step_id: int) -> dict[str, Any]:
        out = {}
        for t in _STEP_TABLES:
            r = self._con.execute(f"SELECT json FROM {t} WHERE step_id=?", (step_id,)).fetchone()
            out[t[:-1]] = json.loads(r[0]) if r else None
        return out

    def param_writes(self) -> list[dict[str, Any]]:
        return [dict(r) for r in self._con.execute("SELECT * FROM param_writes ORDER BY id")]

    def originals(self, *, include_restored: bool = False) -> dict[str, float]:
        q = "SELECT name, value FROM originals"
        if not include_restored:
            q += " WHERE restored_wall_s IS NULL"
        return {r[0]: r[1] for r in self._con.execute(q + " ORDER BY name")}

    def meta(self) -> dict[str, str]:
        return {r[0]: r[1] for r in self._con.execute("SELECT key, value FROM meta")}

    def events(self) -> list[dict[str, Any]]:
        return [dict(r) for r in self._con.execute("SELECT * FROM events ORDER BY id")]

    def salvage(self) -> dict[str, dict[str, Any]]:
        """What a damaged journal still holds, per table, never raising (for ``journal`` and ``restore``).

        Each table maps to ``{"rows": readable rows, "bad_rows": rows that cannot be read (text
        that is not UTF-8, JSON that does not parse), "missing_columns": [...], "error": None or
        why the table cannot be read at all}``.  Rows are read one by one only when the whole
        table cannot be read in one go.
        """
        expected = _expected_columns()
        out: dict[str, dict[str, Any]] = {}
        for table, cols in expected.items():
            info: dict[str, Any] = {"rows": 0, "bad_rows": 0, "missing_columns": [], "error": None}
            out[table] = info
            try:
                have = {r[1] for r in self._con.execute(f"PRAGMA table_info({table})")}
                if not have:
                    info["error"] = "table missing"
                    continue
                info["missing_columns"] = [c for c in cols if c not in have]
                json_col = "json" in have
                try:
                    rows = self._con.execute(f"SELECT * FROM {table}").fetchall()
                    for r in rows:
                        _ok_row(r, json_col)
                    info["rows"] = len(rows)
                    continue
                except (sqlite3.DatabaseError, ValueError):
                    pass
                for (rowid,) in self._con.execute(f"SELECT rowid FROM {table}").fetchall():
                    try:
                        _ok_row(self._con.execute(f"SELECT * FROM {table} WHERE rowid=?", (rowid,)).fetchone(),
                                json_col)
                        info["rows"] += 1
                    except (sqlite3.DatabaseError, ValueError):
                        info["bad_rows"] += 1
            except sqlite3.DatabaseError as exc:
                info["error"] = str(exc)
        return out

    def close(self) -> None:
        self._con.close()

    def __enter__(self) -> "JournalReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
