"""What a run of the service did (bounded: it runs for months) and the terminal's status line."""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

from flightsw.quantiles import StreamingQuantiles
from flightsw.records import Step, is_finite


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
    exc, night_u = getattr(step, "excess_time_s", math.nan), getattr(step, "night_certificate_u", math.nan)
    night = ((f" exc={exc / 3600.0:.1f}h" if is_finite(exc) else "")
             + (f" nightU={night_u:.3f}" if is_finite(night_u) else ""))
    return (f"t={s.t_s:7.1f}s {v} {i} {spd_s} Ipv={e.ipv_a:5.2f}±{e.ipv_std_a:4.2f}A Pnon={e.pnon:5.2f} "
            f"U={m.upper_bound:5.3f}/eps={m.epsilon:g} {ok} act={d.action.value} mode={mode}{night}"
            f"{'' if link_ok else ' LINK-LOST'}{(' ' + note) if note else ''}")
