"""Journal: real SQLite files, a writer killed with SIGKILL mid-write."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from flightsw.adapters.journal import Journal, JournalError, JournalReader
from flightsw.records import Action, Decision, Estimate, Margin, ParamWrite, Sample, Step

ROOT = Path(__file__).resolve().parents[1]


def make_step(t: float, *, act: bool = False) -> Step:
    s = Sample(t_s=t, battery_voltage_v=22.0 + 0.01 * t, battery_current_a=4.0, pv_current_a=3.0,
               velocity_ned_m_s=(3.0, 4.0, 0.0), source="test")
    e = Estimate(t_s=t, ipv_a=3.0, ipv_std_a=0.1, pg_w=66.0, pg_std_w=2.0, pc_w=88.0, pc_std_w=3.0,
                 pnon=88.0 / 66.0, pnon_std=0.05, bus_voltage_v=22.0, ipv_bounds_a=(2.7, 3.3),
                 pg_bounds_w=(60.0, 72.0), pc_bounds_w=(80.0, 96.0), degraded=t > 5, degraded_reason="x")
    m = Margin(t_s=t, upper_bound=0.2, lower_bound=0.01, epsilon=0.05, pnon_sup=float("inf"), ok=False)
    w = (ParamWrite("MPC_XY_VEL_MAX", 8.0, previous=12.0, unit="m/s"),) if act else ()
    d = Decision(t_s=t, action=Action.LIMIT_SPEED if act else Action.NONE, reason="r", writes=w,
                 numbers={"u": 0.2})
    return Step(s, e, m, d)


def test_roundtrip_and_reader(tmp_path):
    p = tmp_path / "j.sqlite"
    with Journal(p) as j:
        for i in range(10):
            j.record_step(make_step(float(i), act=(i == 7)), mode="active", executed=(i == 7))
        assert j.pending == 10
        assert j.flush() == 10
        j.save_originals({"MPC_XY_VEL_MAX": 12.0, "MPC_XY_P": 0.95})
        j.save_originals({"MPC_XY_VEL_MAX": 8.0})  # first save wins
        j.record_param_write("MPC_XY_VEL_MAX", before=12.0, requested=8.0, after=8.0, ok=True,
                             result="verified", txn_id="t1")
        j.event("start", "hello")
    r = JournalReader(p)
    assert r.integrity_check() == "ok"
    steps = r.steps()
    assert [s["step_id"] for s in steps] == list(range(1, 11))
    assert steps[7]["action"] == "LIMIT_SPEED" and steps[7]["executed"] == 1
    assert steps[7]["writes"][0]["name"] == "MPC_XY_VEL_MAX"
    assert steps[3]["ground_speed_m_s"] == pytest.approx(5.0)
    assert [s["step_id"] for s in r.steps(tail=3)] == [8, 9, 10]
    full = r.step_json(2)
    assert full["margin"]["pnon_sup"] == "inf"
    assert full["estimate"]["ipv_bounds_a"] == [2.7, 3.3]
    assert r.originals() == {"MPC_XY_P": 0.95, "MPC_XY_VEL_MAX": 12.0}
    pw = r.param_writes()
    assert pw[0]["before"] == 12.0 and pw[0]["after"] == 8.0 and pw[0]["ok"] == 1
    assert r.events()[0]["kind"] == "start"


def test_restore_marks_and_new_episode(tmp_path):
    p = tmp_path / "j.sqlite"
    j = Journal(p)
    j.save_originals({"A": 1.0})
    j.mark_restored(["A"])
    assert j.originals() == {}
    j.save_originals({"A": 2.0})  # a new episode after a restore saves afresh
    assert j.originals() == {"A": 2.0}
    j.close()
    # the step id continues after reopening
    j2 = Journal(p)
    assert j2.record_step(make_step(0.0)) == 1
    j2.flush()
    assert j2.record_step(make_step(1.0)) == 2
    j2.close()


def test_reader_refuses_bad_files(tmp_path):
    with pytest.raises(JournalError, match="no such journal"):
        JournalReader(tmp_path / "missing.sqlite")
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"not a database at all" * 100)
    with pytest.raises(JournalError, match="not a"):
        JournalReader(bad)
    with pytest.raises(JournalError, match="synchronous"):
        Journal(tmp_path / "x.sqlite", synchronous="OFF")


WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from tests.test_journal import make_step
    from flightsw.adapters.journal import Journal
    j = Journal(sys.argv[1], synchronous=sys.argv[2])
    j.save_originals({{"MPC_XY_VEL_MAX": 12.0}})
    i = 0
    while True:
        for _ in range(25):
            j.record_step(make_step(float(i), act=(i % 10 == 0)))
            i += 1
        j.flush()
        j.record_param_write("MPC_XY_VEL_MAX", before=12.0, requested=8.0, after=8.0, ok=True,
                             result="verified", txn_id=str(i))
        if i == 250:
            print("ready", flush=True)
""")


@pytest.mark.parametrize("sync", ["NORMAL", "FULL"])
def test_consistent_after_sigkill(tmp_path, sync):
    p = tmp_path / "k.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=str(ROOT)), str(p), sync],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "ready", proc.stderr.read()
        time.sleep(0.15)  # let it be in the middle of further batches
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # The next start: a writer opens it (recovering the WAL), then a reader checks.
    Journal(p).close()
    r = JournalReader(p)
    assert r.integrity_check() == "ok"
    c = r.counts()
    # Whole batches only: every committed step has all four records, batches of 25.
    assert c["samples"] == c["estimates"] == c["margins"] == c["decisions"]
    assert c["samples"] >= 250 and c["samples"] % 25 == 0
    assert len(r.steps()) == c["samples"]
    assert r.originals() == {"MPC_XY_VEL_MAX": 12.0}
    # one param write per committed batch, give or take the one in flight at the kill
    assert c["samples"] // 25 - 1 <= c["param_writes"] <= c["samples"] // 25
    last = r.steps(tail=1)[0]
    assert json.loads(json.dumps(last))["step_id"] == c["samples"]


def test_writer_refuses_a_damaged_journal_instead_of_writing_over_it(tmp_path):
    from flightsw.adapters.journal import Journal, JournalError
    p = tmp_path / "j.sqlite"
    with Journal(p, synchronous="NORMAL") as j:
        j.event("start")
    raw = bytearray(p.read_bytes())
    raw[100:4096] = b"\xff" * (4096 - 100)          # the schema page destroyed, header kept
    p.write_bytes(bytes(raw))
    before = p.read_bytes()
    with pytest.raises(JournalError, match="journal"):
        Journal(p, synchronous="NORMAL")
    assert p.read_bytes() == before


def test_writer_thread_commits_steps_while_safety_records_commit_at_once(tmp_path):
    """Steps flushed by the journal's own thread; a safety record is on disk when its call
    returns (a second connection sees it at once), and nothing is lost or interleaved."""
    import threading

    j = Journal(tmp_path / "j.sqlite", synchronous="NORMAL")
    j.start_writer(0.01)
    stop = threading.Event()

    def produce():
        t = 0.0
        while not stop.is_set():
            j.record_step(make_step(t))
            t += 0.1

    th = threading.Thread(target=produce)
    th.start()
    try:
        for k in range(50):
            j.record_param_write("MPC_XY_VEL_MAX", before=12.0, requested=8.0, after=8.0, ok=True,
                                 result="verified", txn_id=f"t{k}")
            with JournalReader(tmp_path / "j.sqlite") as r:     # acknowledged: visible to another reader now
                assert r.counts()["param_writes"] == k + 1
    finally:
        stop.set()
        th.join()
    deadline = time.monotonic() + 5.0
    while j.pending and time.monotonic() < deadline:         # the writer thread drains the batch by itself
        time.sleep(0.01)
    assert j.pending == 0
    recorded = j._next_step - 1
    j.close()
    with JournalReader(tmp_path / "j.sqlite") as r:
        c = r.counts()
        assert r.integrity_check() == "ok"
    assert c["samples"] == c["decisions"] == recorded > 0 and c["param_writes"] == 50


def test_a_failed_flush_keeps_the_batch_for_the_next(tmp_path):
    j = Journal(tmp_path / "j.sqlite")
    for t in range(5):
        j.record_step(make_step(float(t)))
    j._con.execute("PRAGMA query_only = ON")                 # the disk refuses writes for a while
    with pytest.raises(Exception):
        j.flush()
    assert j.pending == 5 and j.flush_errors == 1 and "readonly" in j.last_error.lower()
    j._con.execute("PRAGMA query_only = OFF")
    assert j.flush() == 5
    j.close()
    with JournalReader(tmp_path / "j.sqlite") as r:
        assert [round(s["t_s"]) for s in r.steps()] == [0, 1, 2, 3, 4]
