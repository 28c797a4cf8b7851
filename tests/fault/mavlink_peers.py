"""Hostile MAVLink peers for the fault tests: real pymavlink endpoints on loopback UDP.

:class:`SecondSource` is a second "autopilot" on the same ids (system 1,
component 1) talking to the service's ``udpin`` port, as two vehicles left on
the default id (or an injector) do: it sends HEARTBEATs whose contents differ
from the real vehicle's and answers every PARAM_SET and PARAM_REQUEST_READ it
hears with a false PARAM_VALUE (``echo_value``, 19 in the field report), at
once, so it often arrives before the real echo.  It can also send one-off
messages (a hostile ATTITUDE timestamp).
"""
from __future__ import annotations

import socket
import threading
import time

from pymavlink.dialects.v20 import common as m2

PARAM_SET, PARAM_REQUEST_READ = 23, 20


class SecondSource:
    def __init__(self, port: int, *, echo_value: float = 19.0, heartbeat_hz: float = 2.0,
                 answer_params: bool = True, heartbeats: bool = True):
        self.dest = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.echo_value = float(echo_value)
        self.heartbeat_hz = heartbeat_hz
        self.answer_params = answer_params
        self.heartbeats = heartbeats
        self.echoes = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="second-source", daemon=True)

    def start(self) -> "SecondSource":
        self._t.start()
        return self

    def _send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.dest)

    def send_attitude(self, time_boot_ms: int) -> None:
        self._send(m2.MAVLink_attitude_message(time_boot_ms & 0xFFFFFFFF, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def _recv(self) -> list:
        try:
            data, _ = self.sock.recvfrom(65535)
        except (TimeoutError, OSError):
            return []
        try:
            return self.mav.parse_buffer(data) or []
        except m2.MAVError:
            return []

    def _run(self) -> None:
        nxt = 0.0
        mode = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if not self.heartbeats and now >= nxt:
                # something harmless, so that MAVSDK learns this address and sends to it too
                nxt = now + 1.0 / self.heartbeat_hz
                self._send(m2.MAVLink_system_time_message(int(time.time() * 1e6), 0))
            if self.heartbeats and now >= nxt:
                nxt = now + 1.0 / self.heartbeat_hz
                mode ^= 1
                # a quadrotor in a mode the real vehicle is not in (and it flips)
                self._send(m2.MAVLink_heartbeat_message(
                    m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_PX4, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    (3 + mode) << 16, m2.MAV_STATE_STANDBY, 3))
            for m in self._recv():
                if not self.answer_params or m.get_msgId() not in (PARAM_SET, PARAM_REQUEST_READ):
                    continue
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
                if not name:
                    continue
                self._send(m2.MAVLink_param_value_message(name.encode()[:16], self.echo_value,
                                                          m2.MAV_PARAM_TYPE_REAL32, 1000, 0))
                self.echoes += 1

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2.0)
        self.sock.close()
