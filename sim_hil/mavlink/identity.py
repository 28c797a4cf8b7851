"""PX4's identity as the simulated vehicle presents it: ids, modes, stream rates, capabilities, version."""
from __future__ import annotations


from pymavlink.dialects.v20 import common as mavlink2

from flightsw.telemetry import conventions as cv
from flightsw.telemetry import mavlink_codec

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
    "SYSTEM_TIME": 1.0,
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
    "ESC_INFO": mavlink_codec.MAVLINK_MSG_ID_ESC_INFO,
    "ESC_STATUS": mavlink_codec.MAVLINK_MSG_ID_ESC_STATUS,
    "MISSION_CURRENT": m2.MAVLINK_MSG_ID_MISSION_CURRENT,
    "TIMESYNC": m2.MAVLINK_MSG_ID_TIMESYNC,
    "SYSTEM_TIME": m2.MAVLINK_MSG_ID_SYSTEM_TIME,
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

UINT16_MAX = cv.UINT16_MAX
INT16_MAX = cv.INT16_MAX
