"""One autopilot's messages at local times -> Samples at vehicle time: the live link's path, replayable.

:class:`LinkTelemetry` is what :class:`~flightsw.adapters.mavsdk_link.MavsdkLink` does with every
telemetry message it receives, as a pure object: the vehicle clock (:class:`VehicleClock`: the
autopilot's boot time from ATTITUDE ``time_boot_ms`` plus the local time since), the assembler
(:class:`~flightsw.telemetry.assembler.TelemetryAssembler`) and the rule that no Sample leaves
before the vehicle's clock is known.  Local time is an argument (the live link passes its
monotonic clock in whole microseconds since it started; the audit replay passes the recorded
.tlog's timestamps relative to the same origin), so the same messages at the same local times
give bit-identical Samples: that is what ``flightsw replay TLOG --against JOURNAL`` checks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from flightsw.records import Sample
from flightsw.telemetry.assembler import TelemetryAssembler, TelemetryPolicy, _get
from flightsw.telemetry.clock import BootObservation, VehicleClock

__all__ = ["LinkTelemetry", "Fed"]


@dataclass
class Fed:
    """What one message did: the Samples it released, the clock observation (ATTITUDE), whether a
    new Sample became pending (the message that triggers it is the one whose arrival the latency
    counts from) and whether the clock switched to local time (no timestamped message came)."""

    samples: list[Sample] = field(default_factory=list)
    boot: BootObservation | None = None
    new_pending: bool = False
    went_untimed: bool = False


class LinkTelemetry:
    """Vehicle clock + assembler + emission gate for one autopilot."""

    def __init__(self, policy: TelemetryPolicy, *, source: str = "mavsdk", untimed_fallback_s: float = 5.0,
                 max_forward_jump_s: float = 5.0, confirm_samples: int = 3) -> None:
        self.asm = TelemetryAssembler(policy, source=source)
        self.clock = VehicleClock(max_forward_jump_s=max_forward_jump_s, confirm_samples=confirm_samples,
                                  untimed_fallback_s=untimed_fallback_s)
        self.clock.start(0.0)   # local time counts from the link's start
        self.withheld = 0       # Samples made before the vehicle's clock and arming state were known (never emitted)

    @property
    def policy(self) -> TelemetryPolicy:
        return self.asm.policy

    def set_autopilot(self, autopilot: str) -> None:
        """The autopilot the link detected: ArduPilot's SERVO_OUTPUT_RAW gives no duty until the
        motor order (``SERVOn_FUNCTION``) is known."""
        self.asm.autopilot = autopilot
        self.asm.servo_enabled = autopilot != "ardupilot"

    def vehicle_time_s(self, local_s: float) -> float:
        return self.clock.now(local_s)

    def feed(self, local_s: float, name: str, fields: Any) -> Fed:
        """Apply message ``name`` (a mapping or a pymavlink message) that arrived at ``local_s`` [s]."""
        out = Fed()
        if name in ("BATTERY_STATUS", "SYS_STATUS"):
            self.clock.battery_seen(local_s)
        elif name == "ATTITUDE":
            ms = _get(fields, "time_boot_ms")
            if isinstance(ms, (int, float)) and math.isfinite(ms) and ms > 0:
                out.boot = self.clock.observe(ms * 1e-3, local_s)
                if out.boot.first:
                    # values stamped in local time since connect would reach the estimator as a
                    # Sample at t = 0.1 s followed by one at the vehicle's uptime (issue 14)
                    self.asm.rebase()
        asm = self.asm
        vt = self.clock.now(local_s)
        ready = asm.poll(vt)
        if ready is not None:
            ok, switched = self.clock.ready(local_s)
            out.went_untimed = switched
            # nor before a HEARTBEAT said whether the vehicle is armed: the first Sample of a service
            # started on a flying vehicle must say it flies (the policy never acts on "unknown")
            if ok and ready.armed is not None:
                out.samples.append(ready)
            else:
                self.withheld += 1
        was_pending = asm.pending_t_s is not None
        asm.update(vt, name, fields)
        out.new_pending = asm.pending_t_s is not None and not was_pending
        return out

    def current_sample(self, local_s: float) -> Sample:
        """A Sample of the freshest values at ``local_s``, outside the schedule (a look: the rate is untouched)."""
        asm = self.asm
        last, count = asm.last_emit_t_s, asm.samples
        t = self.clock.now(local_s)
        s = asm.sample(t)
        asm.last_emit_t_s, asm.samples = last, count
        return s if s is not None else Sample(t_s=t, source=asm.source)
