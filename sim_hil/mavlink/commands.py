"""Command protocol: COMMAND_LONG/INT with acks (a retried command with side effects answered from a cache), offboard, timesync."""
from __future__ import annotations

import logging
import math
import time
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from sim_hil.mavlink.identity import MSG_ID_BY_NAME, MSG_NAME_BY_ID, PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_TO_SIM_MODE
from sim_hil.mavlink.values import _finite

log = logging.getLogger(__name__)

m2 = mavlink2


#: commands without side effects on the vehicle: a repeat is simply executed again
#: (so a retried REQUEST_MESSAGE gets its message)
_READ_ONLY_COMMANDS = {
    m2.MAV_CMD_REQUEST_MESSAGE, m2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, m2.MAV_CMD_GET_HOME_POSITION,
    m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAV_CMD_GET_MESSAGE_INTERVAL,
}


class CommandProtocol:
    """COMMAND_LONG / COMMAND_INT with COMMAND_ACK, offboard setpoints, TIMESYNC (mixin of MavlinkVehicle)."""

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


def _result_name(result: int) -> str:
    return {0: "accepted", 1: "temporarily_rejected", 2: "denied", 3: "unsupported", 4: "failed"}.get(result, str(result))
