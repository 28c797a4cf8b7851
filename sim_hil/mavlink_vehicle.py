"""The simulated vehicle as a MAVLink 2 endpoint with a PX4 identity (pymavlink).

:class:`MavlinkVehicle` wraps a :class:`sim_hil.simulation.Simulation` and
speaks MAVLink 2 over UDP or TCP as system 1 / component 1, so MAVSDK 4.x,
QGroundControl or pymavlink's ``mavutil`` treat it as a PX4 autopilot.

Addresses (pymavlink spelling):
    ``udpout:HOST:PORT``  send to HOST:PORT (MAVSDK listens with ``udpin://HOST:PORT``),
                          answer whoever sends back to our ephemeral port;
    ``udpin:HOST:PORT``   (or ``udp:``) listen; reply to every peer heard from;
    ``tcpin:HOST:PORT``   TCP server (MAVSDK ``tcpout://HOST:PORT`` connects);
    ``tcp:HOST:PORT``     TCP client, reconnecting every second until it connects.

Protocol coverage:
    telemetry streams at PX4's normal-mode default rates (:data:`DEFAULT_RATES_HZ`,
    simulated time), changeable with MAV_CMD_SET_MESSAGE_INTERVAL, built from
    ``Simulation.measure()`` (a sensor dropout, None, silences its streams);
    HEARTBEAT additionally at least once per wall second when paced, so a
    slow-running sim keeps MAVSDK's link alive; parameter protocol v1 (PX4
    bytewise INT32 encoding, echo of the stored value after PARAM_SET, also
    when refused); COMMAND_LONG / COMMAND_INT with COMMAND_ACK (a retried
    command with side effects is answered from a cache, never executed twice);
    ESC_INFO / ESC_STATUS from :mod:`sim_hil.mavlink_messages`; mission protocol (upload, download, clear,
    set current, MISSION_CURRENT, MISSION_ITEM_REACHED); offboard through
    SET_POSITION_TARGET_LOCAL_NED (OFFBOARD refused until a setpoint arrived;
    PX4's offboard-loss failsafe: no setpoint for COM_OF_LOSS_T wall seconds ->
    HOLD); TIMESYNC (answers requests, sends its own at 1 Hz).

Battery convention: BATTERY_STATUS ``id`` 0 is the main battery (bus voltage,
current positive = discharging, MAVLink's convention; ``battery_remaining`` from
the state of charge).  ``id`` 1 is the PV array / MPPT seen as a second
"battery" (PX4's second battery instance, BAT2): ``current_battery`` is MINUS the
MPPT output current into the bus (Eq. 16's I_PV, the state's ``pv_current_a``),
so it is negative while the array charges the bus; ``voltages[0]`` is the
array-side PV voltage (``pv_voltage_v``), ``temperature`` the cell temperature,
``battery_remaining`` = -1 (not a store), ``battery_function`` =
MAV_BATTERY_FUNCTION_UNKNOWN, ``charge_state`` = CHARGING while it delivers
current.  Without a PV sensor in the scenario (``pv_current_a`` None) id 1 is
not sent.  Voltages over 65.534 V spill into ``voltages[1]`` as the spec says.

Robustness: every datagram or stream chunk goes through pymavlink's parser in
robust mode; bad bytes, unknown ids, messages for other systems and
unexpected messages are counted in :attr:`MavlinkVehicle.stats` and ignored;
an exception inside a handler is counted (``rx_handler_errors``) and never
leaves the loop.

Time: ``time_boot_ms`` / ``time_usec`` are simulated time since the sim's
start.  ``lockstep=True`` steps the plant as fast as possible (deterministic
telemetry schedule in sim time); otherwise the loop is paced so that
sim time = speed x wall time.  ``tlog_path`` records every sent and received
message as .tlog (8-byte big-endian microseconds since the Unix epoch, then the
raw packet; timestamps are ``tlog_epoch_s`` + sim time, readable by
``mavutil.mavlink_connection(path)``).
"""
from __future__ import annotations

import collections
import errno
import ipaddress
import logging
import math
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from pymavlink.dialects.v20 import common as mavlink2

from flightsw.control.mission_plan import MissionRawItem
from sim_hil import mavlink_messages as extra_msgs

log = logging.getLogger(__name__)

m2 = mavlink2
SYSTEM_ID = 1
COMPONENT_ID = 1

# ---------------------------------------------------------------------------
# PX4 identity
# ---------------------------------------------------------------------------
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6

#: simulator mode name -> PX4 (main, sub) custom mode
SIM_MODE_TO_PX4: dict[str, tuple[int, int]] = {
    "TAKEOFF": (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
    "HOLD": (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    "MISSION": (PX4_MAIN_AUTO, PX4_AUTO_MISSION),
    "LAND": (PX4_MAIN_AUTO, PX4_AUTO_LAND),
    "RTL": (PX4_MAIN_AUTO, PX4_AUTO_RTL),
    "OFFBOARD": (PX4_MAIN_OFFBOARD, 0),
}
PX4_TO_SIM_MODE: dict[tuple[int, int], str] = {v: k for k, v in SIM_MODE_TO_PX4.items()}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (int(main) << 16) | (int(sub) << 24)


def px4_mode_from_custom(custom_mode: int) -> tuple[int, int]:
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


#: PX4 v1.14 "normal" link-mode default stream rates [Hz of simulated time].
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "BATTERY_STATUS": 0.5,
    "ATTITUDE": 15.0,
    "ATTITUDE_QUATERNION": 10.0,  # PX4 streams it in onboard mode; cheap and MAVSDK uses it
    "LOCAL_POSITION_NED": 1.0,
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 0.5,
    "EXTENDED_SYS_STATE": 1.0,
    "SERVO_OUTPUT_RAW": 1.0,
    "ACTUATOR_OUTPUT_STATUS": 1.0,
    "ESC_INFO": 1.0,
    "ESC_STATUS": 1.0,
    "MISSION_CURRENT": 1.0,
    "TIMESYNC": 1.0,  # PX4 uses 10 Hz; 1 Hz keeps the shared test machines quiet
}

MSG_ID_BY_NAME: dict[str, int] = {
    "HEARTBEAT": m2.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": m2.MAVLINK_MSG_ID_SYS_STATUS,
    "BATTERY_STATUS": m2.MAVLINK_MSG_ID_BATTERY_STATUS,
    "ATTITUDE": m2.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": m2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": m2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "GPS_RAW_INT": m2.MAVLINK_MSG_ID_GPS_RAW_INT,
    "HOME_POSITION": m2.MAVLINK_MSG_ID_HOME_POSITION,
    "EXTENDED_SYS_STATE": m2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "SERVO_OUTPUT_RAW": m2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "ACTUATOR_OUTPUT_STATUS": m2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
    "ESC_INFO": extra_msgs.MAVLINK_MSG_ID_ESC_INFO,
    "ESC_STATUS": extra_msgs.MAVLINK_MSG_ID_ESC_STATUS,
    "MISSION_CURRENT": m2.MAVLINK_MSG_ID_MISSION_CURRENT,
    "TIMESYNC": m2.MAVLINK_MSG_ID_TIMESYNC,
    "AUTOPILOT_VERSION": m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}
MSG_NAME_BY_ID = {v: k for k, v in MSG_ID_BY_NAME.items()}

#: AUTOPILOT_VERSION.capabilities (what PX4 announces, minus FTP and terrain we lack)
CAPABILITIES = (
    m2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | m2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | m2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | m2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | m2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | m2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | m2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
#: PX4 version encoding major<<24 | minor<<16 | patch<<8 | type (255 = release): v1.14.0
FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255

SENSORS = (
    m2.MAV_SYS_STATUS_SENSOR_3D_GYRO | m2.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | m2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m2.MAV_SYS_STATUS_SENSOR_GPS
    | m2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | m2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | m2.MAV_SYS_STATUS_SENSOR_YAW_POSITION | m2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | m2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | m2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | m2.MAV_SYS_STATUS_AHRS | m2.MAV_SYS_STATUS_SENSOR_BATTERY | m2.MAV_SYS_STATUS_PREARM_CHECK
)

EARTH_RADIUS_M = 6378137.0

UINT16_MAX = 65535
INT16_MAX = 32767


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


# ---------------------------------------------------------------------------
# .tlog writer
# ---------------------------------------------------------------------------
class TlogWriter:
    """MAVProxy/QGC .tlog: per message an 8-byte big-endian timestamp [us since
    the Unix epoch] followed by the raw MAVLink packet bytes."""

    def __init__(self, path, *, epoch_s: float | None = None) -> None:
        self.path = str(path)
        self._f = open(self.path, "wb")
        self.epoch_us = int((time.time() if epoch_s is None else epoch_s) * 1e6)
        self.count = 0

    def write(self, t_s: float, packet: bytes) -> None:
        self._f.write(struct.pack(">Q", self.epoch_us + int(round(t_s * 1e6))))
        self._f.write(packet)
        self.count += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------
def encode_param_value(value: float, is_int: bool) -> float:
    """PX4 bytewise encoding: an INT32 travels as the float with the same 4 bytes."""
    if is_int:
        return struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
    return float(value)


def decode_param_value(raw: float, param_type: int) -> float:
    """Inverse of :func:`encode_param_value` for an incoming PARAM_SET."""
    b = struct.pack("<f", raw)
    if param_type == m2.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", b)[0])
    if param_type == m2.MAV_PARAM_TYPE_UINT32:
        return float(struct.unpack("<I", b)[0])
    if param_type in (m2.MAV_PARAM_TYPE_INT8, m2.MAV_PARAM_TYPE_INT16):
        return float(struct.unpack("<i", b)[0])
    if param_type in (m2.MAV_PARAM_TYPE_UINT8, m2.MAV_PARAM_TYPE_UINT16):
        return float(struct.unpack("<I", b)[0])
    return float(raw)


def _finite(x, default=0.0) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return default
    return x if math.isfinite(x) else default


def _clamp_int(x, lo, hi, default):
    try:
        v = float(x)
    except (TypeError, ValueError):
        return default
    if not math.isfinite(v):
        return default
    return int(max(lo, min(hi, round(v))))


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """ZYX Euler angles [rad] -> quaternion [w, x, y, z] (MAVLink convention)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


@dataclass
class _Stream:
    name: str
    interval_s: float | None  # None = disabled
    default_interval_s: float | None
    next_t_s: float = 0.0


@dataclass
class _Upload:
    peer: tuple[int, int]
    mission_type: int
    count: int
    items: list = field(default_factory=list)
    next_seq: int = 0
    last_request_wall: float = 0.0
    retries: int = 0


#: commands without side effects on the vehicle: a repeat is simply executed again
#: (so a retried REQUEST_MESSAGE gets its message)
_READ_ONLY_COMMANDS = {
    m2.MAV_CMD_REQUEST_MESSAGE, m2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, m2.MAV_CMD_GET_HOME_POSITION,
    m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAV_CMD_GET_MESSAGE_INTERVAL,
}

MISSION_NAV_COMMANDS = {
    m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_CMD_NAV_LOITER_UNLIM, m2.MAV_CMD_NAV_LOITER_TIME,
    m2.MAV_CMD_NAV_RETURN_TO_LAUNCH, m2.MAV_CMD_NAV_LAND, m2.MAV_CMD_NAV_TAKEOFF,
}
MISSION_DO_COMMANDS = {m2.MAV_CMD_DO_CHANGE_SPEED}
MISSION_FRAMES = {
    m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, m2.MAV_FRAME_GLOBAL_INT,
    m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_FRAME_LOCAL_NED, m2.MAV_FRAME_MISSION,
}


# One mission item exactly as uploaded (MISSION_ITEM_INT fields): flightsw's own type.
RawMissionItem = MissionRawItem


# ---------------------------------------------------------------------------
# The endpoint
# ---------------------------------------------------------------------------
class MavlinkVehicle:
    """A :class:`~sim_hil.simulation.Simulation` behind a PX4-like MAVLink 2 endpoint.

    Args:
        sim: the plant + autopilot emulation (``step()``, ``measure()``, ...).
        address: pymavlink-style address, e.g. ``"udpout:127.0.0.1:14540"``.
        speed: sim seconds per wall second when paced (ignored in lockstep).
        lockstep: step as fast as possible instead of pacing.
        tlog_path: write every sent and received message to this .tlog file.
        tlog_epoch_s: Unix time of sim t = 0 in the tlog (default: wall clock at start).
        rates_hz: overrides of :data:`DEFAULT_RATES_HZ` (0 disables a stream).
        home: (lat_deg, lon_deg, alt_amsl_m) of the local NED origin (default: the sim's ``home``).
        can_feed: optional :class:`sim_hil.can_feed.CanFeed`; ``send(state)`` every
            ``can_feed.period_s`` of sim time (else at ``can_rate_hz``).
        can_rate_hz: PV/battery CAN frame rate [Hz of sim time] for a feed without ``period_s``.
        step_hook: optional callable(vehicle) after every sim step (truth logging).
        allow_remote: accept a non-loopback host (refused by default: the
            simulated vehicle takes PARAM_SET and commands from its peers).
    """

    def __init__(self, sim, address: str, *, speed: float = 1.0, lockstep: bool = False,
                 tlog_path=None, tlog_epoch_s: float | None = None,
                 rates_hz: dict[str, float] | None = None,
                 home: tuple[float, float, float] | None = None,
                 can_feed=None, can_rate_hz: float = 5.0, step_hook: Callable[["MavlinkVehicle"], None] | None = None,
                 allow_remote: bool = False) -> None:
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed: must be a positive number, got {speed!r}")
        rates = dict(DEFAULT_RATES_HZ)
        for name, hz in (rates_hz or {}).items():
            if name not in rates:
                raise ValueError(f"rates_hz: unknown stream {name!r}; known: {sorted(rates)}")
            if not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz >= 0):
                raise ValueError(f"rates_hz[{name!r}]: must be >= 0 Hz, got {hz!r}")
            rates[name] = float(hz)
        self.sim = sim
        self.address = address
        self.speed = float(speed)
        self.lockstep = bool(lockstep)
        self.home_lat_deg, self.home_lon_deg, self.home_alt_m = (float(h) for h in (home or sim.home))
        self.can_feed = can_feed
        if not (isinstance(can_rate_hz, (int, float)) and can_rate_hz > 0):
            raise ValueError(f"can_rate_hz: must be > 0, got {can_rate_hz!r}")
        # the feed's own period when it has one (CanFeed(rate_hz=...)); measure() only then
        self._can_interval_s = float(getattr(can_feed, "period_s", 1.0 / float(can_rate_hz)))
        self._can_next_t_s = float(sim.t_s)
        self.step_hook = step_hook
        self.stats: collections.Counter = collections.Counter()
        self.rx_by_type: collections.Counter = collections.Counter()
        self.tx_by_type: collections.Counter = collections.Counter()
        self.link = open_link(address, allow_remote=allow_remote)
        self.local_address = self.link.local_address
        self.mav = m2.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self._parsers: dict[Any, Any] = {}
        self.tlog = TlogWriter(tlog_path, epoch_s=tlog_epoch_s) if tlog_path else None
        self._streams: dict[str, _Stream] = {}
        for name, hz in rates.items():
            iv = 1.0 / hz if hz > 0 else None
            self._streams[name] = _Stream(name, iv, iv, next_t_s=float(sim.t_s))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._state = None
        self._state_t = None
        self._last_hb_wall = 0.0
        self._cmd_cache: dict[tuple, tuple] = {}
        self._upload: _Upload | None = None
        self.missions: dict[int, list[RawMissionItem]] = {0: [], 1: [], 2: []}
        self.mission_current_seq = 0
        self._last_reported_current = -1
        self._reached_sent: set[int] = set()
        self.last_setpoint_t_s: float | None = None
        self._last_setpoint_wall: float | None = None
        self._esc_counter = 0
        self._wall0 = None
        self._sim0 = None
        self.lag_s = 0.0
        self.boot_offset_s = 0.0         # sim time of the last reboot: time_boot_ms counts from it
        self.named_values: collections.Counter = collections.Counter()
        self._silent_until = 0.0

    # ------------------------------------------------------------------ time
    @property
    def t_s(self) -> float:
        return float(self.sim.t_s)

    def _boot_ms(self) -> int:
        return int((self.t_s - self.boot_offset_s) * 1000.0) & 0xFFFFFFFF

    def _boot_us(self) -> int:
        return int((self.t_s - self.boot_offset_s) * 1e6)

    def reboot(self, silence_s: float = 1.0) -> None:
        """The autopilot restarts (a fault to inject, or MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN on the
        ground): silent for ``silence_s`` of wall time, then its clock (time_boot_ms) starts
        again at zero.  Parameters persist, as PX4's do; the plant flies on."""
        self._silent_until = time.monotonic() + float(silence_s)
        self.boot_offset_s = self.t_s
        self.stats["reboots"] += 1

    # ----------------------------------------------------------------- output
    def send(self, msg) -> None:
        """Pack with our sequence number, send on every peer, log to the tlog."""
        if self._silent_until and time.monotonic() < self._silent_until:
            return  # rebooting
        try:
            buf = msg.pack(self.mav)
        except Exception as exc:  # a value out of range for its field: count, never raise
            self.stats["tx_pack_errors"] += 1
            log.debug("pack %s: %s", msg.get_type(), exc)
            return
        self.mav.seq = (self.mav.seq + 1) % 256
        self.link.send(buf)
        self.stats["tx_messages"] += 1
        self.stats["tx_bytes"] += len(buf)
        self.tx_by_type[msg.get_type()] += 1
        if self.tlog is not None:
            self.tlog.write(self.t_s, buf)

    # ------------------------------------------------------------ sim access
    def state(self):
        """The measured vehicle state for this sim step (one measure() per step)."""
        t = self.sim.t_s
        if self._state is None or self._state_t != t:
            self._state = self.sim.measure()
            self._state_t = t
        return self._state

    def _invalidate(self) -> None:
        """Input changed the sim (arm, mode, param): rebuild the state on next use.

        Safe for determinism: the sim draws its sensor noise once per step."""
        self._state = None

    def _armed(self) -> bool:
        return bool(self.state().armed)

    def _mode(self) -> str:
        return str(self.state().mode)

    def _landed_state(self) -> int:
        s = self.state()
        if s.landed:
            return m2.MAV_LANDED_STATE_ON_GROUND
        if s.mode == "TAKEOFF":
            return m2.MAV_LANDED_STATE_TAKEOFF
        if s.mode == "LAND":
            return m2.MAV_LANDED_STATE_LANDING
        return m2.MAV_LANDED_STATE_IN_AIR

    def _ned_to_global(self, n: float, e: float, d: float) -> tuple[int, int, float]:
        lat = self.home_lat_deg + math.degrees(n / EARTH_RADIUS_M)
        lon = self.home_lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(self.home_lat_deg))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), self.home_alt_m - d

    def _global_to_ned(self, lat_e7: int, lon_e7: int) -> tuple[float, float]:
        n = math.radians(lat_e7 * 1e-7 - self.home_lat_deg) * EARTH_RADIUS_M
        e = math.radians(lon_e7 * 1e-7 - self.home_lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.home_lat_deg))
        return n, e

    # ------------------------------------------------------------- telemetry
    def _rotor_count(self) -> int:
        try:
            return int(self.sim.vehicle.rotors.count)
        except AttributeError:
            return 4

    def _mav_type(self) -> int:
        return {3: m2.MAV_TYPE_TRICOPTER, 4: m2.MAV_TYPE_QUADROTOR, 6: m2.MAV_TYPE_HEXAROTOR,
                8: m2.MAV_TYPE_OCTOROTOR}.get(self._rotor_count(), m2.MAV_TYPE_QUADROTOR)

    def _heartbeat(self):
        main, sub = SIM_MODE_TO_PX4.get(self._mode(), (PX4_MAIN_POSCTL, 0))
        base = (m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m2.MAV_MODE_FLAG_STABILIZE_ENABLED
                | m2.MAV_MODE_FLAG_GUIDED_ENABLED)
        if main in (PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD):
            base |= m2.MAV_MODE_FLAG_AUTO_ENABLED
        armed = self._armed()
        if armed:
            base |= m2.MAV_MODE_FLAG_SAFETY_ARMED
        status = m2.MAV_STATE_ACTIVE if armed else m2.MAV_STATE_STANDBY
        return m2.MAVLink_heartbeat_message(self._mav_type(), m2.MAV_AUTOPILOT_PX4, base,
                                            px4_custom_mode(main, sub), status, 3)

    def _battery_main(self, s):
        v = _finite(s.battery_voltage_v)
        i = s.battery_current_a
        rem = s.battery_remaining_frac
        charge = m2.MAV_BATTERY_CHARGE_STATE_OK
        if i is not None and i < 0:
            charge = m2.MAV_BATTERY_CHARGE_STATE_CHARGING
        elif rem is not None and rem < 0.07:
            charge = m2.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif rem is not None and rem < 0.15:
            charge = m2.MAV_BATTERY_CHARGE_STATE_LOW
        consumed = s.battery_consumed_ah
        return m2.MAVLink_battery_status_message(
            0, m2.MAV_BATTERY_FUNCTION_ALL, m2.MAV_BATTERY_TYPE_LION, INT16_MAX, _cells_mv(v),
            _clamp_int(i * 100.0, -32768, 32767, -1) if i is not None else -1,
            _clamp_int(consumed * 1000.0, 0, 2**31 - 1, -1) if consumed is not None else -1,
            -1, _clamp_int(rem * 100.0, 0, 100, -1) if rem is not None else -1, 0, charge, [0, 0, 0, 0], 0, 0)

    def _battery_pv(self, s):
        """PV/MPPT as BATTERY_STATUS id 1: voltages[0] = array voltage, current = -I_PV (into the bus)."""
        v = _finite(s.pv_voltage_v)
        i = _finite(s.pv_current_a)
        tc = getattr(s, "cell_temp_c", None)
        temp = _clamp_int(tc * 100.0, -32767, 32766, INT16_MAX) if tc is not None else INT16_MAX
        charge = m2.MAV_BATTERY_CHARGE_STATE_CHARGING if i > 0 else m2.MAV_BATTERY_CHARGE_STATE_OK
        return m2.MAVLink_battery_status_message(
            1, m2.MAV_BATTERY_FUNCTION_UNKNOWN, m2.MAV_BATTERY_TYPE_UNKNOWN, temp, _cells_mv(v),
            _clamp_int(-i * 100.0, -32768, 32767, -1), -1, -1, -1, 0, charge, [0, 0, 0, 0], 0, 0)

    def _sys_status(self, s):
        v, i, rem = s.battery_voltage_v, s.battery_current_a, s.battery_remaining_frac
        rx_err = self.stats["rx_bad_data"]
        return m2.MAVLink_sys_status_message(
            SENSORS, SENSORS, SENSORS, 200,
            _clamp_int(v * 1000.0, 0, UINT16_MAX - 1, UINT16_MAX) if v is not None else UINT16_MAX,
            _clamp_int(i * 100.0, -32768, 32767, -1) if i is not None else -1,
            _clamp_int(rem * 100.0, 0, 100, -1) if rem is not None else -1,
            0, min(rx_err, UINT16_MAX), 0, 0, 0, 0)

    def _attitude(self, s):
        r, p, y = (_finite(a) for a in s.attitude_rpy_rad)
        w = [_finite(a) for a in (getattr(s, "body_rates_rad_s", None) or (0.0, 0.0, 0.0))]
        return m2.MAVLink_attitude_message(self._boot_ms(), r, p, y, *w)

    def _attitude_quaternion(self, s):
        r, p, y = (_finite(a) for a in s.attitude_rpy_rad)
        w = [_finite(a) for a in (getattr(s, "body_rates_rad_s", None) or (0.0, 0.0, 0.0))]
        return m2.MAVLink_attitude_quaternion_message(self._boot_ms(), *euler_to_quaternion(r, p, y), *w,
                                                      [0.0, 0.0, 0.0, 0.0])

    def _local_position(self, s):
        x, y, z = (_finite(a) for a in s.position_ned_m)
        vx, vy, vz = (_finite(a) for a in s.velocity_ned_m_s)
        return m2.MAVLink_local_position_ned_message(self._boot_ms(), x, y, z, vx, vy, vz)

    def _global_position(self, s):
        x, y, z = (_finite(a) for a in s.position_ned_m)
        vx, vy, vz = (_finite(a) for a in s.velocity_ned_m_s)
        lat, lon, alt = self._ned_to_global(x, y, z)
        yaw = _finite(s.attitude_rpy_rad[2])
        hdg = int(round(math.degrees(yaw) % 360.0 * 100)) % 36000
        return m2.MAVLink_global_position_int_message(
            self._boot_ms(), lat, lon, int(round(alt * 1000)), int(round(-z * 1000)),
            _clamp_int(vx * 100, -32768, 32767, 0), _clamp_int(vy * 100, -32768, 32767, 0),
            _clamp_int(vz * 100, -32768, 32767, 0), hdg)

    def _gps_raw(self, s):
        x, y, z = (_finite(a) for a in s.position_ned_m)
        vx, vy, _ = (_finite(a) for a in s.velocity_ned_m_s)
        lat, lon, alt = self._ned_to_global(x, y, z)
        cog = int(round(math.degrees(math.atan2(vy, vx)) % 360.0 * 100)) % 36000
        return m2.MAVLink_gps_raw_int_message(self._boot_us(), m2.GPS_FIX_TYPE_3D_FIX, lat, lon,
                                              int(round(alt * 1000)), 80, 120,
                                              _clamp_int(math.hypot(vx, vy) * 100, 0, UINT16_MAX - 1, 0), cog, 12)

    def _home_position(self):
        lat, lon, alt = self._ned_to_global(0.0, 0.0, 0.0)
        return m2.MAVLink_home_position_message(lat, lon, int(round(alt * 1000)), 0.0, 0.0, 0.0,
                                                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._boot_us())

    def _extended_sys_state(self):
        return m2.MAVLink_extended_sys_state_message(m2.MAV_VTOL_STATE_MC, self._landed_state())

    def _duties(self, s) -> list[float]:
        d = getattr(s, "motor_duty", None) or ()
        return [_finite(x) for x in d]

    def _servo_output_raw(self, s):
        pwm = [_clamp_int(1000 + 1000 * max(0.0, min(1.0, d)), 0, UINT16_MAX, 0) for d in self._duties(s)]
        pwm = (pwm + [0] * 16)[:16]
        return m2.MAVLink_servo_output_raw_message(self._boot_us() & 0xFFFFFFFF, 0, *pwm)

    def _actuator_output_status(self, s):
        d = self._duties(s)
        vals = [1000.0 + 1000.0 * max(0.0, min(1.0, x)) for x in d][:32]
        return m2.MAVLink_actuator_output_status_message(self._boot_us(), (1 << len(vals)) - 1,
                                                         (vals + [0.0] * 32)[:32])

    def _esc_groups(self, n):
        return range(0, max(n, 1), 4)

    def _esc_info(self, s):
        n = self._rotor_count()
        self._esc_counter = (self._esc_counter + 1) & 0xFFFF
        out = []
        for idx in self._esc_groups(n):
            k = min(4, n - idx)
            out.append(extra_msgs.MAVLink_esc_info_message(
                idx, self._boot_us(), self._esc_counter, n, extra_msgs.ESC_CONNECTION_TYPE_CAN,
                (1 << k) - 1, [0, 0, 0, 0], [0, 0, 0, 0], [INT16_MAX] * 4))
        return out

    def _esc_status(self, s):
        n = self._rotor_count()
        w = [_finite(x) for x in (getattr(s, "rotor_speed_rad_s", None) or ())]
        cur = [_finite(x) for x in (getattr(s, "esc_current_a", None) or ())]
        v = _finite(getattr(s, "esc_voltage_v", None), _finite(s.battery_voltage_v))
        out = []
        for idx in self._esc_groups(n):
            rpm = [_clamp_int(x * 60.0 / (2 * math.pi), -2**31, 2**31 - 1, 0) for x in w[idx:idx + 4]]
            cc = cur[idx:idx + 4]
            k = min(4, n - idx)
            out.append(extra_msgs.MAVLink_esc_status_message(
                idx, self._boot_us(), (rpm + [0] * 4)[:4], ([v] * k + [0.0] * 4)[:4], (cc + [0.0] * 4)[:4]))
        return out

    def _mission_current(self):
        total = len(self.missions[0])
        if total == 0:
            state = m2.MISSION_STATE_NO_MISSION
        elif self._mission_finished():
            state = m2.MISSION_STATE_COMPLETE
        elif self._mode() == "MISSION":
            state = m2.MISSION_STATE_ACTIVE
        else:
            state = m2.MISSION_STATE_NOT_STARTED if self.mission_current_seq == 0 else m2.MISSION_STATE_PAUSED
        return m2.MAVLink_mission_current_message(self.mission_current_seq, total, state,
                                                  1 if self._mode() == "MISSION" else 0)

    def _timesync_request(self):
        return m2.MAVLink_timesync_message(0, int(self.t_s * 1e9))

    def _autopilot_version(self):
        return m2.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011,
            0x53494D48494C0001)

    #: streams -> VehicleState fields they need (a sensor dropout, None, silences the stream)
    _NEEDS = {
        "SYS_STATUS": (), "BATTERY_STATUS": ("battery_voltage_v",),
        "ATTITUDE": ("attitude_rpy_rad",), "ATTITUDE_QUATERNION": ("attitude_rpy_rad",),
        "LOCAL_POSITION_NED": ("position_ned_m", "velocity_ned_m_s"),
        "GLOBAL_POSITION_INT": ("position_ned_m", "velocity_ned_m_s", "attitude_rpy_rad"),
        "GPS_RAW_INT": ("position_ned_m", "velocity_ned_m_s"),
        "SERVO_OUTPUT_RAW": ("motor_duty",), "ACTUATOR_OUTPUT_STATUS": ("motor_duty",),
        "ESC_INFO": (), "ESC_STATUS": ("rotor_speed_rad_s",),
    }

    def _build(self, name: str) -> list:
        if name == "HEARTBEAT":
            return [self._heartbeat()]
        if name == "HOME_POSITION":
            return [self._home_position()]
        if name == "EXTENDED_SYS_STATE":
            return [self._extended_sys_state()]
        if name == "MISSION_CURRENT":
            return [self._mission_current()]
        if name == "TIMESYNC":
            return [self._timesync_request()]
        if name == "AUTOPILOT_VERSION":
            return [self._autopilot_version()]
        s = self.state()
        if any(getattr(s, f, None) is None for f in self._NEEDS[name]):
            self.stats["tx_skipped_no_sensor"] += 1
            return []
        if name == "SYS_STATUS":
            return [self._sys_status(s)]
        if name == "BATTERY_STATUS":
            out = [self._battery_main(s)]
            if s.pv_current_a is not None:  # no PV monitor in the scenario: no id 1
                out.append(self._battery_pv(s))
            return out
        if name == "ATTITUDE":
            return [self._attitude(s)]
        if name == "ATTITUDE_QUATERNION":
            return [self._attitude_quaternion(s)]
        if name == "LOCAL_POSITION_NED":
            return [self._local_position(s)]
        if name == "GLOBAL_POSITION_INT":
            return [self._global_position(s)]
        if name == "GPS_RAW_INT":
            return [self._gps_raw(s)]
        if name == "SERVO_OUTPUT_RAW":
            return [self._servo_output_raw(s)]
        if name == "ACTUATOR_OUTPUT_STATUS":
            return [self._actuator_output_status(s)]
        if name == "ESC_INFO":
            return self._esc_info(s)
        if name == "ESC_STATUS":
            return self._esc_status(s)
        raise KeyError(name)

    def emit(self, name: str) -> None:
        """Send one instance of stream ``name`` now (also used for REQUEST_MESSAGE)."""
        try:
            msgs = self._build(name)
        except Exception as exc:  # a malformed state must not stop the link
            self.stats["tx_build_errors"] += 1
            log.debug("build %s: %s", name, exc)
            return
        for msg in msgs:
            self.send(msg)

    def _send_due_telemetry(self) -> None:
        t = self.t_s
        for st in self._streams.values():
            if st.interval_s is None or t + 1e-9 < st.next_t_s:
                continue
            self.emit(st.name)
            # next slot on the grid; skip missed slots instead of bursting
            st.next_t_s += st.interval_s
            if st.next_t_s <= t:
                st.next_t_s = t + st.interval_s
            if st.name == "HEARTBEAT":
                self._last_hb_wall = time.monotonic()
        # paced runs slower than real time: keep MAVSDK's link alive in wall time (not in
        # lockstep, whose output must depend on sim time only)
        if not self.lockstep and time.monotonic() - self._last_hb_wall > 1.0:
            self.emit("HEARTBEAT")
            self._last_hb_wall = time.monotonic()

    def set_message_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, else period [us]."""
        name = MSG_NAME_BY_ID.get(int(msg_id))
        if name is None or name not in self._streams:
            return m2.MAV_RESULT_UNSUPPORTED
        st = self._streams[name]
        if interval_us < 0:
            st.interval_s = None
        elif interval_us == 0:
            st.interval_s = st.default_interval_s
        else:
            st.interval_s = max(interval_us * 1e-6, 1e-3)  # cap at 1 kHz of sim time
        st.next_t_s = self.t_s
        return m2.MAV_RESULT_ACCEPTED

    def message_interval_us(self, name: str) -> int:
        st = self._streams[name]
        return -1 if st.interval_s is None else int(round(st.interval_s * 1e6))

    # ----------------------------------------------------------------- input
    def poll(self) -> int:
        """Read and handle everything waiting on the link; returns messages handled."""
        n = 0
        try:
            chunks = self.link.recv()
        except Exception as exc:  # socket trouble is counted, the loop goes on
            self.stats["rx_socket_errors"] += 1
            log.debug("recv: %s", exc)
            return 0
        for peer, data in chunks:
            self.stats["rx_packets"] += 1
            self.stats["rx_bytes"] += len(data)
            n += self.feed(data, peer)
        self._service_upload()
        return n

    def feed(self, data: bytes, peer: Any = None) -> int:
        """Parse raw bytes from ``peer`` and handle the messages (public for tests/replay)."""
        parser = self._parsers.get(peer)
        if parser is None:
            parser = m2.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
            parser.robust_parsing = True
            if len(self._parsers) > 32:
                self._parsers.clear()
            self._parsers[peer] = parser
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some garbage even in robust mode
            self.stats["rx_bad_data"] += 1
            self._parsers.pop(peer, None)
            log.debug("parse: %s", exc)
            return 0
        handled = 0
        for msg in msgs:
            handled += self._dispatch(msg)
        return handled

    def _dispatch(self, msg) -> int:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.stats["rx_bad_data"] += 1
            return 0
        if mtype == "UNKNOWN" or isinstance(msg, m2.MAVLink_unknown):
            self.stats["rx_unknown_msgid"] += 1
            return 0
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (SYSTEM_ID, COMPONENT_ID):
            self.stats["rx_own_echo"] += 1  # our own packets echoed by a broadcast link
            return 0
        self.stats["rx_messages"] += 1
        self.rx_by_type[mtype] += 1
        if self.tlog is not None:
            self.tlog.write(self.t_s, bytes(msg.get_msgbuf()))
        tsys = getattr(msg, "target_system", None)
        tcomp = getattr(msg, "target_component", None)
        if (tsys is not None and tsys not in (0, SYSTEM_ID)) or (tcomp is not None and tcomp not in (0, COMPONENT_ID)):
            self.stats["rx_not_for_us"] += 1
            return 0
        handler = self._handlers.get(mtype)
        if handler is None:
            if mtype not in ("HEARTBEAT", "PARAM_VALUE", "COMMAND_ACK", "STATUSTEXT", "SYSTEM_TIME"):
                self.stats["rx_unexpected"] += 1
            return 1
        try:
            handler(self, msg, src)
        except Exception as exc:  # malformed field values: count, keep flying
            self.stats["rx_handler_errors"] += 1
            log.debug("handler %s: %s", mtype, exc, exc_info=True)
        return 1

    # ----- params
    def _param_names(self) -> list[str]:
        return self.sim.params.names()

    def _param_is_int(self, name: str) -> bool:
        return self.sim.params.param_type(name) == "INT32"

    def _send_param(self, name: str, index: int | None = None, count: int | None = None) -> None:
        names = self._param_names()
        if index is None:
            index = names.index(name)
        is_int = self._param_is_int(name)
        value = self.sim.get_param(name)
        self.send(m2.MAVLink_param_value_message(
            name.encode("ascii"), encode_param_value(value, is_int),
            m2.MAV_PARAM_TYPE_INT32 if is_int else m2.MAV_PARAM_TYPE_REAL32,
            len(names) if count is None else count, index))

    def _on_param_request_list(self, msg, src) -> None:
        names = self._param_names()
        for i, name in enumerate(names):
            self._send_param(name, i, len(names))

    def _on_param_request_read(self, msg, src) -> None:
        names = self._param_names()
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self.stats["param_unknown"] += 1
                return
            name = names[msg.param_index]
        else:
            name = _param_id(msg.param_id)
            if name not in names:
                self.stats["param_unknown"] += 1  # PX4 stays silent for unknown names
                return
        self._send_param(name)

    def _on_named_value_float(self, msg, src) -> None:
        """A companion's report (flightsw's P_non, U_bound, I_PV): counted by name, for the tests."""
        name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
        self.named_values[name.rstrip("\x00")] += 1

    def _on_param_set(self, msg, src) -> None:
        name = _param_id(msg.param_id)
        names = self._param_names()
        if name not in names:
            self.stats["param_unknown"] += 1
            return
        value = decode_param_value(msg.param_value, msg.param_type)
        ok = False
        try:
            ok = bool(self.sim.set_param(name, value))
        except (ValueError, TypeError) as exc:  # out of range or wrong type: echo the old value
            log.info("PARAM_SET %s=%r refused: %s", name, value, exc)
        self._invalidate()
        if not ok:
            self.stats["param_set_refused"] += 1
        self._send_param(name)  # echo: MAVSDK accepts only when value and type match
        for other in getattr(self.sim.params, "last_side_effects", ()):
            self._send_param(other)  # PX4 announces the parameters it changed itself

    # ----- commands
    def _ack(self, command: int, result: int, src, progress: int = 0) -> None:
        self.send(m2.MAVLink_command_ack_message(command, result, progress, 0, src[0], src[1]))

    def _on_command_long(self, msg, src) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg.command, params, src, msg.confirmation, frame=None)

    def _on_command_int(self, msg, src) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(msg.command, params, src, None, frame=msg.frame)

    def _command(self, command: int, params, src, confirmation, frame) -> None:
        key = (src, command)
        pkey = tuple(round(p, 6) if isinstance(p, float) and math.isfinite(p) else str(p) for p in params)
        cached = self._cmd_cache.get(key)
        now = time.monotonic()
        # MAVSDK resends an unacknowledged command (confirmation+1 on COMMAND_LONG);
        # answer the repeat from the cache so it never acts twice.
        if command not in _READ_ONLY_COMMANDS and cached is not None and cached[0] == pkey and (
                (confirmation is not None and confirmation > 0) or (confirmation is None and now - cached[2] < 1.0)):
            self.stats["cmd_duplicates"] += 1
            self._ack(command, cached[1], src)
            return
        after: list[Callable[[], None]] = []
        try:
            result = self._execute(command, params, frame, after)
        except (ValueError, TypeError, OverflowError) as exc:  # NaN / inf / junk in a param
            log.info("command %d refused: %s", command, exc)
            result = m2.MAV_RESULT_DENIED
        except Exception as exc:  # the sim failed: say so instead of staying silent
            self.stats["rx_handler_errors"] += 1
            log.warning("command %d failed: %s", command, exc)
            result = m2.MAV_RESULT_FAILED
        self._invalidate()
        self._cmd_cache[key] = (pkey, result, now)
        self.stats["cmd_" + _result_name(result)] += 1
        self._ack(command, result, src)
        for fn in after:  # messages PX4 sends after the ACK (REQUEST_MESSAGE replies)
            fn()

    def _execute(self, command: int, p, frame, after: list) -> int:
        sim = self.sim
        A, D, U = m2.MAV_RESULT_ACCEPTED, m2.MAV_RESULT_DENIED, m2.MAV_RESULT_UNSUPPORTED
        if command == m2.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                return A if (self._armed() or sim.arm()) else D
            if not self._armed():
                return A
            return A if sim.disarm() else D  # in the air: refused, as PX4 does
        if command == m2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and int(round(p[0])) == 1:
            if self._armed():
                return D  # PX4 refuses a reboot while armed
            after.append(self.reboot)
            return A
        if command == m2.MAV_CMD_NAV_TAKEOFF:
            alt = None
            if math.isfinite(p[6]):  # param7: AMSL altitude (MAVSDK sends home + MIS_TAKEOFF_ALT)
                rel = frame in (m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
                alt = float(p[6]) if rel else float(p[6]) - self.home_alt_m
                if alt <= 0.0:
                    alt = None  # below home: use MIS_TAKEOFF_ALT, as PX4 does
            if self._mode() == "TAKEOFF" and self._armed():
                return A
            return A if sim.takeoff(alt) else D
        if command == m2.MAV_CMD_NAV_LAND:
            if self._mode() == "LAND":
                return A
            return A if sim.land() else D
        if command == m2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return A if (self._mode() == "RTL" or sim.return_to_launch()) else D
        if command == m2.MAV_CMD_DO_SET_MODE:
            return self._set_mode_px4(int(p[0]), int(_finite(p[1])), int(_finite(p[2])))
        if command == m2.MAV_CMD_MISSION_START:
            if not self.missions[0]:
                return D
            return A if sim.start_mission() else D
        if command == m2.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = int(_finite(p[0], -1))
            return A if self._set_mission_current(seq) else D
        if command == m2.MAV_CMD_DO_CHANGE_SPEED:
            speed = float(p[1])
            if not math.isfinite(speed):
                return D
            if speed < 0:  # -1: back to default (MPC_XY_CRUISE)
                speed = float(sim.get_param("MPC_XY_CRUISE"))
            return A if sim.change_speed(speed) else D
        if command == m2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self.set_message_interval(int(_finite(p[0], -1)), _finite(p[1], 0.0))
        if command == m2.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = MSG_NAME_BY_ID.get(int(_finite(p[0], -1)))
            if name not in self._streams:
                return U
            after.append(lambda: self.send(m2.MAVLink_message_interval_message(
                MSG_ID_BY_NAME[name], self.message_interval_us(name))))
            return A
        if command == m2.MAV_CMD_REQUEST_MESSAGE:
            name = MSG_NAME_BY_ID.get(int(_finite(p[0], -1)))
            if name is None:
                return U
            after.append(lambda: self.emit(name))
            return A
        if command == m2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            after.append(lambda: self.emit("AUTOPILOT_VERSION"))
            return A
        if command == m2.MAV_CMD_GET_HOME_POSITION:
            after.append(lambda: self.emit("HOME_POSITION"))
            return A
        self.stats["cmd_unsupported_ids"] += 1
        return U

    def _set_mode_px4(self, base: int, main: int, sub: int) -> int:
        """DO_SET_MODE with a PX4 custom mode -> the sim's mode (idempotent)."""
        A, D = m2.MAV_RESULT_ACCEPTED, m2.MAV_RESULT_DENIED
        if not base & m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return m2.MAV_RESULT_UNSUPPORTED
        if main == PX4_MAIN_AUTO and sub == 0:
            sub = PX4_AUTO_LOITER
        mode = PX4_TO_SIM_MODE.get((main, sub if main == PX4_MAIN_AUTO else 0))
        if mode is None:
            return m2.MAV_RESULT_UNSUPPORTED  # manual, acro, ... : the emulation has none
        if mode == self._mode():
            return A
        sim = self.sim
        if mode == "OFFBOARD" and self.last_setpoint_t_s is None:
            return D  # PX4 needs a setpoint stream before OFFBOARD
        if mode == "MISSION":
            return A if (self.missions[0] and sim.start_mission()) else D
        if mode == "TAKEOFF":
            return A if sim.takeoff(None) else D
        if mode == "LAND":
            return A if sim.land() else D
        if mode == "HOLD":
            return A if sim.hold() else D
        if mode == "RTL":
            return A if sim.return_to_launch() else D
        return A if sim.set_mode(mode) else D

    # ----- offboard
    def _on_set_position_target_local_ned(self, msg, src) -> None:
        if msg.coordinate_frame not in (m2.MAV_FRAME_LOCAL_NED, 0):
            self.stats["setpoint_bad_frame"] += 1
            return
        mask = msg.type_mask
        pos = vel = yaw = None
        if not mask & 0b111:
            pos = (float(msg.x), float(msg.y), float(msg.z))
        if not mask & 0b111000:
            vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not mask & m2.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            yaw = float(msg.yaw)
        if (pos and not all(map(math.isfinite, pos))) or (vel and not all(map(math.isfinite, vel))) or (
                yaw is not None and not math.isfinite(yaw)):
            self.stats["setpoint_not_finite"] += 1
            return
        if pos is None and vel is None:
            self.stats["setpoint_unsupported"] += 1  # acceleration / thrust-only setpoints
            return
        try:
            self.sim.set_offboard_setpoint(position_ned_m=pos, velocity_ned_m_s=vel, yaw_rad=yaw)
        except ValueError as exc:
            self.stats["setpoint_refused"] += 1
            log.debug("setpoint refused: %s", exc)
            return
        self.last_setpoint_t_s = self.t_s
        self._last_setpoint_wall = time.monotonic()

    # ----- timesync
    def _on_timesync(self, msg, src) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock, echo theirs
            self.send(m2.MAVLink_timesync_message(int(self.t_s * 1e9), msg.ts1))

    # ----- mission protocol
    def _mission_finished(self) -> bool:
        return bool(self.missions[0]) and bool(self.state().mission_finished)

    def _on_mission_count(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype not in self.missions:
            self._mission_ack(src, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if msg.count == 0:
            self._commit_mission(mtype, [])
            self._mission_ack(src, m2.MAV_MISSION_ACCEPTED, mtype)
            return
        if msg.count > 1000:
            self._mission_ack(src, m2.MAV_MISSION_NO_SPACE, mtype)
            return
        self._upload = _Upload(src, mtype, msg.count, [None] * msg.count)
        self._request_next()

    def _request_next(self) -> None:
        up = self._upload
        self.send(m2.MAVLink_mission_request_int_message(up.peer[0], up.peer[1], up.next_seq, up.mission_type))
        up.last_request_wall = time.monotonic()

    def _service_upload(self) -> None:
        up = self._upload
        if up is None or time.monotonic() - up.last_request_wall < 0.5:
            return
        if up.retries >= 5:
            self._upload = None
            self.stats["mission_upload_timeouts"] += 1
            self._mission_ack(up.peer, m2.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            return
        up.retries += 1
        self._request_next()

    def _on_mission_item_int(self, msg, src) -> None:
        self._mission_item(msg, src, int(msg.x), int(msg.y))

    def _on_mission_item(self, msg, src) -> None:  # deprecated float version
        if msg.frame in (m2.MAV_FRAME_LOCAL_NED, m2.MAV_FRAME_MISSION):
            self._mission_item(msg, src, int(round(msg.x * 1e4)), int(round(msg.y * 1e4)))
        else:
            self._mission_item(msg, src, int(round(msg.x * 1e7)), int(round(msg.y * 1e7)))

    def _mission_item(self, msg, src, x: int, y: int) -> None:
        up = self._upload
        if up is None or src != up.peer or getattr(msg, "mission_type", 0) != up.mission_type:
            self.stats["mission_item_unexpected"] += 1
            return
        if msg.seq != up.next_seq:
            self.stats["mission_item_out_of_order"] += 1
            self._request_next()
            return
        item = RawMissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                              msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z, up.mission_type)
        err = self._check_item(item)
        if err != m2.MAV_MISSION_ACCEPTED:
            self._upload = None
            self._mission_ack(src, err, up.mission_type)
            return
        up.items[msg.seq] = item
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            self._request_next()
            return
        self._upload = None
        try:
            self._commit_mission(up.mission_type, up.items)
        except (ValueError, TypeError) as exc:
            log.info("mission refused: %s", exc)
            self._mission_ack(src, m2.MAV_MISSION_INVALID, up.mission_type)
            return
        except Exception as exc:  # the sim failed: tell the sender instead of going silent
            self.stats["rx_handler_errors"] += 1
            log.warning("mission commit failed: %s", exc)
            self._mission_ack(src, m2.MAV_MISSION_ERROR, up.mission_type)
            return
        self._mission_ack(src, m2.MAV_MISSION_ACCEPTED, up.mission_type)

    def _check_item(self, item: RawMissionItem) -> int:
        if item.mission_type != 0:
            return m2.MAV_MISSION_ACCEPTED  # fence / rally: stored, not flown
        if item.command not in MISSION_NAV_COMMANDS | MISSION_DO_COMMANDS:
            return m2.MAV_MISSION_UNSUPPORTED
        if item.command in MISSION_NAV_COMMANDS and item.command != m2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if item.frame not in MISSION_FRAMES or item.frame == m2.MAV_FRAME_MISSION:
                return m2.MAV_MISSION_UNSUPPORTED_FRAME
            if item.frame != m2.MAV_FRAME_LOCAL_NED:
                if not -90e7 <= item.x <= 90e7:
                    return m2.MAV_MISSION_INVALID_PARAM5_X
                if not -180e7 <= item.y <= 180e7:
                    return m2.MAV_MISSION_INVALID_PARAM6_Y
            if not math.isfinite(item.z):
                return m2.MAV_MISSION_INVALID_PARAM7
        return m2.MAV_MISSION_ACCEPTED

    def _item_local(self, it: RawMissionItem) -> tuple[float, float, float]:
        """NED position [m] of a navigation item (x, y of LOCAL_NED items are 1e-4 m)."""
        if it.frame == m2.MAV_FRAME_LOCAL_NED:
            return it.x * 1e-4, it.y * 1e-4, float(it.z)
        n, e = self._global_to_ned(it.x, it.y)
        if it.frame in (m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_INT):
            return n, e, self.home_alt_m - float(it.z)
        return n, e, -float(it.z)

    def _commit_mission(self, mission_type: int, items: list[RawMissionItem]) -> None:
        if mission_type != 0:
            self.missions[mission_type] = list(items)
            return
        if items:
            self.sim.set_mission(self._to_sim_items(items))
        else:
            self.sim.clear_mission()
        self.missions[0] = list(items)
        self.mission_current_seq = 0
        self._last_reported_current = -1
        self._reached_sent = set()
        self._invalidate()
        self.send(self._mission_current())

    def _to_sim_items(self, items: list[RawMissionItem]):
        """MAVLink items -> the sim's MissionItem (lat/lon, altitude above home), one to one."""
        from sim_hil.simulation import MissionItem

        out = []
        for it in items:
            lat = lon = rel = 0.0
            if it.command in MISSION_NAV_COMMANDS and it.command != m2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                if it.frame == m2.MAV_FRAME_LOCAL_NED:  # x, y in 1e-4 m, z down
                    lat_e7, lon_e7, _ = self._ned_to_global(it.x * 1e-4, it.y * 1e-4, 0.0)
                    lat, lon, rel = lat_e7 * 1e-7, lon_e7 * 1e-7, -float(it.z)
                else:
                    lat, lon = it.x * 1e-7, it.y * 1e-7
                    amsl = it.frame in (m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_INT)
                    rel = float(it.z) - self.home_alt_m if amsl else float(it.z)
            speed = None
            if it.command == m2.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2) and it.param2 > 0:
                speed = float(it.param2)
            hold = float(it.param1) if it.command in (m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_CMD_NAV_LOITER_TIME) else 0.0
            if it.command == m2.MAV_CMD_NAV_LOITER_UNLIM:
                hold = 1e9  # loiter until told otherwise
            acc = float(it.param2) if it.command == m2.MAV_CMD_NAV_WAYPOINT and it.param2 > 0 else None
            command = m2.MAV_CMD_NAV_WAYPOINT if it.command in (m2.MAV_CMD_NAV_LOITER_TIME,
                                                                m2.MAV_CMD_NAV_LOITER_UNLIM) else it.command
            out.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=rel, command=command,
                                   speed_m_s=speed, acceptance_radius_m=acc,
                                   hold_s=hold if math.isfinite(hold) and hold > 0 else 0.0, seq=it.seq))
        return out

    def _mission_ack(self, src, result: int, mission_type: int) -> None:
        self.send(m2.MAVLink_mission_ack_message(src[0], src[1], result, mission_type))

    def _on_mission_request_list(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        items = self.missions.get(mtype)
        if items is None:
            self._mission_ack(src, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        self.send(m2.MAVLink_mission_count_message(src[0], src[1], len(items), mtype))

    def _on_mission_request_int(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        items = self.missions.get(mtype)
        if items is None or not 0 <= msg.seq < len(items):
            self._mission_ack(src, m2.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[msg.seq]
        self.send(m2.MAVLink_mission_item_int_message(
            src[0], src[1], it.seq, it.frame, it.command, 1 if (mtype == 0 and it.seq == self.mission_current_seq) else 0,
            it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, mtype))

    _on_mission_request = _on_mission_request_int  # deprecated float request: answer with ITEM_INT

    def _on_mission_ack(self, msg, src) -> None:
        pass  # end of a download; nothing to release

    def _on_mission_clear_all(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        types = list(self.missions) if mtype == m2.MAV_MISSION_TYPE_ALL else [mtype]
        if any(t not in self.missions for t in types):
            self._mission_ack(src, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if 0 in types and self._mode() == "MISSION":
            self.sim.hold()
        for t in types:
            self._commit_mission(t, [])
        self._mission_ack(src, m2.MAV_MISSION_ACCEPTED, mtype)

    def _on_mission_set_current(self, msg, src) -> None:
        self._set_mission_current(msg.seq)

    def _set_mission_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.missions[0]) or not self.sim.set_current_mission_item(seq):
            return False
        self.mission_current_seq = seq
        self._reached_sent = {s for s in self._reached_sent if s < seq}
        self._last_reported_current = seq
        self._invalidate()
        self.send(self._mission_current())
        return True

    def _track_mission(self) -> None:
        """Follow the sim's mission progress: MISSION_CURRENT on change, MISSION_ITEM_REACHED once per item."""
        if not self.missions[0]:
            return
        s = self.state()
        reached = int(s.mission_reached_seq)
        for seq in range(reached + 1):
            if seq not in self._reached_sent:
                self._reached_sent.add(seq)
                self.send(m2.MAVLink_mission_item_reached_message(seq))
        # PX4 reports the last item as current once the mission is complete
        self.mission_current_seq = len(self.missions[0]) - 1 if s.mission_finished else int(s.mission_current_seq)
        if self.mission_current_seq != self._last_reported_current:
            self._last_reported_current = self.mission_current_seq
            self.send(self._mission_current())

    _handlers: dict[str, Callable] = {
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "NAMED_VALUE_FLOAT": _on_named_value_float,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target_local_ned,
        "TIMESYNC": _on_timesync,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_ITEM_INT": _on_mission_item_int,
        "MISSION_ITEM": _on_mission_item,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST_INT": _on_mission_request_int,
        "MISSION_REQUEST": _on_mission_request,
        "MISSION_ACK": _on_mission_ack,
        "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "MISSION_SET_CURRENT": _on_mission_set_current,
    }

    # ------------------------------------------------------------------ loop
    #: paced mode: minimum wall time between wake-ups [s] (input wakes the loop at once)
    PACE_MIN_SLEEP_S = 0.01

    def step(self) -> None:
        """One plant step, then mission tracking, telemetry due, CAN feed, hooks."""
        self.sim.step()
        self._after_step()

    def _offboard_failsafe(self) -> None:
        """PX4's offboard-loss failsafe: no setpoint for COM_OF_LOSS_T -> HOLD.

        The gap is measured in wall time because the companion streams in wall
        time (MAVSDK: 20 Hz); in sim time a 20x-paced run would trip it falsely."""
        if self._last_setpoint_wall is None or self._mode() != "OFFBOARD":
            return
        try:
            timeout_s = float(self.sim.get_param("COM_OF_LOSS_T"))
        except (KeyError, ValueError):
            return
        if timeout_s > 0 and time.monotonic() - self._last_setpoint_wall > timeout_s:
            self.stats["offboard_loss_failsafe"] += 1
            log.warning("offboard setpoints lost for %.1f s: HOLD", timeout_s)
            self.sim.hold()
            self._invalidate()

    def _after_step(self) -> None:
        try:
            self._offboard_failsafe()
            self._track_mission()
        except Exception as exc:
            self.stats["mission_track_errors"] += 1
            log.debug("mission tracking: %s", exc)
        self._send_due_telemetry()
        if self.can_feed is not None and self.t_s + 1e-9 >= self._can_next_t_s:
            self._can_next_t_s = max(self._can_next_t_s + self._can_interval_s, self.t_s)
            try:
                self.can_feed.send(self.state())
            except Exception as exc:  # a CAN hiccup must not stop the MAVLink side
                self.stats["can_errors"] += 1
                log.debug("can feed: %s", exc)
        if self.step_hook is not None:
            self.step_hook(self)

    def run(self, duration_s: float | None = None, stop_event: threading.Event | None = None) -> None:
        """Run until ``duration_s`` of sim time has passed or a stop is requested."""
        stop = stop_event or self._stop
        t_end = None if duration_s is None else self.t_s + float(duration_s)
        dt = float(self.sim.dt_s)
        self._wall0 = time.monotonic()
        self._sim0 = self.t_s
        self._last_wake = self._wall0
        socks = self.link.fileno_list
        self._send_due_telemetry()
        self.poll()
        while not stop.is_set() and not self._stop.is_set():
            if t_end is not None and self.t_s >= t_end - 1e-9:
                break
            if self.lockstep:
                self.step()
                self.poll()
                continue
            target = self._sim0 + (time.monotonic() - self._wall0) * self.speed
            n = 0
            while self.t_s + 0.5 * dt <= target and n < 200:  # catch up, bounded, input read every step
                self.step()
                self.poll()
                n += 1
                if t_end is not None and self.t_s >= t_end - 1e-9:
                    break
            self.lag_s = max(0.0, target - self.t_s)
            if n == 0:
                self.poll()
            # sleep until the next step is due, but at least PACE_MIN_SLEEP_S: a few steps per
            # wake-up cost less CPU than one (input still wakes select at once)
            next_due = self._wall0 + (self.t_s + dt - self._sim0) / self.speed
            wait = max(next_due, self._last_wake + self.PACE_MIN_SLEEP_S) - time.monotonic()
            if wait > 0:
                try:
                    ready, _, _ = select.select(socks(), [], [], min(wait, 0.05))
                except (OSError, ValueError):
                    time.sleep(min(wait, 0.05))
                    ready = []
                if ready:
                    self.poll()
            self._last_wake = time.monotonic()

    def start(self, duration_s: float | None = None) -> threading.Thread:
        """Run in a daemon thread; :meth:`stop` ends it."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_guarded, args=(duration_s,),
                                        name="sim_hil-mavlink", daemon=True)
        self._thread.start()
        return self._thread

    def _run_guarded(self, duration_s) -> None:
        try:
            self.run(duration_s)
        except Exception:
            self.stats["loop_crashes"] += 1
            log.exception("sim loop ended by an exception")
            raise

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._thread = None

    def close(self) -> None:
        self.stop()
        self.link.close()
        if self.tlog is not None:
            self.tlog.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _cells_mv(v: float) -> list[int]:
    """BATTERY_STATUS.voltages: total in cell 0, the rest UINT16_MAX (spec's 'cells unknown'),
    with cell 1 carrying the excess above 65534 mV."""
    mv = max(0, int(round(v * 1000.0)))
    cells = [UINT16_MAX] * 10
    if mv > UINT16_MAX - 1:
        cells[0] = UINT16_MAX - 1
        cells[1] = min(mv - (UINT16_MAX - 1), UINT16_MAX - 1)
    else:
        cells[0] = mv
    return cells


def _result_name(result: int) -> str:
    return {0: "accepted", 1: "temporarily_rejected", 2: "denied", 3: "unsupported", 4: "failed"}.get(result, str(result))
