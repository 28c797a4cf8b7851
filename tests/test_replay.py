"""Replay: the live Pipeline over logs; outputs, missing fields, bad logs, fleet in a process pool and on Dask."""
from __future__ import annotations

import json
import math
import random
import shutil
from pathlib import Path

import pytest

from flightsw.adapters.config import load_settings
from flightsw.adapters.logs import open_log
from flightsw.cli import main as cli_main
from flightsw.pipeline_factory import pipeline_from_settings
from flightsw.replay import COLUMNS, ReplayOptions, replay_log, replay_many, write_outputs
from flightsw.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[1]
SHARED_BIN = REPO.parent / "shared" / "data" / "arducopter-3.1.3-2014-10-18.bin"
needs_bin = pytest.mark.skipif(not SHARED_BIN.exists(),
                               reason=f"public ArduPilot log not present at {SHARED_BIN} (../shared/data)")
PNGS = ("pc.png", "pg_ipv.png", "pnon_ouq.png", "battery.png", "decisions.png")
SUMMARY_KEYS = ("duration_s", "energy_consumed_wh", "energy_generated_wh", "time_pnon_above_1_s",
                "ouq_upper_bound", "decisions", "fields_missing", "could_not_estimate", "stop_reason", "complete")


@pytest.fixture(scope="module")
def sim_logs(tmp_path_factory):
    from replay_fixtures import sim_flight_logs

    return sim_flight_logs(tmp_path_factory.mktemp("sim"), duration_s=30.0)


def _integral(t, y):
    return sum(y[k] * (t[k + 1] - t[k]) for k in range(len(t) - 1) if math.isfinite(y[k]))


def test_replay_runs_the_live_pipeline_and_writes_every_output(sim_logs, tmp_path):
    tlog, _ = sim_logs
    res = replay_log(tlog, "section7-sphere")
    assert res.readable and res.step_errors == 0
    c = res.columns
    assert len(c["t_s"]) == res.report.samples > 100

    # the same Pipeline object the service uses, fed the same samples, gives the same timeline
    veh = load_vehicle("section7-sphere")
    pipe = pipeline_from_settings(load_settings(), veh, "px4", assume_writes_applied=True)
    direct = [pipe.step(s) for s in open_log(tlog, motor_count=veh.rotors.count).samples()]
    assert [st.estimate.pnon for st in direct] == pytest.approx(c["pnon"], nan_ok=True)
    assert [st.margin.upper_bound for st in direct] == pytest.approx(c["upper_bound"], nan_ok=True)
    assert [st.decision.action.value for st in direct] == c["action"]

    out = tmp_path / "out"
    files = write_outputs(res, out, png=True)
    try:
        import pyarrow.parquet as pq
    except ImportError:  # parquet is optional: the summary must say it was not written
        pq = None
        assert any("pyarrow is not installed" in n for n in res.summary["notes"])
    for name in ("timeline.csv", "summary.json", "summary.md", "report.html") + PNGS + (
            ("timeline.parquet",) if pq else ()):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        assert name in files
    for png in PNGS:
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f'src="{png}"' in (out / "report.html").read_text()

    s = json.loads((out / "summary.json").read_text())
    for k in SUMMARY_KEYS:
        assert k in s, k
    assert s["duration_s"] == pytest.approx(30.0, abs=0.5)
    # energies are the integrals of the timeline's estimates (rectangle rule, log time)
    assert s["energy_consumed_wh"] == pytest.approx(_integral(c["t_s"], c["pc_w"]) / 3600, rel=1e-9)
    assert s["energy_generated_wh"] == pytest.approx(_integral(c["t_s"], c["pg_w"]) / 3600, rel=1e-9)
    assert math.isfinite(s["energy_consumed_wh"]) and s["energy_generated_wh"] > 0
    pv_w = [v * i for v, i in zip(c["battery_voltage_v"], c["pv_current_a"])]
    assert s["measured_pv_energy_wh"] == pytest.approx(_integral(c["t_s"], pv_w) / 3600, rel=1e-9)
    assert s["measured_pv_energy_wh"] > 0  # the sim's MPPT channel is in the tlog
    above = sum(c["t_s"][k + 1] - c["t_s"][k] for k in range(len(c["t_s"]) - 1) if c["pnon"][k] > 1)
    assert s["time_pnon_above_1_s"] == pytest.approx(above)
    ub = s["ouq_upper_bound"]
    assert 0.0 <= ub["p5"] <= ub["p50"] <= ub["p95"] <= ub["max"] <= 1.0
    assert sum(s["decisions"]["counts"].values()) == len(c["t_s"])
    assert "pv_current_a" not in s["fields_missing"]
    md = (out / "summary.md").read_text()
    assert "P_non > 1" in md and "OUQ upper bound" in md

    if pq is not None:
        table = pq.read_table(out / "timeline.parquet")
        assert table.column_names == list(COLUMNS)
        assert table.num_rows == len(c["t_s"])
        assert table.column("t_s").to_pylist() == pytest.approx(c["t_s"])
    with open(out / "timeline.csv") as fh:
        assert sum(1 for _ in fh) == len(c["t_s"]) + 1


@needs_bin
def test_public_dataflash_replay_says_what_it_could_not_estimate(tmp_path):
    out = tmp_path / "bin"
    rc = cli_main(["replay", str(SHARED_BIN), "--vehicle", "brunel-quadrotor", "--out", str(out)])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["format"] == "dataflash" and s["autopilot"] == "ardupilot" and s["complete"]
    assert s["duration_s"] == pytest.approx(331.0, abs=1.0)
    assert s["steps"] == 332
    for f in ("pv_current_a", "motor_duty", "rotor_speed_rad_s"):
        assert f in s["fields_missing"]
    cne = " ".join(s["could_not_estimate"])
    assert "no PV channel" in cne and "no motor outputs" in cne
    assert s["energy_consumed_wh"] > 0
    # battery energy from CURR V x I agrees with the log's own charge counter (CurrTot, mAh) x mean voltage
    r = open_log(SHARED_BIN)
    samples = list(r.samples())
    used_ah = r.report.params["BATT_CAPACITY"] * (samples[0].battery_remaining_frac - samples[-1].battery_remaining_frac) / 1000
    mean_v = sum(x.battery_voltage_v for x in samples) / len(samples)
    assert s["battery_energy_out_wh"] == pytest.approx(used_ah * mean_v, rel=0.1)
    md = (out / "summary.md").read_text()
    assert "no PV channel" in md and "no motor outputs" in md
    assert (out / "report.html").is_file()
    # writes are fed back as confirmed values (active mode): each write starts where the last one left off
    last: dict[str, float] = {}
    writes = [w for d in s["decisions"]["list"] for w in d["writes"]]
    for w in writes:
        if w["name"] in last:
            assert w["previous"] == pytest.approx(last[w["name"]])
        else:
            assert w["previous"] == pytest.approx(r.report.params[w["name"]])  # the log's own value
        last[w["name"]] = w["value"]


def test_truncated_log_replays_what_is_readable_and_garbage_exits_nonzero(sim_logs, tmp_path):
    tlog, _ = sim_logs
    data = tlog.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 3 + 5])
    out = tmp_path / "cut"
    assert cli_main(["replay", str(cut), "--vehicle", "brunel-quadrotor", "--out", str(out), "--no-plots"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert not s["complete"] and "truncated" in s["stop_reason"]
    assert 5.0 < s["duration_s"] < 15.0
    assert "INCOMPLETE" in (out / "summary.md").read_text()

    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(random.Random(2).getrandbits(8) for _ in range(5000)))
    out2 = tmp_path / "junk"
    assert cli_main(["replay", str(junk), "--vehicle", "brunel-quadrotor", "--out", str(out2)]) == 1
    s2 = json.loads((out2 / "summary.json").read_text())
    assert not s2["readable"] and s2["steps"] == 0 and s2["stop_reason"]


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    log = tmp_path / "x.csv"
    log.write_text("t_s,battery_voltage_v\n0,15\n")
    assert cli_main(["replay", str(log), "--vehicle", "no-such-vehicle", "--out", str(tmp_path / "o")]) == 2
    assert "no-such-vehicle" in capsys.readouterr().err
    assert cli_main(["replay", str(tmp_path / "missing.tlog"), "--vehicle", "brunel-quadrotor"]) == 2
    assert "missing.tlog" in capsys.readouterr().err


def _fleet_dir(sim_logs, tmp_path) -> Path:
    tlog, truth = sim_logs
    d = tmp_path / "logs"
    d.mkdir()
    shutil.copy(tlog, d / "a.tlog")
    (d / "b.tlog").write_bytes(tlog.read_bytes()[: tlog.stat().st_size // 2])
    shutil.copy(truth, d / "c-truth.csv")
    (d / "d.bin").write_bytes(bytes(random.Random(4).getrandbits(8) for _ in range(3000)))
    return d


def _per_log(fleet):
    return {Path(r["log"]).name: r for r in fleet["per_log"]}


@pytest.fixture(scope="module")
def fleet_serial(sim_logs, tmp_path_factory):
    """(log folder, the serial in-process fleet replay of it) shared by the parallel tests."""
    tmp = tmp_path_factory.mktemp("fleet")
    d = _fleet_dir(sim_logs, tmp)
    serial = replay_many(sorted(d.iterdir()), "brunel-quadrotor", tmp / "serial", jobs=1,
                         options=ReplayOptions(plots=False), progress=False)
    return d, serial


def test_fleet_replay_in_a_process_pool_matches_serial(fleet_serial, tmp_path, capfd):
    d, serial = fleet_serial
    rc = cli_main(["replay", str(d), "--vehicle", "brunel-quadrotor", "--out", str(tmp_path / "par"),
                   "--jobs", "2", "--no-plots"])
    assert rc == 0
    err = capfd.readouterr().err
    assert "replay [" in err and "4/4" in err  # the progress bar
    fleet = json.loads((tmp_path / "par" / "fleet_summary.json").read_text())
    assert fleet["logs"] == 4 and fleet["readable_logs"] == 3 and fleet["jobs"] == 2
    assert [Path(p).name for p in fleet["unreadable_logs"]] == ["d.bin"]
    assert [Path(p).name for p in fleet["incomplete_logs"]] == ["b.tlog"]
    par, ser = _per_log(fleet), _per_log(serial)
    for name in ("a.tlog", "b.tlog", "c-truth.csv"):
        assert par[name]["estimated_energy_consumed_wh"] == pytest.approx(ser[name]["estimated_energy_consumed_wh"], rel=1e-12)
        assert (Path(par[name]["out_dir"]) / "summary.json").is_file()
    assert fleet["energy_consumed_wh"] == pytest.approx(sum(r["estimated_energy_consumed_wh"] for r in ser.values()
                                                            if r["estimated_energy_consumed_wh"] is not None))
    assert (tmp_path / "par" / "fleet_summary.md").is_file() and (tmp_path / "par" / "fleet.csv").is_file()


def test_fleet_replay_on_a_local_dask_cluster(fleet_serial, tmp_path):
    distributed = pytest.importorskip("dask.distributed", reason="dask[distributed] not installed")
    d, serial = fleet_serial
    logs = sorted(d.iterdir())
    opts = ReplayOptions(plots=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        fleet = replay_many(logs, "brunel-quadrotor", tmp_path / "dask", scheduler=addr, options=opts,
                            progress=False)
    assert fleet["scheduler"] == addr and fleet["readable_logs"] == 3
    par, ser = _per_log(fleet), _per_log(serial)
    for name in ("a.tlog", "b.tlog", "c-truth.csv"):
        assert par[name]["estimated_energy_consumed_wh"] == pytest.approx(ser[name]["estimated_energy_consumed_wh"], rel=1e-12)
        assert par[name]["estimated_time_pnon_above_1_s"] == pytest.approx(ser[name]["estimated_time_pnon_above_1_s"])
