"""Audit a flight: replay what a live run recorded and compare it step by step with its journal.

``flightsw run/demo --record DIR`` writes every MAVLink message the link fed its assembler to a
.tlog on the link's local time, and journals every pipeline input that is not a Sample
(parameter read-backs, originals, resets) with the number of steps before it.  The audit feeds
the recording to the same :class:`~flightsw.telemetry.link_stream.LinkTelemetry` (vehicle clock,
assembler, emission gate) and the same pipeline (:func:`~flightsw.pipeline_factory.pipeline_from_settings`
with the flight's config), applies the journaled inputs at the same points, and compares each
step's sample, estimate, margin and decision with what the live service journaled: numbers to
``tol`` (relative or absolute), everything else exactly.  The first difference is reported.

The Step's live endurance numbers (issue 17: ``excess_time_s``, ``charge_margin_s``,
``night_certificate_u``, the journal's ``endurance`` table) are compared too, as the record
``endurance``: NaN (NULL in the journal: not computed) equals NaN.  Older journals stay comparable:
one without the ``endurance`` table is compared without those three (a note says so), and a Sample
field the journal's sample does not hold (``lat_deg``, ``lon_deg``, ``time_utc_s`` were added to
Sample later) matches a replayed None; a replayed value where the journal has none is a difference.
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import can

from flightsw.adapters.can_bus import DroneCanDecoder, power_fields
from flightsw.adapters.config import Settings
from flightsw.adapters.journal import JournalReader
from flightsw.pipeline_factory import pipeline_from_settings, telemetry_policy
from flightsw.telemetry.conventions import json_safe
from flightsw.telemetry.link_stream import LinkTelemetry

__all__ = ["AuditError", "AuditReport", "Difference", "audit_flight", "read_tlog"]

_TS = struct.Struct(">Q")


class AuditError(ValueError):
    """The recording or the journal cannot be audited (missing, corrupt, not from one run)."""


@dataclass(frozen=True)
class Difference:
    step_id: int
    t_s: float
    record: str          # sample / estimate / margin / decision / endurance (or "stream": a step missing)
    path: str            # key path inside the record
    live: Any
    replay: Any

    def __str__(self) -> str:
        return (f"step {self.step_id} (t = {self.t_s:.3f} s): {self.record}.{self.path}: "
                f"live {self.live!r}, replay {self.replay!r}")


@dataclass
class AuditReport:
    steps_live: int = 0
    steps_compared: int = 0
    samples_replayed: int = 0
    inputs_applied: int = 0
    first_difference: Difference | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.first_difference is None and self.steps_compared == self.steps_live and self.steps_live > 0


def read_tlog(path: str | Path) -> Iterator[tuple[int, Any]]:
    """(timestamp [us since the epoch], pymavlink message) of each record of a clean .tlog.

    A recording is written by flightsw itself: a record that does not decode is an
    :class:`AuditError` naming its byte offset, not something to skip.
    """
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    from flightsw.telemetry import mavlink_codec

    mavlink_codec.register()
    data = Path(path).read_bytes()
    parser = mav2.MAVLink(None)
    ofs, size = 0, len(data)
    while ofs < size:
        if ofs + 9 > size:
            raise AuditError(f"{path}: truncated record at byte {ofs}")
        ts = _TS.unpack_from(data, ofs)[0]
        magic = data[ofs + 8]
        if magic == 0xFD:
            flen = 12 + data[ofs + 9] + (13 if data[ofs + 10] & 0x01 else 0)
        elif magic == 0xFE:
            flen = 8 + data[ofs + 9]
        else:
            raise AuditError(f"{path}: no MAVLink packet at byte {ofs + 8}")
        pkt = data[ofs + 8:ofs + 8 + flen]
        try:
            msg = parser.decode(bytearray(pkt))
        except Exception as exc:
            raise AuditError(f"{path}: undecodable record at byte {ofs}: {exc}") from exc
        yield ts, msg
        ofs += 8 + flen


def _diff(live: Any, replay: Any, path: str, tol: float) -> tuple[str, Any, Any] | None:
    """The first (path, live, replay) where the two JSON values differ, or None."""
    if isinstance(live, dict) and isinstance(replay, dict):
        for k in sorted(set(live) | set(replay)):
            if k not in live or k not in replay:
                return f"{path}.{k}".lstrip("."), live.get(k, "<absent>"), replay.get(k, "<absent>")
            d = _diff(live[k], replay[k], f"{path}.{k}", tol)
            if d is not None:
                return d
        return None
    if isinstance(live, list) and isinstance(replay, list):
        if len(live) != len(replay):
            return f"{path}[len]".lstrip("."), len(live), len(replay)
        for i, (a, b) in enumerate(zip(live, replay)):
            d = _diff(a, b, f"{path}[{i}]", tol)
            if d is not None:
                return d
        return None
    num = (int, float)
    if isinstance(live, num) and isinstance(replay, num) and not isinstance(live, bool) and not isinstance(replay, bool):
        a, b = float(live), float(replay)
        if a == b or abs(a - b) <= tol * max(1.0, abs(a), abs(b)):
            return None
        return path.lstrip("."), live, replay
    if live != replay:
        return path.lstrip("."), live, replay
    return None


#: the Step's live endurance fields (issue 17), journaled in the ``endurance`` table
ENDURANCE_FIELDS = ("excess_time_s", "charge_margin_s", "night_certificate_u")


def _nan_none(x: Any) -> float | None:
    """A journaled / computed number with NaN as None (SQLite stores NaN as NULL)."""
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x


def _older_sample(live: Any, replay: Any) -> Any:
    """``replay`` without the keys a sample journaled before they existed lacks, where they are None."""
    if not (isinstance(live, dict) and isinstance(replay, dict)):
        return replay
    return {k: v for k, v in replay.items() if k in live or v is not None}


def audit_flight(tlog: str | Path, journal: str | Path, settings: Settings, vehicle: Any, *,
                 tol: float = 1e-9) -> AuditReport:
    """Replay ``tlog`` as the live run that journaled to ``journal`` saw it; compare every step."""
    rep = AuditReport()
    with JournalReader(journal) as jr:
        meta = jr.meta()
        if "record_t0_us" not in meta:
            raise AuditError(f"{journal}: no recording in this journal (run with --record DIR)")
        t0_us = int(meta["record_t0_us"])
        first = int(meta.get("record_first_step", "1"))
        autopilot = meta.get("autopilot", "px4")
        inputs = []
        for ev in jr.events():
            if ev["kind"] == "pipeline_input" and ev["id"] is not None:
                inputs.append(json.loads(ev["text"]))
        live_ids = [r["step_id"] for r in jr.steps() if r["step_id"] >= first]
        live = {sid: jr.step_json(sid) for sid in live_ids}
        has_endurance = bool(getattr(jr, "_has_endurance", True))
        if has_endurance:
            rows = {r["step_id"]: r for r in jr.steps() if r["step_id"] >= first}
            for sid in live_ids:
                live[sid]["endurance"] = {f: _nan_none(rows[sid][f]) for f in ENDURANCE_FIELDS}
        dropped = int(meta.get("record_samples_dropped", "0") or 0)
        errors = int(meta.get("record_errors", "0") or 0)
    rep.steps_live = len(live_ids)
    if meta.get("can_channel"):
        rep.notes.append(f"CAN power frames from {meta['can_channel']} replayed from the recording's CAN_FRAME records")
    if dropped:
        rep.notes.append(f"the live sample queue dropped {dropped} sample(s) the recording holds: "
                         "the steps cannot all match")
    if errors:
        rep.notes.append(f"{errors} message(s) could not be recorded")
    if not has_endurance:
        rep.notes.append("the journal has no endurance table (written before issue 17): excess time, charge "
                         "margin and night certificate not compared")
    records = ("sample", "estimate", "margin", "decision") + (("endurance",) if has_endurance else ())
    stream = LinkTelemetry(telemetry_policy(settings, vehicle), source="mavsdk")
    # the CAN frames the live run received, decoded as its CanPowerReader decoded them
    local = [0.0]
    can_decoder = DroneCanDecoder(node_id=settings.can.node_id, clock=lambda: local[0])
    stream.set_autopilot(autopilot)
    pipe = pipeline_from_settings(settings, vehicle, autopilot if autopilot in ("px4", "ardupilot") else "px4")
    pending = list(inputs)
    steps_done = 0

    def apply_inputs() -> None:
        while pending and pending[0]["after_steps"] <= steps_done:
            x = pending.pop(0)
            getattr(pipe, x["call"])(x["arg"])
            rep.inputs_applied += 1

    k = 0
    for ts_us, msg in read_tlog(tlog):
        local_s = (ts_us - t0_us) * 1e-6
        name = msg.get_type()
        if name == "CAN_FRAME":
            local[0] = local_s
            reading = can_decoder.feed(can.Message(arbitration_id=msg.id, data=bytes(msg.data[:msg.len]),
                                                   is_extended_id=True))
            if reading is None:
                continue
            name, fields = power_fields(reading)
            fed = stream.feed(local_s, name, fields)
        else:
            fed = stream.feed(local_s, name, msg)
        for sample in fed.samples:
            rep.samples_replayed += 1
            if k >= len(live_ids):
                continue  # the live run had ended (or stopped stepping) here
            apply_inputs()
            step = pipe.step(sample)
            steps_done += 1
            sid = live_ids[k]
            k += 1
            mine = {"sample": _older_sample(live[sid]["sample"], json_safe(step.sample)),
                    "estimate": json_safe(step.estimate), "margin": json_safe(step.margin),
                    "decision": json_safe(step.decision),
                    "endurance": {f: _nan_none(getattr(step, f)) for f in ENDURANCE_FIELDS}}
            for rec in records:
                d = _diff(live[sid][rec], mine[rec], "", tol)
                if d is not None:
                    t = live[sid]["sample"].get("t_s", math.nan) if live[sid]["sample"] else math.nan
                    rep.first_difference = Difference(sid, float(t), rec, *d)
                    rep.steps_compared = k - 1
                    return rep
    rep.steps_compared = k
    if k < len(live_ids):
        sid = live_ids[k]
        rep.first_difference = Difference(sid, float(live[sid]["sample"].get("t_s", math.nan)), "stream",
                                          "step", "journaled", "the recording ends before it")
    if rep.samples_replayed > k:
        rep.notes.append(f"{rep.samples_replayed - k} sample(s) after the last journaled step (the live run "
                         "stopped stepping there)")
    return rep
