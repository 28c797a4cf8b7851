"""The sample clock of MAVLink telemetry: the vehicle's boot time, the same live and in replay.

A Sample's ``t_s`` is the autopilot's boot time of the last timestamped message (ATTITUDE
``time_boot_ms``) plus the local time since that message arrived: on the live link the
companion's monotonic clock, in a replay the recorder's timestamps of a .tlog.  The same
messages at the same local times give the same ``t_s``, so a recorded flight replays with the
filter's dt as it flew.  One bad boot timestamp is held, a jump is believed once confirmed
(:class:`~flightsw.estimation.clock_guard.ClockGuard`); :meth:`VehicleClock.observe` says what
happened so the live link can raise its reboot / clock-step events.  Pure: local time is an
argument.
"""
from __future__ import annotations

from dataclasses import dataclass

from flightsw.estimation.clock_guard import ClockGuard, ClockVerdict


@dataclass(frozen=True)
class BootObservation:
    """What one timestamped message did to the clock.

    held: the timestamp was off the time base and is held (not used);
    glitch: accepted right after a held one (off the base and straight back);
    reboot: confirmed going back by more than the forward-jump limit (the autopilot restarted);
    step: any other confirmed new time base; expected_s: where the clock would have been;
    first: the first vehicle time: what was stamped before it (local time since connect) is on
    another time base and must not reach the estimator.
    """

    held: bool = False
    glitch: bool = False
    reboot: bool = False
    step: bool = False
    expected_s: float = 0.0
    first: bool = False


class VehicleClock:
    """Vehicle boot time from timestamped messages and a local clock passed in as ``local_s``."""

    def __init__(self, *, max_forward_jump_s: float = 5.0, confirm_samples: int = 3,
                 untimed_fallback_s: float = 5.0) -> None:
        self.guard = ClockGuard(max_forward_jump_s=max_forward_jump_s, confirm_samples=confirm_samples)
        self.untimed_fallback_s = float(untimed_fallback_s)
        self.boot_s: float | None = None       # vehicle time at the last timestamped message [s]
        self.boot_local_s = 0.0                # local time of that message [s]
        self.origin_local_s: float | None = None   # local time 0 when there is no vehicle time
        self.first_battery_local_s: float | None = None
        self.untimed = False
        self._held = False

    def start(self, local_s: float) -> None:
        """Local time of connect: the clock before any timestamped message counts from it."""
        if self.origin_local_s is None:
            self.origin_local_s = local_s

    def observe(self, boot_s: float, local_s: float) -> BootObservation:
        """A timestamped message: the vehicle's boot time ``boot_s`` arrived at ``local_s``."""
        prev = self.boot_s
        chk = self.guard.check(boot_s)
        if chk.verdict is ClockVerdict.HOLD:
            self._held = True
            return BootObservation(held=True)  # one bad timestamp never moves the vehicle clock
        glitch = chk.verdict is ClockVerdict.ACCEPT and self._held
        self._held = False
        reboot = step = False
        expected = 0.0
        if chk.verdict is ClockVerdict.NEW_BASE and prev is not None:
            expected = prev + (local_s - self.boot_local_s)
            # confirmed going back: the autopilot's clock restarted (a small step back is a correction)
            reboot = chk.backward and prev - boot_s > self.guard.max_forward_jump_s
            step = not reboot
        self.boot_s, self.boot_local_s = boot_s, local_s
        return BootObservation(glitch=glitch, reboot=reboot, step=step, expected_s=expected, first=prev is None)

    def battery_seen(self, local_s: float) -> None:
        if self.first_battery_local_s is None:
            self.first_battery_local_s = local_s

    def now(self, local_s: float) -> float:
        """The sample time at local time ``local_s`` [s]."""
        if self.boot_s is None:
            return local_s - (self.origin_local_s if self.origin_local_s is not None else local_s)
        return self.boot_s + (local_s - self.boot_local_s)

    def ready(self, local_s: float) -> tuple[bool, bool]:
        """(Samples may be emitted, this call switched to local time).  Not before the vehicle's clock is
        known (local time would jump to its uptime later), unless no timestamped message came within
        ``untimed_fallback_s`` of the first battery data."""
        if self.boot_s is not None or self.untimed:
            return True, False
        first = self.first_battery_local_s
        if first is None or local_s - first < self.untimed_fallback_s:
            return False, False
        self.untimed = True
        return True, True
