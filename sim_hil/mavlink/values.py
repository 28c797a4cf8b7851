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
