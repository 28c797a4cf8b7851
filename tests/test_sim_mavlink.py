"""sim_hil's MAVLink endpoint against pymavlink clients over real UDP/TCP sockets.

Each test runs S's real Simulation behind a MavlinkVehicle on its own port.
"""
from __future__ import annotations

import math
import random
import socket
import struct
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m2

from sim_fixtures import free_tcp_port, free_udp_port, make_simulation, sim_endpoint, wait_until
from flightsw.telemetry import mavlink_codec
from flightsw.telemetry.assembler import TelemetryAssembler, TelemetryPolicy
from sim_hil.mavlink import (
    DEFAULT_RATES_HZ, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO, AddressError, MavlinkVehicle,
    decode_param_value, encode_param_value, parse_address, px4_custom_mode, px4_mode_from_custom,
)

pytestmark = pytest.mark.timeout(60)


class Client:
    """A GCS on a raw UDP socket with a MAVLink 2 packer/parser (sysid 255)."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = m2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = m2.MAVLink(None)
        self.parser.robust_parsing = True
        self.peer = None
        self.inbox: list = []

    def close(self):
        self.sock.close()

    def pump(self, timeout_s: float = 0.05) -> list:
        """Receive for up to ``timeout_s``; new messages also go to the inbox."""
        out = []
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                data, peer = self.sock.recvfrom(65535)
            except socket.timeout:
                if time.monotonic() >= deadline:
                    break
                continue
            self.peer = peer
            out.extend(self.parser.parse_buffer(data) or [])
            if time.monotonic() >= deadline:
                break
        self.inbox.extend(out)
        del self.inbox[:-5000]
        return out

    def wait(self, mtype: str, pred=lambda m: True, timeout_s: float = 5.0):
        """First unconsumed message of ``mtype`` satisfying ``pred`` (consumes it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            for k, msg in enumerate(self.inbox):
                if msg.get_type() == mtype and pred(msg):
                    del self.inbox[k]
                    return msg
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no {mtype} within {timeout_s} s")
            self.pump(0.02)

    def collect(self, seconds: float) -> list:
        """Everything that arrives in the next ``seconds`` (the inbox is emptied first)."""
        self.pump(0.0)
        self.inbox.clear()
        out = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            out += self.pump(0.02)
        self.inbox.clear()
        return out

    def send(self, msg):
        if self.peer is None:
            self.wait("HEARTBEAT")
        self.sock.sendto(msg.pack(self.mav), self.peer)
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes):
        self.sock.sendto(data, self.peer)

    def command_long(self, cmd, *params, confirmation=0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(m2.MAVLink_command_long_message(1, 1, cmd, confirmation, *p))
        return self.wait("COMMAND_ACK", lambda a: a.command == cmd)


@pytest.fixture
def link():
    """(endpoint, client) on a fresh UDP port, sim paced at 10x."""
    port = free_udp_port()
    client = Client(port)
    with sim_endpoint(port=port, speed=10.0) as ep:
        client.wait("HEARTBEAT")
        yield ep, client
    client.close()


# --------------------------------------------------------------------- identity
def test_heartbeat_identity_and_px4_modes(link):
    ep, c = link
    hb = c.wait("HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.autopilot == m2.MAV_AUTOPILOT_PX4
    assert hb.base_mode & m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_header().mlen >= 0 and hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing
    ack = c.command_long(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    hb = c.wait("HEARTBEAT", lambda h: h.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED)
    ack = c.command_long(m2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), math.nan)
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    hb = c.wait("HEARTBEAT", lambda h: px4_mode_from_custom(h.custom_mode)[0] == PX4_MAIN_AUTO)
    assert px4_mode_from_custom(hb.custom_mode) in ((PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF), (PX4_MAIN_AUTO, PX4_AUTO_LOITER))
    assert px4_custom_mode(4, 3) == (4 << 16) | (3 << 24)


def test_autopilot_version_home_and_unknown_commands(link):
    ep, c = link
    ack = c.command_long(m2.MAV_CMD_REQUEST_MESSAGE, float(m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    assert ack.result == m2.MAV_RESULT_ACCEPTED
    av = c.wait("AUTOPILOT_VERSION")
    assert av.capabilities & m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & m2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.capabilities & m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert c.command_long(m2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0).result == m2.MAV_RESULT_ACCEPTED
    c.wait("AUTOPILOT_VERSION")
    assert c.command_long(m2.MAV_CMD_REQUEST_MESSAGE, float(m2.MAVLINK_MSG_ID_HOME_POSITION)).result == 0
    home = c.wait("HOME_POSITION")
    assert abs(home.latitude * 1e-7 - ep.vehicle.home_lat_deg) < 1e-6
    # a command the vehicle does not implement is answered, never ignored
    assert c.command_long(m2.MAV_CMD_DO_SET_SERVO, 1.0, 1500.0).result == m2.MAV_RESULT_UNSUPPORTED
    assert c.command_long(m2.MAV_CMD_REQUEST_MESSAGE, 9999.0).result == m2.MAV_RESULT_UNSUPPORTED
    # COMMAND_INT gets an ACK too
    c.send(m2.MAVLink_command_int_message(1, 1, 0, m2.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                          float(m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0, 0, 0, 0, 0, 0))
    assert c.wait("COMMAND_ACK", lambda a: a.command == m2.MAV_CMD_REQUEST_MESSAGE).result == 0
    # a command for another system is not ours to answer
    before = ep.vehicle.stats["rx_not_for_us"]
    c.send(m2.MAVLink_command_long_message(7, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert wait_until(lambda: ep.vehicle.stats["rx_not_for_us"] > before, 3)
    assert not ep.sim.truth().armed


def test_duplicate_command_is_acked_from_cache_not_executed_twice(link):
    ep, c = link
    assert c.command_long(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == 0
    assert c.command_long(m2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)).result == 0
    calls = []
    orig = ep.sim.takeoff
    ep.sim.takeoff = lambda *a, **k: calls.append(a) or orig(*a, **k)  # count executions (real method runs)
    try:
        ack = c.command_long(m2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7), confirmation=1)  # MAVSDK's retry
        assert ack.result == m2.MAV_RESULT_ACCEPTED
        assert calls == [] and ep.vehicle.stats["cmd_duplicates"] >= 1
    finally:
        ep.sim.takeoff = orig


def test_set_message_interval_changes_stream_rate(link):
    ep, c = link
    mid = float(m2.MAVLINK_MSG_ID_BATTERY_STATUS)
    assert c.command_long(m2.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / 10.0).result == 0  # 10 Hz sim time
    c.collect(0.2)
    t0 = ep.vehicle.t_s
    got = [m for m in c.collect(1.0) if m.get_type() == "BATTERY_STATUS" and m.id == 0]
    sim_s = ep.vehicle.t_s - t0
    assert sim_s > 1.0
    assert 10.0 * sim_s * 0.6 < len(got) < 10.0 * sim_s * 1.4 + 2
    assert c.command_long(m2.MAV_CMD_SET_MESSAGE_INTERVAL, mid, -1.0).result == 0  # off
    c.collect(0.2)
    assert not [m for m in c.collect(0.6) if m.get_type() == "BATTERY_STATUS"]
    assert c.command_long(m2.MAV_CMD_GET_MESSAGE_INTERVAL, mid).result == 0
    assert c.wait("MESSAGE_INTERVAL").interval_us == -1
    assert c.command_long(m2.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 0.0).result == 0  # back to default
    assert ep.vehicle.message_interval_us("BATTERY_STATUS") == int(1e6 / DEFAULT_RATES_HZ["BATTERY_STATUS"])


# ------------------------------------------------------------------- telemetry
def test_full_telemetry_set_and_pv_battery_convention(link):
    ep, c = link
    for mid in (m2.MAVLINK_MSG_ID_BATTERY_STATUS, mavlink_codec.MAVLINK_MSG_ID_ESC_STATUS,
                mavlink_codec.MAVLINK_MSG_ID_ESC_INFO):
        assert c.command_long(m2.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), 2e5).result == 0  # 5 Hz
    msgs = c.collect(1.0)
    seen = {m.get_type() for m in msgs}
    for t in ("HEARTBEAT", "SYS_STATUS", "BATTERY_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION",
              "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HOME_POSITION", "EXTENDED_SYS_STATE",
              "SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS", "ESC_INFO", "ESC_STATUS", "TIMESYNC"):
        assert t in seen, f"{t} not streamed"
    b0 = c.wait("BATTERY_STATUS", lambda b: b.id == 0)
    b1 = c.wait("BATTERY_STATUS", lambda b: b.id == 1)
    truth = ep.sim.truth()
    assert b0.voltages[0] * 1e-3 == pytest.approx(truth.battery_voltage_v, rel=0.05)
    assert 0 <= b0.battery_remaining <= 100
    # PV instance: current NEGATIVE while the array charges the bus (clear sky, sun up)
    assert truth.pv_current_a > 0.1
    assert b1.current_battery < 0
    assert -b1.current_battery * 1e-2 == pytest.approx(truth.pv_current_a, rel=0.1, abs=0.2)
    assert b1.battery_remaining == -1
    esc = c.wait("ESC_STATUS")
    assert isinstance(esc, mavlink_codec.message_class("ESC_STATUS"))
    info = c.wait("ESC_INFO")
    assert info.count == ep.sim.vehicle.rotors.count
    gp = c.wait("GLOBAL_POSITION_INT")
    assert abs(gp.lat * 1e-7 - ep.vehicle.home_lat_deg) < 1e-3
    # the same second of messages through the service's assembler (sim time from time_boot_ms)
    n = ep.sim.vehicle.rotors.count
    asm = TelemetryAssembler(TelemetryPolicy(n_motors=n))
    samples = []
    t = 0.0
    for m in msgs:
        t = max(t, getattr(m, "time_boot_ms", 0) * 1e-3)
        s = asm.feed(t, m.get_type(), m)
        if s is not None:
            samples.append(s)
    last = asm.flush() or samples[-1]
    assert len(samples) >= 3  # BATTERY_STATUS / SYS_STATUS at 5 Hz for 1 s
    assert asm.autopilot == "px4" and last.armed is False and last.landed is True
    assert last.battery_voltage_v == pytest.approx(truth.battery_voltage_v, rel=0.05)
    assert last.pv_current_a == pytest.approx(truth.pv_current_a, rel=0.1, abs=0.2)  # sign: into the bus
    assert last.pv_voltage_v == pytest.approx(truth.pv_voltage_v, rel=0.05)
    assert len(last.motor_duty) == n and len(last.rotor_speed_rad_s) == n and len(last.esc_current_a) == n


def test_pymavlink_mavutil_lists_all_parameters():
    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        with sim_endpoint(port=port, speed=10.0) as ep:
            assert conn.wait_heartbeat(timeout=5) is not None
            assert conn.target_system == 1
            names = ep.sim.params.names()
            conn.mav.param_request_list_send(1, 1)
            got, idx = {}, set()
            deadline = time.monotonic() + 10
            while len(got) < len(names) and time.monotonic() < deadline:
                msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
                if msg is None:
                    continue
                assert msg.param_count == len(names)
                got[msg.param_id] = (msg.param_value, msg.param_type)
                idx.add(msg.param_index)
            assert set(got) == set(names)
            assert idx == set(range(len(names)))
            for name in names:
                raw, ptype = got[name]
                want_int = ep.sim.params.param_type(name) == "INT32"
                assert ptype == (m2.MAV_PARAM_TYPE_INT32 if want_int else m2.MAV_PARAM_TYPE_REAL32)
                assert decode_param_value(raw, ptype) == pytest.approx(ep.sim.get_param(name), rel=1e-6)
    finally:
        conn.close()


def test_offboard_needs_a_setpoint_and_falls_back_to_hold_when_setpoints_stop(link):
    ep, c = link
    offboard = (float(m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0)
    assert c.command_long(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == 0
    assert c.command_long(m2.MAV_CMD_DO_SET_MODE, *offboard).result == m2.MAV_RESULT_DENIED
    setpoint = m2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, m2.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000, 0.0, 0.0, -2.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
    c.send(setpoint)
    assert wait_until(lambda: ep.vehicle.last_setpoint_t_s is not None, 3)
    c.send(setpoint)  # fresh: the loss timer (COM_OF_LOSS_T = 1 wall s) runs from the last one
    assert c.command_long(m2.MAV_CMD_DO_SET_MODE, *offboard).result == m2.MAV_RESULT_ACCEPTED
    # stream setpoints, as an offboard client does, until a HEARTBEAT reports OFFBOARD
    # (on a loaded machine the first one can come after the loss timeout otherwise)
    deadline = time.monotonic() + 5.0
    while True:
        c.send(setpoint)
        try:
            c.wait("HEARTBEAT", lambda h: px4_mode_from_custom(h.custom_mode)[0] == 6, 0.2)
            break
        except TimeoutError:
            assert time.monotonic() < deadline, "no OFFBOARD heartbeat while streaming setpoints"
    assert ep.vehicle.stats["offboard_loss_failsafe"] == 0
    c.inbox.clear()  # HEARTBEATs from before the switch (HOLD after arming) are not the failsafe's
    # no more setpoints: after COM_OF_LOSS_T (1 s of the sender's wall time) PX4 goes to HOLD
    hb = c.wait("HEARTBEAT", lambda h: px4_mode_from_custom(h.custom_mode) == (PX4_MAIN_AUTO, PX4_AUTO_LOITER), 5)
    assert hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
    assert ep.vehicle.stats["offboard_loss_failsafe"] == 1


# ------------------------------------------------------------------ parameters
def test_param_set_echo_int_bytewise_and_refusals(link):
    ep, c = link
    names = ep.sim.params.names()
    c.send(m2.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_P_ACC", 3.25, m2.MAV_PARAM_TYPE_REAL32))
    pv = c.wait("PARAM_VALUE", lambda p: p.param_id == "MPC_XY_VEL_P_ACC")
    assert pv.param_value == pytest.approx(3.25) and pv.param_count == len(names)
    assert pv.param_index == names.index("MPC_XY_VEL_P_ACC")
    assert ep.sim.get_param("MPC_XY_VEL_P_ACC") == pytest.approx(3.25)
    # INT32 travels bytewise (PX4): 7 as the float with the same bits
    c.send(m2.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", encode_param_value(3, True), m2.MAV_PARAM_TYPE_INT32))
    pv = c.wait("PARAM_VALUE", lambda p: p.param_id == "COM_OBL_RC_ACT")
    assert pv.param_type == m2.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 3
    assert ep.sim.get_param("COM_OBL_RC_ACT") == 3
    # outside PX4's published range: stored, as PX4 stores it (it only warns), and counted, so
    # flightsw's own bounds are what keeps such a value from being written
    c.send(m2.MAVLink_param_set_message(1, 1, b"MPC_XY_P", 1e6, m2.MAV_PARAM_TYPE_REAL32))
    pv = c.wait("PARAM_VALUE", lambda p: p.param_id == "MPC_XY_P" and p.param_value > 1.0)
    assert pv.param_value == pytest.approx(1e6) and ep.sim.params.outside_published == {"MPC_XY_P": 1e6}
    # a negative gain is refused: the echo carries the unchanged value so the sender sees the failure
    refused = ep.vehicle.stats["param_set_refused"]
    c.send(m2.MAVLink_param_set_message(1, 1, b"MPC_XY_P", -1.0, m2.MAV_PARAM_TYPE_REAL32))
    assert wait_until(lambda: ep.vehicle.stats["param_set_refused"] == refused + 1, 3)
    pv = c.wait("PARAM_VALUE", lambda p: p.param_id == "MPC_XY_P")
    assert pv.param_value == pytest.approx(1e6) and ep.sim.get_param("MPC_XY_P") == pytest.approx(1e6)
    # read by name and by index; unknown name stays silent (as PX4) and is counted
    c.send(m2.MAVLink_param_request_read_message(1, 1, b"", names.index("MPC_Z_P")))
    assert c.wait("PARAM_VALUE", lambda p: p.param_id == "MPC_Z_P").param_index == names.index("MPC_Z_P")
    c.send(m2.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    assert wait_until(lambda: ep.vehicle.stats["param_unknown"] >= 1, 3)


# --------------------------------------------------------------------- mission
def _upload(c, items, mission_type=0):
    c.send(m2.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    for _ in items:
        req = c.wait("MISSION_REQUEST_INT")
        it = items[req.seq]
        c.send(m2.MAVLink_mission_item_int_message(1, 1, req.seq, it[0], it[1], 0, 1, it[2], it[3], 0, math.nan,
                                                   it[4], it[5], it[6], mission_type))
    return c.wait("MISSION_ACK")


def test_mission_upload_download_clear_and_set_current(link):
    ep, c = link
    lat0, lon0 = int(ep.vehicle.home_lat_deg * 1e7), int(ep.vehicle.home_lon_deg * 1e7)
    F = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [(F, m2.MAV_CMD_NAV_TAKEOFF, 0, 0, lat0, lon0, 3.0),
             (F, m2.MAV_CMD_DO_CHANGE_SPEED, 1, 2.0, 0, 0, 0.0),
             (F, m2.MAV_CMD_NAV_WAYPOINT, 0, 0, lat0 + 900, lon0, 3.0),
             (F, m2.MAV_CMD_NAV_LAND, 0, 0, lat0 + 900, lon0, 0.0)]
    assert _upload(c, items).type == m2.MAV_MISSION_ACCEPTED
    c.send(m2.MAVLink_mission_request_list_message(1, 1, 0))
    assert c.wait("MISSION_COUNT").count == len(items)
    for seq, it in enumerate(items):
        c.send(m2.MAVLink_mission_request_int_message(1, 1, seq, 0))
        got = c.wait("MISSION_ITEM_INT", lambda m: m.seq == seq)
        assert (got.frame, got.command, got.x, got.y) == (it[0], it[1], it[4], it[5])
        assert got.z == pytest.approx(it[6])
    c.send(m2.MAVLink_mission_ack_message(1, 1, 0, 0))
    c.send(m2.MAVLink_mission_set_current_message(1, 1, 2))
    assert c.wait("MISSION_CURRENT", lambda m: m.seq == 2).total == len(items)
    # unsupported command and bad latitude are refused with the right MISSION_ACK
    bad = [(F, m2.MAV_CMD_DO_SET_SERVO, 1, 1500, 0, 0, 0.0)]
    assert _upload(c, bad).type == m2.MAV_MISSION_UNSUPPORTED
    bad = [(F, m2.MAV_CMD_NAV_WAYPOINT, 0, 0, int(95e7), lon0, 3.0)]
    assert _upload(c, bad).type == m2.MAV_MISSION_INVALID_PARAM5_X
    assert len(ep.vehicle.missions[0]) == len(items)  # a refused upload keeps the old mission
    c.send(m2.MAVLink_mission_clear_all_message(1, 1, 0))
    assert c.wait("MISSION_ACK").type == m2.MAV_MISSION_ACCEPTED
    c.send(m2.MAVLink_mission_request_list_message(1, 1, 0))
    assert c.wait("MISSION_COUNT").count == 0


# ---------------------------------------------------------------- robustness
def test_fuzz_random_bytes_and_corrupted_packets_never_crash(link):
    ep, c = link
    rng = random.Random(1234)
    good = m2.MAVLink_param_request_read_message(1, 1, b"MPC_XY_P", -1).pack(c.mav)
    for i in range(1500):
        kind = rng.randrange(4)
        if kind == 0:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        elif kind == 1:  # valid frame with flipped bytes (CRC, length, payload)
            b = bytearray(good)
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            data = bytes(b)
        elif kind == 2:  # MAVLink 2 magic then junk / truncated frames
            data = b"\xfd" + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
        else:  # well-formed frames of random message ids with random payloads
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 60)))
            hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, i % 256, 255, 190,
                              rng.choice([0, 20, 21, 23, 39, 44, 47, 73, 76, 84, 75, 11, 4, 999, 12345]), 0)
            data = hdr + payload + struct.pack("<H", rng.randrange(65536))
        c.send_raw(data)
        if i % 100 == 0:
            c.pump(0.0)
    # random payloads on real message ids with a correct CRC reach the handlers
    for i in range(300):
        mid = rng.choice([20, 21, 23, 39, 44, 47, 51, 73, 75, 76, 84, 41, 43, 45, 111])
        cls = m2.mavlink_map[mid]
        payload = bytes(rng.randrange(256) for _ in range(cls.unpacker.size))
        msg = c.mav.decode(bytearray(_frame(c.mav, mid, payload, cls.crc_extra)))
        c.send_raw(bytes(msg.get_msgbuf()))
    c.pump(0.2)
    assert ep.vehicle._thread is not None and ep.vehicle._thread.is_alive()
    st = ep.vehicle.stats
    assert st["rx_bad_data"] > 100
    assert st["loop_crashes"] == 0
    # still fully functional
    c.send(m2.MAVLink_param_request_read_message(1, 1, b"MPC_XY_P", -1))
    assert c.wait("PARAM_VALUE", lambda p: p.param_id == "MPC_XY_P")
    c.wait("HEARTBEAT")


def _frame(mav, msg_id: int, payload: bytes, crc_extra: int) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190, msg_id & 0xFFFF, msg_id >> 16)
    crc = m2.x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return hdr + payload + struct.pack("<H", crc.crc)


def test_feed_survives_garbage_directly():
    """The parse/dispatch path without sockets, at volume (seeded)."""
    sim = make_simulation()
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{free_udp_port()}", lockstep=True)
    try:
        rng = random.Random(7)
        for _ in range(3000):
            mv.feed(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))), peer=("x", 1))
        assert mv.stats["rx_bad_data"] > 0
        for _ in range(50):
            mv.step()
    finally:
        mv.close()


# ----------------------------------------------------------- tlog, lockstep, tcp
def test_tlog_has_sent_and_received_messages_and_mavutil_reads_it(tmp_path):
    path = tmp_path / "flight.tlog"
    port = free_udp_port()
    c = Client(port)
    try:
        with sim_endpoint(port=port, speed=10.0, tlog_path=str(path), tlog_epoch_s=1.7e9):
            c.wait("HEARTBEAT")
            c.send(m2.MAVLink_param_request_read_message(1, 1, b"MPC_XY_P", -1))
            c.wait("PARAM_VALUE")
            c.collect(0.3)
    finally:
        c.close()
    log = mavutil.mavlink_connection(str(path))
    types, stamps, srcs = [], [], set()
    while True:
        msg = log.recv_match()
        if msg is None:
            break
        types.append(msg.get_type())
        stamps.append(msg._timestamp)
        srcs.add(msg.get_srcSystem())
    assert "HEARTBEAT" in types and "PARAM_VALUE" in types and "PARAM_REQUEST_READ" in types
    assert srcs >= {1, 255}
    assert stamps == sorted(stamps) and 1.7e9 <= stamps[0] < 1.7e9 + 100


def test_lockstep_is_deterministic(tmp_path):
    files = []
    for k in range(2):
        path = tmp_path / f"run{k}.tlog"
        sim = make_simulation(seed=3)
        mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{free_udp_port()}", lockstep=True, tlog_path=str(path),
                            tlog_epoch_s=0.0, rates_hz={"TIMESYNC": 0})
        sim.arm()
        sim.takeoff(3.0)
        mv.run(duration_s=3.0)
        mv.close()
        files.append(path.read_bytes())
    assert len(files[0]) > 1000 and files[0] == files[1]


def test_tcp_server_transport():
    port = free_tcp_port()
    sim = make_simulation()
    with sim_endpoint(sim=sim, transport="tcp", port=port, speed=10.0):
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
        try:
            hb = conn.wait_heartbeat(timeout=5)
            assert hb is not None and hb.autopilot == m2.MAV_AUTOPILOT_PX4
            conn.mav.param_request_read_send(1, 1, b"MPC_Z_P", -1)
            pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
            assert pv is not None and pv.param_id == "MPC_Z_P"
        finally:
            conn.close()


def test_tcp_client_transport_connects_to_a_server():
    port = free_tcp_port()
    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        mv = MavlinkVehicle(make_simulation(), f"tcp:127.0.0.1:{port}", speed=10.0)
        mv.start()
        try:
            assert server.wait_heartbeat(timeout=5) is not None
            server.mav.param_request_read_send(1, 1, b"MPC_XY_P", -1)
            pv = server.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
            assert pv is not None and pv.param_index == mv.sim.params.index("MPC_XY_P")
        finally:
            mv.close()
    finally:
        server.close()


def test_bad_addresses_and_options_are_named():
    for bad in ("udpout:127.0.0.1", "serial:/dev/x:57600", "udpout:127.0.0.1:notaport", "udpout:127.0.0.1:70000"):
        with pytest.raises(AddressError, match="address"):
            parse_address(bad)
    sim = make_simulation()
    with pytest.raises(ValueError, match="speed"):
        MavlinkVehicle(sim, "udpout:127.0.0.1:14999", speed=0)
    with pytest.raises(ValueError, match="rates_hz"):
        MavlinkVehicle(sim, "udpout:127.0.0.1:14999", rates_hz={"NOPE": 1.0})


# --------------------------------------------------------------------- CLIs
def test_python_m_sim_hil_writes_tlog_truth_log_and_can_frames(tmp_path, capsys):
    import can

    from sim_hil.__main__ import main as sim_main
    from sim_hil.truth_log import read_truth_log

    tlog, truth = tmp_path / "run.tlog", tmp_path / "truth.csv"
    listener = can.Bus(interface="virtual", channel="sim-mavlink-cli", receive_own_messages=False)
    try:
        rc = sim_main(["--udp", f"udpout:127.0.0.1:{free_udp_port()}", "--lockstep", "--duration", "2",
                       "--tlog", str(tlog), "--truth-log", str(truth), "--can", "virtual:sim-mavlink-cli",
                       "--json"])
        assert rc == 0
        frames = []
        while (f := listener.recv(timeout=0.0)) is not None:
            frames.append(f)
    finally:
        listener.shutdown()
    import json
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["sim_s"] == pytest.approx(2.0, abs=0.01)
    assert summary["stats"]["tx_messages"] > 50
    assert len(frames) >= 5  # PV/battery DroneCAN frames at 5 Hz for 2 sim s
    rows = read_truth_log(truth)
    assert len(rows) >= 390  # one row per 5 ms step
    log = mavutil.mavlink_connection(str(tlog))
    assert log.recv_match(type="HEARTBEAT") is not None


def test_flightsw_sim_command_delegates_and_refuses_bad_address(capsys):
    from flightsw.cli import main as flightsw_main

    assert flightsw_main(["sim", "--udp", f"udpout:127.0.0.1:{free_udp_port()}", "--lockstep",
                          "--duration", "0.5"]) == 0
    assert flightsw_main(["sim", "--udp", "udpout:nowhere"]) == 2
    assert "address" in capsys.readouterr().err
