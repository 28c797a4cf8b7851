"""Re-time the vehicle's mission through MAVSDK: download, plan, upload, resume.

Download the mission through mission_raw, plan it with
:func:`flightsw.control.mission_plan.plan_mission_retime`, upload it only when
it changed, then put the vehicle back on the mission item it was flying
(MISSION_SET_CURRENT) and command that leg's speed live
(MAV_CMD_DO_CHANGE_SPEED), because a new mission restarts at item 0 on PX4,
ArduPilot and sim_hil.

A failed upload: the MAVLink mission protocol replaces the stored mission only
once the last item arrived (PX4 writes the new plan to its other dataman slot
and switches on completion; sim_hil commits on the last item), so the vehicle
keeps the mission it had.  :func:`retime_vehicle_mission` says so only after
checking: it waits for the link and downloads the mission again
(``vehicle_mission`` = "original" | "new" | "unknown").
"""
from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

from flightsw.control.mission_plan import MissionRawItem, MissionRetimePlan, plan_mission_retime
from flightsw.control.retiming import RetimeLimits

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
