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
protocol, plain datagram socket, no extra dependenc"""
from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import math
import os
import signal
import sys
from typing import Any, Callable, TextIO

from flightsw.adapters.aiotools import cancel_and_wait, with_timeout
from flightsw.adapters.config import Settings, core_params
from flightsw.adapters.journal import Journal
from flightsw.adapters.param_writer import ParamWriter
from flightsw.pipeline_factory import telemetry_policy
from flightsw.records import Action, Sample, Step
from flightsw.service.actuation import Actuation, LiveLimit, restore_live_speed
from flightsw.service.loops import Loops
from flightsw.service.summary import ServiceSummary
from flightsw.service.systemd import SdNotify
from flightsw.service.wiring import effective_bounds, firmware_clamps, relevant_params

log = logging.getLogger("flightsw.service")


class Service(Actuation, Loops):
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
        self._live_limit: LiveLimit | None = None  # a live speed a LIMIT_SPEED commanded (None: none)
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
        t0 = self.link.wall_time_of_local_zero_s()
        self.recorder = TelemetryRecorder(path, t0_unix_s=t0, autopilot=self.settings.connection.autopilot)
        self.link.recorder = self.recorder
        self.journal.set_meta("record_tlog", os.path.abspath(path))
        self.journal.set_meta("record_t0_us", str(self.recorder.t0_us))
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
        # The pipeline is built once the link knows the autopilot; its endurance stage imports pvlib
        # (0.5-2 s, longer on a loaded CPU): import it now, before samples can queue behind it (the
        # audit saw the live queue drop 5 samples when the import happened after the connect)
        if getattr(self.vehicle, "has_pv", False) and core_params(s, "endurance").enabled:
            from flightsw.endurance.live import faiman_coefficients
            faiman_coefficients()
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
