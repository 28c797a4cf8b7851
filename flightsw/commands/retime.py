"""``flightsw retime``: re-time the vehicle's mission under the solar power budget.

Download the mission through MAVSDK's mission_raw, cap every leg's speed at
the solar-powered / certified speed (Section VI, :mod:`flightsw.control.retiming`),
rewrite or insert MAV_CMD_DO_CHANGE_SPEED items so the vehicle never flies a
leg faster than the cap, and upload it only when it changed; then put the
vehicle back on the mission item it was flying (MISSION_SET_CURRENT) and
command that leg's speed live (MAV_CMD_DO_CHANGE_SPEED), because a new mission
restarts at item 0 on PX4, ArduPilot and sim_hil.

Only ever lowers speeds: an existing DO_CHANGE_SPEED above the cap is lowered
to it, one below is kept; a DO_CHANGE_SPEED item is inserted before the first
navigation item flown faster than the cap (the vehicle's default cruise speed
above the cap).  Waypoint positions, frames and every other item are untouched.

Figure 11's acceleration bound a_max(v) = (P_g - P_av - 1/2 rho C_d A v^3) / (m v)
at the cap is reported (``accel_limit_m_s2``; PX4 ``MPC_ACC_HOR``, ArduPilot
``WPNAV_ACCEL``) but not written: parameter writes go through the service's
bounded, verified :class:`flightsw.adapters.param_writer.ParamWriter`.

A failed upload: the MAVLink mission protocol replaces the stored mission only
once the last item arrived (PX4 writes the new plan to its other dataman slot
and switches on completion; sim_hil commits on the last item), so the vehicle
keeps the mission it had.  :func:`retime_vehicle_mission` says so only after
checking: it waits for the link and downloads the mission again
(``vehicle_mission`` = "original" | "new" | "unknown").

:func:`plan_mission_retime` is pure (items in, items out); the async part
is :func:`retime_vehicle_mission`.
"""
from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

from flightsw.control.retiming import RetimedMission, RetimeLimits, Waypoint, retime_mission

HELP = "re-time the vehicle's mission: cap leg speeds at the solar / certified speed (DO_CHANGE_SPEED)"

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
EARTH_RADIUS_M = 6378137.0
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
        d = dataclasses.asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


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
        n = math.radians(lat - lat0) * EARTH_RADIUS_M
        e = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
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


# ---------------------------------------------------------------------------
# on the vehicle


@dataclass
class RetimeResult:
    ok: bool
    changed: bool
    uploaded: bool
    dry_run: bool
    reason: str
    plan: MissionRetimePlan | None = None
    vehicle_mission: str = "unchanged"        # unchanged | new | original | other | unknown
    resume_ok: bool | None = None
    live_speed_ok: bool | None = None
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "changed": self.changed, "uploaded": self.uploaded, "dry_run": self.dry_run,
                "reason": self.reason, "vehicle_mission": self.vehicle_mission, "resume_ok": self.resume_ok,
                "live_speed_ok": self.live_speed_ok, "warnings": list(self.warnings),
                "plan": self.plan.to_dict() if self.plan is not None else None,
                "items": [it.to_dict() for it in self.plan.items] if self.plan is not None else []}


async def vehicle_default_speed_m_s(link: Any) -> float | None:
    """The vehicle's cruise speed outside DO_CHANGE_SPEED [m/s] from its speed parameters, None if unreadable."""
    from flightsw.control.autopilot_params import ParamMap
    pm = ParamMap(link.autopilot if link.autopilot in ("px4", "ardupilot") else "px4")
    vals = {}
    for n in pm.speed_names():
        try:
            vals[n] = await link.get_param(n)
        except Exception:
            continue
    v = pm.speed_limit_m_s(vals) if vals else None
    return v if v is not None and math.isfinite(v) and v > 0 else None


def _current_seq(link: Any, items: Sequence[Any], since: float) -> int | None:
    """The vehicle's current item: a MISSION_CURRENT that arrived after ``since`` (the download's
    start), else the item the download flagged ``current``."""
    mc = link.mission_current(since=since) if hasattr(link, "mission_current") else None
    if mc is not None and 0 <= mc[0] < len(items):
        return mc[0]
    flagged = [int(it.seq) for it in items if int(it.current) == 1]
    return flagged[0] if flagged else None


async def _wait_connected(link: Any, wait_s: float) -> bool:
    loop = asyncio.get_running_loop()
    end = loop.time() + wait_s
    while not link.connected and loop.time() < end:
        await asyncio.sleep(0.1)
    return bool(link.connected)


async def retime_vehicle_mission(link: Any, limits: RetimeLimits, *, default_speed_m_s: float | None = None,
                                 dry_run: bool = False, command_live_speed: bool = True,
                                 verify_wait_s: float = 10.0, journal: Any = None) -> RetimeResult:
    """Download, re-time (:func:`plan_mission_retime`), upload when changed, resume, command the leg speed.

    ``link``: a connected :class:`flightsw.adapters.mavsdk_link.MavsdkLink`
    (every call on it is bounded by its timeouts).  ``default_speed_m_s``:
    None = read from the vehicle's speed parameters.  Never raises for a
    vehicle-side failure: ``RetimeResult.ok`` / ``reason`` say what happened.
    A failed upload is followed by a check download (after waiting up to
    ``verify_wait_s`` for the link): ``vehicle_mission`` "original" means the
    vehicle verifiably kept its previous mission.
    """
    def note(kind: str, text: str) -> None:
        if journal is not None:
            try:
                journal.event(kind, text)
            except Exception:
                pass

    t_download = time.monotonic()
    try:
        items = await link.download_mission()
    except Exception as exc:
        return RetimeResult(False, False, False, dry_run, f"cannot download the mission: {exc}")
    if default_speed_m_s is None:
        default_speed_m_s = await vehicle_default_speed_m_s(link)
    cur = _current_seq(link, items, t_download) if items else None
    try:
        plan = plan_mission_retime(items, limits, default_speed_m_s=default_speed_m_s, current_seq=cur)
    except ValueError as exc:
        return RetimeResult(False, False, False, dry_run, f"cannot re-time this mission: {exc}")
    if not plan.feasible:
        return RetimeResult(False, False, False, dry_run, f"not re-timed: {plan.reason}", plan)
    if not plan.changed or dry_run:
        return RetimeResult(True, plan.changed, False, dry_run,
                            ("dry run: would upload; " if dry_run and plan.changed else "") + plan.reason, plan)
    # the vehicle may have moved on while we planned: take the freshest current item
    cur2 = _current_seq(link, items, t_download)
    if cur2 != cur:
        plan = plan_mission_retime(items, limits, default_speed_m_s=default_speed_m_s, current_seq=cur2)
    res = RetimeResult(False, True, False, False, plan.reason, plan)
    try:
        await link.upload_mission(plan.items)
    except Exception as exc:
        res.reason = f"upload failed ({exc})"
        kept = "unknown"
        loop = asyncio.get_running_loop()
        deadline = loop.time() + verify_wait_s
        last_err = ""
        while loop.time() < deadline:
            # the link may not be declared lost yet: retry the check until it answers or time is up
            if not await _wait_connected(link, max(0.0, deadline - loop.time())):
                break
            try:
                back = [MissionRawItem.from_any(i) for i in await link.download_mission()]
            except Exception as exc2:
                last_err = str(exc2)
                await asyncio.sleep(0.5)
                continue
            if [b.content() for b in back] == [o.content() for o in plan.original]:
                kept = "original"
            elif [b.content() for b in back] == [n.content() for n in plan.items]:
                kept = "new"
            else:
                kept = "other"
            break
        if kept == "unknown" and last_err:
            res.warnings.append(f"check download failed: {last_err}")
        res.vehicle_mission = kept
        res.reason += {"original": "; the vehicle keeps its previous mission (checked by download)",
                       "new": "; but the vehicle holds the re-timed mission (checked by download)",
                       "other": "; the vehicle holds a mission that is neither (changed meanwhile?)",
                       "unknown": "; could not check which mission the vehicle holds: download it before "
                                  "relying on it"}[kept]
        res.uploaded = kept == "new"
        note("retime_failed", res.reason)
        if not res.uploaded:
            return res
    res.uploaded = True
    res.vehicle_mission = "new"
    note("retime", f"{plan.reason}; resume at item {plan.resume_index}")
    res.resume_ok = True
    if plan.resume_index > 0:
        try:
            await link.set_current_mission_item(plan.resume_index)
        except Exception as exc:
            res.resume_ok = False
            res.warnings.append(f"MISSION_SET_CURRENT {plan.resume_index} failed ({exc}): the vehicle restarts "
                                f"the mission at item 0")
    if command_live_speed and plan.resume_index > 0 and plan.resume_speed_m_s is not None:
        try:
            await link.set_current_speed(plan.resume_speed_m_s)
            res.live_speed_ok = True
        except Exception as exc:
            res.live_speed_ok = False
            res.warnings.append(f"live DO_CHANGE_SPEED {plan.resume_speed_m_s:.2f} m/s failed ({exc})")
    for w in res.warnings:
        note("retime_warning", w)
    res.ok = bool(res.resume_ok)
    res.reason = f"uploaded: {plan.reason}" + ("" if res.ok else "; " + "; ".join(res.warnings))
    return res


# ---------------------------------------------------------------------------
# command line


def add_arguments(p) -> None:
    p.add_argument("--connect", metavar="URL", help="MAVSDK URL (default: the config's connection.url)")
    p.add_argument("--vehicle", metavar="V", help="shipped vehicle name or TOML path (default: the config's)")
    p.add_argument("--config", metavar="FILE", help="service config (connection settings)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed-m-s", type=float, metavar="X",
                   help="certified speed [m/s] to cap at (also capped at speed_margin x the solar speed)")
    g.add_argument("--pg-w", type=float, metavar="W", help="solar power P_g [W] for the solar speed "
                                                           "(default: the vehicle's eta G A_PV)")
    p.add_argument("--speed-margin", type=float, default=0.9,
                   help="fraction of the solar-powered speed used for cruise (default 0.9)")
    p.add_argument("--dry-run", action="store_true", help="plan and print, do not upload")
    p.add_argument("--no-live-speed", action="store_true",
                   help="after upload do not command the resumed leg's speed (MAV_CMD_DO_CHANGE_SPEED)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def _print_plan(res: RetimeResult, out) -> None:
    plan = res.plan
    if plan is not None:
        print(f"speed cap {plan.speed_cap_m_s:.2f} m/s (solar speed {plan.solar_speed_m_s:.2f} m/s); "
              f"Fig. 11 acceleration bound {plan.accel_limit_m_s2:.2f} m/s^2 (MPC_ACC_HOR / WPNAV_ACCEL, "
              f"not written)", file=out)
        if plan.retimed is not None:
            print(f"{'to item':>7} {'dist m':>8} {'req m/s':>8} {'new m/s':>8} {'acc m/s2':>8} {'time s':>8}  why",
                  file=out)
            for leg, tgt in zip(plan.retimed.legs, plan.leg_targets):
                req = f"{leg.requested_speed_m_s:8.2f}" if leg.requested_speed_m_s < 1e3 else "   dflt?"
                print(f"{tgt:7d} {leg.distance_m:8.1f} {req} {leg.speed_m_s:8.2f} {leg.accel_m_s2:8.2f} "
                      f"{leg.duration_s:8.1f}  {leg.limited_by}", file=out)
        for c in plan.rewritten:
            print(f"  DO_CHANGE_SPEED seq {c.seq}: {c.old_m_s:g} -> {c.new_m_s:g} m/s", file=out)
        for k in plan.inserted:
            print(f"  inserted DO_CHANGE_SPEED {plan.items[k].param2:g} m/s at item {k}", file=out)
        if plan.changed:
            print(f"  resume at item {plan.resume_index} (vehicle was at {plan.current_seq})", file=out)
    for w in res.warnings:
        print(f"warning: {w}", file=out)
    print(f"retime: {res.reason}", file=out)


async def retime_command(settings, vehicle, *, url: str | None, speed_m_s: float | None, pg_w: float | None,
                         speed_margin: float = 0.9, dry_run: bool = False, live_speed: bool = True,
                         as_json: bool = False, out=None) -> int:
    out = out if out is not None else sys.stdout
    from flightsw.adapters.mavsdk_link import LinkError, MavsdkLink
    from flightsw.control.retiming import limits_for_vehicle
    try:
        limits = limits_for_vehicle(vehicle, pg_w=pg_w, certified_speed_m_s=speed_m_s, speed_margin=speed_margin)
    except ValueError as exc:
        print(f"retime: {exc}", file=sys.stderr)
        return 2
    c = settings.connection
    link = MavsdkLink(url or c.url, autopilot=c.autopilot, system_wait_s=c.system_wait_s,
                      param_timeout_s=c.param_timeout_s, command_timeout_s=c.command_timeout_s,
                      max_concurrent_calls=c.max_concurrent_calls, executor_workers=c.executor_workers,
                      heartbeat_timeout_s=c.heartbeat_timeout_s, mission_timeout_s=c.mission_timeout_s,
                      telemetry_rate_hz=1.0)
    try:
        await link.connect()
    except LinkError as exc:
        print(f"retime: {exc}", file=sys.stderr)
        return 1
    try:
        res = await retime_vehicle_mission(link, limits, dry_run=dry_run, command_live_speed=live_speed,
                                           verify_wait_s=max(5.0, 2 * c.heartbeat_timeout_s))
    finally:
        await link.close()
    if as_json:
        print(json.dumps(res.to_dict(), allow_nan=False, default=str), file=out)
    else:
        _print_plan(res, out)
    return 0 if res.ok else 1


def run(args) -> int:
    from flightsw.adapters.config import ConfigError, load_settings
    from flightsw.vehicle import load_vehicle
    try:
        s = load_settings(args.config, check_core=False)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    for name in ("speed_m_s", "pg_w"):
        v = getattr(args, name, None)
        if v is not None and not (math.isfinite(v) and v > 0):
            print(f"retime: --{name.replace('_', '-')} must be a finite number > 0, got {v!r}", file=sys.stderr)
            return 2
    if not 0 < args.speed_margin <= 1:
        print(f"retime: --speed-margin must be in (0, 1], got {args.speed_margin!r}", file=sys.stderr)
        return 2
    try:
        vehicle = load_vehicle(args.vehicle or s.service.vehicle)
    except (OSError, ValueError, KeyError) as exc:
        print(f"retime: vehicle {args.vehicle or s.service.vehicle!r}: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(retime_command(s, vehicle, url=args.connect, speed_m_s=args.speed_m_s, pg_w=args.pg_w,
                                      speed_margin=args.speed_margin, dry_run=args.dry_run,
                                      live_speed=not args.no_live_speed, as_json=args.json))
