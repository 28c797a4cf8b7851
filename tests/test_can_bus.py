"""DroneCAN codec and reader over python-can's real virtual bus."""
from __future__ import annotations

import asyncio
import math
import random
from types import SimpleNamespace

import can
import pytest

from flightsw.adapters.can_bus import (BatteryReading, CanPowerReader, DroneCanDecoder, DroneCanEncoder,
                                       PvReading, open_bus, parse_channel, socketcan_available)
from sim_hil.can_feed import CanFeed


def test_parse_channel():
    assert parse_channel("virtual:0") == ("virtual", "0", {})
    assert parse_channel("socketcan:can0") == ("socketcan", "can0", {})
    assert parse_channel("slcan:/dev/ttyACM0@1000000") == ("slcan", "/dev/ttyACM0", {"bitrate": 1000000})
    for bad in ("virtual", "nosuchbus:0", "virtual:", "slcan:/dev/x@fast", ""):
        with pytest.raises(ValueError):
            parse_channel(bad)


def test_roundtrip_encode_decode():
    enc, dec = DroneCanEncoder(42), DroneCanDecoder()
    frames = enc.mppt_stream(array_voltage_v=21.5, array_current_a=3.2, array_power_w=68.8,
                             bus_voltage_v=22.2, pv_current_a=3.0, output_power_w=66.6, temperature_c=31)
    assert len(frames) > 1 and all(f.is_extended_id for f in frames)  # multi-frame: CRC exercised
    out = [dec.feed(f) for f in frames]
    r = out[-1]
    assert out[:-1] == [None] * (len(frames) - 1)
    assert isinstance(r, PvReading) and r.node_id == 42
    # float16 on the wire: ~3 significant digits
    assert r.pv_current_a == pytest.approx(3.0, abs=0.01)
    assert r.array_voltage_v == pytest.approx(21.5, abs=0.02)
    assert r.bus_voltage_v == pytest.approx(22.2, abs=0.02)
    assert r.temperature_c == 31
    b = [dec.feed(f) for f in enc.battery_info(voltage_v=22.1, current_a=5.5, remaining_frac=0.8)][-1]
    assert isinstance(b, BatteryReading)
    assert b.voltage_v == pytest.approx(22.1, abs=0.02) and b.current_a == pytest.approx(5.5, abs=0.01)
    assert b.remaining_frac == pytest.approx(0.8)
    assert dec.stats.mppt == 1 and dec.stats.battery == 1 and dec.stats.malformed == 0


def test_sign_convention_flag():
    enc, dec = DroneCanEncoder(7), DroneCanDecoder(current_sign=-1.0)
    r = [dec.feed(f) for f in enc.mppt_stream(array_voltage_v=20, array_current_a=-2.0, array_power_w=40,
                                               bus_voltage_v=22, pv_current_a=-1.8, output_power_w=40)][-1]
    assert r.pv_current_a == pytest.approx(1.8, abs=0.01)  # device reports negative; adapter flips to "into bus"


def test_malformed_and_partial_frames_counted_and_ignored():
    rng = random.Random(1)
    now = [0.0]
    enc, dec = DroneCanEncoder(42), DroneCanDecoder(partial_timeout_s=0.5, clock=lambda: now[0])
    good = enc.mppt_stream(array_voltage_v=21, array_current_a=3, array_power_w=63, bus_voltage_v=22,
                           pv_current_a=2.8, output_power_w=62)
    # 1: standard-id frame, empty frame
    assert dec.feed(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)) is None
    assert dec.feed(can.Message(arbitration_id=good[0].arbitration_id, data=b"", is_extended_id=True)) is None
    # 2: a transfer cut off after its first frame, then the complete one
    assert dec.feed(good[0]) is None
    now[0] = 1.0  # the cut-off transfer expires
    # 3: corrupted payload byte -> CRC mismatch
    bad = [can.Message(arbitration_id=f.arbitration_id, data=bytes(f.data), is_extended_id=True) for f in good]
    d = bytearray(bad[1].data); d[0] ^= 0xFF; bad[1].data = d
    assert [dec.feed(f) for f in bad] == [None] * len(bad)
    # 4: continuation without start
    assert dec.feed(good[1]) is None
    # 5: random garbage with our data type id
    for _ in range(200):
        n = rng.randint(1, 8)
        dec.feed(can.Message(arbitration_id=good[0].arbitration_id, data=bytes(rng.randrange(256) for _ in range(n)),
                             is_extended_id=True))
    # still decodes a good transfer afterwards
    r = [dec.feed(f) for f in good][-1]
    assert isinstance(r, PvReading) and r.pv_current_a == pytest.approx(2.8, abs=0.01)
    s = dec.stats
    assert s.malformed >= 4 and s.partial_dropped >= 1
    # other node filtered
    dec2 = DroneCanDecoder(node_id=10)
    assert all(dec2.feed(f) is None for f in good) and dec2.stats.ignored == len(good)


def test_reader_on_virtual_bus_with_canfeed():
    """CanFeed (the sim side) -> python-can virtual bus -> Notifier -> asyncio reader."""
    chan = "virtual:flightsw-test-can-1"

    async def main():
        got = []
        reader = CanPowerReader(chan, on_reading=got.append)
        await reader.start()
        feed = CanFeed(chan, node_id=42)
        try:
            for k in range(5):
                st = SimpleNamespace(pv_voltage_v=20.0 + k, pv_current_a=2.0 + 0.5 * k, pv_power_w=60.0,
                                     battery_voltage_v=22.0, battery_current_a=4.0 - k,
                                     battery_remaining_frac=0.9)
                feed.send(st)
                # a burst of junk between messages must not disturb the stream
                feed.bus.send(can.Message(arbitration_id=0x1F4E292A, data=b"\x00", is_extended_id=True))
                assert await reader.wait_reading(2.0)
            for _ in range(100):  # the last junk frame was sent after the last battery frame
                if reader.stats.battery >= 5 and reader.stats.malformed >= 5:
                    break
                await asyncio.sleep(0.02)
        finally:
            feed.close()
            await reader.stop()
        return got, reader

    got, reader = asyncio.run(main())
    pv = [r for r in got if isinstance(r, PvReading)]
    bat = [r for r in got if isinstance(r, BatteryReading)]
    assert len(pv) == 5 and len(bat) == 5
    assert [round(r.pv_current_a, 2) for r in pv] == [2.0, 2.5, 3.0, 3.5, 4.0]
    assert pv[-1].array_voltage_v == pytest.approx(24.0, abs=0.02)
    assert pv[0].array_current_a == pytest.approx(3.0, abs=0.01)   # 60 W / 20 V
    assert bat[-1].current_a == pytest.approx(0.0, abs=0.01)
    assert reader.fresh_pv() is not None
    assert reader.stats.malformed >= 5


def test_open_bus_errors():
    with pytest.raises(ValueError):
        open_bus("bogus:0")


@pytest.mark.skipif(not socketcan_available(), reason="no AF_CAN sockets on this machine (no SocketCAN)")
def test_socketcan_vcan0():
    bus = open_bus("socketcan:vcan0")
    bus.shutdown()


def test_canfeed_update_rate_in_sim_time():
    sent = []

    class Bus:  # python-can's own virtual bus, wrapped to count what goes out
        def __init__(self):
            self.inner = open_bus("virtual:flightsw-test-can-rate")

        def send(self, m, timeout=None):
            sent.append(m)
            self.inner.send(m, timeout)

    b = Bus()
    feed = CanFeed(b, rate_hz=2.0, battery_info=False)
    st = SimpleNamespace(pv_voltage_v=20.0, pv_current_a=2.0, pv_power_w=50.0, battery_voltage_v=22.0)
    per_msg = len(feed.frames_for(st))
    t = 0.0
    while t < 10.0 - 1e-9:   # 10 s of sim time at 100 Hz steps
        feed.update(t, st)
        t += 0.01
    b.inner.shutdown()
    assert len(sent) == 20 * per_msg
