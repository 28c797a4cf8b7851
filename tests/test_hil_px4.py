"""PX4 simulator-MAVLink bridge (issue 15) against a scripted PX4-like peer (pymavlink, common
dialect): the protocol in :class:`Px4SimulatorBackend`, then TCP on loopback (PX4 SITL is the
client, as with Gazebo) and a serial port (a pty, as PX4 HITL on a board's USB port)."""
from __future__ import annotations

import math
import os
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightsw.vehicle import GRAVITY_M_S2
from sim_hil.hil.profile import load_profile
from sim_hil.hil.px4_simulator import (ACCEL_BITS, BARO_BITS, GYRO_BITS, LOCKSTEP_FLAG, MAG_BITS, RESET_BIT,
                                       Px4SimulatorBackend, Px4SimulatorServer, parse_px4_address)
from sim_hil.hil.sitl import free_tcp_port
from sim_hil.hil.world import HilWorld, mag_field_ned_gauss

DT = 0.004
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


class Px4Peer:
    """What PX4's simulator_mavlink sends and reads, scripted."""

    def __init__(self) -> None:
        self.out = bytearray()
        self.mav = mavlink.MAVLink(self, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True

    def write(self, b: bytes) -> None:
        self.out += b

    def actuators(self, t_us: int, controls=(0.0,) * 4, *, armed: bool = True, lockstep: bool = True) -> bytes:
        self.out.clear()
        c = list(controls) + [0.0] * (16 - len(controls))
        self.mav.hil_actuator_controls_send(t_us, c, ARMED if armed else 0, LOCKSTEP_FLAG if lockstep else 0)
        return bytes(self.out)

    def parse(self, data: bytes) -> list:
        return [m for m in (self.rx.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]


def _backend(vehicle: str = "section7-sphere", noisy: bool = False) -> Px4SimulatorBackend:
    return Px4SimulatorBackend(HilWorld(load_profile(vehicle), "clear-sky", seed=1, dt_s=DT), noisy=noisy)


def _fly(b: Px4SimulatorBackend, peer: Px4Peer, n: int, controls=(0.0,) * 4, **kw) -> list:
    """n lockstep rounds: each actuator message answers the last sensor time."""
    msgs = []
    for _ in range(n):
        msgs += peer.parse(b.receive(peer.actuators(b.last_sensor_us, controls, **kw)))
    return msgs


def _of(msgs, t: str) -> list:
    return [m for m in msgs if m.get_type() == t]


# -- lockstep -------------------------------------------------------------------------------------
def test_one_step_per_actuator_message_and_none_without():
    b, peer = _backend(), Px4Peer()
    assert b.world.steps == 0 and b.receive(b"") == b""
    for k in range(1, 26):
        msgs = peer.parse(b.receive(peer.actuators(b.last_sensor_us)))
        sensors = _of(msgs, "HIL_SENSOR")
        assert len(sensors) == 1 and sensors[0].time_usec == round(k * DT * 1e6)
        assert b.world.steps == k
    assert (b.stats.actuator_msgs, b.stats.steps, b.stats.free_steps, b.stats.lockstep) == (25, 25, 0, True)
    assert b.receive(b"") == b"" and b.world.steps == 25   # PX4 silent: the plant waits


def test_a_second_answer_to_the_same_sensor_time_does_not_step():
    b, peer = _backend(), Px4Peer()
    _fly(b, peer, 10)
    old = b.last_sensor_us - round(DT * 1e6)
    out = peer.parse(b.receive(peer.actuators(old, (0.3,) * 4)))
    assert out == [] and b.world.steps == 10 and b.stats.stale == 1
    assert b.controls[:4] == pytest.approx((0.3,) * 4)   # outputs still taken


def test_without_the_lockstep_flag_messages_only_set_outputs():
    b, peer = _backend(), Px4Peer()
    assert peer.parse(b.receive(peer.actuators(0, (0.5,) * 4, lockstep=False))) == []
    assert b.world.steps == 0 and b.stats.lockstep is False and not b.lockstep
    msgs = peer.parse(b.free_step())    # the server's real-time clock steps it
    assert len(_of(msgs, "HIL_SENSOR")) == 1 and b.world.outputs == pytest.approx([0.5] * 4)


def test_disarmed_outputs_are_zero_thrust():
    b, peer = _backend(), Px4Peer()
    _fly(b, peer, 3, (0.8,) * 4, armed=False)
    assert b.world.outputs == [0.0] * 4 and not b.stats.armed
    _fly(b, peer, 1, (0.8,) * 4)
    assert b.world.outputs == pytest.approx([0.8] * 4) and b.stats.armed


def test_reconnection_resets_the_plant_and_flags_the_reset():
    b, peer = _backend(), Px4Peer()
    _fly(b, peer, 500, (0.4,) * 4)
    assert b.world.position_ned()[2] < -0.05
    b.new_connection()
    assert (b.stats.restarts, b.world.resets, b.world.t_s, b.started) == (1, 1, 0.0, False)
    first = _of(peer.parse(b.free_step()), "HIL_SENSOR")[0]
    assert first.fields_updated & RESET_BIT and first.time_usec == round(DT * 1e6)
    second = _of(_fly(b, peer, 1), "HIL_SENSOR")[0]
    assert not second.fields_updated & RESET_BIT


# -- sensor rates and fields_updated -----------------------------------------------------------------
def test_sensor_rates_and_fields_updated():
    b, peer = _backend(), Px4Peer()
    msgs = _fly(b, peer, 250)   # one simulated second at 250 Hz
    sensors = _of(msgs, "HIL_SENSOR")
    assert len(sensors) == 250
    assert all(s.fields_updated & (ACCEL_BITS | GYRO_BITS) == ACCEL_BITS | GYRO_BITS for s in sensors)
    mag = [s for s in sensors if s.fields_updated & MAG_BITS]
    baro = [s for s in sensors if s.fields_updated & BARO_BITS]
    assert abs(len(mag) - 100) <= 1 and all(s.fields_updated & MAG_BITS == MAG_BITS for s in mag)
    assert len(baro) == 50 and all(s.fields_updated & BARO_BITS == BARO_BITS for s in baro)
    assert not any(s.fields_updated & (1 << 10) for s in sensors)   # no airspeed sensor
    assert len(_of(msgs, "HIL_GPS")) == 10 and len(_of(msgs, "HIL_STATE_QUATERNION")) == 50
    gps_t = [m.time_usec for m in _of(msgs, "HIL_GPS")]
    assert [t2 - t1 for t1, t2 in zip(gps_t, gps_t[1:])] == [100_000] * 9
    assert b.stats.sent == {"HIL_SENSOR": 250, "HIL_GPS": 10, "HIL_STATE_QUATERNION": 50}
    mag_t = [s.time_usec for s in mag]
    assert (mag_t[-1] - mag_t[0]) / (len(mag_t) - 1) == pytest.approx(10_000, rel=0.01)   # 100 Hz on average


# -- units and frames ---------------------------------------------------------------------------------
def test_units_at_rest_on_the_ground():
    b, peer = _backend(), Px4Peer()
    msgs = _fly(b, peer, 30)
    s = [m for m in _of(msgs, "HIL_SENSOR") if m.fields_updated & BARO_BITS][-1]
    assert (s.xacc, s.yacc, s.zacc) == pytest.approx((0, 0, -GRAVITY_M_S2), abs=1e-4)   # specific force, FRD
    assert (s.xgyro, s.ygyro, s.zgyro) == pytest.approx((0, 0, 0), abs=1e-6)
    alt0 = b.world.sim.home[2]
    assert s.pressure_alt == pytest.approx(alt0, abs=0.5)
    assert s.abs_pressure == pytest.approx(1013.25 * (1 - 2.25577e-5 * alt0) ** 5.25588, abs=0.05)  # hPa
    assert 5 < s.temperature < 20
    m = [m for m in _of(msgs, "HIL_SENSOR") if m.fields_updated & MAG_BITS][-1]
    assert (m.xmag, m.ymag, m.zmag) == pytest.approx(mag_field_ned_gauss(), abs=1e-5)  # level, north: NED = body
    assert m.zmag > 0.4 and m.xmag > 0.1          # gauss, pointing down and north at 51.5 N
    g = _of(msgs, "HIL_GPS")[-1]
    home = b.world.sim.home    # the scenario's home
    assert (g.lat, g.lon) == (pytest.approx(home[0] * 1e7, abs=2), pytest.approx(home[1] * 1e7, abs=2))
    assert g.alt == pytest.approx(home[2] * 1000, abs=5) and g.fix_type == 3 and g.cog == 65535
    q = _of(msgs, "HIL_STATE_QUATERNION")[-1]
    assert list(q.attitude_quaternion) == pytest.approx([1, 0, 0, 0])
    assert q.zacc == pytest.approx(-1000, abs=2)          # mG
    assert q.alt == g.alt and (q.lat, q.lon) == (g.lat, g.lon)


def test_climb_and_attitude_conventions():
    b, peer = _backend(), Px4Peer()
    msgs = _fly(b, peer, 500, (0.4,) * 4)   # 2 s, 54 N against 22 N
    g = _of(msgs, "HIL_GPS")[-1]
    q = _of(msgs, "HIL_STATE_QUATERNION")[-1]
    alt0 = b.world.sim.home[2]
    assert g.vd < -50 and q.vz < -50 and g.alt > alt0 * 1000 + 500   # up is -down, cm/s; alt mm
    baro = [m for m in _of(msgs, "HIL_SENSOR") if m.fields_updated & BARO_BITS][-1]
    assert baro.pressure_alt > alt0 + 0.5
    # attitude: w, x, y, z body -> NED (roll 0.4 rad alone -> x component sin 0.2)
    w = b.world
    w.sim.plant.x[6] = 0.4
    b._next["truth"] = -math.inf
    q = _of(_fly(b, peer, 1, (0.4,) * 4), "HIL_STATE_QUATERNION")[-1]
    assert q.attitude_quaternion[0] == pytest.approx(math.cos(0.2), abs=2e-3)
    assert q.attitude_quaternion[1] == pytest.approx(math.sin(0.2), abs=2e-3)
    assert abs(q.attitude_quaternion[2]) < 2e-3 and abs(q.attitude_quaternion[3]) < 2e-3


# -- actuator mapping and parameter files per shipped vehicle ----------------------------------------
@pytest.mark.parametrize("vehicle", ["section7-sphere", "brunel-quadrotor"])
def test_control_allocation_parameters_match_the_plant(vehicle):
    prof = load_profile(vehicle)
    p = prof.firmware_params("px4")
    b = _backend(vehicle)
    pl = b.world.sim.plant
    lay = pl.layout
    assert p["CA_AIRFRAME"] == 0 and p["CA_ROTOR_COUNT"] == pl.n == 4
    # thrust model: linear for thrust-commanded ESCs, quadratic for duty ESCs (thrust ~ duty^2)
    f = p["THR_MDL_FAC"]
    assert f == {"speed": 0.0, "duty": 1.0}[prof.esc_mode]
    # the output PX4 gives at MPC_THR_HOVER (t = (1 - f) u + f u^2) makes the plant carry its net weight
    t = p["MPC_THR_HOVER"]
    u = t if f == 0 else (-(1 - f) + math.sqrt((1 - f) ** 2 + 4 * f * t)) / (2 * f)
    w = HilWorld(prof, "clear-sky", seed=0, dt_s=0.004)
    w.sim.plant.x[2], w.sim.plant.on_ground = -50.0, False
    for _ in range(1500):
        w.step([u] * 4, "px4")
    lift = sum(w.sim.plant.out.rotor_thrust_n)
    assert lift == pytest.approx(pl.m * pl.g_net, rel=0.05), (u, lift)
    assert p["MPC_THR_MIN"] < t  # below the hover thrust: it can descend
    for i, rotor in enumerate(prof.motor_map["px4"]):
        # Motor i+1 -> controls[i]: pwm_out_sim's PWM_MAIN_FUNCn in SITL, HIL_ACT_FUNCn on a board (HITL)
        assert p[f"PWM_MAIN_FUNC{i + 1}"] == p[f"HIL_ACT_FUNC{i + 1}"] == 101 + i
        assert (p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"]) == pytest.approx(lay.positions[rotor][:2])
        # PX4: KM > 0 spins counter-clockwise seen from above; the plant's torque sign +1 (reaction
        # torque along -z) is a clockwise rotor
        assert math.copysign(1, p[f"CA_ROTOR{i}_KM"]) == -lay.torque_sign[rotor]
        assert abs(p[f"CA_ROTOR{i}_KM"]) == pytest.approx(pl.kq / pl.kf if hasattr(pl, "kq") else
                                                          prof.vehicle.motor.prop_drag_nm_s2_rad2
                                                          / prof.vehicle.motor.thrust_constant_n_s2_rad2)
        # one control drives exactly that rotor
        bb, peer = _backend(vehicle), Px4Peer()
        c = [0.0] * 4
        c[i] = 0.5
        _fly(bb, peer, 1, c)
        assert [r for r, u in enumerate(bb.world.outputs) if u > 0] == [rotor]
        assert bb.world.outputs[rotor] == pytest.approx(0.5)


def test_non_finite_and_out_of_range_controls_are_clipped():
    b, peer = _backend(), Px4Peer()
    _fly(b, peer, 1, (math.nan, -0.5, 1.7, 0.25))
    assert b.world.outputs == pytest.approx([0.0, 0.0, 1.0, 0.25])


# -- TCP: PX4 SITL connects to us -------------------------------------------------------------------
def _serve(b: Px4SimulatorBackend, address: str, **kw):
    srv = Px4SimulatorServer(b, address, **kw)
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"stop_event": stop}, daemon=True)
    th.start()
    return srv, stop, th


def _read_until(sock: socket.socket, peer: Px4Peer, pred, timeout_s: float = 3.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    sock.settimeout(0.2)
    while time.monotonic() < deadline and not pred(got):
        try:
            data = sock.recv(65536)
        except socket.timeout:
            continue
        if not data:
            break
        got += peer.parse(data)
    return got


def test_tcp_peer_boot_then_lockstep_then_restart():
    b = _backend()
    port = free_tcp_port()
    srv, stop, th = _serve(b, f"tcp:127.0.0.1:{port}", boot_speed=20.0)
    peer = Px4Peer()
    s = socket.create_connection(("127.0.0.1", port), timeout=2)
    try:
        # booting: the plant steps on its own until PX4's first actuator message
        boot = _read_until(s, peer, lambda g: len(_of(g, "HIL_SENSOR")) >= 20)
        assert len(_of(boot, "HIL_SENSOR")) >= 20 and b.stats.free_steps >= 20 and b.stats.steps == 0
        t = max(m.time_usec for m in _of(boot, "HIL_SENSOR"))
        # lockstep: one sensor message back per actuator message
        for k in range(100):
            s.sendall(peer.actuators(t, (0.1,) * 4))
            got = _read_until(s, peer, lambda g: any(m.get_type() == "HIL_SENSOR" and m.time_usec > t for m in g))
            newer = [m.time_usec for m in _of(got, "HIL_SENSOR") if m.time_usec > t]
            assert newer, k
            t = max(newer)
        time.sleep(0.1)  # late boot-step answers drained; now count
        _read_until(s, peer, lambda g: False, timeout_s=0.3)
        steps = b.world.steps
        time.sleep(0.5)
        assert b.world.steps == steps                     # no actuator message, no step
        assert b.stats.steps >= 99 and b.stats.lockstep
    finally:
        s.close()
    # PX4 restarts: a new connection finds the plant reset
    s = socket.create_connection(("127.0.0.1", port), timeout=2)
    try:
        got = _read_until(s, peer, lambda g: len(_of(g, "HIL_SENSOR")) >= 1)
        assert _of(got, "HIL_SENSOR")[0].fields_updated & RESET_BIT
        assert b.stats.restarts == 1 and srv.connections == 2
    finally:
        s.close()
        stop.set()
        th.join(3)
        srv.close()


def test_serial_hitl_steps_in_real_time():
    pytest.importorskip("serial", reason="pyserial (pymavlink's mavutil.mavserial) not installed")
    master, slave = os.openpty()
    import tty
    tty.setraw(master)
    b = _backend()
    srv, stop, th = _serve(b, f"serial:{os.ttyname(slave)}:921600")
    peer = Px4Peer()
    try:
        os.write(master, peer.actuators(0, (0.2,) * 4, lockstep=False))
        got: list = []
        t0 = time.monotonic()
        os.set_blocking(master, False)
        while time.monotonic() - t0 < 1.0:
            try:
                got += peer.parse(os.read(master, 65536))
            except BlockingIOError:
                time.sleep(0.005)
        wall = time.monotonic() - t0
        n = len(_of(got, "HIL_SENSOR"))
        assert 0.5 * wall / DT < n < 1.5 * wall / DT + 30       # about 250 Hz of wall time
        assert b.stats.lockstep is False and b.world.outputs == pytest.approx([0.2] * 4)
    finally:
        stop.set()
        th.join(3)
        srv.close()
        os.close(master)
        os.close(slave)


def test_px4_address_forms():
    assert parse_px4_address("tcp:127.0.0.1:4560") == ("tcp", "127.0.0.1", 4560)
    assert parse_px4_address("serial:/dev/ttyACM0:921600") == ("serial", "/dev/ttyACM0", 921600)
    with pytest.raises(ValueError, match="loopback only"):
        parse_px4_address("tcp:0.0.0.0:4560")
    for bad in ("udp:127.0.0.1:4560", "tcp:127.0.0.1", "tcp:127.0.0.1:x", "serial:/dev/ttyACM0:0"):
        with pytest.raises(ValueError):
            parse_px4_address(bad)
