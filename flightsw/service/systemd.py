"""sd_notify for systemd: READY / WATCHDOG / STOPPING over ``$NOTIFY_SOCKET`` (plain datagram socket)."""
from __future__ import annotations

import os
import socket


# ---------------------------------------------------------------------------
# systemd notify


class SdNotify:
    """sd_notify(3) over the ``NOTIFY_SOCKET`` datagram socket; a no-op outside systemd."""

    def __init__(self, env: dict[str, str] | None = None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self.addr: str | None = None
        self.sock: socket.socket | None = None
        if addr:
            self.addr = "\0" + addr[1:] if addr.startswith("@") else addr  # abstract namespace
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ok_pid = not pid or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 1e6 if usec.isdigit() and ok_pid else None

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def notify(self, msg: str) -> bool:
        if self.sock is None:
            return False
        try:
            self.sock.sendto(msg.encode(), self.addr)
            return True
        except OSError:
            return False

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
