"""ArduPilot SITL ``--model JSON`` bridge (issue 15) against a scripted peer: the protocol in
:meth:`ArduPilotJsonBackend.handle` and the same over a loopback UDP socket."""
from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time

import pytest

from flightsw.vehicle import GRAVITY_M_S2
from sim_hil.hil.ardupilot_json import (MAGIC_16, MAGIC_32, ArduPilotJsonBackend, ArduPilotJsonServer,
                                        decode_servo_packet, encode_servo_packet, encode_state,
                                        encode_state_reference, parse_address, pwm_to_unit, state_json)
from sim_hil.hil.profile import load_profile, shipped_profiles
from sim_hil.hil.sitl import free_udp_port
from sim_hil.hil.world import HilWorld

RATE = 400


def _backend(vehicle: str = "section7-sphere", noisy: bool = False) -> ArduPilotJsonBackend:
    return ArduPilotJsonBackend(HilWorld(load_profile(vehicle), "clear-sky", seed=1), noisy=noisy)


def _pkt(frame: int, pwm=(1000, 1000, 1000, 1000), *, rate: int = RATE, channels: int = 16) -> bytes:
    return encode_servo_packet(rate, frame, pwm, channels=channels)


def _state(reply: bytes) -> dict:
    assert reply.startswith(b"\n") and reply.endswith(b"\n")
    return json.loads(reply)


# -- packet formats ---------------------------------------------------------------------------------
def test_servo_packet_16_and_32_channels_byte_layout():
    p16 = _pkt(7, (1100, 1200, 1300, 1400))
    assert len(p16) == 2 + 2 + 4 + 2 * 16
    assert struct.unpack_from("<HHI4H", p16) == (18458, RATE, 7, 1100, 1200, 1300, 1400)
    p32 = _pkt(8, [1500] * 32, channels=32)
    assert len(p32) == 2 + 2 + 4 + 2 * 32
    assert struct.unpack_from("<HHI", p32) == (29569, RATE, 8)
    d = decode_servo_packet(p32)
    assert (d.magic, d.frame_rate_hz, d.frame_count, len(d.pwm_us)) == (MAGIC_32, RATE, 8, 32)
    d = decode_servo_packet(p16)
    assert (d.magic, len(d.pwm_us), d.pwm_us[:5]) == (MAGIC_16, 16, (1100, 1200, 1300, 1400, 0))


@pytest.mark.parametrize("data, why", [
    (b"\x01", "bytes"),
    (struct.pack("<HHI16H", 1234, RATE, 0, *[1000] * 16), "bad magic"),
    (_pkt(0)[:-2], "must be 40 bytes"),
    (_pkt(0) + b"\0\0", "must be 40 bytes"),
    (struct.pack("<HHI32H", MAGIC_32, RATE, 0, *[1000] * 32)[:40], "must be 72 bytes"),
    (_pkt(0, rate=0), "frame_rate 0"),
])
def test_malformed_packets_are_counted_and_not_answered(data, why):
    b = _backend()
    with pytest.raises(ValueError, match=why):
        decode_servo_packet(data)
    assert b.handle(data) is None
    assert (b.stats.bad_packets, b.stats.steps, b.world.steps) == (1, 0, 0)
    assert why in b.stats.last_error


def test_32_channel_packets_drive_the_same_motors():
    a, b = _backend(), _backend()
    a.handle(_pkt(0, (1600, 1400, 1300, 1200)))
    b.handle(_pkt(0, [1600, 1400, 1300, 1200] + [1900] * 28, channels=32))
    assert a.world.outputs == b.world.outputs
    assert a.world.outputs != [0.0] * 4


def test_pwm_to_unit():
    assert [pwm_to_unit(p) for p in (0, 900, 1000, 1250, 1500, 2000, 2200)] == [0, 0, 0, 0.25, 0.5, 1, 1]


# -- lockstep ----------------------------------------------------------------------------------------
def test_one_plant_step_of_one_over_frame_rate_per_new_frame():
    b = _backend()
    assert b.world.steps == 0  # nothing steps on its own
    for k in range(40):
        reply = b.handle(_pkt(k))
        assert b.world.steps == k + 1
        assert _state(reply)["timestamp"] == pytest.approx((k + 1) / RATE, abs=1e-12)
    assert b.world.dt_s == pytest.approx(1.0 / RATE)
    assert (b.stats.frames, b.stats.steps, b.stats.duplicates, b.stats.lost_frames) == (40, 40, 0, 0)


def test_a_repeated_frame_is_answered_again_without_a_step():
    b = _backend(noisy=True)
    for k in range(5):
        first = b.handle(_pkt(k))
    again = b.handle(_pkt(4))
    assert again == first  # byte for byte the same answer, noise included
    assert (b.world.steps, b.stats.duplicates, b.stats.steps) == (5, 1, 5)
    nxt = b.handle(_pkt(5))
    assert _state(nxt)["timestamp"] == pytest.approx(6 / RATE)


def test_lost_frames_are_counted_and_the_plant_steps_once():
    b = _backend()
    for k in (0, 1, 5, 6, 10):
        b.handle(_pkt(k))
    assert b.stats.lost_frames == 3 + 3
    assert b.world.steps == 5


def test_frame_count_going_back_is_a_restart_that_resets_the_plant():
    b = _backend()
    for k in range(400):
        b.handle(_pkt(k, (2000,) * 4))  # full thrust for 1 s: it climbs
    assert b.world.position_ned()[2] < -0.1
    s = _state(b.handle(_pkt(0)))
    assert (b.stats.restarts, b.world.resets) == (1, 1)
    assert s["timestamp"] == pytest.approx(1 / RATE)   # time from zero again
    assert s["position"] == [0.0, 0.0, 0.0] and s["velocity"] == [0.0, 0.0, 0.0]


def test_frame_rate_change_sets_the_step_but_a_one_hz_truncation_does_not():
    b = _backend()
    b.handle(_pkt(0, rate=400))
    b.handle(_pkt(1, rate=399))       # ArduPilot truncating 399.99 Hz: ignored
    assert b.world.dt_s == pytest.approx(1 / 400) and b.stats.rate_changes == 0
    b.handle(_pkt(2, rate=1000))
    assert b.world.dt_s == pytest.approx(1 / 1000) and b.stats.rate_changes == 1
    t = b.world.t_s
    b.handle(_pkt(3, rate=1000))
    assert b.world.t_s == pytest.approx(t + 1e-3)


def test_a_fixed_bridge_rate_ignores_the_frame_rate_asked_for():
    b = ArduPilotJsonBackend(HilWorld(load_profile("section7-sphere"), "clear-sky", seed=1), rate_hz=400)
    for k in range(10):
        s = _state(b.handle(_pkt(k, rate=1200)))   # what ArduCopter SITL asks for at first
    assert s["timestamp"] == pytest.approx(10 / 400) and b.frame_rate_hz == 1200
    b.handle(_pkt(0, rate=1200))                   # a restart keeps the bridge's rate
    assert b.world.dt_s == pytest.approx(1 / 400) and b.stats.restarts == 1


# -- JSON state: fields and units ---------------------------------------------------------------------
def test_json_fields_and_the_vehicle_at_rest():
    b = _backend("brunel-quadrotor")
    s = _state(b.handle(_pkt(0)))
    assert set(s) == {"timestamp", "imu", "position", "velocity", "quaternion", "airspeed", "battery"}
    assert set(s["imu"]) == {"gyro", "accel_body"} and set(s["battery"]) == {"voltage", "current"}
    # at rest, level: the accelerometer reads the specific force: -g on body z (FRD: z down)
    assert s["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -GRAVITY_M_S2], abs=1e-6)
    assert s["imu"]["gyro"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert s["quaternion"] == pytest.approx([1.0, 0.0, 0.0, 0.0])
    v, i, _ = b.world.battery()
    assert s["battery"] == pytest.approx({"voltage": v, "current": i}, abs=1e-5)
    assert 10.0 < s["battery"]["voltage"] < 60.0
    wire = b.handle(_pkt(1))
    assert b'"accel_body":' in wire and b", " not in wire  # compact: SIM_JSON.cpp reads `key":value`


def test_climb_is_negative_down_in_ned():
    b = _backend()
    for k in range(800):
        s = _state(b.handle(_pkt(k, (1400,) * 4)))  # 4 x 13.5 N against 11 N net weight, 2 s
    assert s["position"][2] < -1.0 and s["velocity"][2] < -1.0
    assert math.hypot(s["position"][0], s["position"][1]) < 0.5  # only the scenario's light wind


def _posed(roll=0.0, pitch=0.0, yaw=0.0) -> dict:
    w = HilWorld(load_profile("section7-sphere"), "clear-sky", seed=1)
    x = w.sim.plant.x
    x[6], x[7], x[8] = roll, pitch, yaw
    w.accel_ned = (0.0, 0.0, 0.0)  # at rest in that attitude
    return state_json(w, noisy=False)


def test_state_line_is_the_json_of_the_state_byte_for_byte():
    """The directly formatted JSON line (the bridge's fast path) is json.dumps of state_json."""
    fast, ref = (HilWorld(load_profile("section7-sphere"), "gusty", seed=4) for _ in range(2))
    pwm = [1500, 1480, 1520, 1500]
    for k in range(600):
        for w in (fast, ref):
            w.step([pwm_to_unit(p) for p in pwm], "ardupilot")
        a, b = encode_state(fast, noisy=True), encode_state_reference(ref, noisy=True)
        assert a == b
        assert encode_state(fast, noisy=False) == encode_state_reference(fast, noisy=False)
    s = json.loads(a)
    assert s["position"][2] < -0.5 and len(s["quaternion"]) == 4  # it climbed (a real state, not zeros)
    fast.sim.plant.x[3] = math.nan  # a non-finite value is written 0 (still valid JSON)
    assert encode_state(fast, False) == encode_state_reference(fast, False) and b"NaN" not in encode_state(fast, False)


def test_quaternion_is_w_x_y_z_body_to_ned():
    h = 0.3
    assert _posed(roll=2 * h)["quaternion"] == pytest.approx([math.cos(h), math.sin(h), 0, 0], abs=1e-6)
    assert _posed(pitch=2 * h)["quaternion"] == pytest.approx([math.cos(h), 0, math.sin(h), 0], abs=1e-6)
    assert _posed(yaw=math.pi / 2)["quaternion"] == pytest.approx([math.sqrt(.5), 0, 0, math.sqrt(.5)], abs=1e-6)


def test_specific_force_is_in_the_body_frame_frd():
    g = GRAVITY_M_S2
    th = 0.2
    # nose up: body x tilts up, so the upward specific force has a +x component
    assert _posed(pitch=th)["imu"]["accel_body"] == pytest.approx([g * math.sin(th), 0, -g * math.cos(th)],
                                                                  abs=1e-5)
    # right wing down: body y points partly down, the upward force reads -y
    assert _posed(roll=th)["imu"]["accel_body"] == pytest.approx([0, -g * math.sin(th), -g * math.cos(th)],
                                                                 abs=1e-5)
    # yaw does not change what a level accelerometer feels
    assert _posed(yaw=1.0)["imu"]["accel_body"] == pytest.approx([0, 0, -g], abs=1e-5)


# -- actuator mapping per shipped vehicle ---------------------------------------------------------------
#: ArduCopter's + quad (FRAME_TYPE 0): motor number -> (position, spin seen from above)
COPTER_PLUS = {1: ("right", "ccw"), 2: ("left", "ccw"), 3: ("front", "cw"), 4: ("back", "cw")}


def _where(pos) -> str:
    x, y = pos[0], pos[1]
    return {(1, 0): "front", (-1, 0): "back", (0, 1): "right", (0, -1): "left"}[
        (int(round(math.copysign(1, x))) if abs(x) > 1e-9 else 0, int(round(math.copysign(1, y))) if abs(y) > 1e-9 else 0)]


@pytest.mark.parametrize("vehicle", ["section7-sphere", "brunel-quadrotor"])
def test_each_servo_drives_the_rotor_arducopter_expects(vehicle):
    assert vehicle in shipped_profiles()
    prof = load_profile(vehicle)
    parm = prof.firmware_params("ardupilot")
    assert (parm["FRAME_CLASS"], parm["FRAME_TYPE"]) == (1, 0)
    assert [parm[f"SERVO{k}_FUNCTION"] for k in range(1, 5)] == [33, 34, 35, 36]  # Motor1..4
    # thrust curve: linear for thrust-commanded ESCs, quadratic for duty ESCs (thrust ~ duty^2)
    assert parm["MOT_THST_EXPO"] == {"speed": 0.0, "duty": 1.0}[prof.esc_mode] and parm["SIM_RATE_HZ"] in (200, RATE)
    for motor in range(1, 5):
        b = _backend(vehicle)
        pwm = [1000] * 4
        pwm[motor - 1] = 1500
        b.handle(_pkt(0, pwm))
        lay = b.world.sim.plant.layout
        driven = [r for r, u in enumerate(b.world.outputs) if u > 0]
        assert len(driven) == 1 and b.world.outputs[driven[0]] == pytest.approx(0.5)
        r = driven[0]
        # a rotor whose reaction torque is -z (sign +1 about the thrust axis -z) spins clockwise seen from above
        spin = "cw" if lay.torque_sign[r] > 0 else "ccw"
        assert (_where(lay.positions[r]), spin) == COPTER_PLUS[motor], (vehicle, motor)


@pytest.mark.parametrize("vehicle", ["section7-sphere", "brunel-quadrotor"])
def test_hover_thrust_parameter_is_the_plants_net_weight(vehicle):
    b = _backend(vehicle)
    pl = b.world.sim.plant
    parm = load_profile(vehicle).firmware_params("ardupilot")
    # ArduCopter's hover throttle maps to the output MOT_SPIN_MIN + (MOT_SPIN_MAX - MOT_SPIN_MIN) x
    # curve(throttle): the throttle itself (MOT_THST_EXPO 0) or its square root (MOT_THST_EXPO 1)
    lo, hi, th = parm["MOT_SPIN_MIN"], parm["MOT_SPIN_MAX"], parm["MOT_THST_HOVER"]
    assert parm["MOT_THST_EXPO"] in (0.0, 1.0) and 0.125 <= th <= 0.6875  # ArduCopter's hover range
    out = lo + (hi - lo) * (math.sqrt(th) if parm["MOT_THST_EXPO"] == 1.0 else th)
    if load_profile(vehicle).esc_mode == "speed":
        assert out == pytest.approx(pl.m * pl.g_net / (pl.n * pl.fmax), abs=0.005)
    # the low thrust limit lets a buoyant vehicle descend: at MOT_SPIN_MIN it sinks
    w = HilWorld(load_profile(vehicle), "clear-sky", seed=0)
    w.sim.plant.x[2], w.sim.plant.on_ground = -50.0, False
    for _ in range(2000):
        w.step([lo] * 4, "ardupilot")
    assert sum(w.sim.plant.out.rotor_thrust_n) < 0.8 * pl.m * pl.g_net
    # and at that output the plant, airborne, neither climbs nor sinks
    pl.x[2], pl.on_ground = -20.0, False
    h_pwm = int(round(1000 + 1000 * out))
    for k in range(800):   # rotors spin up from rest
        s = _state(b.handle(_pkt(k, (h_pwm,) * 4)))
    v0 = s["velocity"][2]
    for k in range(800, 1200):
        s = _state(b.handle(_pkt(k, (h_pwm,) * 4)))
    assert abs(s["velocity"][2] - v0) < 0.15            # < 0.15 m/s^2 of vertical acceleration
    assert s["imu"]["accel_body"][2] == pytest.approx(-GRAVITY_M_S2, abs=0.2)


# -- the same over UDP ------------------------------------------------------------------------------
def test_loopback_udp_peer_lockstep():
    b = _backend()
    port = free_udp_port()
    srv = ArduPilotJsonServer(b, f"127.0.0.1:{port}")
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"stop_event": stop}, daemon=True)
    th.start()
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    try:
        for k in range(50):
            peer.sendto(_pkt(k), ("127.0.0.1", port))
            s = _state(peer.recvfrom(4096)[0])
            assert s["timestamp"] == pytest.approx((k + 1) / RATE)
        peer.sendto(_pkt(49), ("127.0.0.1", port))          # a resend: answered, no step
        assert _state(peer.recvfrom(4096)[0])["timestamp"] == pytest.approx(50 / RATE)
        peer.sendto(b"junk", ("127.0.0.1", port))           # not answered
        peer.settimeout(0.3)
        with pytest.raises(socket.timeout):
            peer.recvfrom(4096)
        time.sleep(0.2)
        assert b.world.steps == 50                          # the peer stopped: so did the plant
        assert (b.stats.duplicates, b.stats.bad_packets) == (1, 1)
        assert srv.peer == peer.getsockname()
    finally:
        stop.set()
        th.join(2)
        srv.close()
        peer.close()


def test_address_is_loopback_unless_allowed():
    assert parse_address("127.0.0.1:9002") == ("127.0.0.1", 9002)
    assert parse_address(":9002") == ("127.0.0.1", 9002)
    with pytest.raises(ValueError, match="loopback only"):
        parse_address("0.0.0.0:9002")
    assert parse_address("0.0.0.0:9002", allow_remote=True) == ("0.0.0.0", 9002)
    for bad in ("127.0.0.1:x", "127.0.0.1:0", "127.0.0.1:70000"):
        with pytest.raises(ValueError):
            parse_address(bad)
