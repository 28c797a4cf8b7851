"""MAVLink 2 codec: pymavlink's shipped dialects, plus the messages they lack, from mavgen.

pymavlink 2.4.50's generated dialects have no ESC_INFO (290) or ESC_STATUS (291).  Those two
are defined in ``mavlink/esc.xml`` (origin noted there) and turned into Python by pymavlink's
own ``mavgen`` on first use (about 0.1 s, once per process), so the wire order, CRC_EXTRA and
pack/unpack are mavgen's, not hand-written.  :func:`register` adds the generated classes to the
``mavlink_map`` of pymavlink's ``common`` and ``ardupilotmega`` dialects, so every pymavlink
parser in the process (the simulator's endpoint, the tlog reader, a test's client) decodes
them.  A pymavlink whose dialect already has a message keeps its own class.
"""
from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import sys
import tempfile
import threading
from pathlib import Path
from types import ModuleType

XML_PATH = Path(__file__).with_name("mavlink") / "esc.xml"
MAVLINK_MSG_ID_ESC_INFO = 290
MAVLINK_MSG_ID_ESC_STATUS = 291

_lock = threading.Lock()
_generated: ModuleType | None = None


def generated_module() -> ModuleType:
    """The Python module mavgen makes from ``esc.xml`` (generated once per process)."""
    global _generated
    with _lock:
        if _generated is None:
            _generated = _generate()
        return _generated


def _generate() -> ModuleType:
    from pymavlink.generator import mavgen
    from pymavlink.generator.mavparse import PROTOCOL_2_0

    with tempfile.TemporaryDirectory(prefix="flightsw-mavgen-") as d:
        out = os.path.join(d, "flightsw_esc.py")
        opts = mavgen.Opts(out, wire_protocol=PROTOCOL_2_0, language="Python3", validate=False)
        with contextlib.redirect_stdout(io.StringIO()):  # mavgen prints its progress
            ok = mavgen.mavgen(opts, [str(XML_PATH)])
        if not ok or not os.path.exists(out):
            raise RuntimeError(f"pymavlink mavgen failed on {XML_PATH}")
        name = "flightsw.telemetry._mavgen_esc"
        spec = importlib.util.spec_from_file_location(name, out)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return mod


def _dialects() -> list[ModuleType]:
    from pymavlink.dialects.v20 import ardupilotmega, common

    return [common, ardupilotmega]


def message_class(name: str) -> type:
    """The pymavlink message class for ``name`` ("ESC_STATUS", "BATTERY_STATUS", ...)."""
    attr = f"MAVLink_{name.lower()}_message"
    for mod in _dialects():
        cls = getattr(mod, attr, None)
        if cls is not None:
            return cls
    return getattr(generated_module(), attr)


def register() -> None:
    """Make the shipped dialects' parsers decode the generated messages too (idempotent)."""
    gen = generated_module()
    for mod in _dialects():
        for msg_id, cls in gen.mavlink_map.items():
            mod.mavlink_map.setdefault(msg_id, cls)


def esc_status(index: int, time_usec: int, rpm, voltage, current):
    """An ESC_STATUS message (ESCs ``index`` .. ``index + 3``)."""
    return message_class("ESC_STATUS")(index, time_usec, list(rpm), list(voltage), list(current))


def esc_info(index: int, time_usec: int, counter: int, count: int, connection_type: int, info: int,
             failure_flags, error_count, temperature):
    """An ESC_INFO message (ESCs ``index`` .. ``index + 3``)."""
    return message_class("ESC_INFO")(index, time_usec, counter, count, connection_type, info,
                                     list(failure_flags), list(error_count), list(temperature))


def esc_connection_type(name: str) -> int:
    """``ESC_CONNECTION_TYPE_<name>`` from the XML (e.g. "CAN" -> 4)."""
    return int(getattr(generated_module(), f"ESC_CONNECTION_TYPE_{name}"))


register()
