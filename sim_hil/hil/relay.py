"""A loopback MAVLink relay between a SITL firmware and flightsw that drops the SITL's made-up messages.

PX4 SITL's ``simulator_mavlink`` publishes ESC telemetry it computes from its own actuator outputs
(``SimulatorMavlink::send_esc_telemetry``: current = 1 + 15 |u| A, rpm = 6000 u, marked "TODO:
magic number"), and PX4 streams it as ``ESC_STATUS``.  It knows nothing of the plant: on the Section
VII sphere it reads 2.3 A per ESC (430 W) where the plant's ESCs draw 0.96 A (190 W), and the
service, which takes ESC currents and rotor speeds as measurements of the load, saw two loads that
disagree.  A real vehicle's ESC telemetry is measured by its ESCs; in HIL the plant's is not on the
firmware's link at all, so the relay removes the fabricated one (ArduPilot's equivalent is switched
off at the source: ``SIM_ESC_TELEM 0`` in the vehicles' ``.ardupilot.parm``).

``Relay(listen_port, to_port, drop={291})``: binds 127.0.0.1:listen_port (where the firmware sends;
``host="0.0.0.0"`` for a firmware on another machine),
forwards every datagram from the firmware to 127.0.0.1:to_port (the service) with the frames of the
dropped message ids cut out, and every datagram from the service back to the firmware unchanged.
MAVLink v1 and v2 frames (signed or not) are recognised; bytes that do not parse as frames are
forwarded as they are.
"""
from __future__ import annotations

import socket
import threading
from dataclasses import dataclass, field

ESC_STATUS = 291
ESC_INFO = 290
_V1, _V2 = 0xFE, 0xFD


def drop_messages(data: bytes, drop: frozenset[int] | set[int]) -> tuple[bytes, int]:
    """``data`` with the MAVLink frames whose message id is in ``drop`` removed; (bytes, frames cut)."""
    out = bytearray()
    i, n, cut = 0, len(data), 0
    while i < n:
        b = data[i]
        if b == _V2 and i + 10 <= n:
            ln, incompat = data[i + 1], data[i + 2]
            size = 10 + ln + 2 + (13 if incompat & 0x01 else 0)
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        elif b == _V1 and i + 6 <= n:
            ln = data[i + 1]
            size = 6 + ln + 2
            msgid = data[i + 5]
        else:
            out += data[i:]  # not a frame start: pass the rest through untouched
            break
        if i + size > n:
            out += data[i:]
            break
        if msgid in drop:
            cut += 1
        else:
            out += data[i:i + size]
        i += size
    return bytes(out), cut


@dataclass
class RelayStats:
    to_service: int = 0
    to_firmware: int = 0
    dropped: dict = field(default_factory=dict)   # frames cut, per message id


class Relay:
    """Firmware <-> service on loopback; see the module doc."""

    def __init__(self, listen_port: int, to_port: int, *, drop=frozenset({ESC_STATUS, ESC_INFO}),
                 host: str = "127.0.0.1") -> None:
        self.drop = frozenset(drop)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, listen_port))
        self.sock.settimeout(0.2)
        self.service = ("127.0.0.1", to_port)
        self.firmware: tuple[str, int] | None = None
        self.stats = RelayStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="hil-relay")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                if addr == self.service:
                    if self.firmware is not None:
                        self.sock.sendto(data, self.firmware)
                        self.stats.to_firmware += 1
                    continue
                self.firmware = addr
                kept, cut = drop_messages(data, self.drop)
                if cut:
                    self._count_dropped(data)
                if kept:
                    self.sock.sendto(kept, self.service)
                    self.stats.to_service += 1
            except OSError:
                pass  # the service is not listening yet: MAVLink is lossy anyway

    def _count_dropped(self, data: bytes) -> None:
        for mid in self.drop:
            left, cut = drop_messages(data, {mid})
            if cut:
                self.stats.dropped[mid] = self.stats.dropped.get(mid, 0) + cut

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def relay_url(url: str) -> tuple[str, int] | None:
    """(host, port) a relay can take over for the service's MAVSDK ``url``: a UDP port the service
    listens on (``udpin://HOST:PORT``, or the legacy ``udp://[HOST]:PORT``); None for any other link
    (serial, TCP, udpout: the firmware does not send to a port of ours there)."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in ("udpin", "udp"):
        return None
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    host = host or "0.0.0.0"
    if host == "localhost":
        host = "127.0.0.1"
    return host, int(port)
