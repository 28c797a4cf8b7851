"""The HIL MAVLink relay (issue 15): PX4 SITL's made-up ESC telemetry does not reach the service."""
from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from flightsw.telemetry import mavlink_codec
from sim_hil.hil.relay import ESC_INFO, ESC_STATUS, Relay, drop_messages, relay_url
from sim_hil.hil.sitl import free_udp_port


class _Buf:
    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, b: bytes) -> None:
        self.data += b


def _frames(*, signed: bool = False) -> tuple[bytes, bytes, bytes]:
    buf = _Buf()
    mav = mavlink.MAVLink(buf, srcSystem=1, srcComponent=1)
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.link_id = 1
        mav.signing.sign_outgoing = True
    out = []
    for msg in (mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
                mavlink_codec.esc_status(0, 123, [6000, 6000, 5900, 6100], [47.0] * 4, [2.3] * 4),
                mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)):
        buf.data.clear()
        mav.send(msg)
        out.append(bytes(buf.data))
    return tuple(out)


def _parse(data: bytes) -> list[str]:
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    return [m.get_type() for m in rx.parse_buffer(data) or []]


def test_esc_status_frames_are_cut_and_the_rest_kept_byte_for_byte():
    hb, esc, att = _frames()
    assert esc[0] == 0xFD and (esc[7] | esc[8] << 8 | esc[9] << 16) == ESC_STATUS
    kept, cut = drop_messages(hb + esc + att + esc, {ESC_STATUS, ESC_INFO})
    assert cut == 2 and kept == hb + att
    assert _parse(kept) == ["HEARTBEAT", "ATTITUDE"]
    assert drop_messages(hb + att, {ESC_STATUS}) == (hb + att, 0)


def test_signed_v2_frames_and_v1_frames_keep_their_length():
    hb, esc, att = _frames(signed=True)
    assert hb[2] & 0x01 and len(hb) == 10 + hb[1] + 2 + 13  # a signed frame carries 13 more bytes
    kept, cut = drop_messages(esc + hb + esc + att, {ESC_STATUS})
    assert cut == 2 and kept == hb + att
    # MAVLink 1: 0xFE, len, seq, sys, comp, msgid, payload, crc (a HEARTBEAT and an ATTITUDE)
    hb1 = bytes([0xFE, 9, 0, 1, 1, 0]) + bytes(9) + b"\x12\x34"
    att1 = bytes([0xFE, 28, 1, 1, 1, 30]) + bytes(28) + b"\x56\x78"
    assert drop_messages(hb1 + att1, {ESC_STATUS}) == (hb1 + att1, 0)
    assert drop_messages(hb1 + esc + att1, {ESC_STATUS}) == (hb1 + att1, 1)


def test_bytes_that_are_not_frames_pass_unchanged():
    hb, esc, _ = _frames()
    junk = b"\x00\x01garbage"
    assert drop_messages(junk, {ESC_STATUS}) == (junk, 0)
    assert drop_messages(hb + junk + esc, {ESC_STATUS}) == (hb + junk + esc, 0)  # after junk: untouched
    assert drop_messages(hb + esc[:7], {ESC_STATUS}) == (hb + esc[:7], 0)        # truncated frame kept


def test_relay_forwards_both_ways_without_esc_status():
    listen, service_port = free_udp_port(), free_udp_port()
    service = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    service.bind(("127.0.0.1", service_port))
    service.settimeout(2.0)
    fw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fw.bind(("127.0.0.1", 0))
    fw.settimeout(2.0)
    relay = Relay(listen, service_port)
    hb, esc, att = _frames()
    try:
        fw.sendto(hb + esc, ("127.0.0.1", listen))
        fw.sendto(esc, ("127.0.0.1", listen))   # a datagram of ESC_STATUS only: nothing to forward
        fw.sendto(att, ("127.0.0.1", listen))
        got = [service.recvfrom(65536)[0] for _ in range(2)]
        assert got == [hb, att]
        service.sendto(esc + hb, ("127.0.0.1", listen))  # the service's own messages go back untouched
        assert fw.recvfrom(65536)[0] == esc + hb
        deadline = time.monotonic() + 2
        while relay.stats.to_firmware < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert relay.stats.dropped == {ESC_STATUS: 2} and relay.stats.to_service == 2
        assert relay.stats.to_firmware == 1
    finally:
        relay.close()
        fw.close()
        service.close()


def test_relay_url_takes_only_a_udp_port_the_service_listens_on():
    assert relay_url("udpin://127.0.0.1:14540") == ("127.0.0.1", 14540)
    assert relay_url("udpin://0.0.0.0:14541") == ("0.0.0.0", 14541)
    assert relay_url("udp://:14540") == ("0.0.0.0", 14540)          # MAVSDK's legacy form
    assert relay_url("udpin://localhost:14540") == ("127.0.0.1", 14540)
    for url in ("serial:///dev/ttyACM0:921600", "tcpout://127.0.0.1:5760", "udpout://127.0.0.1:14540",
                "udpin://127.0.0.1", "udpin://127.0.0.1:0", "udpin://127.0.0.1:99999", "14540"):
        assert relay_url(url) is None, url


def test_external_px4_link_goes_through_the_relay():
    """``flightsw hil --firmware px4 --external``: the user's SITL sends its onboard link to the --url
    port; the service gets it from the relay without ESC_STATUS, and its replies reach the firmware."""
    from flightsw.commands.hil import px4_relay
    port = free_udp_port()
    relay, url, why = px4_relay(f"udpin://127.0.0.1:{port}")
    assert relay is not None and why == ""
    scheme, _, hostport = url.partition("://")
    host, _, service_port = hostport.rpartition(":")
    assert scheme == "udpin" and host == "127.0.0.1" and int(service_port) != port
    service = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    service.bind(("127.0.0.1", int(service_port)))
    service.settimeout(2.0)
    fw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fw.bind(("127.0.0.1", 0))
    fw.settimeout(2.0)
    hb, esc, att = _frames()
    try:
        fw.sendto(hb + esc + att, ("127.0.0.1", port))
        assert service.recvfrom(65536)[0] == hb + att
        service.sendto(hb, ("127.0.0.1", port))
        assert fw.recvfrom(65536)[0] == hb
        assert relay.stats.dropped == {ESC_STATUS: 1}
    finally:
        relay.close()
        fw.close()
        service.close()


def test_external_px4_link_that_cannot_be_relayed_is_passed_as_it_is():
    from flightsw.commands.hil import px4_relay
    relay, url, why = px4_relay("serial:///dev/ttyACM0:921600")
    assert relay is None and url == "serial:///dev/ttyACM0:921600" and "not relayed" in why
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        taken = f"udpin://127.0.0.1:{busy.getsockname()[1]}"
        relay, url, why = px4_relay(taken)
        assert relay is None and url == taken and "not relayed" in why
    finally:
        busy.close()
