"""Parameter protocol: PARAM_REQUEST_LIST/READ, PARAM_SET with the stored value echoed (also when refused)."""
from __future__ import annotations

import logging

from pymavlink.dialects.v20 import common as mavlink2

from sim_hil.mavlink.values import decode_param_value, encode_param_value

log = logging.getLogger(__name__)

m2 = mavlink2


class ParamProtocol:
    """MAVLink parameter protocol v1 with PX4's bytewise INT32 encoding (mixin of MavlinkVehicle)."""

    # ----- params
    def _param_names(self) -> list[str]:
        return self.sim.params.names()

    def _param_is_int(self, name: str) -> bool:
        return self.sim.params.param_type(name) == "INT32"

    def _send_param(self, name: str, index: int | None = None, count: int | None = None) -> None:
        names = self._param_names()
        if index is None:
            index = names.index(name)
        is_int = self._param_is_int(name)
        value = self.sim.get_param(name)
        self.send(m2.MAVLink_param_value_message(
            name.encode("ascii"), encode_param_value(value, is_int),
            m2.MAV_PARAM_TYPE_INT32 if is_int else m2.MAV_PARAM_TYPE_REAL32,
            len(names) if count is None else count, index))

    def _on_param_request_list(self, msg, src) -> None:
        names = self._param_names()
        for i, name in enumerate(names):
            self._send_param(name, i, len(names))

    def _on_param_request_read(self, msg, src) -> None:
        names = self._param_names()
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self.stats["param_unknown"] += 1
                return
            name = names[msg.param_index]
        else:
            name = _param_id(msg.param_id)
            if name not in names:
                self.stats["param_unknown"] += 1  # PX4 stays silent for unknown names
                return
        self._send_param(name)

    def _on_named_value_float(self, msg, src) -> None:
        """A companion's report (flightsw's P_non, U_bound, I_PV): counted by name, for the tests."""
        name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
        self.named_values[name.rstrip("\x00")] += 1

    def _on_param_set(self, msg, src) -> None:
        name = _param_id(msg.param_id)
        names = self._param_names()
        if name not in names:
            self.stats["param_unknown"] += 1
            return
        value = decode_param_value(msg.param_value, msg.param_type)
        ok = False
        try:
            ok = bool(self.sim.set_param(name, value))
        except (ValueError, TypeError) as exc:  # out of range or wrong type: echo the old value
            log.info("PARAM_SET %s=%r refused: %s", name, value, exc)
        self._invalidate()
        if not ok:
            self.stats["param_set_refused"] += 1
        self._send_param(name)  # echo: MAVSDK accepts only when value and type match
        for other in getattr(self.sim.params, "last_side_effects", ()):
            self._send_param(other)  # PX4 announces the parameters it changed itself


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]
