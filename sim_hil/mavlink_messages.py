"""MAVLink 2 messages the installed pymavlink's ``common`` dialect lacks.

pymavlink 2.4.50's generated ``common`` has no ESC_INFO (290) or ESC_STATUS
(291), although both are in upstream common.xml.  These classes follow the
generated code's layout (wire order = fields sorted by type size) with the
upstream field lists; ``crc_extra`` is computed here the way mavgen does it
(X.25 CRC over the name, field types, names and array lengths), giving 251
and 10 as in the upstream C headers.  :func:`register` adds them to the
dialect's ``mavlink_map`` so any pymavlink parser in this process (the
endpoint's and a test client's) decodes them.
"""
from __future__ import annotations

import struct
from typing import Sequence

from pymavlink.dialects.v20 import common as mavlink2

_SIZE = {"uint64_t": 8, "int64_t": 8, "double": 8, "uint32_t": 4, "int32_t": 4, "float": 4,
         "uint16_t": 2, "int16_t": 2, "uint8_t": 1, "int8_t": 1, "char": 1}
_FMT = {"uint64_t": "Q", "int64_t": "q", "double": "d", "uint32_t": "I", "int32_t": "i", "float": "f",
        "uint16_t": "H", "int16_t": "h", "uint8_t": "B", "int8_t": "b", "char": "c"}

MAVLINK_MSG_ID_ESC_INFO = 290
MAVLINK_MSG_ID_ESC_STATUS = 291


def crc_extra(name: str, fields: Sequence[tuple[str, str, int]]) -> int:
    """mavgen's CRC_EXTRA seed for message ``name`` with (type, name, array_len) fields."""
    crc = mavlink2.x25crc((name + " ").encode())
    for ftype, fname, alen in _wire_order(fields):
        crc.accumulate((ftype + " ").encode())
        crc.accumulate((fname + " ").encode())
        if alen:
            crc.accumulate(bytes([alen]))
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


def _wire_order(fields):
    # stable sort by element size, largest first (MAVLink wire ordering rule)
    return sorted(fields, key=lambda f: -_SIZE[f[0]])


def _make(msg_id: int, msgname: str, fields: list[tuple[str, str, int]]) -> type:
    ordered = _wire_order(fields)
    fmt = "<" + "".join((str(a) if a else "") + _FMT[t] for t, _, a in ordered)
    names = [n for _, n, _ in fields]
    onames = [n for _, n, _ in ordered]
    extra = crc_extra(msgname, fields)

    class _Msg(mavlink2.MAVLink_message):
        id = msg_id
        fieldnames = names
        ordered_fieldnames = onames
        fieldtypes = [t for t, _, _ in fields]
        fielddisplays_by_name: dict = {}
        fieldenums_by_name: dict = {}
        fieldunits_by_name: dict = {}
        native_format = bytearray(("<" + "".join(_FMT[t] for t, _, _ in ordered)).encode())
        orders = [onames.index(n) for n in names]
        lengths = [a if a else 1 for _, _, a in ordered]
        array_lengths = [a for _, _, a in ordered]
        crc_extra = extra
        unpacker = struct.Struct(fmt)
        instance_field = "index"
        instance_offset = -1

        def __init__(self, *args, **kwargs):
            mavlink2.MAVLink_message.__init__(self, msg_id, msgname)
            self._fieldnames = names
            self._instance_field = "index"
            self._instance_offset = -1
            values = dict(zip(names, args))
            values.update(kwargs)
            for n in names:
                setattr(self, n, values[n])

        def pack(self, mav, force_mavlink1: bool = False) -> bytes:
            flat = []
            for t, n, a in ordered:
                v = getattr(self, n)
                if a:
                    flat.extend(list(v)[:a])
                else:
                    flat.append(v)
            return self._pack(mav, self.crc_extra, self.unpacker.pack(*flat), force_mavlink1=force_mavlink1)

    _Msg.msgname = msgname
    _Msg.__name__ = f"MAVLink_{msgname.lower()}_message"
    _Msg.__qualname__ = _Msg.__name__
    return _Msg


MAVLink_esc_info_message = _make(MAVLINK_MSG_ID_ESC_INFO, "ESC_INFO", [
    ("uint8_t", "index", 0), ("uint64_t", "time_usec", 0), ("uint16_t", "counter", 0),
    ("uint8_t", "count", 0), ("uint8_t", "connection_type", 0), ("uint8_t", "info", 0),
    ("uint16_t", "failure_flags", 4), ("uint32_t", "error_count", 4), ("int16_t", "temperature", 4),
])
MAVLink_esc_status_message = _make(MAVLINK_MSG_ID_ESC_STATUS, "ESC_STATUS", [
    ("uint8_t", "index", 0), ("uint64_t", "time_usec", 0), ("int32_t", "rpm", 4),
    ("float", "voltage", 4), ("float", "current", 4),
])

#: ESC_CONNECTION_TYPE_CAN (upstream enum value 4): the sim's ESCs report on the CAN bus.
ESC_CONNECTION_TYPE_CAN = 4


def register() -> None:
    """Make pymavlink's v2 ``common`` parser decode ESC_INFO and ESC_STATUS (idempotent)."""
    mavlink2.mavlink_map.setdefault(MAVLINK_MSG_ID_ESC_INFO, MAVLink_esc_info_message)
    mavlink2.mavlink_map.setdefault(MAVLINK_MSG_ID_ESC_STATUS, MAVLink_esc_status_message)


register()
