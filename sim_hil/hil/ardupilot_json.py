"""ArduPilot SITL ``--model JSON`` physics backend (libraries/SITL/SIM_JSON.cpp).

ArduPilot sends, from its own UDP port to ours (default 9002), one servo packet per physics frame::

    uint16 magic (18458: 16 channels, 29569: 32 channels with SERVO_32_ENABLE)
    uint16 frame_rate   [Hz]  (SIM_RATE_HZ; the step it asks for is 1 / frame_rate)
    uint32 frame_count  (+1 per frame; from 0 again when SITL restarts; the same frame is re-sent
                         after 1 s without an answer)
    uint16 pwm[16|32]   [us]

and waits for one JSON line back (``"\\n"`` before and after) with ``timestamp`` [s, physics time],
``imu.gyro`` [rad/s body], ``imu.accel_body`` [m/s^2 specific force, body], ``position`` [m NED],
``velocity`` [m/s NED], ``quaternion`` [w, x, y, z], ``airspeed`` [m/s] and ``battery`` {voltage,
current} (the plant's bus).

ArduCopter ignores ``battery``: SIM_JSON's key table (libraries/SITL/SIM_JSON.h, ArduPilot master of
2025-07-21) reads timestamp, imu, position, attitude/quaternion, velocity, rng_1..6, windvane,
airspeed and no_time_sync only, so the FDM battery stays 0 and SITL's analog monitor (BATT_MONITOR
4) would read its own model (SIM_BATT_VOLTAGE - 0.7 V x throttle, 50 A x throttle:
SITL_State_common::update_voltage_current).  No ArduPilot parameter takes the plant's battery over
JSON.  The path that a real vehicle has is DroneCAN: the plant's BatteryInfo goes out on the virtual
CAN bus (sim_hil.can_feed) and flightsw reads it there (``flightsw hil``: can.use_battery_info); for
ArduPilot to read the same frames it needs BATT_MONITOR 8 (UAVCAN_BatteryInfo), CAN_P1_DRIVER 1,
CAN_D1_PROTOCOL 1 and a CAN link into SITL (SocketCAN or SITL's multicast CAN), which the shipped
parameter files do not set up: they say BATT_MONITOR 0.  The field is kept for JSON backends that
do read it and for logs.

Lockstep: exactly one plant step per new frame, of 1 / frame_rate or, with ``rate_hz``, of the
bridge's own step (ArduCopter SITL asks for 1200 Hz whatever SIM_RATE_HZ says and takes the rate
from the timestamps it gets back: a 400 Hz bridge makes it run at 400 Hz); a repeated frame gets the last
answer again without a step; a gap in frame_count is counted as lost frames (still one step: the
firmware did not advance past them either); frame_count going back is a firmware restart and resets
the plant.  :meth:`ArduPilotJsonBackend.handle` is the protocol, sockets are in :meth:`serve`.
"""
from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

from sim_hil.hil.world import HilWorld

MAGIC_16 = 18458
MAGIC_32 = 29569
_FMT = {MAGIC_16: struct.Struct("<HHI16H"), MAGIC_32: struct.Struct("<HHI32H")}
PWM_MIN_US = 1000.0
PWM_MAX_US = 2000.0


@dataclass(frozen=True)
class ServoPacket:
    magic: int
    frame_rate_hz: int
    frame_count: int
    pwm_us: tuple[int, ...]


def encode_servo_packet(frame_rate_hz: int, frame_count: int, pwm_us, *, channels: int = 16) -> bytes:
    """A servo packet as ArduPilot sends it (for tests and scripted peers)."""
    magic = MAGIC_16 if channels == 16 else MAGIC_32
    pwm = list(pwm_us) + [0] * (channels - len(pwm_us))
    return _FMT[magic].pack(magic, frame_rate_hz, frame_count, *pwm[:channels])


def decode_servo_packet(data: bytes) -> ServoPacket:
    """Parse one servo packet; ValueError says what is wrong."""
    if len(data) < 2:
        raise ValueError(f"servo packet of {len(data)} bytes")
    magic = struct.unpack_from("<H", data)[0]
    fmt = _FMT.get(magic)
    if fmt is None:
        raise ValueError(f"bad magic {magic} (expected {MAGIC_16} or {MAGIC_32})")
    if len(data) != fmt.size:
        raise ValueError(f"magic {magic} packet must be {fmt.size} bytes, got {len(data)}")
    vals = fmt.unpack(data)
    if vals[1] <= 0:
        raise ValueError("frame_rate 0")
    return ServoPacket(vals[0], vals[1], vals[2], tuple(vals[3:]))


def pwm_to_unit(pwm_us: int) -> float:
    """Normalised output 0..1 of a PWM width; 0 (channel not driven) is 0."""
    if pwm_us <= 0:
        return 0.0
    return min(1.0, max(0.0, (pwm_us - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US)))


def _v(vals) -> list[float]:
    """Floats for the JSON line (a non-finite value would make it invalid JSON: 0 instead)."""
    out = [float(c) for c in vals]
    return out if math.isfinite(sum(out)) else [c if math.isfinite(c) else 0.0 for c in out]


def state_json(world: HilWorld, noisy: bool = True) -> dict:
    gyro, acc = world.imu(noisy)
    v, i, _ = world.battery()
    vel = world.velocity_ned()
    w = world.sim.plant.wind_ned
    air = math.sqrt((vel[0] - w[0]) ** 2 + (vel[1] - w[1]) ** 2 + (vel[2] - w[2]) ** 2)
    return {
        # full double precision: ArduPilot derives its rate from timestamp differences and truncates
        # it to an integer frame_rate; a rounded timestamp makes 400 Hz read 399.99 -> 399 -> ...
        "timestamp": world.t_s,
        "imu": {"gyro": _v(gyro), "accel_body": _v(acc)},
        "position": _v(world.position_ned()),
        "velocity": _v(vel),
        "quaternion": _v(world.quaternion_wxyz()),
        "airspeed": _v((air,))[0],
        "battery": {"voltage": _v((v,))[0], "current": _v((i,))[0]},
    }


def encode_state_reference(world: HilWorld, noisy: bool = True) -> bytes:
    """:func:`encode_state` through :func:`json.dumps` (the form the fast one must equal byte for byte)."""
    # compact separators: SIM_JSON.cpp skips exactly `key":` before a value
    return ("\n" + json.dumps(state_json(world, noisy), separators=(",", ":")) + "\n").encode("ascii")


_STATE_FMT = ('\n{"timestamp":%r,"imu":{"gyro":[%r,%r,%r],"accel_body":[%r,%r,%r]},"position":[%r,%r,%r],'
              '"velocity":[%r,%r,%r],"quaternion":[%r,%r,%r,%r],"airspeed":%r,'
              '"battery":{"voltage":%r,"current":%r}}\n')


def encode_state(world: HilWorld, noisy: bool = True) -> bytes:
    """The JSON line of :func:`state_json`, formatted directly (``json.dumps`` of the dict cost a
    third of a 400 Hz step): the same bytes, floats in ``repr`` as json writes them."""
    d = state_json(world, noisy)
    imu = d["imu"]
    vals = (d["timestamp"], *imu["gyro"], *imu["accel_body"], *d["position"], *d["velocity"], *d["quaternion"],
            d["airspeed"], d["battery"]["voltage"], d["battery"]["current"])
    return (_STATE_FMT % tuple(float(v) for v in vals)).encode("ascii")


@dataclass
class Stats:
    frames: int = 0
    steps: int = 0
    duplicates: int = 0
    lost_frames: int = 0
    restarts: int = 0
    bad_packets: int = 0
    rate_changes: int = 0
    last_error: str = ""
    extra: dict = field(default_factory=dict)


class ArduPilotJsonBackend:
    """Lockstep protocol state: ``reply = backend.handle(datagram)`` (None: nothing to send)."""

    def __init__(self, world: HilWorld, *, noisy: bool = True, on_step=None, rate_hz: float | None = None) -> None:
        self.world = world
        #: the bridge's own physics rate: ArduPilot measures its rate from our timestamps, so a fixed
        #: step (SIM_JSON's "maximum time step") sets the rate it then asks for; None follows frame_rate
        self.rate_hz = rate_hz
        if rate_hz is not None:
            if not (math.isfinite(rate_hz) and rate_hz > 0):
                raise ValueError(f"rate_hz must be positive, got {rate_hz}")
            world.set_dt(1.0 / rate_hz)
        self.noisy = noisy
        self.stats = Stats()
        self.last_frame: int | None = None
        self.last_reply: bytes | None = None
        self.frame_rate_hz: int | None = None
        self.pwm_us: tuple[int, ...] = ()
        self.on_step = on_step  # called with the world after each plant step (CAN feed, logs)

    def handle(self, data: bytes) -> bytes | None:
        try:
            pkt = decode_servo_packet(data)
        except ValueError as exc:
            self.stats.bad_packets += 1
            self.stats.last_error = str(exc)
            return None
        st = self.stats
        st.frames += 1
        last = self.last_frame
        if last is not None and pkt.frame_count == last:
            st.duplicates += 1  # ArduPilot re-sent a frame we answered: answer again, no step
            return self.last_reply
        if last is not None and pkt.frame_count < last:
            st.restarts += 1  # SITL restarted: the vehicle is back on the ground at home
            self.world.reset()
            self.frame_rate_hz = None
            if self.rate_hz is not None:
                self.world.set_dt(1.0 / self.rate_hz)
        elif last is not None and pkt.frame_count > last + 1:
            st.lost_frames += pkt.frame_count - last - 1
        fr = self.frame_rate_hz
        # a change within 1 Hz is ArduPilot truncating its float rate to the uint16 field: keep ours
        if fr is None or abs(pkt.frame_rate_hz - fr) > 1:
            if fr is not None:
                st.rate_changes += 1
            self.frame_rate_hz = pkt.frame_rate_hz
            if self.rate_hz is None:
                self.world.set_dt(1.0 / pkt.frame_rate_hz)
        self.last_frame = pkt.frame_count
        self.pwm_us = pkt.pwm_us
        self.world.step([pwm_to_unit(p) for p in pkt.pwm_us], "ardupilot")
        st.steps += 1
        if self.on_step is not None:
            self.on_step(self.world)
        self.last_reply = encode_state(self.world, self.noisy)
        return self.last_reply


def parse_address(spec: str, *, allow_remote: bool = False) -> tuple[str, int]:
    host, _, port = spec.rpartition(":")
    host = host or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--ardupilot-json {spec!r}: expected HOST:PORT") from None
    if not 0 < p < 65536:
        raise ValueError(f"--ardupilot-json {spec!r}: port out of range")
    if not allow_remote and host not in ("127.0.0.1", "localhost", "::1"):
        raise ValueError(f"--ardupilot-json {spec!r}: loopback only unless --allow-remote")
    return host, p


class ArduPilotJsonServer:
    """The backend on a UDP socket: answers each servo packet to the address it came from."""

    def __init__(self, backend: ArduPilotJsonBackend, address: str = "127.0.0.1:9002", *,
                 allow_remote: bool = False) -> None:
        self.backend = backend
        host, port = parse_address(address, allow_remote=allow_remote)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()
        self.peer = None
        self.wall_in_step_s = 0.0

    def serve(self, *, duration_s: float | None = None, stop_event: threading.Event | None = None) -> None:
        """Serve until ``stop_event`` is set or ``duration_s`` of simulated time has passed."""
        b = self.backend
        while not (stop_event is not None and stop_event.is_set()):
            if duration_s is not None and b.world.t_s >= duration_s:
                return
            try:
                data, addr = self.sock.recvfrom(512)
            except socket.timeout:
                continue
            except OSError:
                return
            t0 = time.perf_counter()
            reply = b.handle(data)
            self.wall_in_step_s += time.perf_counter() - t0
            if reply is not None:
                self.peer = addr
                try:
                    self.sock.sendto(reply, addr)
                except OSError:
                    pass

    def close(self) -> None:
        self.sock.close()
