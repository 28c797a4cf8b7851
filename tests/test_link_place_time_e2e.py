"""The live link's place and date (issue 17): MAVSDK against sim_hil's MAVLink vehicle delivers
GLOBAL_POSITION_INT and SYSTEM_TIME to the assembler, so the live Sample carries the GPS fix and UTC
the live night certificate takes instead of the config's; against an ArduPilot-like peer the link
asks for both streams (ArduPilot sends nothing until asked)."""
from __future__ import annotations

import asyncio
import datetime as dt

import pytest

from ardupilot_peer import ArduPilotPeer
from sim_fixtures import free_udp_port, sim_endpoint

from flightsw.adapters.mavsdk_link import MavsdkLink

pytestmark = pytest.mark.e2e


async def _samples(url: str, want, n: int = 80, **kw):
    link = MavsdkLink(url, system_wait_s=10.0, telemetry_rate_hz=5.0, **kw)
    await link.connect()
    try:
        got = []
        for _ in range(n):
            item = await link.next_sample(1.0)
            if item is not None:
                got.append(item[0])
                if want(item[0]):
                    break
        return got, link.stream_errors
    finally:
        await link.close()


def test_live_samples_carry_the_sim_vehicles_fix_and_utc():
    with sim_endpoint("section7-sphere", "clear-sky", speed=5.0) as ep:
        sun = ep.sim.env.cfg.sun
        assert sun.mode == "solar"
        home_lat, home_lon = ep.vehicle.home_lat_deg, ep.vehicle.home_lon_deg
        got, errors = asyncio.run(asyncio.wait_for(
            _samples(ep.mavsdk_url, lambda s: s.time_utc_s is not None and s.lat_deg is not None), 60))
        boot_offset = ep.vehicle.boot_offset_s
    assert errors == [], errors
    s = got[-1]
    assert s.lat_deg is not None and s.time_utc_s is not None, got[-3:]
    # the vehicle hovers near its home: the fix is there to well under a kilometre
    assert s.lat_deg == pytest.approx(home_lat, abs=0.01) and s.lon_deg == pytest.approx(home_lon, abs=0.01)
    # the sim's UTC at t = 0: day_of_year and solar time of its sun, in 2025, at the home longitude
    t0 = (dt.datetime(2025, 1, 1, tzinfo=dt.timezone.utc).timestamp() + (sun.day_of_year - 1) * 86400.0
          + (sun.solar_time_h - home_lon / 15.0) * 3600.0)
    assert s.time_utc_s == pytest.approx(t0 + s.t_s + boot_offset, abs=0.5)


def test_link_asks_ardupilot_for_the_position_and_time_streams():
    port = free_udp_port()
    with ArduPilotPeer(port) as peer:
        got, errors = asyncio.run(asyncio.wait_for(
            _samples(f"udpin://127.0.0.1:{port}", lambda s: True, n=10, n_motors=4), 60))
        asked = dict(peer.intervals_us)
    assert errors == [], errors
    assert 33 in asked and 2 in asked, sorted(asked)        # GLOBAL_POSITION_INT, SYSTEM_TIME
    assert asked[33] == pytest.approx(0.5e6) and asked[2] == pytest.approx(0.5e6)
