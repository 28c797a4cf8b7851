"""Field encodings of the endpoint: PX4's bytewise INT32 parameters, finite numbers, quaternions."""
from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import common as mavlink2

m2 = mavlink2

# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def encode_param_value(value: float, is_int: bool) -> float:
    """PX4 bytewise encoding: an INT32 travels as the float with the same 4 bytes."""
    if is_int:
        return struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
    return float(value)


def decode_param_value(raw: float, param_type: int) -> float:
    """Inverse of :func:`encode_param_value` for an incoming PARAM_SET."""
    b = struct.pack("<f", raw)
    if param_type == m2.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", b)[0])
    if param_type == m2.MAV_PARAM_TYPE_UINT32:
        return float(struct.unpack("<I", b)[0])
    if param_type in (m2.MAV_PARAM_TYPE_INT8, m2.MAV_PARAM_TYPE_INT16):
        return float(struct.unpack("<i", b)[0])
    if param_type in (m2.MAV_PARAM_TYPE_UINT8, m2.MAV_PARAM_TYPE_UINT16):
        return float(struct.unpack("<I", b)[0])
    return float(raw)


def _finite(x, default=0.0) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return default
    return x if math.isfinite(x) else default


def _clamp_int(x, lo, hi, default):
    try:
        v = float(x)
    except (TypeError, ValueError):
        return default
    if not math.isfinite(v):
        return default
    return int(max(lo, min(hi, round(v))))


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """ZYX Euler angles [rad] -> quaternion [w, x, y, z] (MAVLink convention)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


#: BATTERY_STATUS / SYS_STATUS ``current_battery`` is int16 centiamperes; -1 means "not measured"
CURRENT_CA_LIMIT = 32767


def current_battery_ca(current_a) -> tuple[int, bool]:
    """(``current_battery`` [cA] for a current [A], whether it was clamped).

    -1 when the current is not measured (None or not finite).  A measured current beyond what int16 cA
    holds (+-327.67 A) is sent as +-INT16_MAX (as ArduPilot's GCS_MAVLink constrains it): MAVLink has
    no way to say more; the caller says it was clamped.  A measured -0.01 A is sent as 0, never as -1
    (which a receiver reads as "no current sensor")."""
    try:
        a = float(current_a)
    except (TypeError, ValueError):
        return -1, False
    if not math.isfinite(a):
        return -1, False
    ca = int(round(a * 100.0))
    if ca > CURRENT_CA_LIMIT or ca < -CURRENT_CA_LIMIT:
        return (CURRENT_CA_LIMIT if ca > 0 else -CURRENT_CA_LIMIT), True
    return (0 if ca == -1 else ca), False
