"""A scripted ArduCopter-like MAVLink peer for CI (issue 14), where ArduPilot differs from PX4.

Not a simulator: a pymavlink endpoint that behaves as ArduCopter 4.x does on
the points the companion service depends on (measured on ArduCopter SITL,
/work/shared/notes/mavsdk-4-and-can.md):

* HEARTBEAT as MAV_AUTOPILOT_ARDUPILOTMEGA / MAV_TYPE_QUADROTOR, GUIDED = custom
  mode 4; **no telemetry streams until asked** with MAV_CMD_SET_MESSAGE_INTERVAL;
  ACTUATOR_OUTPUT_STATUS is DENIED (ArduPilot sends SERVO_OUTPUT_RAW) and
  ESC_TELEMETRY_5_TO_8 is DENIED on a four-motor frame; REQUEST_MESSAGE for
  AUTOPILOT_VERSION answered;
* parameters with ArduPilot's names and types (cm/s WPNAV_SPEED, INT8
  SERVOn_FUNCTION with 33..36 = motor 1..4, in a non-trivial channel order),
  values cast into the float field (not PX4's bytewise encoding);
* motor outputs only in SERVO_OUTPUT_RAW, on the channels SERVOn_FUNCTION says;
* MAV_CMD_DO_CHANGE_SPEED refused (FAILED) while disarmed on the ground,
  accepted in GUIDED while flying;
* battery in BATTERY_STATUS (id 0, cA, per-cell mV) and SYS_STATUS, with a
  real sensor's noise (a bit-identical value for seconds is a stuck sensor to
  the estimator); an MPPT as BATTERY_STATUS id 1 (ArduPilot's scripting or
  DroneCAN battery monitor: ``BATT2_MONITOR``), current positive into the bus.

The test sets the vehicle state (armed, landed, battery current, PWM) and
reads back what the companion asked for (``requested_intervals``,
``param_sets``, ``speed_commands``).
"""
from __future__ import annotations

import random
import socket
import threading
import time

from pymavlink.dialects.v20 import common as m2

MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE = 511, 512
DENIED_STREAMS = {375: m2.MAV_RESULT_DENIED,      # ACTUATOR_OUTPUT_STATUS
                  11031: m2.MAV_RESULT_DENIED}     # ESC_TELEMETRY_5_TO_8 on a quad
GUIDED = 4

#: name -> (value, MAV_PARAM_TYPE); motor 1..4 on channels 3, 1, 4, 2 (a real frame can be wired so)
PARAMS = {
    "WPNAV_SPEED": (1000.0, m2.MAV_PARAM_TYPE_REAL32), "WPNAV_ACCEL": (250.0, m2.MAV_PARAM_TYPE_REAL32),
    "WPNAV_SPEED_UP": (250.0, m2.MAV_PARAM_TYPE_REAL32), "WPNAV_SPEED_DN": (150.0, m2.MAV_PARAM_TYPE_REAL32),
    "PSC_POSXY_P": (1.0, m2.MAV_PARAM_TYPE_REAL32), "PSC_VELXY_P": (2.0, m2.MAV_PARAM_TYPE_REAL32),
    "PSC_VELXY_I": (1.0, m2.MAV_PARAM_TYPE_REAL32), "PSC_VELXY_D": (0.5, m2.MAV_PARAM_TYPE_REAL32),
    "PSC_POSZ_P": (1.0, m2.MAV_PARAM_TYPE_REAL32), "PSC_VELZ_P": (5.0, m2.MAV_PARAM_TYPE_REAL32),
    "PSC_ACCZ_P": (0.3, m2.MAV_PARAM_TYPE_REAL32), "PSC_ACCZ_I": (1.0, m2.MAV_PARAM_TYPE_REAL32),
    "FRAME_CLASS": (1.0, m2.MAV_PARAM_TYPE_INT8), "BATT_CAPACITY": (5000.0, m2.MAV_PARAM_TYPE_INT32),
    "SERVO1_FUNCTION": (34.0, m2.MAV_PARAM_TYPE_INT16), "SERVO2_FUNCTION": (36.0, m2.MAV_PARAM_TYPE_INT16),
    "SERVO3_FUNCTION": (33.0, m2.MAV_PARAM_TYPE_INT16), "SERVO4_FUNCTION": (35.0, m2.MAV_PARAM_TYPE_INT16),
    "SERVO5_FUNCTION": (0.0, m2.MAV_PARAM_TYPE_INT16), "SERVO6_FUNCTION": (0.0, m2.MAV_PARAM_TYPE_INT16),
    "SERVO7_FUNCTION": (0.0, m2.MAV_PARAM_TYPE_INT16), "SERVO8_FUNCTION": (0.0, m2.MAV_PARAM_TYPE_INT16),
}
#: ArduPilot's parameter ranges where it refuses values (it does for WPNAV_SPEED: 20..2000)
RANGES = {"WPNAV_SPEED": (20.0, 2000.0), "WPNAV_ACCEL": (50.0, 500.0)}


class ArduPilotPeer:
    """Send to the companion's ``udpin`` port as system 1 / component 1 (ArduCopter)."""

    def __init__(self, port: int):
        self.dest = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.params = {n: v for n, (v, _) in PARAMS.items()}
        self.armed = False
        self.landed = True
        self.voltage_v = 16.4
        self.current_a = 0.0            # scripted by the test
        self.pv_current_a: float | None = None   # MPPT output as BATTERY_STATUS id 1 (None: no MPPT)
        self._rng = random.Random(7)
        self.motor_pwm = (1000, 1000, 1000, 1000)   # motor 1..4 (mapped to channels by SERVOn_FUNCTION)
        self.intervals_us: dict[int, float] = {}
        self.requested_intervals: list[int] = []
        self.named_values: dict[str, int] = {}
        self.param_sets: list[tuple[str, float, bool]] = []    # name, value, armed at the time
        self.speed_commands: list[tuple[float, int]] = []       # m/s, MAV_RESULT
        self._last_sent: dict[int, float] = {}
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="ardupilot-peer", daemon=True)

    # ---- lifecycle
    def start(self) -> "ArduPilotPeer":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()

    def __enter__(self) -> "ArduPilotPeer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def set_state(self, **kw) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self, k, v)

    # ---- wire
    def _send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.dest)
        except OSError:
            pass

    def _ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _ack(self, cmd: int, result: int, src) -> None:
        self._send(m2.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]))

    def _param_value(self, name: str) -> None:
        names = list(PARAMS)
        # ArduPilot casts integers into the float field
        self._send(m2.MAVLink_param_value_message(name.encode(), float(self.params[name]), PARAMS[name][1],
                                                  len(names), names.index(name)))

    # ---- streams
    def _due(self, msg_id: int, now: float) -> bool:
        us = self.intervals_us.get(msg_id)
        if not us or us <= 0:
            return False
        if now - self._last_sent.get(msg_id, 0.0) >= us * 1e-6:
            self._last_sent[msg_id] = now
            return True
        return False

    def _servo_raw(self) -> list[int]:
        raw = [0] * 16
        for ch in range(1, 17):
            fn = int(self.params.get(f"SERVO{ch}_FUNCTION", 0))
            if 33 <= fn <= 36:   # the attitude loop never holds a PWM to the microsecond
                raw[ch - 1] = int(self.motor_pwm[fn - 33]) + (self._rng.randint(-3, 3) if self.armed else 0)
        return raw

    def _streams(self, now: float) -> None:
        with self._lock:
            armed, landed, v, i, pv = self.armed, self.landed, self.voltage_v, self.current_a, self.pv_current_a
        v += self._rng.gauss(0.0, 0.02)
        i += self._rng.gauss(0.0, 0.05)
        if now - self._last_sent.get(0, 0.0) >= 1.0:
            self._last_sent[0] = now
            base = m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
            self._send(m2.MAVLink_heartbeat_message(m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                                    GUIDED, m2.MAV_STATE_ACTIVE if armed else m2.MAV_STATE_STANDBY,
                                                    3))
            self._send(m2.MAVLink_extended_sys_state_message(0, m2.MAV_LANDED_STATE_ON_GROUND if landed
                                                             else m2.MAV_LANDED_STATE_IN_AIR))
        ms = self._ms()
        if self._due(147, now):
            cells = [int(v / 4 * 1000)] * 4 + [65535] * 6
            self._send(m2.MAVLink_battery_status_message(0, m2.MAV_BATTERY_FUNCTION_ALL, m2.MAV_BATTERY_TYPE_LIPO,
                                                         2500, cells, int(i * 100), -1, -1, 80))
            if pv is not None:
                ipv = pv + self._rng.gauss(0.0, 0.02)
                self._send(m2.MAVLink_battery_status_message(1, m2.MAV_BATTERY_FUNCTION_ALL, m2.MAV_BATTERY_TYPE_UNKNOWN,
                                                             32767, [int(v * 1000)] + [65535] * 9, int(ipv * 100),
                                                             -1, -1, -1))
        if self._due(1, now):
            self._send(m2.MAVLink_sys_status_message(0, 0, 0, 500, int(v * 1000), int(i * 100), 80, 0, 0, 0, 0,
                                                     0, 0))
        if self._due(30, now):
            self._send(m2.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        if self._due(32, now):
            vn = 0.0 if landed else 3.0
            self._send(m2.MAVLink_local_position_ned_message(ms, vn * ms / 1000.0, 0.0, 0.0 if landed else -10.0,
                                                             vn, 0.0, 0.0))
        if self._due(33, now):
            self._send(m2.MAVLink_global_position_int_message(ms, 515000000, -1000000, 100000,
                                                              0 if landed else 10000, 0 if landed else 300, 0, 0,
                                                              0))
        if self._due(36, now):
            raw = self._servo_raw()
            self._send(m2.MAVLink_servo_output_raw_message(ms * 1000, 0, *raw))

    # ---- requests
    def _handle(self, m, src) -> None:
        t = m.get_type()
        if t == "COMMAND_LONG":
            cmd = m.command
            if cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
                mid = int(m.param1)
                self.requested_intervals.append(mid)
                if mid in DENIED_STREAMS:
                    self._ack(cmd, DENIED_STREAMS[mid], src)
                    return
                self.intervals_us[mid] = m.param2
                self._ack(cmd, m2.MAV_RESULT_ACCEPTED, src)
            elif cmd == MAV_CMD_REQUEST_MESSAGE:
                self._ack(cmd, m2.MAV_RESULT_ACCEPTED, src)
                if int(m.param1) == 148:
                    caps = (m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                            | m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT | m2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
                    self._send(m2.MAVLink_autopilot_version_message(caps, 0x04060000, 0, 0, 0, b"\0" * 8, b"\0" * 8,
                                                                    b"\0" * 8, 0, 0, 1))
            elif cmd == m2.MAV_CMD_DO_CHANGE_SPEED:
                with self._lock:
                    ok = self.armed and not self.landed
                res = m2.MAV_RESULT_ACCEPTED if ok else m2.MAV_RESULT_FAILED
                self.speed_commands.append((float(m.param2), res))
                self._ack(cmd, res, src)
            else:
                self._ack(cmd, m2.MAV_RESULT_UNSUPPORTED, src)
        elif t == "NAMED_VALUE_FLOAT":
            key = m.name if isinstance(m.name, str) else m.name.decode()
            self.named_values[key] = self.named_values.get(key, 0) + 1
        elif t == "PARAM_REQUEST_LIST":
            for n in PARAMS:
                self._param_value(n)
        elif t == "PARAM_REQUEST_READ":
            name = m.param_id if m.param_index < 0 else list(PARAMS)[m.param_index]
            name = name.decode() if isinstance(name, bytes) else name
            if name in PARAMS:
                self._param_value(name)
        elif t == "PARAM_SET":
            name = m.param_id.decode() if isinstance(m.param_id, bytes) else m.param_id
            if name in PARAMS:
                lo, hi = RANGES.get(name, (-1e9, 1e9))
                with self._lock:
                    self.param_sets.append((name, float(m.param_value), self.armed))
                if lo <= m.param_value <= hi:
                    self.params[name] = float(m.param_value)
                self._param_value(name)   # the stored value: a refused set echoes the old one

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, src = self.sock.recvfrom(65535)
                for m in self.mav.parse_buffer(data) or []:
                    self._handle(m, (m.get_srcSystem(), m.get_srcComponent()))
            except (TimeoutError, OSError):
                pass
            except m2.MAVError:
                pass
            self._streams(time.monotonic())
