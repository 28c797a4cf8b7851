"""The companion-computer service: all asyncio wiring in one place.

    MAVSDK link (telemetry samples) --+
                                      +--> Pipeline.step(sample) --> Step
    CAN reader (MPPT, BatteryInfo) ---+        |
                                               +--> journal (every step, batched)
                                               +--> ground: NAMED_VALUE_FLOAT, STATUSTEXT
                                               +--> mode: monitor (report) | advise (report the
                                                    action) | active (ParamWriter transaction, then
                                                    for speed changes MAV_CMD_DO_CHANGE_SPEED to the
                                                    new cap and, when configured, the mission re-timed)

The pipeline is the pure core shared with log replay; this module only moves
records between it and the world.  Every task the service starts is
cancelled and awaited at the end; SIGINT / SIGTERM end it cleanly (with the
saved originals restored when ``service.restore_on_exit``); under systemd it
sends READY / WATCHDOG / STOPPING through ``$NOTIFY_SOCKET`` (sd_notify
protocol, plain datagram socket, no extra dependency).
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import json
import logging
import math
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, TextIO

from flightsw.adapters.aiotools import cancel_and_wait, with_timeout
from flightsw.adapters.config import Settings
from flightsw.adapters.journal import Journal
from flightsw.adapters.param_writer import ParamWriter, TxnResult
from flightsw.pipeline_factory import telemetry_policy
from flightsw.quantiles import StreamingQuantiles
from flightsw.records import Action, Sample, Step, is_finite

log = logging.getLogger("flightsw.service")


# ---------------------------------------------------------------------------
# systemd notify


class SdNotify:
    """sd_notify(3) over the ``NOTIFY_SOCKET`` datagram socket; a no-op outside systemd."""

    def __init__(self, env: dict[str, str] | None = None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self.addr: str | None = None
        self.sock: socket.socket | None = None
        if addr:
            self.addr = "\0" + addr[1:] if addr.startswith("@") else addr  # abstract namespace
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ok_pid = not pid or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 1e6 if usec.isdigit() and ok_pid else None

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def notify(self, msg: str) -> bool:
        if self.sock is None:
            return False
        try:
            self.sock.sendto(msg.encode(), self.addr)
            return True
        except OSError:
            return False

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


# ---------------------------------------------------------------------------
# pieces built from the settings


def effective_bounds(settings: Settings, autopilot: str) -> dict[str, Any]:
    """The writer's bounds: the one parameter table narrowed by the config's ``[bounds]``, exactly
    the specs the policy decides in (:meth:`ParamMap.with_limits`), as write-plan
    :class:`~flightsw.control.write_plan.Limits` (resolution and safe direction included).

    Never falls back to the un-narrowed bounds: a failure here is an error, not a wider envelope.
    The other autopilot's names keep their configured bound (they are never written here)."""
    from flightsw.control.autopilot_params import ParamMap
    from flightsw.control.write_plan import limits_of
    pm = ParamMap(autopilot if autopilot in ("px4", "ardupilot") else "px4").with_limits(settings.bounds)
    return {n: pm.spec(n).limits if n in pm.names else limits_of(b) for n, b in settings.bounds.items()}


def firmware_clamps(autopilot: str) -> dict[str, tuple[str, ...]]:
    """{cap: parameters the autopilot lowers to it by itself} from the one parameter table."""
    from flightsw.control.autopilot_params import ParamMap
    return ParamMap(autopilot if autopilot in ("px4", "ardupilot") else "px4").firmware_clamps()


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


def relevant_params(settings: Settings, autopilot: str) -> list[str]:
    """Parameter names the policy reads (the autopilot's map, else the configured bounds)."""
    try:
        from flightsw.control.autopilot_params import ParamMap
        names = list(ParamMap(autopilot if autopilot in ("px4", "ardupilot") else "px4").names)
    except Exception:
        px4 = autopilot != "ardupilot"
        names = [n for n in settings.bounds if n.startswith("MPC_") == px4]
    return names


# ---------------------------------------------------------------------------
# the service


SUMMARY_KEEP = 20_000   # newest steps kept for the terminal's timeline (the journal keeps them all)


@dataclass
class ServiceSummary:
    steps: int = 0
    decisions_acting: int = 0
    transactions: int = 0
    transactions_ok: int = 0
    rollbacks: int = 0
    restored: bool | None = None
    max_upper_bound: float = 0.0
    max_pnon: float = 0.0
    first_t_s: float | None = None
    last_t_s: float | None = None
    # Bounded: the service runs for months (10 Hz x 90 days = 7.8 million steps): latency as a
    # streaming sketch over every step, the timeline as a ring of the newest steps.
    latency_ms: StreamingQuantiles = field(default_factory=StreamingQuantiles)
    last_latency_ms: float = math.nan
    steps_log: collections.deque = field(default_factory=lambda: collections.deque(maxlen=SUMMARY_KEEP))  # t, U, pnon, action, exec
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=1000))
    link_losses: int = 0
    reboots: int = 0
    writes: list[dict[str, float]] = field(default_factory=list)
    speed_commands: list[tuple[float, bool, str]] = field(default_factory=list)   # speed [m/s], ok, result
    retimes: list[tuple[bool, str]] = field(default_factory=list)                 # ok, reason
    error: str = ""
    link_up: bool = False                 # the autopilot was reached at least once
    originals_left: int = 0               # saved originals still not restored at exit
    conflicts: int = 0                    # times a second MAVLink source was detected
    pipeline_resets: int = 0              # reboots / time-base changes that reset the pipeline
    write_counts: dict[str, int] = field(default_factory=dict)   # policy writes per parameter (this flight)

    @property
    def exit_code(self) -> int:
        """0 only when the link came up and no saved original is left on the vehicle unrestored
        (see deploy/INSTALL.md: 1 link never up, 3 originals not restored)."""
        if not self.link_up:
            return 1
        if self.restored is False or self.originals_left:
            return 3
        return 0


def format_status(step: Step, mode: str, link_ok: bool, note: str = "") -> str:
    s, e, m, d = step.sample, step.estimate, step.margin, step.decision
    v = f"{s.battery_voltage_v:5.2f}V" if is_finite(s.battery_voltage_v) else "  -- V"
    i = f"{s.battery_current_a:+6.2f}A" if is_finite(s.battery_current_a) else "  -- A"
    spd = s.ground_speed_m_s
    spd_s = f"{spd:4.1f}m/s" if spd is not None else " -- m/s"
    ok = "ok" if m.ok else "!!"
    return (f"t={s.t_s:7.1f}s {v} {i} {spd_s} Ipv={e.ipv_a:5.2f}±{e.ipv_std_a:4.2f}A Pnon={e.pnon:5.2f} "
            f"U={m.upper_bound:5.3f}/eps={m.epsilon:g} {ok} act={d.action.value} mode={mode}"
            f"{'' if link_ok else ' LINK-LOST'}{(' ' + note) if note else ''}")


class Service:
    """One run of the service; ``await Service(settings, vehicle).run()``."""

    def __init__(self, settings: Settings, vehicle: Any, *, out: TextIO | None = None,
                 pipeline_factory: Callable[[Settings, Any, str], Any] | None = None,
                 install_signal_handlers: bool = True, notify: SdNotify | None = None,
                 on_step: Callable[[Step, int], None] | None = None, record_dir: str | None = None):
        self.settings = settings
        self.vehicle = vehicle
        self.mode = settings.service.mode
        self.out = out if out is not None else sys.stdout
        if pipeline_factory is None:
            from flightsw.pipeline_factory import pipeline_from_settings as pipeline_factory
        self.pipeline_factory = pipeline_factory   # (settings, vehicle, autopilot) -> Pipeline
        self.install_signal_handlers = install_signal_handlers
        self.notify = notify if notify is not None else SdNotify()
        self.on_step = on_step
        self.record_dir = record_dir   # --record DIR: the MAVLink the link received, as a .tlog
        self.recorder: Any = None
        self._pipe_steps = 0           # pipeline steps done (counted in the pipeline's thread)
        self.summary = ServiceSummary()
        self.stop_event = asyncio.Event()
        self.link: Any = None
        self.can: Any = None
        self.journal: Journal | None = None
        self.writer: ParamWriter | None = None
        self.pipeline: Any = None
        self._tasks: set[asyncio.Task] = set()
        self._txn: asyncio.Task | None = None
        self._last_txn_wall = -math.inf
        self._last_action = Action.NONE
        self._confirmed: dict[str, float] = {}
        self._tty = hasattr(self.out, "isatty") and self.out.isatty()
        self.until_t_s: float | None = None
        self._pre_limit_speed_m_s: float | None = None  # ground speed before the first LIMIT_SPEED
        # The pipeline (OUQ solves) runs on one worker thread, never on the event loop, so a slow
        # solve cannot stall heartbeats, parameter transactions or shutdown; one thread keeps
        # step() and note_params() strictly ordered.
        self._pipe_exec = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="flightsw-pipeline")

    # ------------------------------------------------------------------ pipeline inputs
    def _pipe_step(self, sample: Sample) -> Step:
        """One pipeline step (in the pipeline's thread)."""
        step = self.pipeline.step(sample)
        self._pipe_steps += 1
        return step

    def _pipe_input_now(self, call: str, arg: Any) -> None:
        """A pipeline input other than a Sample (in the pipeline's thread), journaled with the number
        of steps before it, so the audit replay applies it at the same point of the stream."""
        if self.journal is not None:
            self.journal.event("pipeline_input", json.dumps({"after_steps": self._pipe_steps, "call": call,
                                                             "arg": arg}))
        getattr(self.pipeline, call)(arg)

    async def _pipe_input(self, call: str, arg: Any) -> None:
        await asyncio.get_running_loop().run_in_executor(self._pipe_exec, self._pipe_input_now, call, arg)

    def _on_can_frame(self, msg: Any) -> None:
        self._can_local_us = self.link.local_us()
        self.link.record_can_frame(self._can_local_us, msg)

    def _on_can_reading(self, reading: Any) -> None:
        from flightsw.adapters.can_bus import power_fields
        self.link.feed_power(self._can_local_us, *power_fields(reading))

    def _start_recording(self) -> None:
        """``--record DIR``: every message the link feeds its assembler goes to DIR/<session>.tlog on the
        link's local time; the journal says where and on which origin (the audit replay needs both)."""
        from flightsw.telemetry.tlog import TelemetryRecorder
        assert self.journal is not None and self.link is not None
        os.makedirs(self.record_dir, exist_ok=True)
        path = os.path.join(self.record_dir, f"flight-{self.journal.session}.tlog")
        # the link's local time 0 (its monotonic origin) on the wall clock
        t0 = time.time() - (time.monotonic_ns() - self.link._origin_ns) * 1e-9
        self.recorder = TelemetryRecorder(path, t0_unix_s=t0, autopilot=self.settings.connection.autopilot)
        self.link.recorder = self.recorder
        self.journal.set_meta("record_tlog", os.path.abspath(path))
        self.journal.set_meta("record_t0_us", str(self.recorder.writer._t0_us))
        self.journal.set_meta("record_first_step", str(self.journal._next_step))
        self._print(f"[record] MAVLink received -> {path}")

    # ------------------------------------------------------------------ helpers
    def _spawn(self, coro, name: str) -> asyncio.Task:
        t = asyncio.create_task(coro, name=name)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    def _print(self, line: str, *, status: bool = False) -> None:
        try:
            if status and self._tty:
                self.out.write("\r\x1b[K" + line)
            else:
                if self._tty:
                    self.out.write("\r\x1b[K")
                self.out.write(line + "\n")
            self.out.flush()
        except (OSError, ValueError):
            pass

    async def say(self, text: str, severity: str = "info") -> None:
        """STATUSTEXT to the ground + a terminal line + a journal event."""
        self._print(f"[{severity}] {text}")
        self.summary.events.append(text)
        if self.journal is not None:
            self.journal.event("say", text)
        if self.link is not None and self.settings.service.ground_reports and self.link.connected:
            try:
                await self.link.send_statustext(f"flightsw: {text}", severity)
            except Exception as exc:
                log.debug("statustext: %s", exc)

    def request_stop(self) -> None:
        self.stop_event.set()

    # ------------------------------------------------------------------ link events
    def _on_link_event(self, kind: str, text: str) -> None:
        if self.journal is not None:
            self.journal.event(kind, text)
        self.summary.events.append(f"{kind}: {text}")
        self._print(f"[link] {kind}: {text}")
        if kind in ("link_back", "reboot"):
            self._spawn(self._after_link_event(kind), f"after-{kind}")

    async def _after_link_event(self, kind: str) -> None:
        if kind == "reboot" and self.pipeline is not None:
            # the old estimate, margin and timers describe a vehicle that is gone
            self.summary.pipeline_resets += 1
            await self._pipe_input("note_reset", "the link saw the autopilot reboot")
        await asyncio.sleep(0.2)
        if self.writer is not None and self.writer.pending_rollback:
            ok = await self.writer.recover()
            self._print(f"[link] pending rollback {'completed' if ok else 'still pending'}")
        await self._refresh_params()
        if kind == "reboot" and self.writer is not None and self.writer.known_good:
            # PX4 keeps parameters over a reboot; verify the known-good values are what it runs
            diff = {n: v for n, v in self.writer.known_good.items()
                    if n in self._confirmed and abs(self._confirmed[n] - v) > 1e-4 * max(1.0, abs(v))}
            if diff:
                await self.say(f"after reboot {len(diff)} parameter(s) differ from known-good: rewriting", "warning")
                await self.writer.apply(diff)
                await self._refresh_params()

    async def _refresh_params(self) -> None:
        if self.link is None or not self.link.connected:
            return
        names = relevant_params(self.settings, self.link.autopilot)
        vals: dict[str, float] = {}
        for n in names:
            try:
                vals[n] = await self.link.get_param(n)
            except Exception as exc:
                log.debug("param %s: %s", n, exc)
        if vals:
            self._confirmed.update(vals)
            await self._note_params()

    async def _note_params(self) -> None:
        if self.pipeline is not None:
            await self._pipe_input("note_params", dict(self._confirmed))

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
        floor = self.settings.service.speed_floor_m_s
        if cap is None or self.link is None:
            return False
        if cap < floor:
            text = (f"live speed not commanded: cap {cap:.2f} m/s is below service.speed_floor_m_s "
                    f"{floor:.2f} m/s (the parameter caps stay)")
            self.summary.speed_commands.append((cap, False, "below floor"))
            if self.journal is not None:
                self.journal.event("speed_command_skipped", text)
            await self.say(text, "warning")
            return False
        # Never speed the vehicle up with a "limit": on LIMIT_SPEED command only when it
        # flies faster than the cap; on RESTORE go no faster than it flew before the first limit.
        last = getattr(self, "_last_step", None)
        gs = last.sample.ground_speed_m_s if last is not None else None
        if action == Action.LIMIT_SPEED:
            if self._pre_limit_speed_m_s is None and gs is not None:
                self._pre_limit_speed_m_s = gs
            if gs is not None and gs <= cap:
                self.summary.speed_commands.append((cap, False, "already slower"))
                return False
        elif self._pre_limit_speed_m_s is not None:
            cap = min(cap, self._pre_limit_speed_m_s)
        speed = math.floor(cap * 1000.0) / 1000.0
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

    # ------------------------------------------------------------------ loops
    async def _report_loop(self) -> None:
        """NAMED_VALUE_FLOAT P_non, U_bound, I_PV to the ground.

        ArduPilot forwards every one to its other links.  PX4 keeps only the
        last NAMED_VALUE_FLOAT it received and republishes it at its own stream
        rate (measured on PX4 SITL: only I_PV, the last of three, ever reached
        UDP 14550), so on PX4 one name goes per period, in rotation.
        """
        period = self.settings.service.ground_report_interval_s
        turn = 0
        while True:
            await asyncio.sleep(period)
            st = self._last_step
            if st is None or self.link is None or not self.link.connected or not self.settings.service.ground_reports:
                continue
            values = (("P_non", st.estimate.pnon), ("U_bound", st.margin.upper_bound), ("I_PV", st.estimate.ipv_a))
            if self.link.autopilot == "px4":
                values = (values[turn % len(values)],)
                turn += 1
            try:
                for name, v in values:
                    await self.link.send_named_value_float(name, v)
            except Exception as exc:
                log.debug("named value: %s", exc)

    async def _housekeeping_loop(self) -> None:
        status = self.settings.service.status_interval_s
        wd = self.notify.watchdog_s
        next_status = next_wd = time.monotonic()
        conflict_was = ""
        while True:
            now = time.monotonic()
            conflict = getattr(self.link, "conflict", "") if self.link is not None else ""
            if conflict and not conflict_was:
                self.summary.conflicts += 1
                if self.journal is not None:
                    self.journal.event("conflict", conflict)
                await self.say(f"{conflict}: no parameter writes until it clears", "critical")
            elif conflict_was and not conflict:
                await self.say("second-source conflict cleared", "warning")
            conflict_was = conflict
            if now >= next_status:
                st = self._last_step
                if st is not None:
                    line = format_status(st, self.mode, bool(self.link and self.link.connected))
                    if self.settings.service.status_line:
                        self._print(line, status=True)
                    self.notify.notify(f"STATUS={line[:200]}")
                next_status = now + status
            if wd and now >= next_wd:
                # Ping while the loop runs and samples flow.  With the link up but no step for
                # longer than the watchdog period the pipeline is stuck: let systemd restart us.
                # A lost link is not a reason to restart (MAVSDK reconnects by itself).
                link_up = bool(self.link and self.link.connected)
                stalled = link_up and self._last_step_wall and now - self._last_step_wall > max(wd, 5.0)
                if not stalled:
                    self.notify.notify("WATCHDOG=1")
                next_wd = now + wd / 2
            await asyncio.sleep(0.05)

    def account_step(self, step: Step, executed: bool, latency_ms: float) -> None:
        """What every step leaves behind: the bounded summary and the journal's batch (an executed
        step was journalled before its writes).  Memory does not grow with the number of steps."""
        self._last_step = step
        self._last_step_wall = time.monotonic()
        sm = self.summary
        sm.steps += 1
        sm.latency_ms.add(latency_ms)
        sm.last_latency_ms = latency_ms
        sm.first_t_s = step.sample.t_s if sm.first_t_s is None else sm.first_t_s
        sm.last_t_s = step.sample.t_s
        u = step.margin.upper_bound
        sm.max_upper_bound = max(sm.max_upper_bound, u) if math.isfinite(u) else sm.max_upper_bound
        if math.isfinite(step.estimate.pnon):
            sm.max_pnon = max(sm.max_pnon, step.estimate.pnon)
        sm.steps_log.append((step.sample.t_s, u, step.estimate.pnon, step.decision.action.value, executed))
        if self.journal is not None and not executed:
            self.journal.record_step(step, mode=self.mode, executed=executed)

    async def _sample_loop(self) -> None:
        assert self.link is not None
        loop = asyncio.get_running_loop()
        while not self.stop_event.is_set():  # ends by itself on a stop, not only by cancellation
            item = await self.link.next_sample(1.0)
            if item is None:
                continue
            sample, arrival_ns = item
            try:
                step = await loop.run_in_executor(self._pipe_exec, self._pipe_step, sample)
            except Exception as exc:  # bad data must never kill the loop
                log.exception("pipeline step failed")
                self.summary.error = repr(exc)
                continue
            executed = await self._handle_decision(step, journal_first=True)
            self.account_step(step, executed, (time.perf_counter_ns() - arrival_ns) / 1e6)
            if self.on_step is not None:
                self.on_step(step, arrival_ns)
            if self.until_t_s is not None and step.sample.t_s >= self.until_t_s:
                self.request_stop()

    # ------------------------------------------------------------------ run
    async def run(self, *, duration_s: float | None = None, until_t_s: float | None = None) -> ServiceSummary:
        """Run until SIGINT/SIGTERM, ``request_stop()``, ``duration_s`` of wall time or a
        sample with vehicle time ``t_s >= until_t_s``."""
        self.until_t_s = until_t_s
        from flightsw.adapters.mavsdk_link import MavsdkLink
        s = self.settings
        c = s.connection
        self._last_step: Step | None = None
        self._last_step_wall = 0.0
        loop = asyncio.get_running_loop()
        if self.install_signal_handlers:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.add_signal_handler(sig, self.request_stop)
                except (NotImplementedError, RuntimeError):
                    pass
        self.journal = Journal(s.journal.path, synchronous=s.journal.synchronous)
        self.journal.event("start", f"mode={self.mode} url={c.url} config={s.source}")
        # steps are committed on the journal's writer thread, never on this event loop
        self.journal.start_writer(s.journal.flush_interval_s)
        n_motors = c.n_motors or int(getattr(getattr(self.vehicle, "rotors", None), "count", 4) or 4)
        self.link = MavsdkLink(c.url, autopilot=c.autopilot, system_wait_s=c.system_wait_s,
                               telemetry_rate_hz=c.telemetry_rate_hz, param_timeout_s=c.param_timeout_s,
                               command_timeout_s=c.command_timeout_s, max_concurrent_calls=c.max_concurrent_calls,
                               executor_workers=c.executor_workers, heartbeat_timeout_s=c.heartbeat_timeout_s,
                               main_battery_id=c.main_battery_id, pv_battery_id=c.pv_battery_id,
                               pv_current_sign=c.pv_current_sign, n_motors=n_motors,
                               mission_timeout_s=c.mission_timeout_s,
                               telemetry_policy=telemetry_policy(s, self.vehicle))
        self.link.on_event(self._on_link_event)
        if self.record_dir is not None:
            self._start_recording()
        try:
            try:
                await self.link.connect()
            except Exception as exc:
                self.summary.error = str(exc)
                self._print(f"[error] {exc}")
                self.link = None
                return self.summary
            self.summary.link_up = True
            self._print(f"[link] connected to {self.link.autopilot} on {c.url}"
                        f"{' (streams not acknowledged: ' + '; '.join(self.link.stream_errors) + ')' if self.link.stream_errors else ''}")
            if s.can.channel:
                from flightsw.adapters.can_bus import CanPowerReader
                # CAN readings go into the link's assembler at their arrival (the MPPT's PV values win
                # while fresh), and the raw frames into the recording, so the audit replays them too
                self.can = CanPowerReader(s.can.channel, node_id=s.can.node_id, stale_s=s.can.stale_s,
                                          on_frame=self._on_can_frame, on_reading=self._on_can_reading)
                await self.can.start()
                self.journal.set_meta("can_channel", s.can.channel)
                self._print(f"[can] reading DroneCAN power frames on {s.can.channel}")
            ap = self.link.autopilot if self.link.autopilot in ("px4", "ardupilot") else "px4"
            self.pipeline = self.pipeline_factory(s, self.vehicle, ap)
            self.journal.set_meta("autopilot", ap)
            bounds = effective_bounds(s, self.link.autopilot)
            self.writer = ParamWriter(self.link, self.journal, bounds, s.write, say=self.say,
                                      rollback_wait_s=max(5.0, 2 * c.heartbeat_timeout_s + c.param_timeout_s),
                                      dependents=firmware_clamps(self.link.autopilot))
            await self._refresh_params()
            held = self.journal.originals()
            if held:
                # originals from an earlier run that was not restored: RESTORE returns to those
                await self._pipe_input("set_originals", held)
            self.notify.notify("READY=1")
            await self.say(f"started in {self.mode} mode")
            self._spawn(self._sample_loop(), "samples")
            self._spawn(self._housekeeping_loop(), "housekeeping")
            self._spawn(self._report_loop(), "ground-reports")
            waiter = asyncio.ensure_future(self.stop_event.wait())
            try:
                await asyncio.wait([waiter], timeout=duration_s)
            finally:
                waiter.cancel()
        finally:
            await self._shutdown()
        return self.summary

    async def _shutdown(self) -> None:
        self.notify.notify("STOPPING=1")
        # 1: let a retune transaction in flight finish (it rolls back itself on failure)
        if self._txn is not None and not self._txn.done():
            try:
                await with_timeout(asyncio.shield(self._txn), self.settings.connection.param_timeout_s * 4 + 5)
            except (TimeoutError, Exception):
                pass
        # 2: stop our loops, bounded: a task that absorbs its cancellation must not hang the exit
        await cancel_and_wait(list(self._tasks), 5.0, "service tasks")
        self._tasks.clear()
        # 3: originals back on the vehicle if configured
        if (self.writer is not None and self.link is not None and self.settings.service.restore_on_exit
                and self.journal is not None and self.journal.originals()):
            try:
                commanded = self.journal.speed_commanded()
                res = await with_timeout(self.writer.restore(), 30.0)
                self.summary.restored = res.ok
                self._print(f"[exit] restore: {res.reason} ({len(res.applied)} parameters)")
                if res.ok and commanded and self.link.connected:
                    self._print("[exit] " + await restore_live_speed(
                        self.link, self.journal, dict(res.applied), self.link.autopilot,
                        self.settings.connection.command_timeout_s))
            except Exception as exc:
                self.summary.restored = False
                self._print(f"[exit] restore failed: {exc}; run `flightsw restore` when the link is back")
        if self.pipeline is not None:
            self.summary.write_counts = dict(self.pipeline.policy.write_counts)
            if self.journal is not None:
                self.journal.event("write_budget", " ".join(f"{n}={k}" for n, k in sorted(
                    self.summary.write_counts.items())) or "no writes")
        if self.journal is not None:
            try:
                self.summary.originals_left = len(self.journal.originals())
            except Exception as exc:
                log.error("journal: %s", exc)
        if self.writer is not None:
            self.summary.rollbacks = max(self.summary.rollbacks, self.writer.rollbacks)
        if self.link is not None:
            self.summary.link_losses = self.link.link_losses
            self.summary.reboots = self.link.reboots
        if self.can is not None:
            await self.can.stop()
        if self.link is not None:
            await self.link.close()
            if self.recorder is not None:
                self.link.recorder = None
                self.recorder.close()
                if self.journal is not None:
                    # the audit says so when the live queue dropped samples the recording holds
                    self.journal.set_meta("record_samples_dropped", str(self.link.samples_dropped))
                    self.journal.set_meta("record_errors", str(self.recorder.errors))
        if self.journal is not None:
            self.journal.event("stop", f"steps={self.summary.steps}")
            self.journal.close()
        self.notify.close()
        self._pipe_exec.shutdown(wait=False, cancel_futures=True)
        if self._tty:
            self.out.write("\n")
