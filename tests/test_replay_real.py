"""Replay on the real logs in ../shared/data (issue 18): measured energy against an integration written here,
the generic vehicle built from the log, measured-first headline, a folder replay that lists what it skipped."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flightsw.cli import main as cli_main
from flightsw.replay import replay_log
from flightsw.replay.analysis import headline

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real logs folder {DATA} is missing")


def _trapz_wh(t, v, i):
    """This test's own integral of V I dt [Wh] (numpy's trapezoid over every interval)."""
    t, p = np.asarray(t, float), np.asarray(v, float) * np.asarray(i, float)
    ok = np.isfinite(p[:-1]) & np.isfinite(p[1:])
    return float(np.sum((0.5 * (p[:-1] + p[1:]) * np.diff(t))[ok])) / 3600.0


def _raw_ulog(path):
    from pyulog import ULog

    u = ULog(str(path), message_name_filter_list=["battery_status"])
    out = {}
    for d in u.data_list:
        i = np.asarray(d.data["current_a"], float)
        out[d.multi_id] = _trapz_wh(d.data["timestamp"] * 1e-6, d.data["voltage_v"], np.where(i == -1, np.nan, i))
    return out


def _raw_bin(path):
    from pymavlink import DFReader

    df = DFReader.DFReader_binary(str(path), zero_time_base=False)
    t, v, i = [], [], []
    while (m := df.recv_match(type="CURR")) is not None:
        t.append(m.TimeMS * 1e-3)
        v.append(m.Volt * 0.01)  # ArduCopter 3.1 CURR: centi-volts, centi-amps
        i.append(m.Curr * 0.01)
    return {0: _trapz_wh(t, v, i)}


def _raw_text(path):
    """Text log: CURR rows timed by linear interpolation between the GPS rows' GPS time around them."""
    rows = [ln.split(",") for ln in Path(path).read_text(errors="replace").splitlines()]
    data = [r for r in rows if r[0] in ("CURR", "GPS", "ATT", "CTUN", "NTUN", "IMU", "MODE", "EV", "ERR", "CMD",
                                         "PM", "DU32", "D32")]
    pos = np.arange(len(data), dtype=float)
    gps = [(k, float(r[2]) * 1e-3) for k, r in enumerate(data) if r[0] == "GPS"]
    gk, gt = np.array([g[0] for g in gps], float), np.array([g[1] for g in gps])
    rate = np.median(np.diff(gt[:51]) / np.diff(gk[:51]))
    t_all = np.interp(pos, gk, gt)
    t_all[pos < gk[0]] = gt[0] - (gk[0] - pos[pos < gk[0]]) * rate
    t_all[pos > gk[-1]] = gt[-1] + (pos[pos > gk[-1]] - gk[-1]) * np.median(np.diff(gt[-51:]) / np.diff(gk[-51:]))
    cur = [(t_all[k], float(r[3]) * 0.01, float(r[4]) * 0.01) for k, r in enumerate(data) if r[0] == "CURR"]
    t, v, i = zip(*cur)
    return {0: _trapz_wh(t, v, i)}


REAL = [("px4-quadrotor-fmuv6c-8s-lowbatt.ulg", _raw_ulog), ("px4-cubeorange-two-batteries.ulg", _raw_ulog),
        ("arducopter-3.1.3-2014-10-18.bin", _raw_bin), ("arducopter-3.0.1-octo-text.log", _raw_text)]


@pytest.fixture(scope="module")
def replays():
    if not DATA.is_dir():
        pytest.skip(f"real logs folder {DATA} is missing")
    return {name: replay_log(DATA / name, None) for name, _ in REAL}


@needs_data
@pytest.mark.parametrize("name,raw", REAL, ids=[n for n, _ in REAL])
def test_measured_energy_per_battery_matches_an_independent_integration(replays, name, raw):
    s = replays[name].summary
    want = raw(DATA / name)
    got = {b["instance"]: b["energy_wh"] for b in s["measured"]["batteries"]}
    assert sorted(got) == sorted(want)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=5e-4), (name, k)
    assert s["measured"]["energy_wh"] == pytest.approx(sum(want.values()), rel=5e-4)


@needs_data
def test_measured_charge_agrees_with_the_autopilots_own_count_on_the_dataflash_log(replays):
    b = replays["arducopter-3.1.3-2014-10-18.bin"].summary["measured"]["batteries"][0]
    assert b["charge_mah"] == pytest.approx(b["reported_mah"], rel=0.01)  # CurrTot, ArduPilot's 10 Hz count
    u = replays["px4-quadrotor-fmuv6c-8s-lowbatt.ulg"].summary["measured"]["batteries"][0]
    assert u["charge_mah"] == pytest.approx(u["reported_mah"], rel=0.01)  # PX4's discharged_mah


@needs_data
def test_no_vehicle_file_builds_the_generic_vehicle_from_the_log_and_says_so(replays):
    s = replays["px4-quadrotor-fmuv6c-8s-lowbatt.ulg"].summary
    v = s["vehicle"]
    assert v["generic"] and not v["has_pv"] and v["rotor_count"] == 4 and v["cells"] == 8
    assert "CA_ROTOR_COUNT" in v["why"] and "BAT1_N_CELLS" in v["why"]
    t = replays["arducopter-3.0.1-octo-text.log"].summary["vehicle"]
    # ArduCopter 3.0 logs no frame parameter, but its MOT format has one column per motor: Mot1..Mot8
    assert t["rotor_count"] == 8 and "MOT format" in t["why"]
    b = replays["arducopter-3.1.3-2014-10-18.bin"].summary["vehicle"]
    assert "assumed: the log does not say" in b["why"]  # 3.1.3 logs RCOU (8 channels whatever the frame)


@needs_data
def test_headline_leads_with_measured_then_estimated(replays):
    for name, _ in REAL:
        s = replays[name].summary
        lines = headline(s)
        meas = next(k for k, ln in enumerate(lines) if ln.strip().startswith("measured:"))
        est = next(k for k, ln in enumerate(lines) if "estimated by flightsw" in ln)
        assert meas < est
        assert f"{s['measured']['energy_wh']:.2f} Wh" in lines[meas]
    bin_head = headline(replays["arducopter-3.1.3-2014-10-18.bin"].summary)[0]
    assert bin_head.startswith("ArduCopter V3.1.3") and "PX4" not in bin_head.split(" on ")[0]


@needs_data
def test_folder_replay_lists_every_file_it_did_not_replay(tmp_path, capfd):
    rc = cli_main(["replay", str(DATA), "--out", str(tmp_path / "o"), "--no-plots", "--quiet"])
    assert rc == 0
    out, err = capfd.readouterr()
    n_files = sum(1 for p in DATA.iterdir() if p.is_file())
    assert f"replayed 4 of {n_files} files" in out
    assert "README.md: unknown log format" in err
    fleet = json.loads((tmp_path / "o" / "fleet_summary.json").read_text())
    assert [Path(x["file"]).name for x in fleet["skipped_files"]] == ["README.md"]
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "o" / "fleet.parquet")
    assert table.num_rows == 4 and table.column_names[6] == "measured_energy_wh"
    assert (tmp_path / "o" / "fleet.csv").read_text().splitlines()[0].split(",")[6] == "measured_energy_wh"


@needs_data
@pytest.mark.parametrize("name", [n for n, _ in REAL])
def test_soc_and_remaining_time_do_not_jump_over_the_flight(replays, name):
    """Battery health as users expect (issue 18): the SoC moves at most 1.5 % between two battery readings,
    the remaining time never moves more than 5 % beyond the time that passed, and it is given under the
    flight load only (not hours at idle before take-off)."""
    for h in replays[name].analysis["health_series"]:
        t = np.asarray(h["t_s"], float)
        soc = np.asarray(h["soc"], float)
        ok = np.isfinite(soc)
        assert ok.sum() > 10
        assert np.max(np.abs(np.diff(soc[ok]))) <= 0.015, name
        rem = np.asarray(h["remaining_s"], float)
        k = np.flatnonzero(np.isfinite(rem))
        cont = np.diff(k) == 1
        if k.size > 1:
            moved = np.abs(np.diff(rem[k]) + np.diff(t[k]))[cont] / rem[k][:-1][cont]
            assert moved.max() <= 0.05, (name, h["instance"], moved.max())

@needs_data
def test_remaining_time_starts_with_the_flight_load_not_at_idle(replays):
    r = replays["arducopter-3.1.3-2014-10-18.bin"]
    rem = np.asarray(r.analysis["health_series"][0]["remaining_s"], float)
    cur = np.asarray(r.info.batteries[0].current_a, float)  # the same rows the health series was made from
    first = np.flatnonzero(np.isfinite(rem))[0]
    assert cur[:first].min() < 5 and cur[first] > 10  # idle before, flying (27 A) when it starts
    assert rem[first] / 60 < 20  # 6 Ah at 27 A: about a quarter hour, not the 120 min an idle current gives


def test_internal_resistance_rls_recovers_a_known_pack_resistance():
    """Synthetic 4S pack: V = OCV - R I with R = 40 mOhm, OCV sagging 0.5 V over the flight, load steps
    between 8 and 30 A, 5 mV noise: the RLS ends within 10 % of R; the sag-compensated voltage is the OCV."""
    from flightsw.analysis.battery_health import battery_health

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 300.0, 0.1)
    i = np.where((t // 7) % 2 == 0, 8.0, 30.0) + rng.normal(0, 0.3, t.size)
    ocv = 16.4 - 0.5 * t / t[-1]
    v = ocv - 0.040 * i + rng.normal(0, 0.005, t.size)
    h = battery_health(t, v, i, cells=4, capacity_mah=5000)
    assert h["r_final_ohm"] == pytest.approx(0.040, rel=0.10)
    assert h["r_cell_final_ohm"] == pytest.approx(0.010, rel=0.10)
    vc = np.asarray(h["v_comp_v"])[t > 60]
    assert np.median(np.abs(vc - ocv[t > 60])) < 0.02
