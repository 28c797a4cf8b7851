"""PX4's simulator MAVLink API (the ``simulator_mavlink`` module's peer), as Gazebo serves it.

PX4 SITL connects as a TCP client to the simulator (port 4560 + instance); PX4 HITL talks the same
messages over the flight controller's USB/serial port.  With the common MAVLink dialect
(``pymavlink.dialects.v20.common``, no hand-packed messages):

PX4 -> simulator
  ``HIL_ACTUATOR_CONTROLS``: ``controls[16]`` (motors 0..1 in PX4's control-allocation output order,
  ``HIL_ACT_FUNCn``), ``mode`` (``MAV_MODE_FLAG_SAFETY_ARMED`` = armed), ``flags`` bit 0 = lockstep.
simulator -> PX4
  ``HIL_SENSOR`` every plant step: accelerometer (specific force, body FRD, m/s^2), gyro (rad/s),
  and when due magnetometer (gauss, body), barometer (abs_pressure hPa, pressure_alt m,
  temperature C); ``fields_updated`` says which (bits 0-2 accel, 3-5 gyro, 6-8 mag, 9 abs
  pressure, 11 pressure alt, 12 temperature, 31 reset after a restart of the plant).
  ``HIL_GPS`` at the GPS rate (degE7, mm AMSL, cm/s NED, cdeg course).
  ``HIL_STATE_QUATERNION`` as ground truth (quaternion w, x, y, z body->NED; accel in mG).

Lockstep (``flags`` bit 0 set, PX4 SITL): PX4's clock is the ``time_usec`` of our ``HIL_SENSOR``.
Until PX4's first ``HIL_ACTUATOR_CONTROLS`` the plant steps on its own (disarmed, on the ground)
paced at ``boot_speed`` x real time, so that PX4 boots; from then on exactly one plant step per
``HIL_ACTUATOR_CONTROLS`` that answers our latest sensor time (an older ``time_usec`` is a second
answer to a step already taken: outputs kept, no step, counted as ``stale``).  Without the lockstep
flag (PX4 HITL on a board, which runs on its own clock) the plant steps in real time with the latest
outputs.  A new connection (PX4 restarted) resets the plant, and the first sensor message after it
carries the reset bit.

:class:`Px4SimulatorBackend` is the protocol (bytes in, bytes out, no sockets, no clock);
:class:`Px4SimulatorServer` puts it on TCP (``tcp:HOST:PORT``, we listen) or a serial port
(``serial:/dev/ttyACM0:921600``, through ``pymavlink.mavutil.mavserial``).
"""
from __future__ import annotations

import math
import select
import socket
import threading
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from sim_hil.hil.world import HilWorld

# HIL_SENSOR.fields_updated bits (MAVLink HIL_SENSOR_UPDATED_FLAGS)
ACCEL_BITS = 0b111
GYRO_BITS = 0b111 << 3
MAG_BITS = 0b111 << 6
BARO_BITS = (1 << 9) | (1 << 11) | (1 << 12)   # abs pressure, pressure altitude, temperature
DIFF_PRESS_BIT = 1 << 10
RESET_BIT = 1 << 31
LOCKSTEP_FLAG = 1                               # HIL_ACTUATOR_CONTROLS.flags
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # HIL_ACTUATOR_CONTROLS.mode
G0 = 9.80665                                    # mG of HIL_STATE_QUATERNION
SIM_SYSID, SIM_COMPID = 1, 51


@dataclass(frozen=True)
class SensorRates:
    """Rates [Hz] of the sensors slower than the plant step (Gazebo's defaults for PX4 models)."""

    mag_hz: float = 100.0
    baro_hz: float = 50.0
    gps_hz: float = 10.0
    ground_truth_hz: float = 50.0


@dataclass
class Px4Stats:
    actuator_msgs: int = 0
    steps: int = 0          # plant steps answering HIL_ACTUATOR_CONTROLS
    free_steps: int = 0     # plant steps before the first actuator message / without lockstep
    stale: int = 0
    restarts: int = 0
    bad_data: int = 0
    other_msgs: int = 0
    armed: bool = False
    lockstep: bool | None = None
    sent: dict = field(default_factory=dict)   # message type -> count


class _Out:
    """pymavlink's file: collects the encoded bytes of one answer."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, data: bytes) -> None:
        self.buf += data


def _i(v: float, lo: int, hi: int) -> int:
    return int(max(lo, min(hi, round(v)))) if math.isfinite(v) else 0


class Px4SimulatorBackend:
    """``out = backend.receive(data)``: PX4's bytes in, the simulator's bytes out."""

    def __init__(self, world: HilWorld, *, noisy: bool = True, rates: SensorRates = SensorRates(),
                 on_step=None) -> None:
        self.world = world
        self.noisy = noisy
        self.rates = rates
        self.on_step = on_step
        self.stats = Px4Stats()
        self._out = _Out()
        self.mav = mavlink.MAVLink(self._out, srcSystem=SIM_SYSID, srcComponent=SIM_COMPID)
        self.mav.robust_parsing = True
        self.controls: tuple[float, ...] = (0.0,) * 16
        self.started = False            # first HIL_ACTUATOR_CONTROLS seen
        self.last_sensor_us = 0
        self._reset_pending = False
        self._schedule()

    # -- state ------------------------------------------------------------------------------------
    def _schedule(self) -> None:
        self._next = dict.fromkeys(("mag", "baro", "gps", "truth"), -math.inf)

    def new_connection(self) -> None:
        """A (re)connection of PX4: a restarted firmware finds the vehicle on the ground at home."""
        if self.started or self.world.steps:
            self.world.reset()
            self.stats.restarts += 1
            self._reset_pending = True
        self.started = False
        self.stats.lockstep = None
        self.controls = (0.0,) * 16
        self.last_sensor_us = 0
        self._schedule()
        self.mav = mavlink.MAVLink(self._out, srcSystem=SIM_SYSID, srcComponent=SIM_COMPID)
        self.mav.robust_parsing = True

    @property
    def lockstep(self) -> bool:
        return bool(self.started and self.stats.lockstep)

    def outputs(self) -> list[float]:
        """Normalised motor outputs the plant gets (0 while PX4 says disarmed)."""
        if not self.stats.armed:
            return [0.0] * len(self.controls)
        return [c if math.isfinite(c) else 0.0 for c in self.controls]

    # -- protocol ---------------------------------------------------------------------------------
    def receive(self, data: bytes) -> bytes:
        """Parse PX4's bytes; the answer (sensor messages of each step taken) as bytes."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError:
            self.stats.bad_data += 1
            msgs = []
        for msg in msgs:
            self.handle(msg)
        return self._take()

    def handle(self, msg) -> None:
        t = msg.get_type()
        st = self.stats
        if t == "BAD_DATA":
            st.bad_data += 1
            return
        if t != "HIL_ACTUATOR_CONTROLS":
            st.other_msgs += 1
            return
        st.actuator_msgs += 1
        self.controls = tuple(float(c) for c in msg.controls)
        st.armed = bool(msg.mode & ARMED_FLAG)
        first = not self.started
        self.started = True
        st.lockstep = bool(msg.flags & LOCKSTEP_FLAG)
        if not st.lockstep:
            return  # HITL: the server steps in real time with these outputs
        if not first and msg.time_usec and msg.time_usec < self.last_sensor_us:
            st.stale += 1  # answers a sensor message we already stepped past
            return
        self._step()
        st.steps += 1

    def free_step(self) -> bytes:
        """One step without an actuator message (PX4 booting, or HITL in real time)."""
        self._step()
        self.stats.free_steps += 1
        return self._take()

    def _take(self) -> bytes:
        b = bytes(self._out.buf)
        self._out.buf.clear()
        return b

    def _step(self) -> None:
        w = self.world
        w.step(self.outputs(), "px4")
        if self.on_step is not None:
            self.on_step(w)
        self._send_sensors()

    def _due(self, name: str, hz: float) -> bool:
        t = self.world.t_s
        nxt = self._next[name]
        if t + 1e-9 >= nxt:
            period = 1.0 / hz
            # one period after the last due time: the mean rate holds whatever the plant step; a
            # schedule more than a period behind (the first message, a step change) restarts from now
            self._next[name] = nxt + period if t < nxt + period else t + period
            return True
        return False

    def _count(self, t: str) -> None:
        self.stats.sent[t] = self.stats.sent.get(t, 0) + 1

    def _send_sensors(self) -> None:
        w, r, noisy = self.world, self.rates, self.noisy
        t_us = int(round(w.t_s * 1e6))
        self.last_sensor_us = t_us
        gyro, acc = w.imu(noisy)
        bits = ACCEL_BITS | GYRO_BITS
        mag = (0.0, 0.0, 0.0)
        p_hpa = alt = temp = 0.0
        if self._due("mag", r.mag_hz):
            mag = w.mag_body_gauss(noisy)
            bits |= MAG_BITS
        if self._due("baro", r.baro_hz):
            p_pa, alt, temp = w.baro(noisy)
            p_hpa = p_pa / 100.0
            bits |= BARO_BITS
        if self._reset_pending:
            bits |= RESET_BIT
            self._reset_pending = False
        self.mav.hil_sensor_send(t_us, *acc, *gyro, *mag, p_hpa, 0.0, alt, temp, bits, 0)
        self._count("HIL_SENSOR")
        if self._due("gps", r.gps_hz):
            self._send_gps(t_us)
        if self._due("truth", r.ground_truth_hz):
            self._send_truth(t_us)

    def _send_gps(self, t_us: int) -> None:
        w = self.world
        lat, lon, alt = w.global_position()
        vn, ve, vd = w.velocity_ned()
        gs = math.hypot(vn, ve)
        cog = _i(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0, 0, 35999) if gs > 0.05 else 65535
        self.mav.hil_gps_send(t_us, 3, _i(lat * 1e7, -900000000, 900000000), _i(lon * 1e7, -1800000000, 1800000000),
                              _i(alt * 1000.0, -2**31, 2**31 - 1), 100, 100, _i(gs * 100.0, 0, 65534),
                              _i(vn * 100.0, -32767, 32767), _i(ve * 100.0, -32767, 32767),
                              _i(vd * 100.0, -32767, 32767), cog, 12, 0, 0)
        self._count("HIL_GPS")

    def _send_truth(self, t_us: int) -> None:
        w = self.world
        x = w.sim.plant.x
        lat, lon, alt = w.global_position()
        vn, ve, vd = w.velocity_ned()
        acc = w.specific_force_body()
        air = _i(w.airspeed_m_s() * 100.0, 0, 65534)
        mg = [_i(a / G0 * 1000.0, -32767, 32767) for a in acc]
        self.mav.hil_state_quaternion_send(
            t_us, [float(q) for q in w.quaternion_wxyz()], x[9], x[10], x[11],
            _i(lat * 1e7, -900000000, 900000000), _i(lon * 1e7, -1800000000, 1800000000),
            _i(alt * 1000.0, -2**31, 2**31 - 1), _i(vn * 100.0, -32767, 32767), _i(ve * 100.0, -32767, 32767),
            _i(vd * 100.0, -32767, 32767), air, air, *mg)
        self._count("HIL_STATE_QUATERNION")


# -- transports ----------------------------------------------------------------------------------
def parse_px4_address(spec: str, *, allow_remote: bool = False) -> tuple[str, str, int]:
    """``tcp:HOST:PORT`` -> ("tcp", host, port); ``serial:DEVICE:BAUD`` -> ("serial", device, baud)."""
    kind, _, rest = spec.partition(":")
    target, _, num = rest.rpartition(":")
    if kind not in ("tcp", "serial") or not target or not num:
        raise ValueError(f"--px4-hil {spec!r}: expected tcp:HOST:PORT or serial:DEVICE:BAUD")
    try:
        n = int(num)
    except ValueError:
        raise ValueError(f"--px4-hil {spec!r}: {num!r} is not a number") from None
    if kind == "tcp":
        if not 0 < n < 65536:
            raise ValueError(f"--px4-hil {spec!r}: port out of range")
        if not allow_remote and target not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"--px4-hil {spec!r}: loopback only unless --allow-remote")
    elif n <= 0:
        raise ValueError(f"--px4-hil {spec!r}: baud rate must be positive")
    return kind, target, n


class _TcpLink:
    """We listen; PX4 SITL connects (one client at a time)."""

    def __init__(self, host: str, port: int) -> None:
        self.lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind((host, port))
        self.lsock.listen(1)
        self.address = self.lsock.getsockname()
        self.conn: socket.socket | None = None

    def accept(self, timeout_s: float) -> bool:
        r, _, _ = select.select([self.lsock], [], [], timeout_s)
        if not r:
            return False
        self.conn, _ = self.lsock.accept()
        self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return True

    def recv(self, timeout_s: float) -> bytes | None:
        """Bytes, b"" on timeout, None when PX4 went away."""
        r, _, _ = select.select([self.conn], [], [], max(0.0, timeout_s))
        if not r:
            return b""
        try:
            data = self.conn.recv(65536)
        except OSError:
            return None
        return data or None

    def send(self, data: bytes) -> bool:
        try:
            self.conn.sendall(data)
            return True
        except OSError:
            return False

    def drop(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def close(self) -> None:
        self.drop()
        self.lsock.close()


class _SerialLink:
    """A flight controller's port through pymavlink's mavutil (pyserial underneath)."""

    def __init__(self, device: str, baud: int) -> None:
        from pymavlink import mavutil
        try:
            self.port = mavutil.mavserial(device, baud=baud, autoreconnect=False)
        except ImportError as exc:
            raise ValueError(f"--px4-hil serial: {exc} (install pyserial)") from None
        self.address = (device, baud)
        self.conn = True

    def accept(self, timeout_s: float) -> bool:
        return True

    def recv(self, timeout_s: float) -> bytes | None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            try:
                data = self.port.recv(4096)
            except OSError:
                return None
            if data or time.monotonic() >= deadline:
                return bytes(data or b"")
            time.sleep(0.0005)

    def send(self, data: bytes) -> bool:
        try:
            self.port.write(data)
            return True
        except OSError:
            return False

    def drop(self) -> None:
        pass

    def close(self) -> None:
        self.port.close()


class Px4SimulatorServer:
    """The backend on a link; :meth:`serve` runs until stopped (or ``duration_s`` of sim time)."""

    def __init__(self, backend: Px4SimulatorBackend, address: str = "tcp:127.0.0.1:4560", *,
                 allow_remote: bool = False, boot_speed: float = 1.0) -> None:
        self.backend = backend
        kind, target, n = parse_px4_address(address, allow_remote=allow_remote)
        self.kind = kind
        self.link = _TcpLink(target, n) if kind == "tcp" else _SerialLink(target, n)
        self.address = self.link.address
        self.boot_speed = boot_speed
        self.connections = 0
        self.wall_in_step_s = 0.0
        self.connected = threading.Event()

    def serve(self, *, duration_s: float | None = None, stop_event: threading.Event | None = None) -> None:
        b = self.backend
        stopped = lambda: (stop_event is not None and stop_event.is_set()) or (
            duration_s is not None and b.world.t_s >= duration_s)
        while not stopped():
            if not self.link.accept(0.2):
                continue
            self.connections += 1
            if self.connections > 1 or self.kind == "tcp":
                b.new_connection()
            self.connected.set()
            if not self._session(stopped):
                self.link.drop()
                self.connected.clear()
                if self.kind == "serial":
                    return
            else:
                return

    def _session(self, stopped) -> bool:
        """Serve one connection; False when the peer went away, True when told to stop."""
        b, link = self.backend, self.link
        next_free = time.monotonic()
        while not stopped():
            if b.lockstep:
                data = link.recv(0.2)
            else:  # booting or HITL: step in (scaled) real time between reads
                data = link.recv(next_free - time.monotonic())
            if data is None:
                return False
            out = b""
            t0 = time.perf_counter()
            if data:
                out += b.receive(data)
            if not b.lockstep and time.monotonic() >= next_free:
                out += b.free_step()
                speed = self.boot_speed if not b.started else 1.0
                next_free = max(next_free + b.world.dt_s / speed, time.monotonic() - 0.1)
            self.wall_in_step_s += time.perf_counter() - t0
            if out and not link.send(out):
                return False
        return True

    def close(self) -> None:
        self.link.close()
