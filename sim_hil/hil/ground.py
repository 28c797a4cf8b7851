"""A small ground station for HIL flights (pymavlink, one loopback UDP socket) and the flight plan
the HIL checks fly: take off to 10 m, hold 30 s, one 200 m leg north, hold, land.

Everything the plan reports is measured on the plant's truth (:class:`sim_hil.hil.world.HilWorld`),
not on the firmware's estimate: hold error = max 3-D distance from the hold point over the hold,
leg = north distance flown, landing = on the ground and disarmed.
"""
from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_REPOSITION = 192
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_FRAME_GLOBAL_INT = 5
COPTER_GUIDED, COPTER_LAND = 4, 9


class Ground:
    """``Ground(port)`` listens on 127.0.0.1:port; the firmware's ground link sends to it.

    A subclass adds its own bookkeeping in :meth:`_init_state` (called before the threads start) and
    :meth:`_handle` (one parsed message, under ``cond``'s lock).
    """

    def __init__(self, port: int, *, sysid: int = 255, compid: int = 190, target: tuple[int, int] = (1, 1)):
        from pymavlink.dialects.v20 import ardupilotmega as mavlink
        self.mavlink = mavlink
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.peer: tuple[str, int] | None = None
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self._lock = threading.Lock()
        self.cond = threading.Condition()
        self.last: dict[str, Any] = {}
        self.acks: list[tuple[float, int, int]] = []
        self.params: dict[str, Any] = {}
        self.statustext: list[Any] = []
        self._stop = threading.Event()
        self._init_state()
        self._threads = [threading.Thread(target=self._rx_loop, daemon=True, name="hil-gcs-rx"),
                         threading.Thread(target=self._hb_loop, daemon=True, name="hil-gcs-hb")]
        for t in self._threads:
            t.start()

    def _init_state(self) -> None:
        pass

    def write(self, buf: bytes) -> None:  # pymavlink's output
        if self.peer is not None:
            try:
                self.sock.sendto(buf, self.peer)
            except OSError:
                pass

    def send(self, fn: str, *args: Any) -> None:
        with self._lock:
            getattr(self.mav, fn + "_send")(*args)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.sock.close()

    def _hb_loop(self) -> None:
        m = self.mavlink
        while not self._stop.wait(1.0):
            self.send("heartbeat", m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE)

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except (socket.timeout, OSError):
                continue
            if self.peer is None:
                self.peer = addr
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:
                continue
            for msg in msgs:
                self._handle(msg)

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        now = time.monotonic()
        with self.cond:
            if (msg.get_srcSystem(), msg.get_srcComponent()) == self.target:
                self.last[t] = msg
                if t == "COMMAND_ACK":
                    self.acks.append((now, int(msg.command), int(msg.result)))
                elif t == "PARAM_VALUE":
                    name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
                    self.params[name.rstrip("\x00")] = float(msg.param_value)
                elif t == "STATUSTEXT":
                    txt = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                    self.statustext.append(txt.rstrip("\x00"))
            self.cond.notify_all()

    def wait_for(self, pred: Callable[[], Any], timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                v = pred()
                if v or time.monotonic() >= deadline:
                    return v
                self.cond.wait(0.2)

    def msg(self, t: str) -> Any:
        return self.last.get(t)

    def armed(self) -> bool | None:
        hb = self.last.get("HEARTBEAT")
        return None if hb is None else bool(hb.base_mode & 128)

    def command(self, cmd: int, *p: float, timeout_s: float = 3.0, tries: int = 3) -> int | None:
        p = tuple(float(x) for x in p) + (0.0,) * (7 - len(p))
        for k in range(tries):
            t0 = time.monotonic()
            self.send("command_long", *self.target, cmd, k, *p)
            self.wait_for(lambda: any(a[0] >= t0 and a[1] == cmd and a[2] != 5 for a in self.acks), timeout_s)
            res = next((a[2] for a in reversed(self.acks) if a[0] >= t0 and a[1] == cmd and a[2] != 5), None)
            if res is not None:
                return res
        return None

    def command_int(self, cmd: int, frame: int, *p: float, x: int = 0, y: int = 0, z: float = 0.0,
                    timeout_s: float = 3.0) -> int | None:
        p = tuple(float(v) for v in p) + (0.0,) * (4 - len(p))
        for _ in range(3):
            t0 = time.monotonic()
            self.send("command_int", *self.target, frame, cmd, 0, 0, *p, x, y, z)
            self.wait_for(lambda: any(a[0] >= t0 and a[1] == cmd for a in self.acks), timeout_s)
            res = next((a[2] for a in reversed(self.acks) if a[0] >= t0 and a[1] == cmd), None)
            if res is not None:
                return res
        return None

    def set_param(self, name: str, value: float, timeout_s: float = 3.0) -> bool:
        """PARAM_SET and wait for the echo (REAL32 on the wire; both firmwares cast)."""
        m = self.mavlink
        for _ in range(3):
            with self.cond:
                self.params.pop(name, None)
            self.send("param_set", *self.target, name.encode(), float(value), m.MAV_PARAM_TYPE_REAL32)
            got = self.wait_for(lambda: name in self.params, timeout_s)
            if got and abs(self.params[name] - value) <= 1e-4 * max(1.0, abs(value)):
                return True
        return False


@dataclass
class FlightReport:
    """What a HIL flight did, measured on the plant truth (simulated seconds, metres)."""

    firmware: str
    vehicle: str
    armed: bool = False
    takeoff_alt_m: float | None = None
    hold_alt_m: float | None = None
    hold_max_error_m: float | None = None
    hold_alt_rms_error_m: float | None = None
    hold_s: float = 0.0
    leg_north_m: float | None = None
    leg_s: float | None = None
    leg_max_speed_m_s: float | None = None
    landed: bool = False
    disarmed: bool = False
    landing_dist_m: float | None = None
    max_tilt_deg: float = 0.0
    notes: list[str] = field(default_factory=list)

    def met(self, hold_tol_m: float = 1.0, leg_m: float = 200.0) -> bool:
        return bool(self.armed and self.hold_max_error_m is not None and self.hold_max_error_m <= hold_tol_m
                    and self.hold_s >= 30.0 - 1e-6 and self.leg_north_m is not None
                    and self.leg_north_m >= leg_m - 2.0 and self.landed and self.disarmed)

    def summary(self) -> str:
        f = lambda v, fmt=".2f": "-" if v is None else format(v, fmt)
        return (f"{self.firmware} {self.vehicle}: armed {self.armed}, climbed to {f(self.takeoff_alt_m)} m, "
                f"hold {self.hold_s:.0f} s at {f(self.hold_alt_m)} m: max error {f(self.hold_max_error_m)} m "
                f"(alt rms {f(self.hold_alt_rms_error_m, '.3f')} m); leg {f(self.leg_north_m, '.1f')} m north in "
                f"{f(self.leg_s, '.0f')} s (max {f(self.leg_max_speed_m_s)} m/s); landed {self.landed}, "
                f"disarmed {self.disarmed}, {f(self.landing_dist_m, '.1f')} m from the leg's end; "
                f"max tilt {self.max_tilt_deg:.1f} deg" + (f"; notes: {'; '.join(self.notes)}" if self.notes else ""))


class TruthWatch:
    """Samples the plant truth after every step (called by the bridge's on_step hook)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.t_s = 0.0
        self.pos = (0.0, 0.0, 0.0)
        self.vel = (0.0, 0.0, 0.0)
        self.on_ground = True
        self.tilt_deg = 0.0
        self.hold: list[tuple[float, float, float, float]] | None = None
        self.max_tilt_deg = 0.0
        self.max_speed = 0.0

    def __call__(self, world) -> None:
        x = world.sim.plant.x
        with self.lock:
            self.t_s = world.t_s
            self.pos = (x[0], x[1], x[2])
            if world.steps % 8 == 0:
                self.vel = world.velocity_ned()
                self.on_ground = world.sim.plant.on_ground
                tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(x[6]) * math.cos(x[7])))))
                self.tilt_deg = tilt
                if not self.on_ground:
                    self.max_tilt_deg = max(self.max_tilt_deg, tilt)
                self.max_speed = max(self.max_speed, math.hypot(self.vel[0], self.vel[1]))
                if self.hold is not None:
                    self.hold.append((self.t_s, *self.pos))

    def snapshot(self) -> tuple[float, tuple[float, float, float], tuple[float, float, float], bool]:
        with self.lock:
            return self.t_s, self.pos, self.vel, self.on_ground

    def wait_sim(self, seconds: float, wall_timeout_s: float, stop: Callable[[], bool] = lambda: False) -> bool:
        t0 = self.snapshot()[0]
        deadline = time.monotonic() + wall_timeout_s
        while time.monotonic() < deadline:
            if self.snapshot()[0] >= t0 + seconds or stop():
                return True
            time.sleep(0.05)
        return False

    def wait_until(self, pred: Callable[[], bool], wall_timeout_s: float) -> bool:
        deadline = time.monotonic() + wall_timeout_s
        while time.monotonic() < deadline:
            if pred():
                return True
            time.sleep(0.05)
        return False


def fly_plan(firmware: str, gcs: Ground, watch: TruthWatch, vehicle: str, *, alt_m: float = 10.0,
             hold_s: float = 30.0, leg_m: float = 200.0, wall_scale: float = 1.0,
             during: Callable[[], None] | None = None) -> FlightReport:
    """Arm, take off to ``alt_m``, hold ``hold_s`` (sim time), fly ``leg_m`` north, hold, land.

    ``wall_scale``: wall seconds allowed per simulated second (timeouts); ``during`` is called while
    waiting (a caller's status line).
    """
    rep = FlightReport(firmware, vehicle)
    w = lambda s: s * wall_scale + 10.0
    px4 = firmware == "px4"
    deadline = time.monotonic() + w(60)
    while gcs.msg("GLOBAL_POSITION_INT") is None and time.monotonic() < deadline:
        if not px4:  # ArduPilot streams to a ground link only what it is asked for
            gcs.send("request_data_stream", *gcs.target, gcs.mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        gcs.wait_for(lambda: gcs.msg("GLOBAL_POSITION_INT") is not None, 1.0)
    if gcs.msg("GLOBAL_POSITION_INT") is None:
        rep.notes.append("no GLOBAL_POSITION_INT from the firmware")
        return rep
    home = gcs.msg("GLOBAL_POSITION_INT")
    lat0, lon0, alt0 = home.lat * 1e-7, home.lon * 1e-7, home.alt * 1e-3
    # arm (ArduCopter in GUIDED; PX4 takes off from its default mode)
    deadline = time.monotonic() + w(120)
    while time.monotonic() < deadline and not rep.armed:
        if not px4:
            gcs.command(MAV_CMD_DO_SET_MODE, 1, COPTER_GUIDED)
        if gcs.command(MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0 and gcs.wait_for(lambda: gcs.armed(), 3.0):
            rep.armed = True
            break
        time.sleep(2.0)
    if not rep.armed:
        rep.notes.append("not armed: " + " | ".join(gcs.statustext[-5:]))
        return rep
    if px4:
        res = gcs.command(MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, alt0 + alt_m)
    else:
        res = gcs.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
    if res != 0:
        rep.notes.append(f"NAV_TAKEOFF result {res}")
        return rep
    ok = watch.wait_until(lambda: -watch.snapshot()[1][2] >= alt_m - 0.3, w(90))
    rep.takeoff_alt_m = -watch.snapshot()[1][2]
    if not ok:
        rep.notes.append(f"did not reach {alt_m - 0.3:.1f} m")
        return rep
    if px4:  # PX4 holds at the take-off point; reposition to its own point to hold exactly there
        gcs.command_int(MAV_CMD_DO_REPOSITION, MAV_FRAME_GLOBAL_INT, -1.0, 1.0, 0.0, 0.0,
                        x=int(lat0 * 1e7), y=int(lon0 * 1e7), z=alt0 + alt_m)
    else:
        gcs.send("set_position_target_local_ned", 0, *gcs.target, 1, 0b110111111000, 0.0, 0.0, -alt_m,
                 0, 0, 0, 0, 0, 0, 0, 0)
    watch.wait_sim(15.0, w(15))  # settle after the climb
    t_hold0 = watch.snapshot()[0]
    with watch.lock:
        watch.hold = []
    watch.wait_sim(hold_s, w(hold_s))
    with watch.lock:
        samples, watch.hold = watch.hold, None
        t_hold1 = watch.t_s
    if samples:
        n0 = sum(s[1] for s in samples) / len(samples)
        e0 = sum(s[2] for s in samples) / len(samples)
        rep.hold_alt_m = -sum(s[3] for s in samples) / len(samples)
        # error from the commanded hold point (home, alt_m above it)
        rep.hold_max_error_m = max(math.sqrt(s[1] ** 2 + s[2] ** 2 + (s[3] + alt_m) ** 2) for s in samples)
        rep.hold_alt_rms_error_m = math.sqrt(sum((s[3] + alt_m) ** 2 for s in samples) / len(samples))
        rep.hold_s = t_hold1 - t_hold0   # every step's truth was watched; samples are every 8th
        del n0, e0
    # the leg
    t_leg0 = watch.snapshot()[0]
    watch.max_speed = 0.0
    dlat = leg_m / 111_320.0
    if px4:
        gcs.command_int(MAV_CMD_DO_REPOSITION, MAV_FRAME_GLOBAL_INT, -1.0, 1.0, 0.0, 0.0,
                        x=int((lat0 + dlat) * 1e7), y=int(lon0 * 1e7), z=alt0 + alt_m)
    reached = False
    deadline = time.monotonic() + w(leg_m / 0.5)
    while time.monotonic() < deadline:
        if not px4:
            gcs.send("set_position_target_local_ned", 0, *gcs.target, 1, 0b110111111000, leg_m, 0.0, -alt_m,
                     0, 0, 0, 0, 0, 0, 0, 0)
        _, pos, vel, _ = watch.snapshot()
        if during:
            during()
        if math.hypot(pos[0] - leg_m, pos[1]) < 1.5 and math.hypot(vel[0], vel[1]) < 0.3:
            reached = True
            break
        time.sleep(0.5)
    t, pos, _, _ = watch.snapshot()
    rep.leg_north_m, rep.leg_s, rep.leg_max_speed_m_s = pos[0], t - t_leg0, watch.max_speed
    if not reached:
        rep.notes.append(f"leg end not reached (at {pos[0]:.1f} m north)")
    # land
    if px4:
        gcs.command(MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
    else:
        gcs.command(MAV_CMD_DO_SET_MODE, 1, COPTER_LAND)
    rep.disarmed = bool(gcs.wait_for(lambda: gcs.armed() is False, w(alt_m / 0.3 + 40)))
    t, pos, _, on_ground = watch.snapshot()
    rep.landed = bool(on_ground)
    rep.landing_dist_m = math.hypot(pos[0] - leg_m, pos[1])
    rep.max_tilt_deg = watch.max_tilt_deg
    if not rep.disarmed:
        rep.notes.append("not disarmed after landing")
    return rep
