"""The telemetry table: each message PX4 streams, built from ``Simulation.measure()``, and its rate."""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from flightsw.telemetry import conventions as cv
from flightsw.telemetry import mavlink_codec
from sim_hil.mavlink.identity import CAPABILITIES, FLIGHT_SW_VERSION, INT16_MAX, MSG_NAME_BY_ID, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, SENSORS, SIM_MODE_TO_PX4, UINT16_MAX, px4_custom_mode
from sim_hil.mavlink.values import _clamp_int, _finite, current_battery_ca, euler_to_quaternion

log = logging.getLogger(__name__)

m2 = mavlink2


@dataclass


class _Stream:
    name: str
    interval_s: float | None  # None = disabled
    default_interval_s: float | None
    next_t_s: float = 0.0


class TelemetryStreams:
    """Telemetry messages built from the measured state and sent on their schedules (mixin of
    :class:`~sim_hil.mavlink.endpoint.MavlinkVehicle`)."""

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
            0, m2.MAV_BATTERY_FUNCTION_ALL, m2.MAV_BATTERY_TYPE_LION, INT16_MAX, cv.cells_from_voltage(v),
            self._current_ca(i, "battery"),
            _clamp_int(consumed * 1000.0, 0, 2**31 - 1, -1) if consumed is not None else -1,
            -1, cv.remaining_to_pct(rem), 0, charge, [0, 0, 0, 0], 0, 0)

    def _current_ca(self, current_a, what: str) -> int:
        """``current_battery`` [cA] of a current; a current beyond int16 cA is clamped, counted and said once."""
        ca, clamped = current_battery_ca(current_a)
        if clamped:
            self.stats[f"{what}_current_clamped"] += 1
            if self.stats[f"{what}_current_clamped"] == 1:
                log.warning("%s current %.1f A is beyond MAVLink's int16 centiampere current_battery "
                            "(+-327.67 A): sent as %+.2f A (counted in stats['%s_current_clamped'])",
                            what, float(current_a), ca / 100.0, what)
        return ca

    def _battery_pv(self, s):
        """PV/MPPT as BATTERY_STATUS id 1: voltages[0] = array voltage, current = -I_PV (into the bus); a PV
        voltage or current the simulation does not give is sent as unknown (UINT16_MAX cells, -1 cA), not 0."""
        v = s.pv_voltage_v
        i = s.pv_current_a
        i = float(i) if i is not None and math.isfinite(float(i)) else None
        tc = getattr(s, "cell_temp_c", None)
        temp = _clamp_int(tc * 100.0, -32767, 32766, INT16_MAX) if tc is not None else INT16_MAX
        charge = m2.MAV_BATTERY_CHARGE_STATE_CHARGING if i is not None and i > 0 else m2.MAV_BATTERY_CHARGE_STATE_OK
        return m2.MAVLink_battery_status_message(
            cv.PV_BATTERY_ID, m2.MAV_BATTERY_FUNCTION_UNKNOWN, m2.MAV_BATTERY_TYPE_UNKNOWN, temp, cv.cells_from_voltage(v),
            self._current_ca(cv.battery_current_from_pv(i) if i is not None else None, "pv"), -1, -1, -1, 0, charge,
            [0, 0, 0, 0], 0, 0)

    def _sys_status(self, s):
        v, i, rem = s.battery_voltage_v, s.battery_current_a, s.battery_remaining_frac
        rx_err = self.stats["rx_bad_data"]
        return m2.MAVLink_sys_status_message(
            SENSORS, SENSORS, SENSORS, 200,
            _clamp_int(v * 1000.0, 0, UINT16_MAX - 1, UINT16_MAX) if v is not None else UINT16_MAX,
            current_battery_ca(i)[0], cv.remaining_to_pct(rem),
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
        pwm = [cv.duty_to_servo_raw(d) for d in self._duties(s)]
        pwm = (pwm + [0] * 16)[:16]
        return m2.MAVLink_servo_output_raw_message(self._boot_us() & 0xFFFFFFFF, 0, *pwm)

    def _actuator_output_status(self, s):
        d = self._duties(s)
        vals = [cv.duty_to_pwm_us(x) for x in d][:32]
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
            out.append(mavlink_codec.esc_info(
                idx, self._boot_us(), self._esc_counter, n, mavlink_codec.esc_connection_type("CAN"),
                (1 << k) - 1, [0, 0, 0, 0], [0, 0, 0, 0], [INT16_MAX] * 4))
        return out

    def _esc_status(self, s):
        n = self._rotor_count()
        w = [_finite(x) for x in (getattr(s, "rotor_speed_rad_s", None) or ())]
        cur = [_finite(x) for x in (getattr(s, "esc_current_a", None) or ())]
        v = _finite(getattr(s, "esc_voltage_v", None), _finite(s.battery_voltage_v))
        out = []
        for idx in self._esc_groups(n):
            rpm = [cv.rad_s_to_rpm(x) for x in w[idx:idx + 4]]
            cc = cur[idx:idx + 4]
            k = min(4, n - idx)
            out.append(mavlink_codec.esc_status(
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

    def _system_time(self):
        """UTC only where the scenario has a date (sun mode "solar": day_of_year and solar_time_h at
        t = 0, in 2025, at the home longitude); else 0, as an autopilot without GPS time or RTC."""
        sun = getattr(getattr(getattr(self.sim, "env", None), "cfg", None), "sun", None)
        us = 0
        if sun is not None and sun.mode == "solar":
            t0 = 1735689600.0 + (sun.day_of_year - 1) * 86400.0 + (sun.solar_time_h - self.home_lon_deg / 15.0) * 3600.0
            us = int(round((t0 + self.t_s) * 1e6))
        return m2.MAVLink_system_time_message(us, self._boot_ms())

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
        if name == "SYSTEM_TIME":
            return [self._system_time()]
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
