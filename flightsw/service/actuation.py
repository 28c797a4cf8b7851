"""Acting on a decision: the parameter transaction, the commanded speed, the re-timed mission."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from flightsw.adapters.param_writer import TxnResult
from flightsw.records import Action, Step, is_finite


async def restore_live_speed(link: Any, journal: Any, restored: dict[str, float], autopilot: str,
                             timeout_s: float) -> str:
    """After the originals are back: command the live speed they stand for (DO_CHANGE_SPEED), which
    a LIMIT_SPEED had lowered.  Returns what happened, for the terminal and the journal."""
    from flightsw.control.autopilot_params import ParamMap
    pm = ParamMap(autopilot if autopilot in ("px4", "ardupilot") else "px4")
    speed = pm.speed_limit_m_s(restored)
    if speed is None or not speed > 0:
        return "live speed not restored: no restored speed parameter to take it from"
    try:
        await link.set_current_speed(speed, timeout_s=timeout_s)
    except Exception as exc:
        text = f"live speed {speed:.2f} m/s (DO_CHANGE_SPEED) not accepted: {exc}"
        kind = "speed_command_failed"
    else:
        text, kind = f"restore: DO_CHANGE_SPEED {speed:.3f} m/s accepted (the original cruise speed)", "restore_speed"
    if journal is not None:
        journal.event(kind, text)
    return text


@dataclass(frozen=True)
class LiveLimit:
    """A live speed a LIMIT_SPEED commanded (DO_CHANGE_SPEED) and what the vehicle flew before it."""
    before_m_s: float | None    # ground speed when the first live limit was commanded (None: unknown)


@dataclass(frozen=True)
class SpeedPlan:
    """What to command after verified speed writes (pure: :func:`live_speed_plan`)."""
    speed_m_s: float | None      # the DO_CHANGE_SPEED to send, None: send none
    reason: str                  # why none (or "accepted")
    warn: bool                   # say it to the terminal and the journal
    live_limit: LiveLimit | None  # the live limit in force after the command succeeds


def live_speed_plan(action: Action, cap_m_s: float, floor_m_s: float, ground_speed_m_s: float | None,
                    live_limit: LiveLimit | None) -> SpeedPlan:
    """The live speed (MAV_CMD_DO_CHANGE_SPEED) after verified LIMIT_SPEED / RESTORE speed writes.

    Never speed the vehicle up with a limit: on LIMIT_SPEED command the cap only when the vehicle flies
    faster than it.  A RESTORE commands a live speed only when a live limit was commanded, and no faster
    than the vehicle flew before that limit: a vehicle that hovered (0.01 m/s) when the clouds came is
    not told to creep at 0.01 m/s when they go.  No speed below ``floor_m_s`` is ever commanded (the
    parameter caps stay the lasting limit).  Rounded down to 1 mm/s, so never above the cap.
    """
    if action == Action.LIMIT_SPEED:
        if ground_speed_m_s is not None and ground_speed_m_s <= cap_m_s:
            return SpeedPlan(None, "already slower", False, live_limit)
        speed = cap_m_s
        after = live_limit if live_limit is not None else LiveLimit(ground_speed_m_s)
    else:
        if live_limit is None:
            return SpeedPlan(None, "no live limit to lift", False, None)
        before = live_limit.before_m_s
        speed = cap_m_s if before is None else min(cap_m_s, before)
        after = None
    if not speed >= floor_m_s:
        return SpeedPlan(None, (f"live speed not commanded: {speed:.2f} m/s is below service.speed_floor_m_s "
                                f"{floor_m_s:.2f} m/s (the parameter caps stay)"), True,
                         after if action == Action.LIMIT_SPEED else None)
    return SpeedPlan(math.floor(speed * 1000.0) / 1000.0, "accepted", False, after)


class Actuation:
    """Decisions -> the vehicle (mixin of :class:`~flightsw.service.service.Service`)."""

    # ------------------------------------------------------------------ decisions
    async def _execute(self, step: Step) -> None:
        d = step.decision
        assert self.writer is not None
        res: TxnResult = await self.writer.apply(d.writes)
        self.summary.transactions += 1
        if res.ok:
            self.summary.transactions_ok += 1
            self._confirmed.update(res.applied)
            self.summary.writes.append(dict(res.applied))
            await self._note_params()
            if self.journal is not None:
                await self._pipe_input("set_originals", self.journal.originals())
            await self.say(f"{d.action.value}: {res.summary}")
            speed_written = any(n in self._speed_names() for n in res.applied)
            if d.action in (Action.LIMIT_SPEED, Action.RESTORE) and speed_written and self.settings.service.command_speed:
                await self._command_speed(d.action)
            if d.action == Action.LIMIT_SPEED and speed_written and self.settings.service.retime_mission:
                await self._retime_mission(step)
        else:
            if res.rolled_back:
                self.summary.rollbacks += 1
            await self.say(f"{d.action.value} not applied: {res.summary}", "warning")
            await self._refresh_params()

    def _speed_names(self) -> tuple[str, ...]:
        from flightsw.control.autopilot_params import ParamMap
        ap = self.link.autopilot if self.link is not None else "px4"
        return ParamMap(ap if ap in ("px4", "ardupilot") else "px4").speed_names()

    def _speed_cap_m_s(self) -> float | None:
        """The confirmed horizontal speed cap [m/s]: min over the autopilot's speed parameters."""
        from flightsw.control.autopilot_params import ParamMap
        ap = self.link.autopilot if self.link is not None else "px4"
        v = ParamMap(ap if ap in ("px4", "ardupilot") else "px4").speed_limit_m_s(self._confirmed)
        return v if v is not None and math.isfinite(v) and v > 0 else None

    async def _command_speed(self, action: Action) -> bool:
        """After verified LIMIT_SPEED / RESTORE speed writes: MAV_CMD_DO_CHANGE_SPEED to the new cap.

        The live speed is set to the confirmed cap (rounded down to 1 mm/s, so
        never above it); a cap below ``service.speed_floor_m_s`` is not
        commanded.  Bounded by ``connection.command_timeout_s``, journalled
        ("speed_command" / "speed_command_failed") and reported.  A refusal or
        timeout does NOT undo the verified parameter writes: they are the
        lasting limit (the autopilot clamps its mission / reposition speed to
        them); the live command only makes the vehicle slow down now.
        """
        cap = self._speed_cap_m_s()
        if cap is None or self.link is None:
            return False
        last = getattr(self, "_last_step", None)
        gs = last.sample.ground_speed_m_s if last is not None else None
        plan = live_speed_plan(action, cap, self.settings.service.speed_floor_m_s, gs, self._live_limit)
        if plan.speed_m_s is None:
            self.summary.speed_commands.append((cap, False, plan.reason))
            if plan.warn:
                if self.journal is not None:
                    self.journal.event("speed_command_skipped", plan.reason)
                await self.say(plan.reason, "warning")
            self._live_limit = plan.live_limit
            return False
        speed = plan.speed_m_s
        try:
            await self.link.set_current_speed(speed, timeout_s=self.settings.connection.command_timeout_s)
        except Exception as exc:
            text = (f"{action.value}: DO_CHANGE_SPEED {speed:.2f} m/s failed ({exc}); "
                    f"the verified parameter writes stay")
            self.summary.speed_commands.append((speed, False, str(exc)))
            if self.journal is not None:
                self.journal.event("speed_command_failed", text)
            await self.say(text, "warning")
            return False
        self.summary.speed_commands.append((speed, True, "accepted"))
        self._live_limit = plan.live_limit
        if self.journal is not None:
            self.journal.event("speed_command", f"{action.value}: DO_CHANGE_SPEED {speed:.3f} m/s accepted")
        await self.say(f"{action.value}: live speed {speed:.2f} m/s (DO_CHANGE_SPEED)")
        return True

    async def _retime_mission(self, step: Step) -> bool:
        """On LIMIT_SPEED with ``service.retime_mission``: cap the mission's legs at the new speed cap.

        P_g is the live estimate (the solar speed of the present sun), the
        certified speed the confirmed parameter cap; the mission is uploaded
        only when it changed, resumed at the vehicle's current item.  A failure
        is reported; it changes nothing else (the parameter caps stay).
        """
        from flightsw.adapters.mission import retime_vehicle_mission
        from flightsw.control.retiming import limits_for_vehicle
        cap = self._speed_cap_m_s()
        if cap is None or self.link is None:
            return False
        pg = getattr(step.estimate, "pg_w", None)
        pg = float(pg) if is_finite(pg) and pg > 0 else None
        try:
            limits = limits_for_vehicle(self.vehicle, pg_w=pg, certified_speed_m_s=cap)
            res = await retime_vehicle_mission(self.link, limits, default_speed_m_s=cap, journal=self.journal,
                                               verify_wait_s=2 * self.settings.connection.heartbeat_timeout_s)
        except Exception as exc:  # a bad vehicle model must not end the service
            self.summary.retimes.append((False, str(exc)))
            await self.say(f"mission not re-timed: {exc}", "warning")
            return False
        self.summary.retimes.append((res.ok, res.reason))
        if res.changed or not res.ok:
            await self.say(f"mission {'re-timed' if res.ok else 'NOT re-timed'}: {res.reason}",
                           "info" if res.ok else "warning")
        return res.ok

    async def _handle_decision(self, step: Step, journal_first: bool = False) -> bool:
        """Mode handling; returns True when a transaction was started.

        journal_first: record and commit the step (its decision) before the
        transaction starts (write-ahead: after a kill -9 the journal holds the
        decision behind every value sent)."""
        d = step.decision
        changed = d.action != self._last_action
        self._last_action = d.action
        if not d.acts:
            return False
        self.summary.decisions_acting += 1
        writes = " ".join(f"{w.name}={w.value:g}" for w in d.writes)
        if self.mode == "monitor":
            if changed:
                await self.say(f"{d.action.value} would help: {d.reason}", "notice")
            return False
        if self.mode == "advise":
            if changed:
                await self.say(f"ADVISE {d.action.value} {writes}: {d.reason}", "notice")
            return False
        # active
        if not d.writes:
            return False
        if self._txn is not None and not self._txn.done():
            return False
        if time.monotonic() - self._last_txn_wall < self.settings.service.min_write_interval_s:
            return False
        conflict = getattr(self.link, "conflict", "") if self.link is not None else ""
        if conflict:
            return False  # the writer would refuse anyway; the conflict is reported once by housekeeping
        self._last_txn_wall = time.monotonic()
        if journal_first and self.journal is not None:
            self.journal.record_step(step, mode=self.mode, executed=True)
            self.journal.flush()
        self._txn = self._spawn(self._execute(step), "retune")
        return True
