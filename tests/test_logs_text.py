"""DataFlash text logs and the flight information of every format (issue 18), on the real logs in ../shared/data."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from flightsw.adapters.logs import detect_format, find_logs, open_log
from flightsw.adapters.logs.dataflash_text import parse_text_log, row_times
from flightsw.adapters.logs.flightinfo import parse_firmware_text, px4_version, read_flight_info

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TEXT = DATA / "arducopter-3.0.1-octo-text.log"
BIN = DATA / "arducopter-3.1.3-2014-10-18.bin"
ULG8 = DATA / "px4-quadrotor-fmuv6c-8s-lowbatt.ulg"
ULG2 = DATA / "px4-cubeorange-two-batteries.ulg"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real logs folder {DATA} is missing")


@needs_data
def test_text_log_is_detected_read_and_timed_from_gps_rows():
    assert detect_format(TEXT) == "dataflash-text"
    assert TEXT in find_logs(DATA)
    r = open_log(TEXT)
    samples = list(r.samples())
    rep = r.report
    assert rep.complete and rep.stop_reason == "end of file"
    # one Sample per CURR row at least (68 rows), battery in SI units (the log's Volt is centi-volts)
    assert rep.message_counts["CURR"] == 68
    v = [s.battery_voltage_v for s in samples if s.battery_voltage_v is not None]
    assert 13.0 < min(v) and max(v) < 15.2
    assert "battery_current_a" in rep.fields_present and "velocity_ned_m_s" in rep.fields_present
    # GPS rows are 200 ms apart in GPS time: 777 of them span 155.4 s, the rows between are interpolated
    log = parse_text_log(str(TEXT))
    times, clock, notes = row_times(log)
    gps = [(t, row.Time) for t, row in zip(times, log.rows) if row.mtype == "GPS"]
    for (ta, a), (tb, b) in zip(gps, gps[1:]):
        assert tb - ta == pytest.approx((b - a) * 1e-3, abs=1e-9)
    assert all(b >= a for a, b in zip(times, times[1:]))
    assert "GPS" in clock and any("before the first timed row" in n for n in notes)


@needs_data
def test_text_log_garbage_rows_are_counted_not_fatal(tmp_path):
    lines = TEXT.read_bytes().splitlines(keepends=True)
    bad = b"".join(lines[:600]) + b"CURR, 1, 2\nGPS, x, y\n\xff\xfe\x00garbage\n" + b"".join(lines[600:])
    p = tmp_path / "damaged.log"
    p.write_bytes(bad)
    r = open_log(p)
    n = sum(1 for _ in r.samples())
    assert n > 100 and r.report.bad_messages >= 2
    assert sum(r.report.skipped.values()) >= 2


def test_firmware_lines():
    assert parse_firmware_text("APM:Copter V3.4.4-rc1 (5e9c3e2d)")["autopilot"] == "ardupilot"
    assert parse_firmware_text("APM:Copter V3.4.4-rc1 (5e9c3e2d)")["version"] == "3.4.4-rc1"
    assert parse_firmware_text("ArduCopter V3.1.3 (92cdd2a3)")["vehicle"] == "copter"
    # ArduPilot on a Pixhawk names the PX4 middleware and the board: neither is PX4 firmware
    assert "autopilot" not in parse_firmware_text("PX4: 0a59f216 NuttX: a6686464")
    assert "board" in parse_firmware_text("PX4v2 2A002500 17473235 32303436")
    assert px4_version(0x011001C0) == "1.16.1 rc" and px4_version(0x010B02FF) == "1.11.2 release"


@needs_data
@pytest.mark.parametrize("path,fmt,autopilot,firmware,cells,rotors", [
    (TEXT, "dataflash-text", "ardupilot", "ArduCopter V3.0.1", 4, 8),  # its MOT format: Mot1..Mot8 (an octo)
    (BIN, "dataflash", "ardupilot", "ArduCopter V3.1.3", 4, None),
    (ULG8, "ulog", "px4", "PX4 1.16.1", 8, 4),
    (ULG2, "ulog", "px4", "PX4 1.11.2", 12, None),  # the main bus battery (instance 1, 49.5 V): BAT2_N_CELLS
])
def test_flight_info_of_every_real_log(path, fmt, autopilot, firmware, cells, rotors):
    info = read_flight_info(str(path), fmt)
    assert info.autopilot == autopilot
    assert info.firmware.startswith(firmware)
    assert info.cells == cells
    assert info.rotor_count == rotors
    if rotors is None:
        assert "rotor count: the log does not say" in info.notes
    assert info.events, "every real log here holds arming events"
    assert any(e["kind"] == "arm" for e in info.events)


@needs_data
def test_timelines_and_track_of_the_real_logs():
    b = read_flight_info(str(BIN), "dataflash")
    assert [m for _, m in b.modes] == ["STABILIZE", "LOITER", "STABILIZE", "LOITER", "CIRCLE", "RTL"]
    kinds = [e["text"] for e in b.events]
    assert kinds[0] == "armed" and kinds[-1] == "disarmed" and "takeoff" in kinds
    # untimed MODE / EV rows of ArduCopter 3.1 take the time of the next timed row, not 0
    assert b.modes[0][0] > 300.0 and b.events[0]["t_s"] > 300.0
    assert len(b.track["t_s"]) > 1000 and all(-91 < x < 91 for x in b.track["lat_deg"])
    t = read_flight_info(str(TEXT), "dataflash-text")
    assert [m for _, m in t.modes] == ["ALT_HOLD", "LOITER", "ALT_HOLD", "STABILIZE"]
    assert any(e["text"] == "GPS failsafe triggered (code 1)" for e in t.events)
    assert abs(t.track["lat_deg"][0] - 44.029) < 0.01
    u = read_flight_info(str(ULG8), "ulog")
    assert any(e["kind"] == "battery" and "low" in e["text"] for e in u.events)
    assert any("Failsafe activated" in e["text"] for e in u.events)
    assert "GPS track: no position with a 3D fix in the log" in u.notes  # the log's GPS never had a fix
    two = read_flight_info(str(ULG2), "ulog")
    assert sorted(x.instance for x in two.batteries) == [0, 1]
    assert [x.cells for x in sorted(two.batteries, key=lambda x: x.instance)] == [6, 12]
    assert all(math.isfinite(v) for x in two.batteries for v in x.voltage_v)
