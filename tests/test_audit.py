"""Audit a flight (issue 13): the live service records what it received; the replay of that
recording through the same objects reproduces its journal step by step.

The live run is the real thing: sim_hil's MAVLink vehicle over UDP, MAVSDK, the service in active
mode through a cloud that makes it write parameters.  The audit then replays the recorded .tlog
(`flightsw replay TLOG --config C --against JOURNAL`) and must find every step identical: same
samples, estimates, margins (to 1e-9) and decisions, the writes included.
"""
from __future__ import annotations

import asyncio
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim_fixtures import cloud_scenario, free_udp_port

from flightsw.adapters.config import load_settings
from flightsw.adapters.journal import JournalReader
from flightsw.replay.audit import audit_flight

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[1]
UNTIL_S = 110.0
# sim time per wall second: at 10x the 20-sample live queue held 0.2 s of wall time, and a fresh clone's
# first steps (the endurance stage's first sky, cold caches) overran it now and then (41 samples dropped
# at t = 3.5 s, so the steps could not all match); at 4x it holds 0.5 s (on the vehicle, at 1x, 2 s)
SPEED = 4.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A recorded live run through clouds: (settings, config path, journal, tlog, vehicle, summary)."""
    from sim_hil.can_feed import CanFeed
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation
    from flightsw.service import Service

    tmp = tmp_path_factory.mktemp("audit")
    sim = Simulation(None, cloud_scenario(tmp))
    port = free_udp_port()
    chan = f"virtual:audit-{port}"
    feed = CanFeed(chan, rate_hz=5.0)   # the PV/MPPT on CAN too, as on the vehicle: its frames are recorded
    over = dict(connection={"url": f"udpin://127.0.0.1:{port}", "system_wait_s": 15.0, "pv_battery_id": 1,
                            "pv_current_sign": -1.0},
                can={"channel": chan},
                service={"mode": "active", "restore_on_exit": False, "min_write_interval_s": 0.3,
                         "status_line": False},
                journal={"path": str(tmp / "svc.sqlite"), "synchronous": "NORMAL", "flush_interval_s": 0.5})
    settings = load_settings().with_overrides(**over)
    cfg = tmp / "flight.toml"
    cfg.write_text("\n".join(f"[{t}]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in kv.items())
                             for t, kv in over.items()) + "\n")
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=SPEED, can_feed=feed)
    mv.start()
    try:
        svc = Service(settings, sim.vehicle, out=io.StringIO(), install_signal_handlers=False,
                      record_dir=str(tmp / "rec"))
        summary = asyncio.run(asyncio.wait_for(svc.run(duration_s=UNTIL_S / SPEED * 2 + 20, until_t_s=UNTIL_S), 150))
    finally:
        mv.close()
        feed.close()
    tlogs = sorted((tmp / "rec").glob("*.tlog"))
    assert len(tlogs) == 1 and summary.steps > 100, (tlogs, summary.error)
    return settings, cfg, tmp / "svc.sqlite", tlogs[0], sim.vehicle, summary


def test_replay_of_the_recording_reproduces_the_journal_exactly(flight):
    settings, _cfg, journal, tlog, vehicle, summary = flight
    rep = audit_flight(tlog, journal, settings, vehicle)
    assert rep.first_difference is None, (str(rep.first_difference), rep.notes)
    assert rep.ok and rep.steps_compared == rep.steps_live == summary.steps
    # the run acted: the audit compared decisions that wrote parameters, and the inputs fed back
    r = JournalReader(journal)
    acting = [s for s in r.steps() if s["writes"]]
    assert acting and rep.inputs_applied >= 2
    # the PV current came from the CAN MPPT (replayed from the recording's CAN_FRAME records)
    assert any("CAN" in n for n in rep.notes), rep.notes


def test_audit_finds_a_changed_config(flight):
    """The same recording against another config: the first difference is found and named."""
    settings, _cfg, journal, tlog, vehicle, _ = flight
    other = settings.with_overrides(service={"margin_period_s": settings.service.margin_period_s + 1.0})
    rep = audit_flight(tlog, journal, other, vehicle)
    assert not rep.ok and rep.first_difference is not None
    assert rep.first_difference.record in ("margin", "decision", "estimate"), str(rep.first_difference)


def test_cli_replay_against_journal(flight):
    _settings, cfg, journal, tlog, vehicle, _ = flight
    run = subprocess.run([sys.executable, "-m", "flightsw", "replay", str(tlog), "--config", str(cfg),
                          "--vehicle", vehicle.name, "--against", str(journal)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "identical" in run.stdout
    # a journal of another flight: exit non-zero with the first difference printed
    bad = subprocess.run([sys.executable, "-m", "flightsw", "replay", str(tlog), "--config", str(cfg),
                          "--vehicle", vehicle.name, "--against", str(journal), "--audit-tolerance", "-1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "tolerance" in bad.stderr


# --- the endurance fields and the place/date Sample fields (issue 17) ------------------------------

def _journal_copy(journal, dst):
    """A copy of the journal (SQLite's backup: the WAL included) to edit."""
    import sqlite3
    src, out = sqlite3.connect(str(journal)), sqlite3.connect(str(dst))
    src.backup(out)
    src.close()
    return out


def test_audit_compares_the_endurance_fields_and_the_place_date_fields(flight, tmp_path):
    settings, _cfg, journal, tlog, vehicle, _ = flight
    rows = JournalReader(journal).steps()
    first = int(JournalReader(journal).meta().get("record_first_step", "1"))
    # the recorded flight journaled the sim vehicle's GPS fix (GLOBAL_POSITION_INT) in its samples
    sid = next(r["step_id"] for r in rows if r["step_id"] >= first + 5 and r["excess_time_s"] is not None
               and r["night_certificate_u"] is not None)
    assert any(r["excess_time_s"] is None for r in rows if r["step_id"] >= first), "NaN == NaN compared too"
    sample = JournalReader(journal).step_json(sid)["sample"]
    assert isinstance(sample["lat_deg"], float) and isinstance(sample["lon_deg"], float), sample
    # a changed endurance number is found, as the record "endurance"
    for field, value in (("night_certificate_u", 0.123), ("excess_time_s", None)):
        con = _journal_copy(journal, tmp_path / f"{field}.sqlite")
        assert con.execute(f"SELECT {field} FROM endurance WHERE step_id=?", (sid,)).fetchone()[0] is not None
        con.execute(f"UPDATE endurance SET {field}=? WHERE step_id=?", (value, sid))
        con.commit()
        con.close()
        rep = audit_flight(tlog, tmp_path / f"{field}.sqlite", settings, vehicle)
        d = rep.first_difference
        assert d is not None and (d.step_id, d.record, d.path) == (sid, "endurance", field), str(d)
    # and a changed latitude, as the sample's
    con = _journal_copy(journal, tmp_path / "lat.sqlite")
    s2 = dict(sample, lat_deg=sample["lat_deg"] + 0.01)
    con.execute("UPDATE samples SET json=? WHERE step_id=?", (json.dumps(s2), sid))
    con.commit()
    con.close()
    d = audit_flight(tlog, tmp_path / "lat.sqlite", settings, vehicle).first_difference
    assert d is not None and (d.step_id, d.record, d.path) == (sid, "sample", "lat_deg"), str(d)


def test_a_journal_from_before_the_endurance_fields_is_still_comparable(flight, tmp_path):
    """No endurance table and samples without lat/lon/UTC keys (journaled before they existed): the
    audit compares what that journal holds and says what it did not compare; the recording here does
    hold the GPS fix, so a replayed value the old sample lacks is still a difference."""
    settings, _cfg, journal, tlog, vehicle, _ = flight
    con = _journal_copy(journal, tmp_path / "old.sqlite")
    con.execute("DROP TABLE endurance")
    for sid, text in con.execute("SELECT step_id, json FROM samples").fetchall():
        s = json.loads(text)
        for k in ("time_utc_s",):
            s.pop(k, None)
        con.execute("UPDATE samples SET json=? WHERE step_id=?", (json.dumps(s), sid))
    con.commit()
    con.close()
    rep = audit_flight(tlog, tmp_path / "old.sqlite", settings, vehicle)
    assert rep.ok, (str(rep.first_difference), rep.notes)
    assert any("no endurance table" in n for n in rep.notes), rep.notes
    # lat_deg is in the replay (the recording has GLOBAL_POSITION_INT) but not in the old sample
    con = _journal_copy(tmp_path / "old.sqlite", tmp_path / "old2.sqlite")
    for sid, text in con.execute("SELECT step_id, json FROM samples").fetchall():
        s = json.loads(text)
        s.pop("lat_deg", None)
        con.execute("UPDATE samples SET json=? WHERE step_id=?", (json.dumps(s), sid))
    con.commit()
    con.close()
    d = audit_flight(tlog, tmp_path / "old2.sqlite", settings, vehicle).first_difference
    assert d is not None and d.record == "sample" and d.path == "lat_deg" and d.live == "<absent>", str(d)
