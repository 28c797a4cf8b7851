"""The assembler's place and date (issue 17): GLOBAL_POSITION_INT / GPS_RAW_INT -> Sample.lat_deg,
lon_deg and SYSTEM_TIME -> Sample.time_utc_s carried forward on the sample clock, from real
pymavlink-encoded messages (packed to bytes and decoded back, as the tlog reader and the audit see them)."""
from __future__ import annotations

import datetime as dt
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from flightsw.telemetry.assembler import MESSAGES, TelemetryAssembler, TelemetryPolicy
from flightsw.telemetry.link_stream import LinkTelemetry

_TX = m2.MAVLink(None, srcSystem=1, srcComponent=1)
_RX = m2.MAVLink(None)

UTC0 = dt.datetime(2026, 6, 21, 10, 0, tzinfo=dt.timezone.utc).timestamp()


def wire(msg):
    """``msg`` encoded to MAVLink 2 bytes and decoded back."""
    out = _RX.decode(bytearray(msg.pack(_TX)))
    assert out.get_type() == msg.get_type()
    return out


def battery(t_s: float, v_mv: int = 12000):
    return wire(m2.MAVLink_battery_status_message(0, 0, 0, 2500, [v_mv] + [65535] * 9, 500, -1, -1, 80))


def gpi(lat_deg: float, lon_deg: float):
    return wire(m2.MAVLink_global_position_int_message(1000, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)),
                                                       100000, 5000, 0, 0, 0, 0))


def gps_raw(lat_deg: float, lon_deg: float, fix: int):
    return wire(m2.MAVLink_gps_raw_int_message(1000000, fix, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)),
                                               100000, 100, 100, 0, 0, 12))


def system_time(unix_s: float):
    return wire(m2.MAVLink_system_time_message(int(round(unix_s * 1e6)), 1000))


def run(msgs, policy=None):
    """[(t, message)] through one assembler; (samples, assembler)."""
    asm = TelemetryAssembler(policy or TelemetryPolicy(sample_rate_hz=10.0, stale_after_s=2.0), source="test")
    out = []
    for t, m in msgs:
        s = asm.feed(t, m.get_type(), m)
        if s is not None:
            out.append(s)
    s = asm.flush()
    if s is not None:
        out.append(s)
    return out, asm


def test_the_reader_and_the_link_take_the_new_messages():
    assert {"GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYSTEM_TIME"} <= MESSAGES


def test_fix_and_utc_carried_forward_on_the_sample_clock():
    msgs = [(0.0, system_time(UTC0)), (0.05, gpi(51.5, -0.47)), (0.5, battery(0.5)), (0.6, battery(0.6)),
            (1.0, battery(1.0)), (1.3, battery(1.3))]
    samples, asm = run(msgs)
    assert [s.t_s for s in samples] == [0.5, 0.6, 1.0, 1.3]
    for s in samples:
        assert s.lat_deg == pytest.approx(51.5, abs=1e-7) and s.lon_deg == pytest.approx(-0.47, abs=1e-7)
        # the UTC of the sample: the SYSTEM_TIME's plus the sample time since it arrived
        assert s.time_utc_s == pytest.approx(UTC0 + s.t_s, abs=1e-6)
    assert "SYSTEM_TIME" in asm.sources["time_utc_s"] and asm.sources["lat_deg"] == ["GLOBAL_POSITION_INT"]


def test_unknown_values_are_none():
    # ArduPilot's 0/0 before the fix, a fix-less GPS_RAW_INT, a SYSTEM_TIME without UTC
    msgs = [(0.0, system_time(0)), (0.0, gpi(0.0, 0.0)), (0.1, gps_raw(51.5, -0.47, 2)), (0.5, battery(0.5)),
            (1.5, battery(1.5))]
    samples, _ = run(msgs)
    assert samples and all(s.lat_deg is None and s.lon_deg is None and s.time_utc_s is None for s in samples)
    # a known fix that becomes unknown is forgotten at once, not carried until it is stale
    msgs = [(0.0, system_time(UTC0)), (0.0, gpi(10.0, 20.0)), (0.5, battery(0.5)), (0.8, gpi(0.0, 0.0)),
            (0.8, system_time(0)), (1.0, battery(1.0)), (1.5, battery(1.5))]
    samples, _ = run(msgs)
    assert samples[0].lat_deg == pytest.approx(10.0) and samples[0].time_utc_s == pytest.approx(UTC0 + 0.5)
    assert all(s.lat_deg is None and s.time_utc_s is None for s in samples[1:])


def test_gps_raw_int_is_the_fallback_only_without_a_fresh_global_position():
    msgs = [(0.0, gps_raw(45.0, 7.0, 3)), (0.5, battery(0.5))]
    samples, _ = run(msgs)
    assert samples[0].lat_deg == pytest.approx(45.0) and samples[0].lon_deg == pytest.approx(7.0)
    # while GLOBAL_POSITION_INT is fresh, GPS_RAW_INT does not replace it
    msgs = [(0.0, gpi(51.5, -0.47)), (0.1, gps_raw(45.0, 7.0, 3)), (0.5, battery(0.5)),
            (3.0, gps_raw(45.0, 7.0, 4)), (3.5, battery(3.5))]
    samples, _ = run(msgs)
    assert samples[0].lat_deg == pytest.approx(51.5)
    assert samples[1].lat_deg == pytest.approx(45.0)   # GLOBAL_POSITION_INT stale: the GPS fix


def test_stale_like_every_other_field():
    msgs = [(0.0, system_time(UTC0)), (0.0, gpi(51.5, -0.47)), (0.5, battery(0.5)), (1.9, battery(1.9)),
            (2.1, battery(2.1)), (2.2, battery(2.2))]
    samples, asm = run(msgs)
    assert [s.t_s for s in samples] == [0.5, 1.9, 2.1, 2.2]
    assert samples[1].time_utc_s == pytest.approx(UTC0 + 1.9) and samples[1].lat_deg is not None
    assert samples[2].time_utc_s is None and samples[2].lat_deg is None and samples[2].lon_deg is None
    assert asm.stale_drops["time_utc_s"] >= 1 and asm.stale_drops["lat_deg"] >= 1


def test_a_utc_jump_is_the_new_date():
    # no RTC: the autopilot counts from 2000-01-01 + uptime, then GPS time arrives and jumps years ahead
    boot_utc = dt.datetime(2000, 1, 1, tzinfo=dt.timezone.utc).timestamp() + 3.0
    msgs = [(0.0, system_time(boot_utc)), (0.5, battery(0.5)), (1.0, system_time(UTC0 + 1.0)),
            (1.5, battery(1.5)), (2.0, system_time(UTC0 + 2.0)), (2.5, battery(2.5)), (3.0, battery(3.0))]
    samples, _ = run(msgs)
    assert samples[0].time_utc_s == pytest.approx(boot_utc + 0.5)
    assert samples[1].time_utc_s == pytest.approx(UTC0 + 1.5) and samples[2].time_utc_s == pytest.approx(UTC0 + 2.5)


@pytest.mark.parametrize("bad", ["lat", "lon", "year_1999", "year_2101"])
def test_absurd_values_are_refused_and_counted(bad):
    lat, lon, utc = 51.5, -0.47, UTC0
    if bad == "lat":
        lat = 95.0
    elif bad == "lon":
        lon = 190.0
    elif bad == "year_1999":
        utc = dt.datetime(1999, 12, 31, 23, tzinfo=dt.timezone.utc).timestamp()
    else:
        utc = dt.datetime(2101, 1, 1, 1, tzinfo=dt.timezone.utc).timestamp()
    samples, asm = run([(0.0, system_time(utc)), (0.0, gpi(lat, lon)), (0.5, battery(0.5))])
    s = samples[0]
    field = {"lat": "lat_deg", "lon": "lon_deg"}.get(bad, "time_utc_s")
    assert math.isnan(getattr(s, field)) and asm.masked == {field: 1}
    for other in {"lat_deg", "lon_deg", "time_utc_s"} - {field}:
        assert math.isfinite(getattr(s, other))
    # the edges are accepted
    edge = dt.datetime(2100, 12, 31, 23, tzinfo=dt.timezone.utc).timestamp()
    samples, asm = run([(0.0, system_time(edge)), (0.0, gpi(-90.0, 180.0)), (0.5, battery(0.5))])
    assert samples[0].time_utc_s == pytest.approx(edge + 0.5) and samples[0].lat_deg == -90.0 and not asm.masked


def test_link_stream_vehicle_clock_and_the_live_certificate_place():
    """Through the live link's object (vehicle clock from ATTITUDE): the UTC follows the vehicle's time
    between SYSTEM_TIMEs, and the live endurance's now() takes the place and date from the Sample."""
    from flightsw.endurance.live import LiveEndurance, LiveEnduranceParams
    from flightsw.vehicle import load_vehicle
    lt = LinkTelemetry(TelemetryPolicy(sample_rate_hz=10.0), source="mavsdk")
    got = []

    def att(ms):
        return wire(m2.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    hb = wire(m2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    seq = [(0.00, hb), (0.00, att(60000)), (0.02, system_time(UTC0)), (0.03, gpi(-33.9, 151.2))]
    seq += [(0.1 * k, att(60000 + 100 * k)) for k in range(1, 12)]
    seq += [(0.1 * k + 0.05, battery(0.0)) for k in range(1, 12)]
    for local, m in sorted(seq, key=lambda x: x[0]):
        got += lt.feed(local, m.get_type(), m).samples
    assert got
    for s in got:
        assert s.time_utc_s == pytest.approx(UTC0 + (s.t_s - 60.02), abs=1e-6)
        assert s.lat_deg == pytest.approx(-33.9)
    live = LiveEndurance(load_vehicle("section7-sphere"), LiveEnduranceParams())
    utc, lat, lon, src = live.now(got[-1])
    assert (utc, lat, lon) == pytest.approx((got[-1].time_utc_s, -33.9, 151.2)) and src == "GPS time, GPS fix"


def test_tlog_reader_passes_them_through_the_same_assembler(tmp_path):
    """A .tlog sim_hil's MAVLink vehicle really sent (lockstep, loopback UDP): the reader's Samples carry
    the vehicle's fix and the UTC of its solar scenario (clear-sky: day 172, 12.5 h solar at t = 0)."""
    from replay_fixtures import sim_flight_logs
    from flightsw.adapters.logs.tlog import TlogReader
    tlog, _truth = sim_flight_logs(tmp_path, duration_s=10.0, scenario="clear-sky")
    r = TlogReader(str(tlog))
    samples = list(r.samples())
    assert r.report.message_counts.get("SYSTEM_TIME", 0) >= 9 and r.report.message_counts["GLOBAL_POSITION_INT"] > 9
    s = samples[-1]
    t0 = dt.datetime(2025, 6, 21, tzinfo=dt.timezone.utc).timestamp() + (12.5 + 0.4757 / 15.0) * 3600.0
    assert s.time_utc_s == pytest.approx(t0 + s.t_s, abs=0.05)
    assert s.lat_deg == pytest.approx(51.5327, abs=0.01) and s.lon_deg == pytest.approx(-0.4757, abs=0.01)
