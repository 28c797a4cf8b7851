"""Trust one autopilot: detect a second MAVLink source answering with the same ids.

Two vehicles left on the default system id, or anything that injects packets
as (sysid, 1), look to MAVSDK like one autopilot: its parameter protocol takes
the first PARAM_VALUE with the right name, so a false echo becomes the
"read-back", and the writer once trusted 19 m/s as an original.  MAVSDK 4's
mavlink_direct hands us neither sequence numbers nor source addresses, so the
evidence is what two sources cannot hide:

* **parameter echoes**: two different values for one name in answer to one
  request of ours (between the request and ``echo_grace_s`` after its reply),
  one of which the name never really had, ``param_conflicts`` times within
  ``window_s``.  Values it really had are the sole answers of earlier
  requests and our own set targets (with the values the firmware lowers a
  cap's dependents to): a late duplicate of an earlier answer, a retried
  request answered twice, or PX4 announcing a side effect (``MPC_XY_CRUISE``
  clamped to a new ``MPC_XY_VEL_MAX``) is not evidence, nor is a PARAM_VALUE
  outside a request;
* **heartbeats**: the HEARTBEAT contents (type, autopilot, base mode, custom
  mode, system status) flipping back to an earlier state again and again
  (one autopilot changes mode now and then; two interleave);
* **clocks**: the boot time in timestamped messages leaving its time base
  and coming straight back, again and again (one autopilot's clock runs on;
  a reboot or a gap is one confirmed change, not a return).

Any evidence marks a conflict that lasts ``hold_s`` after the last evidence;
the link reports it (``MavsdkLink.conflict``) and the parameter writer sends
nothing while it lasts.  Pure: the caller passes the local monotonic time.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

__all__ = ["SourceGuard"]


@dataclass
class SourceGuard:
    """See the module docstring.  Times are the companion's monotonic seconds.

    hold_s: a conflict is reported this long after its last evidence.
    window_s: evidence older than this is forgotten (heartbeat flips, clock jumps).
    heartbeat_flips, clock_jumps: this many within ``window_s`` make a conflict.
    rel_tol: two parameter values closer than this (relative) are the same value.
    """

    hold_s: float = 15.0
    window_s: float = 10.0
    heartbeat_flips: int = 3
    param_conflicts: int = 2
    clock_jumps: int = 3
    rel_tol: float = 1e-5
    echo_grace_s: float = 0.5
    history_s: float = 120.0
    #: {cap: names the firmware changes by itself when the cap is set} (the parameter table's clamps):
    #: their announcements after a set of the cap are expected, not answers to an older read
    side_effects: dict = field(default_factory=dict)
    reason: str = ""
    since: float | None = None
    last_evidence: float = -math.inf
    conflicts: int = 0
    _pending: dict[str, list] = field(default_factory=dict)   # name -> [asked, answered, values]
    _known: dict[str, collections.deque] = field(default_factory=dict)  # name -> (value, t) it really had
    _param_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))
    _hb_states: collections.deque = field(default_factory=lambda: collections.deque(maxlen=8))
    _hb_flip_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))
    _jump_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))

    def _evidence(self, why: str, now: float) -> None:
        if self.conflict(now) == "":
            self.conflicts += 1
            self.since = now
        self.reason = why
        self.last_evidence = now

    def conflict(self, now: float) -> str:
        """Why the autopilot is not trusted now ("" when it is)."""
        return self.reason if now - self.last_evidence <= self.hold_s else ""

    # ---- parameters --------------------------------------------------------
    def _explained(self, name: str, value: float, now: float) -> bool:
        """A value this name really had lately: the sole answer of a request, or a set target."""
        return any(self._same(value, k) for k, t in self._known.get(name, ()) if now - t <= self.history_s)

    def _remember(self, name: str, value: float, now: float) -> None:
        self._known.setdefault(name, collections.deque(maxlen=16)).append((float(value), now))

    def param_request(self, name: str, now: float, *, set_value: float | None = None) -> None:
        """We are about to ask for ``name`` (a get, or a set to ``set_value``): an answer is expected."""
        old = self._pending.get(name)
        if old is not None and len(old[2]) == 1:
            self._remember(name, old[2][0], now)       # one answer, one value: it was real
        if set_value is not None and math.isfinite(set_value):
            self._remember(name, set_value, now)
            for d in self.side_effects.get(name, ()):  # the firmware may lower these to it: their
                self._remember(d, set_value, now)       # announcements answer no read of ours
                done = self._pending.pop(d, None)
                if done is not None and len(done[2]) == 1:
                    self._remember(d, done[2][0], now)
        self._pending[name] = [now, math.inf, []]

    def param_done(self, name: str, now: float) -> None:
        """Our request for ``name`` returned (answered, failed or timed out)."""
        p = self._pending.get(name)
        if p is not None:
            p[1] = now

    def param_value(self, name: str, value: float, now: float) -> None:
        """A PARAM_VALUE from the autopilot's ids."""
        p = self._pending.get(name)
        if p is None or now > p[1] + self.echo_grace_s:
            return
        v = float(value)
        vals = p[2]
        others = [x for x in vals if not self._same(v, x)]
        if others:
            # Two values for one request.  A late duplicate of an earlier answer, or the echo of
            # our own set, explains itself; a value this name never really had does not.
            odd = [y for y in [v] + others if not self._explained(name, y, now)]
            if odd:
                self._param_times.append(now)
                recent = [t for t in self._param_times if now - t <= self.window_s]
                if len(recent) >= self.param_conflicts:
                    self._evidence(f"second MAVLink source: PARAM_VALUE {name} answered with "
                                   f"{others[0]:g} and {v:g} ({len(recent)} unexplained answers in "
                                   f"{self.window_s:g} s)", now)
        if not any(self._same(v, x) for x in vals):
            vals.append(v)

    def _same(self, a: float, b: float) -> bool:
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return abs(a - b) <= self.rel_tol * max(1.0, abs(a), abs(b))

    # ---- heartbeats --------------------------------------------------------
    def heartbeat(self, state: tuple, now: float) -> None:
        """One HEARTBEAT's contents from the autopilot's ids."""
        states = self._hb_states
        if states and state != states[-1] and state in states:
            self._hb_flip_times.append(now)   # back to a state seen shortly before
        if not states or state != states[-1]:
            states.append(state)
        recent = [t for t in self._hb_flip_times if now - t <= self.window_s]
        if len(recent) >= self.heartbeat_flips:
            self._evidence(f"second MAVLink source: HEARTBEAT contents alternate ({len(recent)} flips in "
                           f"{self.window_s:g} s)", now)

    # ---- clocks --------------------------------------------------------------
    def clock_jump(self, now: float) -> None:
        """The link saw the vehicle's boot time leave its time base and return (ClockGuard HOLD, then ACCEPT)."""
        self._jump_times.append(now)
        recent = [t for t in self._jump_times if now - t <= self.window_s]
        if len(recent) >= self.clock_jumps:
            self._evidence(f"second MAVLink source: vehicle boot time jumps back and forth ({len(recent)} "
                           f"jumps in {self.window_s:g} s)", now)
