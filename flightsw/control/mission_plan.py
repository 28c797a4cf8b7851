"""Mission re-timing plan: cap a MAVLink mission's leg speeds under the solar power budget (pure).

Items in (MISSION_ITEM_INT fields, as MAVSDK's mission_raw and the MAVLink
mission protocol carry them), items out.  Every leg's speed is capped at the
solar-powered / certified speed (Section VI, :mod:`flightsw.control.retiming`):
an existing MAV_CMD_DO_CHANGE_SPEED above the cap is lowered to it, one below
is kept, and a DO_CHANGE_SPEED item is inserted before the first navigation
item flown faster than the cap (the vehicle's default cruise speed above the
cap).  Speeds are only ever lowered; waypoint positions, frames and every
other item are untouched, so planning twice changes nothing.

Figure 11's acceleration bound a_max(v) = (P_g - P_av - 1/2 rho C_d A v^3) / (m v)
at the cap is reported (``accel_limit_m_s2``; PX4 ``MPC_ACC_HOR``, ArduPilot
``WPNAV_ACCEL``), not written.  Uploading the plan to a vehicle is
:mod:`flightsw.adapters.mission`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Iterable

from flightsw.control.retiming import RetimedMission, RetimeLimits, Waypoint, retime_mission
from flightsw.telemetry.conventions import geodetic_to_ned, json_safe

# MAVLink MAV_CMD / MAV_FRAME numbers (common.xml)
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_LOITER_TURNS = 18
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LOITER_TO_ALT = 31
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_INT = 5
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_FRAME_GLOBAL_TERRAIN_ALT = 10
MAV_FRAME_GLOBAL_TERRAIN_ALT_INT = 11
GLOBAL_FRAMES = {MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_FRAME_GLOBAL_INT,
                 MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_FRAME_GLOBAL_TERRAIN_ALT, MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
#: navigation items the vehicle flies to horizontally at the cruise speed
MOVING_NAV = {MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TURNS, MAV_CMD_NAV_LOITER_TIME,
              MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_LOITER_TO_ALT}
#: DO_CHANGE_SPEED param1 speed types that set the horizontal speed (0 airspeed, 1 ground speed)
HORIZONTAL_SPEED_TYPES = (0.0, 1.0)
_SPEED_TOL_M_S = 1e-3


# ---------------------------------------------------------------------------
# the pure planner


@dataclass(frozen=True)
class MissionRawItem:
    """One mission item with the MISSION_ITEM_INT fields (as MAVSDK's mission_raw.MissionItem)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    @classmethod
    def from_any(cls, it: Any) -> "MissionRawItem":
        return cls(int(it.seq), int(it.frame), int(it.command), int(it.current), int(it.autocontinue),
                   float(it.param1), float(it.param2), float(it.param3), float(it.param4), int(it.x), int(it.y),
                   float(it.z), int(getattr(it, "mission_type", 0) or 0))

    def content(self) -> tuple:
        """Everything but seq / current, NaN made comparable (what 'changed' means)."""
        def f(v: float) -> Any:
            return "nan" if math.isnan(v) else round(v, 6)
        return (self.frame, self.command, self.autocontinue, f(self.param1), f(self.param2), f(self.param3),
                f(self.param4), self.x, self.y, f(self.z), self.mission_type)

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))


def change_speed_item(speed_m_s: float, seq: int = 0) -> MissionRawItem:
    """MAV_CMD_DO_CHANGE_SPEED: ground speed (param1 = 1) ``speed_m_s``, throttle unchanged (-1), absolute."""
    return MissionRawItem(seq, MAV_FRAME_MISSION, MAV_CMD_DO_CHANGE_SPEED, 0, 1, 1.0, float(speed_m_s), -1.0, 0.0,
                          0, 0, 0.0, 0)


def _is_speed_item(it: MissionRawItem) -> bool:
    return it.command == MAV_CMD_DO_CHANGE_SPEED and it.param1 in HORIZONTAL_SPEED_TYPES and it.mission_type == 0


def _position_ned_m(it: MissionRawItem, origin: tuple[float, float] | None) -> tuple[float, float, float] | None:
    """Local NED [m] of a navigation item (flat earth around ``origin`` = (lat, lon) [deg]), None if none."""
    if it.frame == MAV_FRAME_LOCAL_NED:
        return it.x * 1e-4, it.y * 1e-4, float(it.z)        # MISSION_ITEM_INT local: x, y in 1e-4 m, z down
    if it.frame in GLOBAL_FRAMES:
        if it.x == 0 and it.y == 0:
            return None                                      # 0/0: "here" (e.g. PX4's takeoff item)
        lat, lon = it.x * 1e-7, it.y * 1e-7
        lat0, lon0 = origin if origin is not None else (lat, lon)
        n, e, _ = geodetic_to_ned((lat0, lon0, 0.0), lat, lon, 0.0)
        return n, e, -float(it.z)
    return None


@dataclass(frozen=True)
class SpeedChange:
    """One rewritten DO_CHANGE_SPEED (original seq, old and new param2 [m/s])."""
    seq: int
    old_m_s: float
    new_m_s: float


@dataclass(frozen=True)
class MissionRetimePlan:
    original: tuple[MissionRawItem, ...]
    items: tuple[MissionRawItem, ...]          # the re-timed mission (seq renumbered, one current)
    changed: bool
    feasible: bool
    reason: str
    speed_cap_m_s: float
    solar_speed_m_s: float
    accel_limit_m_s2: float                    # Fig. 11 bound at the cap (x accel_margin)
    default_speed_m_s: float | None            # the vehicle's cruise speed outside DO_CHANGE_SPEED; None unknown
    leg_targets: tuple[int, ...]               # new index of the item each leg of ``retimed`` flies to
    retimed: RetimedMission | None
    rewritten: tuple[SpeedChange, ...] = ()
    inserted: tuple[int, ...] = ()             # new indices of inserted DO_CHANGE_SPEED items
    current_seq: int | None = None             # the vehicle's current item in the original
    resume_index: int = 0                      # MISSION_SET_CURRENT after upload
    resume_speed_m_s: float | None = None      # speed in effect for the leg flown at resume_index

    def to_dict(self) -> dict[str, Any]:
        legs = []
        if self.retimed is not None:
            for leg, tgt in zip(self.retimed.legs, self.leg_targets):
                legs.append({"to_index": tgt, "distance_m": leg.distance_m,
                             "requested_speed_m_s": _num(leg.requested_speed_m_s), "speed_m_s": leg.speed_m_s,
                             "accel_m_s2": leg.accel_m_s2, "duration_s": _num(leg.duration_s),
                             "limited_by": leg.limited_by})
        return {"changed": self.changed, "feasible": self.feasible, "reason": self.reason,
                "speed_cap_m_s": self.speed_cap_m_s, "solar_speed_m_s": self.solar_speed_m_s,
                "accel_limit_m_s2": self.accel_limit_m_s2, "default_speed_m_s": self.default_speed_m_s,
                "total_duration_s": _num(self.retimed.total_duration_s) if self.retimed else None,
                "legs": legs, "rewritten": [dataclasses.asdict(c) for c in self.rewritten],
                "inserted": list(self.inserted), "current_seq": self.current_seq,
                "resume_index": self.resume_index, "resume_speed_m_s": self.resume_speed_m_s,
                "items_before": len(self.original), "items_after": len(self.items)}


def _num(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def plan_mission_retime(items: Iterable[Any], limits: RetimeLimits, *, default_speed_m_s: float | None = None,
                        current_seq: int | None = None) -> MissionRetimePlan:
    """Re-time a raw mission (pure): cap each leg at ``limits.speed_cap_m_s`` (Section VI, Fig. 11).

    items: MISSION_ITEM_INT-like objects in seq order (mission type 0).
    default_speed_m_s: the speed the vehicle flies without a DO_CHANGE_SPEED
    (PX4 min(MPC_XY_CRUISE, MPC_XY_VEL_MAX), ArduPilot WPNAV_SPEED); None =
    unknown, taken as faster than any cap (so a DO_CHANGE_SPEED is inserted).
    current_seq: the vehicle's current item; the plan resumes there (backed up
    over the DO_CHANGE_SPEED items right before it, so they run again).
    """
    orig = tuple(MissionRawItem.from_any(i) for i in items)
    if default_speed_m_s is not None and not (math.isfinite(default_speed_m_s) and default_speed_m_s > 0):
        raise ValueError(f"default_speed_m_s must be finite and > 0 (or None), got {default_speed_m_s!r}")
    cap = limits.speed_cap_m_s
    default = default_speed_m_s if default_speed_m_s is not None else math.inf
    accel = limits.accel_for_speed(cap)
    base = dict(speed_cap_m_s=cap, solar_speed_m_s=limits.solar_speed_m_s, accel_limit_m_s2=accel,
                default_speed_m_s=default_speed_m_s, current_seq=current_seq)
    if not orig:
        return MissionRetimePlan(orig, orig, False, True, "no mission on the vehicle: nothing to re-time",
                                 leg_targets=(), retimed=None, **base)
    if any(it.mission_type != 0 for it in orig):
        raise ValueError("plan_mission_retime: only mission items (mission_type 0), not fence / rally")

    # requested speed toward every moving navigation item, as the original mission flies it
    # (MAVLink: DO_CHANGE_SPEED param2 > 0 sets it, -1 keeps it, -2 returns to the default)
    eff: float | None = None
    requested: dict[int, float] = {}
    for i, it in enumerate(orig):
        if _is_speed_item(it):
            if it.param2 > 0:
                eff = it.param2
            elif it.param2 <= -2:
                eff = None
        elif it.command in MOVING_NAV:
            requested[i] = eff if eff is not None else default

    # legs between the positioned navigation items (Section VI speed cap, Fig. 11 acceleration)
    origin = next(((it.x * 1e-7, it.y * 1e-7) for it in orig if it.frame in GLOBAL_FRAMES
                   and it.command in MOVING_NAV and (it.x, it.y) != (0, 0)), None)
    nav = [(i, _position_ned_m(orig[i], origin)) for i in requested]
    nav = [(i, p) for i, p in nav if p is not None]
    retimed = None
    target: dict[int, float] = {i: min(r, cap) for i, r in requested.items()}
    legs_to: list[int] = []
    if nav:
        big = 1e3  # stands in for an unknown default in retime_mission (which wants a finite request)
        wps = [Waypoint(*nav[0][1])] + [Waypoint(*p, speed_m_s=min(requested[i], big)) for i, p in nav]
        retimed = retime_mission(wps, limits, default_speed_m_s=min(default, big))
        for (i, _p), leg in zip(nav, retimed.legs):
            target[i] = leg.speed_m_s
            legs_to.append(i)
        if not retimed.feasible:
            return MissionRetimePlan(orig, orig, False, False, retimed.reason, leg_targets=tuple(legs_to),
                                     retimed=retimed, **base)
    elif not cap >= limits.min_speed_m_s:
        return MissionRetimePlan(orig, orig, False, False,
                                 f"speed cap {cap:.2f} m/s below the minimum {limits.min_speed_m_s:.2f} m/s",
                                 leg_targets=(), retimed=None, **base)

    # rewrite: cap every DO_CHANGE_SPEED, insert one where the vehicle would fly faster than its leg target
    new: list[MissionRawItem] = []
    index_map: dict[int, int] = {}
    speed_at: dict[int, float] = {}
    rewritten: list[SpeedChange] = []
    inserted: list[int] = []
    eff_new: float | None = None
    for i, it in enumerate(orig):
        if _is_speed_item(it):
            v = it.param2
            nv = v
            if v > 0:
                nv = min(v, cap)
            elif v < 0 and default > cap + _SPEED_TOL_M_S:
                # -1 (keep) or -2 (default): with a default above the cap either reading may be too fast
                nv = min(cap, eff_new if eff_new is not None else cap)
            if abs(nv - v) > _SPEED_TOL_M_S:
                rewritten.append(SpeedChange(it.seq, v, nv))
                it = dataclasses.replace(it, param2=nv)
            if nv > 0:
                eff_new = nv
            elif nv <= -2:
                eff_new = None
        elif i in target:
            s = target[i]
            flying = eff_new if eff_new is not None else default
            if s > 0 and flying > s + _SPEED_TOL_M_S:
                inserted.append(len(new))
                new.append(change_speed_item(s))
                eff_new = s
            speed_at[len(new)] = eff_new if eff_new is not None else default
        index_map[i] = len(new)
        new.append(it)

    # resume where the vehicle is, re-running the speed items right before that item
    resume = 0
    resume_speed = None
    if current_seq is not None:
        pos = next((k for k, it in enumerate(orig) if it.seq == current_seq), None)
        if pos is not None:
            resume = index_map[pos]
            v = speed_at.get(resume)
            resume_speed = v if v is not None and math.isfinite(v) else None
            while resume > 0 and new[resume - 1].command == MAV_CMD_DO_CHANGE_SPEED:
                resume -= 1
    out = tuple(dataclasses.replace(it, seq=k, current=1 if k == resume else 0) for k, it in enumerate(new))
    changed = [a.content() for a in out] != [b.content() for b in orig]
    why = []
    if rewritten:
        why.append(f"{len(rewritten)} DO_CHANGE_SPEED item(s) lowered to <= {cap:.2f} m/s")
    if inserted:
        why.append(f"{len(inserted)} DO_CHANGE_SPEED {cap:.2f} m/s item(s) inserted")
    reason = (("; ".join(why) if why else f"every leg already flies at <= {cap:.2f} m/s: unchanged")
              + (f" ({retimed.reason})" if retimed is not None else ""))
    return MissionRetimePlan(orig, out, changed, True, reason, leg_targets=tuple(index_map[i] for i in legs_to),
                             retimed=retimed, rewritten=tuple(rewritten), inserted=tuple(inserted),
                             resume_index=resume, resume_speed_m_s=resume_speed, **base)
