"""MAVLink link to the autopilot through MAVSDK 4.x (native binding, ``mavsdk.asyncio``).

What it does:

* connects (``udpin://127.0.0.1:14540``, ``serial:///dev/ttyAMA0:921600``, ...) as
  a companion computer (sysid 1, compid 195), waits for the autopilot's first
  HEARTBEAT with a timeout and reads the autopilot type (PX4 / ArduPilot);
* asks for the streams it needs: ``TelemetryAsync.set_rate_*`` and, for
  messages the plugins do not cover (ESC_STATUS, SERVO_OUTPUT_RAW, ArduPilot's
  ESC telemetry), MAV_CMD_SET_MESSAGE_INTERVAL through mavlink_direct;
  ArduPilot sends nothing but HEARTBEAT until asked;
* subscribes the raw telemetry messages through mavlink_direct (BATTERY_STATUS,
  SYS_STATUS, LOCAL_POSITION_NED, ATTITUDE, ACTUATOR_OUTPUT_STATUS, SERVO_OUTPUT_RAW,
  ESC_STATUS, NAMED_VALUE_FLOAT, GLOBAL_POSITION_INT, GPS_RAW_INT, SYSTEM_TIME, HEARTBEAT,
  EXTENDED_SYS_STATE) and hands their fields to
  :class:`flightsw.telemetry.assembler.TelemetryAssembler`, the one MAVLink-to-Sample
  path (the tlog reader uses it too), at vehicle time: a Sample per flight-battery report,
  at most ``telemetry_rate_hz`` a second (``samples()`` yields ``(sample, arrival_ns)`` with
  the ``time.perf_counter_ns`` of that battery report's arrival, for latency measurement);
* tracks the HEARTBEAT (link loss) and the vehicle's boot time (reboot):
  ``generation`` increases on each, so a parameter transaction can tell that
  the vehicle it talked to may have changed under it.  The boot time goes
  through a :class:`~flightsw.estimation.clock_guard.ClockGuard`: one bad
  timestamp is held, a reboot is believed once confirmed; no sample is
  emitted before the first timestamped message (else the time would jump
  from "seconds since connect" to the vehicle's uptime);
* trusts one autopilot: a :class:`~flightsw.adapters.source_guard.SourceGuard`
  watches PARAM_VALUE echoes, HEARTBEAT contents and the boot time for a
  second source answering as the autopilot; ``conflict`` says why while it
  lasts (the parameter writer sends nothing then);
* reports armed (HEARTBEAT base mode) and landed (EXTENDED_SYS_STATE) in
  each sample;
* parameter get/set with read-back verification, per-call timeouts and a
  bound on concurrent calls;
* NAMED_VALUE_FLOAT and STATUSTEXT to the ground through mavlink_direct;
* the live speed (MAV_CMD_DO_CHANGE_SPEED through ``ActionAsync.set_current_speed``)
  and the mission (download / upload / set current item through ``mission_raw``),
  each bounded by a timeout like every other call.

Shutdown never hangs: MAVSDK's ``destroy()`` blocks forever behind a param
call still waiting for its reply, and cancelling the asyncio side does not end
the C++ call.  So every blocking MAVSDK call runs on this module's own daemon
threads and is tracked; :meth:`close` cancels the subscription tasks, then
waits (bounded) until every tracked call has returned before ``destroy()``.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Callable, Sequence

from flightsw.adapters.aiotools import cancel_and_wait, run_in_daemon_thread, with_timeout
from flightsw.adapters.source_guard import SourceGuard
from flightsw.records import Sample
from flightsw.telemetry.assembler import TelemetryPolicy
from flightsw.telemetry.link_stream import LinkTelemetry
from flightsw.telemetry.conventions import output_to_duty  # noqa: F401  (the one duty <-> PWM rule)

log = logging.getLogger("flightsw.link")

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
#: MAVLink message ids asked for with SET_MESSAGE_INTERVAL beyond the telemetry plugin's set_rate_*
MSG_ID = {"ATTITUDE": 30, "LOCAL_POSITION_NED": 32, "SERVO_OUTPUT_RAW": 36, "SYS_STATUS": 1,
          "BATTERY_STATUS": 147, "ESC_STATUS": 291, "ESC_INFO": 290, "ESC_TELEMETRY_1_TO_4": 11030,
          "ESC_TELEMETRY_5_TO_8": 11031, "ACTUATOR_OUTPUT_STATUS": 375, "GLOBAL_POSITION_INT": 33,
          "GPS_RAW_INT": 24, "SYSTEM_TIME": 2}
#: the place and date of the live night certificate (issue 17) need no more than this [Hz]
PLACE_TIME_RATE_HZ = 2.0
#: MAV_SEVERITY
SEVERITY = {"emergency": 0, "alert": 1, "critical": 2, "error": 3, "warning": 4, "notice": 5, "info": 6,
            "debug": 7}


_mavsdk_log = logging.getLogger("mavsdk")
_log_hooked = False


#: MAVSDK log lines that only mean "no peer yet" (measured against PX4 SITL on udpin://)
_WAITING_CHATTER = ("Sending message failed",)


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines (coloured, on stdout by default) to the ``mavsdk`` logger."""
    global _log_hooked
    if _log_hooked:
        return
    import mavsdk

    def cb(level, message, file, line) -> bool:
        lv = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}.get(int(level), logging.INFO)
        # MAVSDK's INFO chatter is DEBUG here; its warnings stay warnings (param retries...).
        # A udpin link has no peer until the autopilot's first packet: MAVSDK then reports every
        # heartbeat it cannot send as an error, once a second; that is waiting, not a fault.
        if any(message.startswith(p) for p in _WAITING_CHATTER):
            lv = logging.DEBUG
        _mavsdk_log.log(logging.DEBUG if lv <= logging.INFO else lv, "%s", message)
        return True

    mavsdk.log_subscribe(cb)
    _log_hooked = True


class LinkError(RuntimeError):
    """The link cannot do what was asked (no autopilot, closed, call failed)."""


class CallTimeout(LinkError):
    """A MAVSDK call did not return within its timeout (it may still complete later)."""


class CommandError(LinkError):
    """A MAVLink command (e.g. MAV_CMD_DO_CHANGE_SPEED) was refused or timed out; ``result`` says how."""

    def __init__(self, op: str, result: str, detail: str = ""):
        self.op, self.result = op, result
        super().__init__(f"{op}: {result}{(' (' + detail + ')') if detail else ''}")


class MissionError(LinkError):
    """A mission transfer failed; ``result`` is MAVSDK's MissionRawResult name or TIMEOUT."""

    def __init__(self, op: str, result: str, detail: str = ""):
        self.op, self.result = op, result
        super().__init__(f"{op}: {result}{(' (' + detail + ')') if detail else ''}")


class ParamCallError(LinkError):
    """A parameter get/set failed; ``result`` is MAVSDK's ParamResult name or TIMEOUT."""

    def __init__(self, name: str, op: str, result: str, detail: str = ""):
        self.name, self.op, self.result = name, op, result
        super().__init__(f"{op} {name}: {result}{(' (' + detail + ')') if detail else ''}")


# ---------------------------------------------------------------------------
# daemon worker pool: tracked futures, never joined at interpreter exit


class _DaemonPool:
    def __init__(self, workers: int, name: str = "mavsdk-call"):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(workers)]
        for t in self._threads:
            t.start()
        self.inflight: set[concurrent.futures.Future] = set()
        self._lock = threading.Lock()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fut, fn, args = item
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:  # delivered to the awaiting side
                fut.set_exception(exc)
            finally:
                with self._lock:
                    self.inflight.discard(fut)

    def submit(self, fn: Callable, *args: Any) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            self.inflight.add(fut)
        self._q.put((fut, fn, args))
        return fut

    def pending(self) -> list[concurrent.futures.Future]:
        with self._lock:
            return [f for f in self.inflight if not f.done()]

    def shutdown(self) -> None:
        for _ in self._threads:
            self._q.put(None)


# ---------------------------------------------------------------------------
# telemetry state


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class LinkStatus:
    connected: bool
    autopilot: str
    heartbeat_age_s: float
    generation: int
    reboots: int
    link_losses: int
    samples: int
    dropped_samples: int
    pending_calls: int


class MavsdkLink:
    """One autopilot over MAVSDK.  Use ``async with MavsdkLink(url, ...) as link:``."""

    def __init__(self, url: str, *, autopilot: str = "auto", system_wait_s: float = 30.0,
                 telemetry_rate_hz: float = 10.0, param_timeout_s: float = 3.0, command_timeout_s: float = 5.0,
                 max_concurrent_calls: int = 2, executor_workers: int = 16, heartbeat_timeout_s: float = 3.0,
                 main_battery_id: int = 0, pv_battery_id: int = -1, pv_current_sign: float = 1.0,
                 n_motors: int = 4, system_id: int = 1, component_id: int = 195, sample_queue: int = 20,
                 mission_timeout_s: float = 20.0, telemetry_policy: TelemetryPolicy | None = None):
        self.url = url
        self.autopilot_hint = autopilot
        self.system_wait_s = system_wait_s
        self.telemetry_rate_hz = telemetry_rate_hz
        self.param_timeout_s = param_timeout_s
        self.command_timeout_s = command_timeout_s
        self.mission_timeout_s = mission_timeout_s  # one whole mission upload or download
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.main_battery_id = main_battery_id
        self.pv_battery_id = pv_battery_id
        self.pv_current_sign = pv_current_sign
        self.n_motors = max(int(n_motors), 1)
        self.system_id = system_id
        self.component_id = component_id
        self._workers = executor_workers
        self._max_calls = max_concurrent_calls
        self._qsize = sample_queue
        self.autopilot = "unknown"
        self.target_system_id = 1
        self.generation = 0           # +1 on link loss and on reboot
        self.reboots = 0
        self.link_losses = 0
        self.samples_emitted = 0
        self.samples_dropped = 0
        self.connected = False
        self.stream_errors: list[str] = []
        self._event_handlers: list[Callable[[str, str], None]] = []
        # the one MAVLink -> Sample assembly (replay's tlog reader runs the same), at vehicle time
        # the service passes the policy of its settings (pipeline_factory.telemetry_policy: the audit's too)
        self.telemetry_policy = telemetry_policy or TelemetryPolicy(
            sample_rate_hz=telemetry_rate_hz, main_battery_id=main_battery_id, pv_battery_id=pv_battery_id,
            pv_current_sign=pv_current_sign, n_motors=self.n_motors)
        self._pending_arrival = 0
        # The sample clock (vehicle boot time + local time since), shared with the tlog replay.
        # Sequence mode, not paced by the companion's clock: a simulator (or SITL --speedup)
        # runs the vehicle clock faster than real time, and MAVSDK may drop callbacks in bursts.
        # The vehicle clock, the assembler and the emission gate are one pure object that the audit
        # replay runs over the recorded .tlog (local time: whole microseconds since this link started)
        self._lt = LinkTelemetry(self.telemetry_policy, source="mavsdk")
        self._asm = self._lt.asm
        self._origin_ns = time.monotonic_ns()
        self.recorder: Any = None     # a TelemetryRecorder: every message fed to the assembler, as a .tlog
        self.guard = SourceGuard()
        self.untimed_fallback_s = 5.0     # no timestamped message this long after battery data: local time
        self._servo_channels: list[int] | None = None   # ArduPilot: SERVO_OUTPUT_RAW channel of motor k
        self._servo_map_known = False
        self._hb_local = 0.0
        self._param_types: dict[str, str] = {}
        self._no_current_said: set[int] = set()  # battery ids reported once as having no current sensor
        self._mission_cur: tuple[int, int, float] | None = None   # MISSION_CURRENT seq, total, local time
        self._mav = None
        self._system = None
        self._plugins: dict[str, Any] = {}
        self._tasks: list[asyncio.Task] = []
        self._queue: asyncio.Queue | None = None
        self._pool: _DaemonPool | None = None
        self._sem: asyncio.Semaphore | None = None
        self._closed = False

    @property
    def conflict(self) -> str:
        """Why the autopilot is not trusted right now ("" when it is): a second source on its ids."""
        return self.guard.conflict(time.monotonic())

    # ------------------------------------------------------------------ events
    def on_event(self, handler: Callable[[str, str], None]) -> None:
        """``handler(kind, text)`` for "link_lost", "link_back", "reboot"."""
        self._event_handlers.append(handler)

    def _event(self, kind: str, text: str) -> None:
        log.warning("%s: %s", kind, text)
        for h in self._event_handlers:
            try:
                h(kind, text)
            except Exception:  # a handler bug must not kill the link
                log.exception("event handler failed")

    # ------------------------------------------------------------------ calls
    def _blocking(self, name: str) -> Any:
        """The blocking plugin under MAVSDK's asyncio wrapper ``name``.

        The only private attribute of MAVSDK used for calls here, on purpose: the asyncio wrappers run
        every call on the loop's default executor, unbounded and with no way to abandon a call that
        never returns (a link gone mid-transaction), which would starve the service; the link runs
        the same blocking calls on its own bounded pool of daemon threads instead (``_call``)."""
        return self._plugins[name]._plugin

    async def _call(self, fn: Callable, *args: Any, timeout_s: float, bounded: bool = True) -> Any:
        """Run a blocking MAVSDK call on the tracked pool, at most ``max_concurrent_calls`` at once."""
        if self._closed or self._pool is None:
            raise LinkError("link is closed")
        if bounded:
            assert self._sem is not None
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow the caller's cancellation
            try:
                async with asyncio.timeout(timeout_s):
                    await self._sem.acquire()
            except TimeoutError:
                raise CallTimeout(f"{getattr(fn, '__name__', fn)}: no free call slot within {timeout_s:.1f} s") from None
        try:
            fut = self._pool.submit(fn, *args)
            afut = asyncio.wrap_future(fut)
            try:
                async with asyncio.timeout(timeout_s):
                    return await asyncio.shield(afut)
            except TimeoutError:
                # the call goes on in its thread; fetch its late outcome so asyncio does not complain
                afut.add_done_callback(lambda f: f.cancelled() or f.exception())
                raise CallTimeout(f"{getattr(fn, '__name__', fn)} did not return within {timeout_s:.1f} s") from None
            except asyncio.CancelledError:
                afut.add_done_callback(lambda f: f.cancelled() or f.exception())
                raise
        finally:
            if bounded:
                self._sem.release()

    # ------------------------------------------------------------------ connect
    async def connect(self) -> "MavsdkLink":
        from mavsdk.asyncio import Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        route_mavsdk_logs()
        self._pool = _DaemonPool(self._workers)
        self._sem = asyncio.Semaphore(self._max_calls)
        self._queue = asyncio.Queue(maxsize=self._qsize)
        cfg = Configuration.create_manual(self.system_id, self.component_id, True)
        self._mav = Mavsdk(cfg)
        try:
            await self._mav.add_any_connection(self.url)
        except Exception as exc:
            self._mav.destroy()
            self._mav = None
            self._pool.shutdown()
            raise LinkError(f"cannot open {self.url!r}: {exc}") from exc
        system = await self._mav.first_autopilot(self.system_wait_s)
        if system is None:
            await self.close()
            raise LinkError(f"no autopilot HEARTBEAT on {self.url} within {self.system_wait_s:.1f} s")
        self._system = system
        self.target_system_id = await system.get_system_id()
        from mavsdk.asyncio import Autopilot
        ap = await system.autopilot_type()
        detected = {Autopilot.PX4: "px4", Autopilot.ARDUPILOT: "ardupilot"}.get(ap, "generic")
        self.autopilot = detected if self.autopilot_hint == "auto" else self.autopilot_hint
        self._lt.set_autopilot(self.autopilot)
        if self.autopilot in ("px4", "ardupilot"):
            from flightsw.control.autopilot_params import ParamMap
            self.guard.side_effects = ParamMap(self.autopilot).firmware_clamps()
        if self.autopilot_hint != "auto" and detected not in (self.autopilot_hint, "generic"):
            log.warning("configured autopilot %s but the HEARTBEAT says %s", self.autopilot_hint, detected)
        self._plugins = {"telemetry": TelemetryAsync(system), "param": ParamAsync(system),
                         "direct": MavlinkDirectAsync(system), "action": ActionAsync(system),
                         "mission": MissionRawAsync(system)}
        self._hb_local = time.monotonic()
        self.connected = True
        self._start_subscriptions()
        self._tasks.append(asyncio.create_task(self._watch_heartbeat(), name="link-heartbeat-watch"))
        await self.request_streams(self.telemetry_rate_hz)
        if self.autopilot == "ardupilot":
            await self._read_servo_functions()
        return self

    async def __aenter__(self) -> "MavsdkLink":
        return await self.connect()

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def _start_subscriptions(self) -> None:
        direct = self._plugins["direct"]
        # raw MAVLink fields, not the telemetry plugin's converted values (degrees, summed cells):
        # the assembler sees exactly what a recorded .tlog holds
        subs: list[tuple[str, AsyncIterator, Callable]] = [
            (name.lower(), direct.subscribe_message(name), self._on_telemetry)
            for name in ("BATTERY_STATUS", "SYS_STATUS", "LOCAL_POSITION_NED", "ATTITUDE", "ACTUATOR_OUTPUT_STATUS",
                         "SERVO_OUTPUT_RAW", "ESC_STATUS", "NAMED_VALUE_FLOAT",
                         # the GPS fix and UTC: the place and date of the live night certificate
                         "GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYSTEM_TIME")
        ] + [
            ("heartbeat", direct.subscribe_message("HEARTBEAT"), self._on_heartbeat),
            ("mission-current", direct.subscribe_message("MISSION_CURRENT"), self._on_mission_current),
            ("param-value", direct.subscribe_message("PARAM_VALUE"), self._on_param_value),
            ("ext-sys-state", direct.subscribe_message("EXTENDED_SYS_STATE"), self._on_ext_sys_state),
        ]
        for name, gen, handler in subs:
            self._tasks.append(asyncio.create_task(self._consume(name, gen, handler), name=f"link-sub-{name}"))

    async def _consume(self, name: str, gen: AsyncIterator, handler: Callable) -> None:
        try:
            async for item in gen:
                arrival = time.perf_counter_ns()
                try:
                    handler(item, arrival)
                except Exception:  # bad message content: log and keep the stream
                    log.exception("bad %s message", name)
        finally:
            await gen.aclose()  # unsubscribes in MAVSDK

    async def request_streams(self, rate_hz: float) -> list[str]:
        """Ask for every stream; failures are noted (``stream_errors``), not fatal."""
        tel = self._blocking("telemetry")
        calls: list[tuple[str, Callable, tuple]] = [
            ("battery", tel.set_rate_battery, (rate_hz,)),
            ("position_velocity_ned", tel.set_rate_position_velocity_ned, (rate_hz,)),
            ("attitude_euler", tel.set_rate_attitude_euler, (rate_hz,)),
        ]
        extra = ["ESC_STATUS"]
        if self.autopilot == "ardupilot":
            # ArduPilot streams nothing until asked; its motor outputs are SERVO_OUTPUT_RAW (it denies
            # ACTUATOR_OUTPUT_STATUS: COMMAND_DENIED on ArduCopter SITL) and its ESC telemetry has
            # its own messages, 5-8 only for more than four motors (else result 2, DENIED).
            extra = ["BATTERY_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "SYS_STATUS",
                     "ESC_TELEMETRY_1_TO_4"] + (["ESC_TELEMETRY_5_TO_8"] if self.n_motors > 4 else [])
        else:
            calls.append(("actuator_output_status", tel.set_rate_actuator_output_status, (rate_hz,)))
        for m in extra:
            calls.append((m, self._set_message_interval_blocking, (MSG_ID[m], rate_hz)))
        if self.autopilot == "ardupilot":
            # the GPS fix and UTC (PX4 streams both by default: GLOBAL_POSITION_INT, SYSTEM_TIME)
            slow = min(rate_hz, PLACE_TIME_RATE_HZ)
            for m in ("GLOBAL_POSITION_INT", "SYSTEM_TIME"):
                calls.append((m, self._set_message_interval_blocking, (MSG_ID[m], slow)))

        async def one(name, fn, args):
            try:
                await self._call(fn, *args, timeout_s=self.command_timeout_s, bounded=False)
            except Exception as exc:
                self.stream_errors.append(f"{name}: {exc}")

        await asyncio.gather(*(one(*c) for c in calls))
        if self.stream_errors:
            log.info("stream requests not acknowledged: %s", "; ".join(self.stream_errors))
        return self.stream_errors

    def _set_message_interval_blocking(self, msg_id: int, rate_hz: float) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage
        direct = self._blocking("direct")
        fields = {"target_system": self.target_system_id, "target_component": 1,
                  "command": MAV_CMD_SET_MESSAGE_INTERVAL, "confirmation": 0, "param1": float(msg_id),
                  "param2": float(1e6 / rate_hz), "param3": 0.0, "param4": 0.0, "param5": 0.0, "param6": 0.0,
                  "param7": 0.0}
        ack = direct.send_command(MavlinkMessage("COMMAND_LONG", self.system_id, self.component_id,
                                                 self.target_system_id, 1, json.dumps(fields)))
        result = json.loads(ack.fields_json or "{}").get("result", -1)
        if result != 0:
            raise LinkError(f"SET_MESSAGE_INTERVAL({msg_id}) result {result}")

    # ------------------------------------------------------------------ handlers (loop thread)
    def _on_telemetry(self, m: Any, arrival: int) -> None:
        """A telemetry message from the autopilot (mavlink_direct): its fields go to the assembler."""
        if m.system_id != self.target_system_id:
            return
        self._assemble(m.message_name, json.loads(m.fields_json), arrival, m.system_id, m.component_id)

    def wall_time_of_local_zero_s(self) -> float:
        """The wall-clock time [s since the epoch] of the link's local time 0 (the recording's origin)."""
        return time.time() - (time.monotonic_ns() - self._origin_ns) * 1e-9

    def local_us(self) -> int:
        """Local time of the link [whole us since it started] (the time base of the recording)."""
        return self._local_us()

    def record_can_frame(self, local_us: int, msg: Any) -> None:
        """One raw CAN frame as it arrived (python-can ``Message``), recorded as MAVLink CAN_FRAME."""
        # DroneCAN frames are extended data frames; the decoder ignores every other kind
        if self.recorder is not None and msg.is_extended_id and not (msg.is_error_frame or msg.is_remote_frame):
            data = bytes(msg.data or b"")[:8]
            self.recorder.record(local_us, "CAN_FRAME", {"target_system": 0, "target_component": 0, "bus": 0,
                                                         "len": len(data), "id": int(msg.arbitration_id),
                                                         "data": list(data)}, 0, 0)

    def feed_power(self, local_us: int, name: str, fields: Any) -> None:
        """A CAN power reading ("CAN_MPPT" / "CAN_BATTERY", decoded by the CAN adapter on this loop at
        ``local_us``) into the same assembler as the MAVLink telemetry."""
        fed = self._lt.feed(local_us * 1e-6, name, fields)
        for sample in fed.samples:
            self._emit(sample, self._pending_arrival)

    def _local_us(self) -> int:
        """Local time of the link [whole us since it started]: the time the audit replay sees too."""
        return (time.monotonic_ns() - self._origin_ns) // 1000

    def _assemble(self, name: str, fields: Any, arrival: int, sysid: int = 1, compid: int = 1) -> None:
        """Apply one message at its local time; queue the Samples it released."""
        local_us = self._local_us()
        if self.recorder is not None:
            self.recorder.record(local_us, name, fields, sysid, compid)
        self._lt.clock.untimed_fallback_s = self.untimed_fallback_s
        fed = self._lt.feed(local_us * 1e-6, name, fields)
        if fed.boot is not None:
            self._on_boot(fed.boot, name)
        if fed.went_untimed:
            log.warning("no timestamped message from the autopilot in %.0f s: using the companion's clock",
                        self.untimed_fallback_s)
        for sample in fed.samples:
            self._emit(sample, self._pending_arrival)
        if fed.new_pending:
            self._pending_arrival = arrival
        asm = self._asm
        new = asm.no_current_ids - self._no_current_said
        for bid in sorted(new):
            # PX4's battery_status.current_a = -1 means "no current sensor" (its SITL battery does
            # this) and BATTERY_STATUS carries it as -100 cA: not a 1 A charge.  Say so once.
            self._no_current_said.add(bid)
            log.warning("battery %d reports no current (PX4 sends -1 A): estimating without it", bid)

    def _on_boot(self, obs: Any, name: str) -> None:
        """What one timestamped message did to the vehicle clock: events and the source guard."""
        boot = self._lt.clock.boot_s or 0.0
        if obs.glitch:
            # off the base and straight back: a glitch, or a second clock interleaved with ours
            self.guard.clock_jump(time.monotonic())
        if obs.reboot:
            self.reboots += 1
            self.generation += 1
            self._param_types.clear()
            self._event("reboot", f"autopilot boot time went from {obs.expected_s:.1f} s to {boot:.1f} s")
        elif obs.step:
            self._event("clock_step", f"autopilot boot time stepped from {obs.expected_s:.1f} s to {boot:.1f} s")

    async def _read_servo_functions(self) -> None:
        """ArduPilot: which SERVO_OUTPUT_RAW channel drives motor k (``SERVOn_FUNCTION`` = 33..40 for
        motors 1..8, 82..85 for 9..12).  Without it (params unreadable) channel k is motor k."""
        motor_of = {33 + k: k for k in range(8)} | {82 + k: 8 + k for k in range(4)}
        chan: dict[int, int] = {}
        deadline = time.monotonic() + 4 * self.param_timeout_s
        for n in range(1, 17):
            if len(chan) == self.n_motors or time.monotonic() > deadline:
                break
            try:
                fn = int(round(await self.get_param(f"SERVO{n}_FUNCTION")))
            except Exception:
                continue
            if fn in motor_of and motor_of[fn] < self.n_motors:
                chan[motor_of[fn]] = n - 1
        if len(chan) == self.n_motors:
            self._servo_channels = [chan[k] for k in range(self.n_motors)]
        else:
            log.warning("SERVOn_FUNCTION names %d of %d motors: taking channel k as motor k", len(chan),
                        self.n_motors)
        self._servo_map_known = True
        self._asm.servo_channels = self._servo_channels
        self._asm.servo_enabled = True

    def _on_mission_current(self, m: Any, arrival: int) -> None:
        if m.system_id != self.target_system_id:
            return
        f = json.loads(m.fields_json)
        self._mission_cur = (int(f.get("seq", 0)), int(f.get("total", 0) or 0), time.monotonic())

    def _on_param_value(self, m: Any, arrival: int) -> None:
        if m.system_id != self.target_system_id or m.component_id != 1:
            return
        f = json.loads(m.fields_json)
        name = str(f.get("param_id", "")).rstrip("\x00")
        v = _finite(f.get("param_value"))
        if name and v is not None:
            self.guard.param_value(name, v, time.monotonic())

    def _on_ext_sys_state(self, m: Any, arrival: int) -> None:
        if m.system_id != self.target_system_id or m.component_id != 1:
            return
        self._assemble("EXTENDED_SYS_STATE", json.loads(m.fields_json), arrival, m.system_id, m.component_id)

    def _on_heartbeat(self, m: Any, arrival: int) -> None:
        if m.system_id != self.target_system_id or m.component_id != 1:
            return
        now = time.monotonic()
        try:
            f = json.loads(m.fields_json)
            base = int(f.get("base_mode", 0))
            self._assemble("HEARTBEAT", f, arrival, m.system_id, m.component_id)  # armed: MAV_MODE_FLAG_SAFETY_ARMED
            self.guard.heartbeat((f.get("type"), f.get("autopilot"), base, f.get("custom_mode"),
                                  f.get("system_status")), now)
        except (ValueError, TypeError, AttributeError):
            pass
        if not self.connected:
            self.connected = True
            self._event("link_back", f"HEARTBEAT again after {now - self._hb_local:.1f} s")
        self._hb_local = now

    async def _watch_heartbeat(self) -> None:
        period = min(0.2, self.heartbeat_timeout_s / 5)
        while True:
            await asyncio.sleep(period)
            age = time.monotonic() - self._hb_local
            if self.connected and age > self.heartbeat_timeout_s:
                self.connected = False
                self.link_losses += 1
                self.generation += 1
                self._event("link_lost", f"no HEARTBEAT for {age:.1f} s")

    # ------------------------------------------------------------------ samples
    def vehicle_time_s(self) -> float:
        """Vehicle boot time now [s] (from the last timestamped message), or local time since connect."""
        return self._lt.vehicle_time_s(self._local_us() * 1e-6)

    def heartbeat_age_s(self) -> float:
        return time.monotonic() - self._hb_local

    def current_sample(self) -> Sample:
        """A Sample of the freshest values now (vehicle time), outside the emission schedule."""
        return self._lt.current_sample(self._local_us() * 1e-6)

    def _emit(self, sample: Sample, arrival: int) -> None:
        """Queue an assembled Sample (the stream released it: the vehicle's clock is known)."""
        if self._queue is None:
            return
        item = (sample, arrival)
        if self._queue.full():
            self._queue.get_nowait()  # keep the freshest: a late sample is worth less than a current one
            self.samples_dropped += 1
        self._queue.put_nowait(item)
        self.samples_emitted += 1

    async def next_sample(self, timeout_s: float | None = None) -> tuple[Sample, int] | None:
        """The next assembled sample and its trigger's arrival (perf_counter_ns); None on timeout."""
        assert self._queue is not None, "connect() first"
        # Not asyncio.wait_for: on 3.11 a cancel arriving just as a sample is ready is
        # swallowed (the result is returned), and the consumer's loop then never ends.
        return await with_timeout(self._queue.get(), timeout_s, default=None)

    async def samples(self) -> AsyncIterator[tuple[Sample, int]]:
        while not self._closed:
            item = await self.next_sample(1.0)
            if item is not None:
                yield item

    # ------------------------------------------------------------------ params
    def _param_blocking(self, op: str, name: str, value: float | None = None) -> float:
        from mavsdk.plugins.param import ParamError, ParamResult
        p = self._blocking("param")
        kind = self._param_types.get(name)
        order = [kind] if kind else ["float", "int"]
        last: Exception | None = None
        for k in order:
            try:
                if op == "get":
                    v = p.get_param_float(name) if k == "float" else p.get_param_int(name)
                else:
                    if k == "float":
                        p.set_param_float(name, float(value))
                    else:
                        p.set_param_int(name, int(round(float(value))))
                    v = float(value) if k == "float" else float(int(round(float(value))))
                self._param_types[name] = k
                return float(v)
            except ParamError as exc:
                last = exc
                if exc.result not in (ParamResult.WRONG_TYPE, ParamResult.TYPE_MISMATCH) or kind:
                    break
        if isinstance(last, ParamError):
            raise ParamCallError(name, op, last.result.name)
        raise ParamCallError(name, op, "FAILED", repr(last))

    async def get_param(self, name: str) -> float:
        self.guard.param_request(name, time.monotonic())
        try:
            return await self._call(self._param_blocking, "get", name, timeout_s=self.param_timeout_s)
        except CallTimeout as exc:
            raise ParamCallError(name, "get", "TIMEOUT", str(exc)) from None
        finally:
            self.guard.param_done(name, time.monotonic())

    async def set_param(self, name: str, value: float) -> float:
        """Set, then read back; returns the read-back value (the caller compares it with the request)."""
        self.guard.param_request(name, time.monotonic(), set_value=float(value))
        try:
            await self._call(self._param_blocking, "set", name, value, timeout_s=self.param_timeout_s)
        except CallTimeout as exc:
            raise ParamCallError(name, "set", "TIMEOUT", str(exc)) from None
        finally:
            self.guard.param_done(name, time.monotonic())
        return await self.get_param(name)

    def param_is_int(self, name: str) -> bool | None:
        k = self._param_types.get(name)
        return None if k is None else k == "int"

    # ------------------------------------------------------------------ speed and mission
    async def set_current_speed(self, speed_m_s: float, *, timeout_s: float | None = None) -> None:
        """MAV_CMD_DO_CHANGE_SPEED to ``speed_m_s`` [m/s] (MAVSDK ``Action.set_current_speed``).

        Ephemeral on the autopilot (mission / reposition cruise speed; not a
        parameter, gone after a reboot).  Raises :class:`CommandError` with the
        ActionResult name (COMMAND_DENIED, TIMEOUT, ...) or TIMEOUT when the
        call did not return within ``timeout_s`` (default ``command_timeout_s``).
        """
        v = float(speed_m_s)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"set_current_speed: speed_m_s must be finite and > 0, got {speed_m_s!r}")
        from mavsdk.plugins.action import ActionError

        def blocking() -> None:
            try:
                self._blocking("action").set_current_speed(v)
            except ActionError as exc:
                raise CommandError("DO_CHANGE_SPEED", exc.result.name, f"{v:g} m/s") from None

        try:
            await self._call(blocking, timeout_s=timeout_s or self.command_timeout_s)
        except CallTimeout as exc:
            raise CommandError("DO_CHANGE_SPEED", "TIMEOUT", str(exc)) from None

    async def _mission_call(self, op: str, fn: Callable, *args: Any, timeout_s: float | None) -> Any:
        from mavsdk.plugins.mission_raw import MissionRawError

        def blocking():
            try:
                return fn(*args)
            except MissionRawError as exc:
                raise MissionError(op, exc.result.name) from None

        try:
            return await self._call(blocking, timeout_s=timeout_s or self.mission_timeout_s)
        except CallTimeout as exc:
            raise MissionError(op, "TIMEOUT", str(exc)) from None

    async def download_mission(self, *, timeout_s: float | None = None) -> list[Any]:
        """The vehicle's mission as MAVSDK ``mission_raw.MissionItem`` (MISSION_ITEM_INT fields).

        An empty vehicle gives ``[]``; a failed or timed-out transfer raises
        :class:`MissionError` (after asking MAVSDK to cancel the transfer).
        """
        plugin = self._blocking("mission")
        try:
            return list(await self._mission_call("download_mission", plugin.download_mission, timeout_s=timeout_s))
        except MissionError as exc:
            if exc.result == "NO_MISSION_AVAILABLE":
                return []
            if exc.result == "TIMEOUT":
                await self._cancel_transfer(plugin.cancel_mission_download)
            raise

    async def upload_mission(self, items: Sequence[Any], *, timeout_s: float | None = None) -> None:
        """Upload ``items`` (objects with the MISSION_ITEM_INT fields) as the vehicle's mission.

        The MAVLink mission protocol (PX4, ArduPilot, sim_hil) replaces the stored
        mission only once the last item has arrived, so a failed upload leaves
        the previous mission on the vehicle.  MAVSDK requires exactly one item
        with ``current = 1``.  Raises :class:`MissionError` on failure / timeout.
        """
        from mavsdk.plugins.mission_raw import MissionItem

        raw = [it if isinstance(it, MissionItem) else MissionItem(
            int(it.seq), int(it.frame), int(it.command), int(it.current), int(it.autocontinue),
            float(it.param1), float(it.param2), float(it.param3), float(it.param4), int(it.x), int(it.y),
            float(it.z), int(getattr(it, "mission_type", 0))) for it in items]
        plugin = self._blocking("mission")
        try:
            await self._mission_call("upload_mission", plugin.upload_mission, raw, timeout_s=timeout_s)
        except MissionError as exc:
            if exc.result == "TIMEOUT":
                await self._cancel_transfer(plugin.cancel_mission_upload)
            raise

    async def _cancel_transfer(self, fn: Callable) -> None:
        try:
            await self._call(fn, timeout_s=self.command_timeout_s, bounded=False)
        except Exception as exc:  # best effort: the transfer times out in MAVSDK anyway
            log.debug("cancel mission transfer: %s", exc)

    async def set_current_mission_item(self, index: int, *, timeout_s: float | None = None) -> None:
        """MISSION_SET_CURRENT to ``index`` (waits for the vehicle's MISSION_CURRENT)."""
        plugin = self._blocking("mission")
        await self._mission_call("set_current_mission_item", plugin.set_current_mission_item, int(index),
                                 timeout_s=timeout_s or self.command_timeout_s)

    def mission_current(self, *, since: float | None = None) -> tuple[int, int] | None:
        """(seq, total) of the vehicle's last MISSION_CURRENT, None if none arrived (after ``since``,
        a ``time.monotonic()`` value).  Not MAVSDK's ``mission_progress()``: that reports current 0
        until a MISSION_CURRENT arrives, which looks like a real answer."""
        mc = self._mission_cur
        if mc is None or (since is not None and mc[2] < since):
            return None
        return mc[0], mc[1]

    # ------------------------------------------------------------------ ground reports
    def _send_blocking(self, name: str, fields: dict) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage
        self._blocking("direct").send_message(
            MavlinkMessage(name, self.system_id, self.component_id, 0, 0, json.dumps(fields)))

    async def send_named_value_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (name at most 10 characters) for QGroundControl / MAVProxy."""
        if len(name) > 10:
            raise ValueError(f"NAMED_VALUE_FLOAT name {name!r} is longer than 10 characters")
        v = float(value)
        if not math.isfinite(v):
            v = 1e9 if v > 0 else (-1e9 if v < 0 else 0.0)  # JSON and GCS plots cannot carry inf/NaN
        ms = int(self.vehicle_time_s() * 1000) & 0xFFFFFFFF
        await self._call(self._send_blocking, "NAMED_VALUE_FLOAT", {"time_boot_ms": ms, "name": name, "value": v},
                         timeout_s=self.command_timeout_s, bounded=False)

    async def send_statustext(self, text: str, severity: str = "info") -> None:
        """STATUSTEXT (split into 50-character chunks)."""
        sev = SEVERITY.get(severity, 6)
        chunks = [text[i:i + 50] for i in range(0, max(len(text), 1), 50)][:4]
        for c in chunks:
            await self._call(self._send_blocking, "STATUSTEXT", {"severity": sev, "text": c, "id": 0, "chunk_seq": 0},
                             timeout_s=self.command_timeout_s, bounded=False)

    # ------------------------------------------------------------------ status / close
    def status(self) -> LinkStatus:
        return LinkStatus(connected=self.connected, autopilot=self.autopilot, heartbeat_age_s=self.heartbeat_age_s(),
                          generation=self.generation, reboots=self.reboots, link_losses=self.link_losses,
                          samples=self.samples_emitted, dropped_samples=self.samples_dropped,
                          pending_calls=len(self._pool.pending()) if self._pool else 0)

    async def close(self, *, grace_s: float | None = None) -> bool:
        """Cancel subscriptions, finish or time out every call, then destroy MAVSDK.

        Returns True when MAVSDK was destroyed; False when a call was still stuck
        after ``grace_s`` (then destroy is skipped rather than hanging the process).
        """
        if self._closed:
            return True
        self._closed = True
        # bounded: a task that absorbs its cancellation must not hold up the close
        await cancel_and_wait(self._tasks, 5.0, "link tasks")
        self._tasks.clear()
        destroyed = True
        if self._pool is not None:
            grace = grace_s if grace_s is not None else max(self.param_timeout_s, self.command_timeout_s,
                                                             self.mission_timeout_s) + 5.0
            deadline = time.monotonic() + grace
            while self._pool.pending() and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            stuck = self._pool.pending()
            if stuck:
                destroyed = False
                log.error("%d MAVSDK call(s) still waiting after %.1f s: not destroying MAVSDK", len(stuck), grace)
        if self._mav is not None and destroyed:
            plugins, mav = list(self._plugins.values()), self._mav
            self._plugins.clear()
            self._mav = None

            def destroy() -> None:
                for p in plugins:
                    p.destroy()
                mav.destroy()

            # off the loop thread and bounded: destroy() blocks behind any C++ call still waiting
            try:
                await run_in_daemon_thread(destroy, timeout_s=5.0, name="mavsdk-destroy")
            except TimeoutError:
                destroyed = False
                log.error("MAVSDK destroy() did not return within 5.0 s: abandoning the instance")
                _abandon(mav)
            except Exception as exc:  # a failed destroy must not stop the rest of the shutdown
                destroyed = False
                log.error("MAVSDK destroy() failed: %r", exc)
        elif self._mav is not None:
            _abandon(self._mav)
        if self._pool is not None:
            self._pool.shutdown()
        self.connected = False
        return destroyed


_ABANDONED: list[Any] = []


def _abandon(mav: Any) -> None:
    """Keep a Mavsdk with a stuck call out of MAVSDK's exit-time destroy (which would hang)."""
    _ABANDONED.append(mav)  # a strong reference: no __del__ -> destroy either
    try:
        from mavsdk import mavsdk as _m
        _m._live_instances.discard(mav._mavsdk)
    except Exception:
        pass
