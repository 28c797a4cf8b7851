"""Replay as a fast log-analysis tool (issue 18): each log parsed once, the report's lines decimated keeping
their extremes, the report page of a structure built by bokeh once and filled per log (same page as a fresh
build), the PNGs only when asked; and the small defects found on the real logs (MAV_TYPE 22's name, the
cube-orange main battery's cells, the ArduCopter 3.0 octocopter's rotors, the sim's BATTERY_STATUS current
beyond int16 cA, the endurance fields of the Step records in the report)."""
from __future__ import annotations

import html as html_mod
import json
import math
import re

import numpy as np
import pytest

from flightsw.replay import replay_log, write_outputs
from flightsw.replay import report as rp

from test_logs_text import BIN, TEXT, ULG2, ULG8, needs_data  # the real logs in ../shared/data


@pytest.fixture(autouse=True)
def _page_cache(tmp_path, monkeypatch):
    """Each test its own report page cache on disk (none shared with the user's ~/.cache)."""
    monkeypatch.setenv("FLIGHTSW_CACHE_DIR", str(tmp_path / "cache"))
    rp._PAGES.clear()


def test_decimation_keeps_every_spike_dip_and_gap():
    n = 200_000
    t = np.arange(n) * 0.01
    y = np.sin(t)
    y[123_457] = 50.0     # one-row spike
    y[7] = -40.0          # one-row dip
    y[150_000:150_010] = np.nan  # a gap in the log
    tt, yy, zz = rp.decimate(t, y, 2 * y)
    assert tt.size <= rp.MAX_POINTS and tt.size > rp.MAX_POINTS // 2
    assert np.nanmax(yy) == 50.0 and tt[np.nanargmax(yy)] == t[123_457]
    assert np.nanmin(yy) == -40.0 and tt[np.nanargmin(yy)] == t[7]
    assert np.isnan(yy).any()                          # the gap still breaks the line
    assert np.all(np.diff(tt) > 0) and tt[0] == t[0] and tt[-1] == t[-1]
    assert np.array_equal(zz, 2 * yy, equal_nan=True)  # the other series at the same rows
    short = np.arange(10.0)
    assert all(a is b for a, b in zip(rp.decimate(short, short), (short, short)))


def _doc(page: str):
    """The embedded bokeh document of a report page with every model id and the random ids taken out."""
    m = re.search(r'<script type="application/json"[^>]*>(.*?)</script>', page, re.S)
    doc = json.loads(html_mod.unescape(m.group(1)))

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in ("id", "root_ids", "version")}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x
    return strip(list(doc.values())[0])


@needs_data
def test_a_filled_page_is_the_page_bokeh_builds_for_that_log():
    """Two logs of the same page structure: the second fills the first's page; its document must be the
    one bokeh builds for it from scratch (texts, data and time axis its own, nothing of the first left)."""
    a = replay_log(BIN, None)
    b = replay_log(TEXT, None)
    rp._PAGES.clear()
    rp.report_html(a)
    plan_b, _ = rp.report_plan(b)
    assert plan_b.key() in rp._PAGES, "the two logs should share a page structure"
    filled = rp.report_html(b)
    fresh = rp.report_html_direct(b)  # bokeh itself, every text and array given to it
    assert _doc(filled) == _doc(fresh)
    assert re.sub(r"p\d{4,}|[0-9a-f-]{36}", "", filled).count("arducopter-3.1.3") == 0
    assert "arducopter-3.0.1-octo-text.log" in filled


@needs_data
def test_each_ulog_is_parsed_once_and_the_cut_parse_reads_the_same(monkeypatch):
    import pyulog

    from flightsw.adapters.logs import ulog as U

    parses = []
    real = pyulog.ULog

    class Counting(real):
        def __init__(self, *a, **k):
            parses.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(pyulog, "ULog", Counting)
    res = replay_log(ULG8, None)
    assert len(parses) == 1 and res.readable and res.analysis["measured"]["batteries"]
    # the reader's cut file (data messages of unread topics dropped) reads as the whole file does
    whole = U.UlogReader(ULG8, motor_count=4)
    monkeypatch.setattr(U, "_message_walk", lambda data, topics, _w=U._message_walk: _w(data, None))
    a = list(whole.samples())
    monkeypatch.undo()
    cut = U.UlogReader(ULG8, motor_count=4)
    b = list(cut.samples())
    assert repr(a) == repr(b) and whole.report == cut.report


@needs_data
def test_dataflash_and_text_logs_are_read_once(monkeypatch):
    from flightsw.adapters.logs import dataflash, dataflash_text

    calls = {"index": 0, "text": 0}
    real_cls, real_parse = dataflash._resync_reader_class, dataflash_text.parse_text_log

    def cls():
        calls["index"] += 1
        return real_cls()

    def parse(path):
        calls["text"] += 1
        return real_parse(path)

    monkeypatch.setattr(dataflash, "_resync_reader_class", cls)
    monkeypatch.setattr(dataflash_text, "parse_text_log", parse)
    assert replay_log(BIN, None).readable and replay_log(TEXT, None).readable
    assert calls == {"index": 1, "text": 1}


@needs_data
def test_pngs_are_written_only_when_asked(tmp_path):
    res = replay_log(ULG2, None)
    files = write_outputs(res, tmp_path / "a")
    assert "report.html" in files and not any(f.endswith(".png") for f in files)
    assert "flightsw replay --png" in (tmp_path / "a" / "report.html").read_text()
    files = write_outputs(res, tmp_path / "b", png=True)
    assert {"pc.png", "battery.png"} <= set(files)


def test_mav_type_22_has_mavlinks_current_name():
    from flightsw.adapters.logs.flightinfo import _mav_type_name

    assert _mav_type_name(22) == "vtol fixedrotor (MAV_TYPE 22)"
    assert _mav_type_name(2) == "quadrotor (MAV_TYPE 2)"
    assert _mav_type_name(250) == "MAV_TYPE 250"


@needs_data
def test_real_log_vehicles_are_sized_from_the_battery_and_frame_the_log_flew():
    two = replay_log(ULG2, None)
    # the main bus battery is instance 1 (49.5 V, BAT2_N_CELLS = 12), as the reader's battery_voltage_v
    assert two.vehicle["cells"] == 12 and "BAT2_N_CELLS" in two.vehicle["why"]
    assert two.summary["flight"]["vehicle_type"] == "vtol fixedrotor (MAV_TYPE 22)"
    octo = replay_log(TEXT, None)
    assert octo.vehicle["rotor_count"] == 8 and "MOT format" in octo.vehicle["why"]


def test_battery_current_beyond_int16_centiamperes_is_clamped():
    from sim_hil.mavlink.values import current_battery_ca

    assert current_battery_ca(330.0) == (32767, True)
    assert current_battery_ca(-400.0) == (-32767, True)
    assert current_battery_ca(12.34) == (1234, False) and current_battery_ca(-327.67) == (-32767, False)
    assert current_battery_ca(-0.01) == (0, False)   # never -1: that reads as "no current sensor"
    assert current_battery_ca(None) == (-1, False) and current_battery_ca(math.nan) == (-1, False)


def test_sim_endpoint_sends_an_unknown_pv_voltage_as_unknown_and_counts_a_clamped_current(caplog):
    import collections
    import types

    from sim_hil.mavlink.telemetry import TelemetryStreams

    ep = TelemetryStreams()
    ep.stats = collections.Counter()
    s = types.SimpleNamespace(pv_voltage_v=None, pv_current_a=None, battery_voltage_v=6.6, battery_current_a=330.0,
                              battery_remaining_frac=0.0, battery_consumed_ah=4.0)
    pv = ep._battery_pv(s)
    assert pv.voltages[0] == 65535 and pv.current_battery == -1
    with caplog.at_level("WARNING"):
        main = ep._battery_main(s)
        ep._battery_main(s)
    assert main.current_battery == 32767 and ep.stats["battery_current_clamped"] == 2
    assert sum("int16 centiampere" in r.getMessage() for r in caplog.records) == 1  # said once


@needs_data
def test_report_plots_the_endurance_fields_when_the_steps_carry_them():
    res = replay_log(ULG8, None)
    n = len(res.columns["t_s"])
    assert "excess_time_s" in res.columns and len(res.columns["excess_time_s"]) == n
    res.columns["excess_time_s"] = [math.nan] * n
    res.columns["charge_margin_s"] = [math.nan] * n
    res.columns["night_certificate_u"] = [math.nan] * n
    assert "Endurance margins" not in rp.report_html(res)
    res.columns["excess_time_s"] = [3600.0 - k for k in range(n)]
    res.columns["night_certificate_u"] = [0.25] * n
    page = rp.report_html(res)
    assert "Endurance margins" in page and "Night certificate" in page


@needs_data
def test_a_new_process_reads_the_built_page_from_disk(tmp_path, monkeypatch):
    res = replay_log(ULG2, None)
    first = rp.report_html(res)
    files = list((tmp_path / "cache" / "report-pages").glob("*.pickle"))
    assert len(files) == 1
    rp._PAGES.clear()  # as a new process

    def no_bokeh(*a, **k):
        raise AssertionError("the page should come from the disk cache")

    monkeypatch.setattr(rp, "_build_page", no_bokeh)
    assert rp.report_html(res) == first
    files[0].write_bytes(b"not a pickle")  # a damaged cache file is built again, not an error
    rp._PAGES.clear()
    monkeypatch.undo()
    monkeypatch.setenv("FLIGHTSW_CACHE_DIR", str(tmp_path / "cache"))
    assert _doc(rp.report_html(res)) == _doc(first)  # built again (new model ids), the same document
    monkeypatch.setenv("FLIGHTSW_CACHE_DIR", "")  # empty: no disk cache
    assert rp.page_cache_dir() is None


@needs_data
@pytest.mark.parametrize("damage", ["truncated", "corrupt header", "appended data flag"])
def test_a_damaged_ulog_goes_to_pyulog_whole_as_before(tmp_path, monkeypatch, damage):
    """The reader cuts a ULog to its read topics only when its walk finds the file whole: a truncated or
    corrupt file, or one with data appended at offsets, is parsed whole (as before the cut existed)."""
    from flightsw.adapters.logs import ulog as U

    data = bytearray(ULG8.read_bytes())
    if damage == "truncated":
        data = data[: len(data) * 2 // 3]
    elif damage == "corrupt header":
        ofs = 16
        while ofs < len(data) // 2:  # the header of a message half-way in
            ofs += 3 + (data[ofs] | (data[ofs + 1] << 8))
        data[ofs + 2] = 0xEE  # not a ULog message type
    else:
        assert data[16 + 2] == ord("B")  # the flag bits message comes first
        data[16 + 3 + 16] = 1  # appended_offsets[0] = 1: not a real offset
    path = tmp_path / "damaged.ulg"
    path.write_bytes(bytes(data))
    walk = U._message_walk(bytes(data), U.TOPICS)
    assert walk[2] is None  # not cut
    assert (damage == "truncated") == ("truncated" in walk[1]) and (damage == "corrupt header") == ("corrupt" in walk[1])
    r = U.UlogReader(path, motor_count=4)
    got = list(r.samples())
    monkeypatch.setattr(U, "_message_walk", lambda d, topics, _w=U._message_walk: _w(d, None))
    r0 = U.UlogReader(path, motor_count=4)
    assert repr(got) == repr(list(r0.samples())) and r.report == r0.report
    assert got and r.report.samples == len(got)


def test_a_tlog_with_its_vehicle_is_read_once_for_samples_and_flight_info(tmp_path, monkeypatch):
    """With a vehicle given, the tlog reader collects the flight information in its own pass: the same
    information as the flight-info reader's own pass over the file, which is not run."""
    from replay_fixtures import sim_flight_logs

    from flightsw.adapters.logs import flightinfo

    tlog, _ = sim_flight_logs(tmp_path / "sim", duration_s=10.0)
    alone = flightinfo.info_tlog(str(tlog))
    calls = []
    monkeypatch.setattr(flightinfo, "info_tlog", lambda *a, **k: calls.append(a) or alone)
    res = replay_log(tlog, "section7-sphere")
    assert not calls and res.readable
    assert res.info.to_dict() == alone.to_dict() and res.info.track == alone.track
    for a, b in zip(alone.batteries, res.info.batteries):
        assert (a.t_s, a.voltage_v, a.current_a) == (b.t_s, b.voltage_v, b.current_a)
    assert len(alone.batteries) == 2 and alone.modes and alone.events
    # the PV channel (the sim's BATTERY_STATUS id 1) is a charging source, labelled so in the report
    assert [b.charging for b in sorted(alone.batteries, key=lambda b: b.instance)] == [False, True]
    assert "PV/MPPT channel 1 (array) measured" in rp.report_html(res)
