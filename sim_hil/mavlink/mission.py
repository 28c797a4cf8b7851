"""Mission protocol of the simulated PX4: upload, download, clear, set current, progress reports."""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from flightsw.control.mission_plan import MissionRawItem

log = logging.getLogger(__name__)

m2 = mavlink2


@dataclass


class _Upload:
    peer: tuple[int, int]
    mission_type: int
    count: int
    items: list = field(default_factory=list)
    next_seq: int = 0
    last_request_wall: float = 0.0
    retries: int = 0


MISSION_NAV_COMMANDS = {
    m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_CMD_NAV_LOITER_UNLIM, m2.MAV_CMD_NAV_LOITER_TIME,
    m2.MAV_CMD_NAV_RETURN_TO_LAUNCH, m2.MAV_CMD_NAV_LAND, m2.MAV_CMD_NAV_TAKEOFF,
}
MISSION_DO_COMMANDS = {m2.MAV_CMD_DO_CHANGE_SPEED}
MISSION_FRAMES = {
    m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, m2.MAV_FRAME_GLOBAL_INT,
    m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_FRAME_LOCAL_NED, m2.MAV_FRAME_MISSION,
}


# One mission item exactly as uploaded (MISSION_ITEM_INT fields): flightsw's own type.
RawMissionItem = MissionRawItem


class MissionProtocol:
    """Mission protocol: upload, download, clear, set current, MISSION_CURRENT, MISSION_ITEM_REACHED (mixin)."""

    # ----- mission protocol
    def _mission_finished(self) -> bool:
        return bool(self.missions[0]) and bool(self.state().mission_finished)

    def _on_mission_count(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype not in self.missions:
            self._mission_ack(src, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if msg.count == 0:
            self._commit_mission(mtype, [])
            self._mission_ack(src, m2.MAV_MISSION_ACCEPTED, mtype)
            return
        if msg.count > 1000:
            self._mission_ack(src, m2.MAV_MISSION_NO_SPACE, mtype)
            return
        self._upload = _Upload(src, mtype, msg.count, [None] * msg.count)
        self._request_next()

    def _request_next(self) -> None:
        up = self._upload
        self.send(m2.MAVLink_mission_request_int_message(up.peer[0], up.peer[1], up.next_seq, up.mission_type))
        up.last_request_wall = time.monotonic()

    def _service_upload(self) -> None:
        up = self._upload
        if up is None or time.monotonic() - up.last_request_wall < 0.5:
            return
        if up.retries >= 5:
            self._upload = None
            self.stats["mission_upload_timeouts"] += 1
            self._mission_ack(up.peer, m2.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            return
        up.retries += 1
        self._request_next()

    def _on_mission_item_int(self, msg, src) -> None:
        self._mission_item(msg, src, int(msg.x), int(msg.y))

    def _on_mission_item(self, msg, src) -> None:  # deprecated float version
        if msg.frame in (m2.MAV_FRAME_LOCAL_NED, m2.MAV_FRAME_MISSION):
            self._mission_item(msg, src, int(round(msg.x * 1e4)), int(round(msg.y * 1e4)))
        else:
            self._mission_item(msg, src, int(round(msg.x * 1e7)), int(round(msg.y * 1e7)))

    def _mission_item(self, msg, src, x: int, y: int) -> None:
        up = self._upload
        if up is None or src != up.peer or getattr(msg, "mission_type", 0) != up.mission_type:
            self.stats["mission_item_unexpected"] += 1
            return
        if msg.seq != up.next_seq:
            self.stats["mission_item_out_of_order"] += 1
            self._request_next()
            return
        item = RawMissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                              msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z, up.mission_type)
        err = self._check_item(item)
        if err != m2.MAV_MISSION_ACCEPTED:
            self._upload = None
            self._mission_ack(src, err, up.mission_type)
            return
        up.items[msg.seq] = item
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            self._request_next()
            return
        self._upload = None
        try:
            self._commit_mission(up.mission_type, up.items)
        except (ValueError, TypeError) as exc:
            log.info("mission refused: %s", exc)
            self._mission_ack(src, m2.MAV_MISSION_INVALID, up.mission_type)
            return
        except Exception as exc:  # the sim failed: tell the sender instead of going silent
            self.stats["rx_handler_errors"] += 1
            log.warning("mission commit failed: %s", exc)
            self._mission_ack(src, m2.MAV_MISSION_ERROR, up.mission_type)
            return
        self._mission_ack(src, m2.MAV_MISSION_ACCEPTED, up.mission_type)

    def _check_item(self, item: RawMissionItem) -> int:
        if item.mission_type != 0:
            return m2.MAV_MISSION_ACCEPTED  # fence / rally: stored, not flown
        if item.command not in MISSION_NAV_COMMANDS | MISSION_DO_COMMANDS:
            return m2.MAV_MISSION_UNSUPPORTED
        if item.command in MISSION_NAV_COMMANDS and item.command != m2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if item.frame not in MISSION_FRAMES or item.frame == m2.MAV_FRAME_MISSION:
                return m2.MAV_MISSION_UNSUPPORTED_FRAME
            if item.frame != m2.MAV_FRAME_LOCAL_NED:
                if not -90e7 <= item.x <= 90e7:
                    return m2.MAV_MISSION_INVALID_PARAM5_X
                if not -180e7 <= item.y <= 180e7:
                    return m2.MAV_MISSION_INVALID_PARAM6_Y
            if not math.isfinite(item.z):
                return m2.MAV_MISSION_INVALID_PARAM7
        return m2.MAV_MISSION_ACCEPTED

    def _item_local(self, it: RawMissionItem) -> tuple[float, float, float]:
        """NED position [m] of a navigation item (x, y of LOCAL_NED items are 1e-4 m)."""
        if it.frame == m2.MAV_FRAME_LOCAL_NED:
            return it.x * 1e-4, it.y * 1e-4, float(it.z)
        n, e = self._global_to_ned(it.x, it.y)
        if it.frame in (m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_INT):
            return n, e, self.home_alt_m - float(it.z)
        return n, e, -float(it.z)

    def _commit_mission(self, mission_type: int, items: list[RawMissionItem]) -> None:
        if mission_type != 0:
            self.missions[mission_type] = list(items)
            return
        if items:
            self.sim.set_mission(self._to_sim_items(items))
        else:
            self.sim.clear_mission()
        self.missions[0] = list(items)
        self.mission_current_seq = 0
        self._last_reported_current = -1
        self._reached_sent = set()
        self._invalidate()
        self.send(self._mission_current())

    def _to_sim_items(self, items: list[RawMissionItem]):
        """MAVLink items -> the sim's MissionItem (lat/lon, altitude above home), one to one."""
        from sim_hil.simulation import MissionItem

        out = []
        for it in items:
            lat = lon = rel = 0.0
            if it.command in MISSION_NAV_COMMANDS and it.command != m2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                if it.frame == m2.MAV_FRAME_LOCAL_NED:  # x, y in 1e-4 m, z down
                    lat_e7, lon_e7, _ = self._ned_to_global(it.x * 1e-4, it.y * 1e-4, 0.0)
                    lat, lon, rel = lat_e7 * 1e-7, lon_e7 * 1e-7, -float(it.z)
                else:
                    lat, lon = it.x * 1e-7, it.y * 1e-7
                    amsl = it.frame in (m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_INT)
                    rel = float(it.z) - self.home_alt_m if amsl else float(it.z)
            speed = None
            if it.command == m2.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2) and it.param2 > 0:
                speed = float(it.param2)
            hold = float(it.param1) if it.command in (m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_CMD_NAV_LOITER_TIME) else 0.0
            if it.command == m2.MAV_CMD_NAV_LOITER_UNLIM:
                hold = 1e9  # loiter until told otherwise
            acc = float(it.param2) if it.command == m2.MAV_CMD_NAV_WAYPOINT and it.param2 > 0 else None
            command = m2.MAV_CMD_NAV_WAYPOINT if it.command in (m2.MAV_CMD_NAV_LOITER_TIME,
                                                                m2.MAV_CMD_NAV_LOITER_UNLIM) else it.command
            out.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=rel, command=command,
                                   speed_m_s=speed, acceptance_radius_m=acc,
                                   hold_s=hold if math.isfinite(hold) and hold > 0 else 0.0, seq=it.seq))
        return out

    def _mission_ack(self, src, result: int, mission_type: int) -> None:
        self.send(m2.MAVLink_mission_ack_message(src[0], src[1], result, mission_type))

    def _on_mission_request_list(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        items = self.missions.get(mtype)
        if items is None:
            self._mission_ack(src, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        self.send(m2.MAVLink_mission_count_message(src[0], src[1], len(items), mtype))

    def _on_mission_request_int(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        items = self.missions.get(mtype)
        if items is None or not 0 <= msg.seq < len(items):
            self._mission_ack(src, m2.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[msg.seq]
        self.send(m2.MAVLink_mission_item_int_message(
            src[0], src[1], it.seq, it.frame, it.command, 1 if (mtype == 0 and it.seq == self.mission_current_seq) else 0,
            it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, mtype))

    _on_mission_request = _on_mission_request_int  # deprecated float request: answer with ITEM_INT

    def _on_mission_ack(self, msg, src) -> None:
        pass  # end of a download; nothing to release

    def _on_mission_clear_all(self, msg, src) -> None:
        mtype = getattr(msg, "mission_type", 0)
        types = list(self.missions) if mtype == m2.MAV_MISSION_TYPE_ALL else [mtype]
        if any(t not in self.missions for t in types):
            self._mission_ack(src, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if 0 in types and self._mode() == "MISSION":
            self.sim.hold()
        for t in types:
            self._commit_mission(t, [])
        self._mission_ack(src, m2.MAV_MISSION_ACCEPTED, mtype)

    def _on_mission_set_current(self, msg, src) -> None:
        self._set_mission_current(msg.seq)

    def _set_mission_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.missions[0]) or not self.sim.set_current_mission_item(seq):
            return False
        self.mission_current_seq = seq
        self._reached_sent = {s for s in self._reached_sent if s < seq}
        self._last_reported_current = seq
        self._invalidate()
        self.send(self._mission_current())
        return True

    def _track_mission(self) -> None:
        """Follow the sim's mission progress: MISSION_CURRENT on change, MISSION_ITEM_REACHED once per item."""
        if not self.missions[0]:
            return
        s = self.state()
        reached = int(s.mission_reached_seq)
        for seq in range(reached + 1):
            if seq not in self._reached_sent:
                self._reached_sent.add(seq)
                self.send(m2.MAVLink_mission_item_reached_message(seq))
        # PX4 reports the last item as current once the mission is complete
        self.mission_current_seq = len(self.missions[0]) - 1 if s.mission_finished else int(s.mission_current_seq)
        if self.mission_current_seq != self._last_reported_current:
            self._last_reported_current = self.mission_current_seq
            self.send(self._mission_current())
