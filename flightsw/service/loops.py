"""The service's loops: samples through the pipeline, ground reports, housekeeping (watchdog, link, budget)."""
from __future__ import annotations

import asyncio
import logging
import math
import time

from flightsw.records import Step
from flightsw.service.summary import format_status

log = logging.getLogger("flightsw.service")

#: NAMED_VALUE_FLOAT names (<= 10 characters, MAVLink's limit) of the Step's endurance fields, in hours
#: for the two margins (a float32 of hours reads at a glance on a ground station)
ENDURANCE_NAMES = (("EXCESS_H", "excess_time_s", 1.0 / 3600.0), ("CHG_MRG_H", "charge_margin_s", 1.0 / 3600.0),
                   ("NIGHT_U", "night_certificate_u", 1.0))


def endurance_values(step: Step) -> tuple[tuple[str, float], ...]:
    """The endurance NAMED_VALUE_FLOATs of ``step`` that are finite (an infinite margin is not sent)."""
    out = []
    for name, field, scale in ENDURANCE_NAMES:
        v = getattr(step, field, math.nan)
        if isinstance(v, float) and math.isfinite(v):
            out.append((name, v * scale))
    return tuple(out)


class Loops:
    """The loops of a running service (mixin of :class:`~flightsw.service.service.Service`)."""

    # ------------------------------------------------------------------ loops
    async def _report_loop(self) -> None:
        """NAMED_VALUE_FLOAT P_non, U_bound, I_PV to the ground, and the live endurance numbers
        (issue 17) when the pipeline has them: EXCESS_H (excess time [h]), CHG_MRG_H (charge
        margin [h]), NIGHT_U (the night certificate's U); a NaN one (not computed, no PV) is not sent.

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
            values += endurance_values(st)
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
