"""MAVLink transports by pymavlink-style address (udpout/udpin/tcpin/tcp), loopback unless allowed."""
from __future__ import annotations

import collections
import errno
import ipaddress
import logging
import socket
import time
from typing import Any

log = logging.getLogger(__name__)


class AddressError(ValueError):
    """A MAVLink address string that this endpoint cannot use (names the problem)."""


# ---------------------------------------------------------------------------
# Links
# ---------------------------------------------------------------------------


def parse_address(address: str) -> tuple[str, str, int]:
    """``"udpout:127.0.0.1:14540"`` -> ("udpout", "127.0.0.1", 14540).

    Accepts pymavlink's kinds udpout, udpin, udp (= udpin), tcpin, tcp (client).
    """
    if not isinstance(address, str) or address.count(":") != 2:
        raise AddressError(f"address {address!r}: expected KIND:HOST:PORT, e.g. udpout:127.0.0.1:14540")
    kind, host, port_s = address.split(":")
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpout", "udpin", "tcpin", "tcp"):
        raise AddressError(f"address {address!r}: kind {kind!r} not one of udpout, udpin, udp, tcpin, tcp")
    try:
        port = int(port_s)
    except ValueError:
        raise AddressError(f"address {address!r}: port {port_s!r} is not an integer") from None
    if not 0 <= port <= 65535 or (port == 0 and kind in ("udpout", "tcp")):
        raise AddressError(f"address {address!r}: port {port} out of range")
    if not host:
        raise AddressError(f"address {address!r}: empty host")
    return kind, host, port


class _Link:
    """Byte transport: non-blocking sockets, ``recv()`` -> [(peer_key, bytes)]."""

    max_peers = 16

    def fileno_list(self) -> list[socket.socket]:
        raise NotImplementedError

    def send(self, data: bytes) -> int:
        raise NotImplementedError

    def recv(self) -> list[tuple[Any, bytes]]:
        raise NotImplementedError

    def close(self) -> None:
        for s in self.fileno_list():
            try:
                s.close()
            except OSError:
                pass


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def _check_exposure(host: str, allow_remote: bool) -> None:
    """Loopback by default: a wider bind or peer is an explicit choice (``allow_remote``)."""
    if not allow_remote and not _is_loopback(host):
        raise AddressError(f"host {host!r} is not a loopback address; the simulator listens on loopback only "
                           "unless --allow-remote is given")


class _UdpLink(_Link):
    def __init__(self, kind: str, host: str, port: int, allow_remote: bool = False) -> None:
        _check_exposure(host, allow_remote)
        self.kind = kind
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.peers: collections.OrderedDict = collections.OrderedDict()
        if kind == "udpin":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
        else:
            self.dest = (socket.gethostbyname(host), port)
            self.peers[self.dest] = True
            # bind the sending socket too: unbound, the kernel would give it 0.0.0.0 and
            # anyone on the network could send it commands (PARAM_SET) through its port
            self.sock.bind(("127.0.0.1" if _is_loopback(host) else "0.0.0.0", 0))
        self.sock.setblocking(False)
        self.local_address = self.sock.getsockname() if kind == "udpin" else None

    def fileno_list(self):
        return [self.sock]

    def send(self, data: bytes) -> int:
        sent = 0
        for peer in list(self.peers):
            try:
                self.sock.sendto(data, peer)
                sent += 1
            except (BlockingIOError, InterruptedError):
                pass  # buffer full: UDP drops, as a radio would
            except OSError as exc:
                if exc.errno not in (errno.ECONNREFUSED, errno.ENETUNREACH, errno.EHOSTUNREACH):
                    log.debug("udp send to %s: %s", peer, exc)
        return sent

    def recv(self):
        out = []
        for _ in range(256):
            try:
                data, peer = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable surfaces here on Linux
                continue
            if self.kind == "udpin" and peer not in self.peers:
                self.peers[peer] = True
                while len(self.peers) > self.max_peers:
                    self.peers.popitem(last=False)
            out.append((peer, data))
        return out


class _TcpLink(_Link):
    def __init__(self, kind: str, host: str, port: int, allow_remote: bool = False) -> None:
        _check_exposure(host, allow_remote)
        self.kind = kind
        self.addr = (host, port)
        self.clients: dict[socket.socket, Any] = {}
        self._out: dict[socket.socket, bytearray] = {}
        self.server: socket.socket | None = None
        self._next_connect = 0.0
        if kind == "tcpin":
            self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.server.bind(self.addr)
            self.server.listen(4)
            self.server.setblocking(False)
            self.local_address = self.server.getsockname()
        else:
            self.local_address = None
            self._try_connect()

    def _try_connect(self) -> None:
        now = time.monotonic()
        if self.clients or now < self._next_connect:
            return
        self._next_connect = now + 1.0
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.settimeout(0.2)
        try:
            s.connect(self.addr)
        except OSError:
            s.close()
            return
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.clients[s] = self.addr

    def fileno_list(self):
        return ([self.server] if self.server else []) + list(self.clients)

    def _drop(self, s: socket.socket) -> None:
        self.clients.pop(s, None)
        self._out.pop(s, None)
        try:
            s.close()
        except OSError:
            pass

    def send(self, data: bytes) -> int:
        if self.kind == "tcp":
            self._try_connect()
        sent = 0
        for s in list(self.clients):
            buf = self._out.setdefault(s, bytearray())
            buf += data
            try:
                n = s.send(buf)  # non-blocking: keep the rest for the next send (no torn packets)
                del buf[:n]
                sent += 1
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(s)
                continue
            if len(buf) > (1 << 20):  # a reader that stopped reading: let it go
                self._drop(s)
        return sent

    def recv(self):
        out = []
        if self.server is not None:
            while True:
                try:
                    c, peer = self.server.accept()
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                c.setblocking(False)
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.clients[c] = peer
                while len(self.clients) > self.max_peers:
                    self._drop(next(iter(self.clients)))
        elif not self.clients:
            self._try_connect()
        for s, peer in list(self.clients.items()):
            try:
                data = s.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                self._drop(s)
                continue
            if not data:
                self._drop(s)
                continue
            out.append((peer, data))
        return out


def open_link(address: str, *, allow_remote: bool = False) -> _Link:
    """Open the transport for a pymavlink-style address (see module doc).

    Loopback only unless ``allow_remote``: a non-loopback host is refused."""
    kind, host, port = parse_address(address)
    try:
        if kind.startswith("udp"):
            return _UdpLink(kind, host, port, allow_remote)
        return _TcpLink(kind, host, port, allow_remote)
    except OSError as exc:
        raise AddressError(f"address {address!r}: {exc}") from exc
