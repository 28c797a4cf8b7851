"""The safe retune transaction: save, clamp, write, read back, verify, or roll back.

One call of :meth:`ParamWriter.apply` is one transaction over a few autopilot
parameters (e.g. the PX4 velocity gains and ``MPC_XY_VEL_MAX`` together):

1. refuse names without a configured bound (unless ``write.allow_unlisted``);
2. read the present values (``before``: the known-good values to fall back to);
3. save the originals to the journal before the first change ever (first save
   wins, so a restarted service never takes its own retuned values for them);
4. plan each value with the core's write plan (:func:`flightsw.control.write_plan.plan_value`,
   the one the policy and replay apply): the bound ``[min, max]``, the step limit
   around the present value, the fraction limit around the original, the resolution;
5. write each, read it back, compare; also check that the link did not drop and
   the autopilot did not reboot meanwhile (the link's ``generation``);
6. on a failed read-back, a timeout, a link loss or a reboot: write every
   touched parameter back to ``before`` (also the one whose reply was lost: it
   may have been applied), verify, and say so.  A rollback that cannot complete
   (link gone) stays pending and :meth:`ParamWriter.recover` finishes it when
   the link is back.

**Bounds are an invariant, not a step.**  Every value this writer sends, a
decision's, a rollback's, a restore's or a pending recovery's, passes one gate
(:meth:`ParamWriter._send`): a value outside the effective bound is never sent,
whatever produced it.  A read-back outside the bound is a failed write; a
present value or saved original outside it is reported and never becomes a
rollback or restore target.  Originals are saved only from a consistent read
(two reads that agree, both inside the bound, no second MAVLink source
reported by the link), so a false PARAM_VALUE echo cannot poison them.  While
the link reports a second source on the autopilot's ids (``target.conflict``)
no write is sent at all; rollbacks wait for it to clear.

**The firmware's own side effects** (``dependents``: PX4 lowers ``MPC_XY_CRUISE``
and ``MPC_VEL_MANUAL`` to ``MPC_XY_VEL_MAX`` whenever a parameter changes):
the dependents' originals are saved with the cap's, a raised cap is written
before its dependents and a lowered one after them, the expected side effect
is journalled as an intent before the cap is sent, and the dependents are read
back afterwards; a change the writer did not make is journalled
(``side_effect``) and reported, and a restore re-checks every value it wrote.

Every write, rollback and restore is journalled (before, requested, read-back,
result), and its intent is committed *before* the value is sent (write-ahead),
so after a kill -9 the journal explains every value on the vehicle.
:meth:`restore` puts the saved originals back and marks them restored.

The target is anything with ``generation: int``, ``connected: bool``,
``async get_param(name) -> float`` and ``async set_param(name, value) -> float``
(the read-back), and optionally ``conflict: str`` (non-empty while a second
source answers as the autopilot), i.e. :class:`flightsw.adapters.mavsdk_link.MavsdkLink`.
"""
from __future__ import annotations

import asyncio
import itertools
import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Awaitable, Callable, Iterable, Mapping, Protocol, Sequence

from flightsw.adapters.config import Bound, WriteConfig
from flightsw.control.write_plan import limits_of, plan_value
from flightsw.records import ParamWrite

log = logging.getLogger("flightsw.params")


class ParamTarget(Protocol):
    generation: int
    connected: bool

    async def get_param(self, name: str) -> float: ...

    async def set_param(self, name: str, value: float) -> float: ...


@dataclass(frozen=True)
class WriteOutcome:
    name: str
    requested: float          # what the policy asked for
    value: float              # after clamping: what was written
    before: float | None
    after: float | None       # read back
    ok: bool
    result: str               # verified | mismatch | TIMEOUT | link_lost | reboot | ...


@dataclass(frozen=True)
class TxnResult:
    txn_id: str
    ok: bool
    reason: str
    outcomes: tuple[WriteOutcome, ...] = ()
    rolled_back: bool = False
    rollback_ok: bool = True
    clamped: Mapping[str, tuple[float, float]] = field(default_factory=dict)  # name -> (requested, written)
    applied: Mapping[str, float] = field(default_factory=dict)                 # verified values now on the vehicle

    @property
    def summary(self) -> str:
        if self.ok:
            parts = [f"{n}={v:g}" for n, v in self.applied.items()]
            cl = f" (clamped {', '.join(self.clamped)})" if self.clamped else ""
            return f"set {' '.join(parts)}{cl}"
        rb = ("rolled back" if self.rollback_ok else "ROLLBACK INCOMPLETE") if self.rolled_back else "nothing written"
        return f"retune failed: {self.reason}; {rb}"


class WriteRefused(ValueError):
    """A write the configuration forbids (no bound for the name, or a value outside it)."""


class UntrustedRead(RuntimeError):
    """A parameter read that cannot be trusted (inconsistent, outside bounds, second source)."""


#: relative slack on a bound for values that went through the autopilot's float32
BOUND_REL_TOL = 1e-6


Say = Callable[[str, str], Awaitable[None] | None]


class ParamWriter:
    def __init__(self, target: ParamTarget, journal: Any, bounds: Mapping[str, Bound],
                 write: WriteConfig | None = None, *, say: Say | None = None,
                 clock: Callable[[], float] | None = None, rollback_wait_s: float = 10.0,
                 dependents: Mapping[str, Sequence[str]] | None = None):
        self.target = target
        self.journal = journal
        self.bounds = dict(bounds)
        self.cfg = write or WriteConfig()
        self.say_cb = say
        self.clock = clock
        self.rollback_wait_s = rollback_wait_s
        # cap -> the parameters the firmware lowers to it (only those we may hold originals for)
        self.dependents = {c: tuple(d for d in ds if d in self.bounds) for c, ds in (dependents or {}).items()}
        self.known_good: dict[str, float] = {}
        self.pending_rollback: dict[str, float] = {}   # name -> value still to put back
        self._ids = itertools.count(1)
        self._lock = asyncio.Lock()
        self.transactions = 0
        self.rollbacks = 0

    # ------------------------------------------------------------------ helpers
    async def _say(self, text: str, severity: str = "info") -> None:
        log.log(logging.WARNING if severity in ("warning", "error", "critical") else logging.INFO, "%s", text)
        if self.say_cb is not None:
            try:
                r = self.say_cb(text, severity)
                if asyncio.iscoroutine(r):
                    await r
            except Exception:  # reporting must never break a rollback
                log.exception("say failed")

    def _t(self) -> float | None:
        return self.clock() if self.clock else None

    def in_bounds(self, name: str, value: float | None) -> bool:
        """True when ``value`` may be on the vehicle for ``name``: finite and inside its bound.

        A name without a bound is allowed only with ``write.allow_unlisted``.
        The slack is float32 rounding of a bound value on the autopilot only.
        """
        if value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        b = self.bounds.get(name)
        if b is None:
            return bool(self.cfg.allow_unlisted)
        tol = BOUND_REL_TOL * max(1.0, abs(b.min), abs(b.max))
        return b.min - tol <= value <= b.max + tol

    def conflict(self) -> str:
        """Why the link does not trust its autopilot right now ("" when it does)."""
        c = getattr(self.target, "conflict", "")
        return c if isinstance(c, str) else ("second MAVLink source" if c else "")

    async def _send(self, name: str, value: float) -> float:
        """The one place a value leaves for the vehicle: refuses anything outside the bound."""
        if not self.in_bounds(name, value):
            b = self.bounds.get(name)
            rng = f"[{b.min:g}, {b.max:g}]" if b is not None else "(no bound configured)"
            raise WriteRefused(f"{name}={value!r} is outside its bound {rng}: not sent")
        why = self.conflict()
        if why:
            raise WriteRefused(f"{name}: not sent while {why}")
        return await self.target.set_param(name, value)

    def _close(self, a: float | None, b: float, is_int: bool = False) -> bool:
        if a is None or not math.isfinite(a):
            return False
        if is_int:
            return round(a) == round(b)
        return abs(a - b) <= max(self.cfg.verify_abs_tol, self.cfg.verify_rel_tol * abs(b))

    def _journal_write(self, txn: str, kind: str, name: str, before, requested, after, ok, result) -> None:
        if self.journal is not None:
            try:
                self.journal.record_param_write(name, before=before, requested=requested, after=after, ok=ok,
                                                result=result, txn_id=txn, kind=kind, t_s=self._t())
            except Exception:  # the write itself matters more than its record
                log.exception("journal write failed")

    async def _write_verify(self, name: str, value: float, gen0: int, is_int: bool) -> tuple[bool, float | None, str]:
        """One write with retries; (ok, read_back, result)."""
        result, after = "not attempted", None
        if not self.in_bounds(name, value):
            return False, None, "refused: outside bounds"
        for _attempt in range(1 + max(0, self.cfg.retries)):
            if not self.target.connected:
                return False, None, "link_lost"
            if self.conflict():
                return False, None, "conflict: " + self.conflict()
            try:
                after = await self._send(name, value)
            except WriteRefused as exc:
                return False, None, f"refused: {exc}"
            except Exception as exc:
                result = getattr(exc, "result", None) or type(exc).__name__
                result = str(result)
                if self.target.generation != gen0:
                    return False, None, "link_lost_or_reboot"
                continue
            if self.target.generation != gen0:
                return False, after, "link_lost_or_reboot"
            if self.conflict():
                return False, after, "conflict: " + self.conflict()
            if not self.in_bounds(name, after):
                # never believed, never a rollback target: whoever answered, it is not our value
                return False, after, f"read back {after!r} outside bounds"
            if self._close(after, value, is_int):
                return True, after, "verified"
            result = f"mismatch (read back {after!r})"
        return False, after, result

    async def _consistent_read(self, name: str) -> float:
        """Two reads that agree and lie inside the bound, with no second source reported."""
        a = await self.target.get_param(name)
        b = await self.target.get_param(name)
        if self.conflict():
            raise UntrustedRead(f"{name}: {self.conflict()}")
        if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or not self._close(a, b):
            raise UntrustedRead(f"{name}: two reads disagree ({a!r}, {b!r}); a second source may be answering")
        if not self.in_bounds(name, a):
            raise UntrustedRead(f"{name}: present value {a!r} is outside its bound")
        return a

    # ------------------------------------------------------------------ originals
    def trusted_originals(self) -> tuple[dict[str, float], dict[str, float]]:
        """The journal's unrestored originals split into (inside bounds, outside bounds)."""
        held = self.journal.originals() if self.journal is not None else {}
        good = {n: v for n, v in held.items() if self.in_bounds(n, v)}
        return good, {n: v for n, v in held.items() if n not in good}

    async def save_originals(self, names: Iterable[str]) -> dict[str, float]:
        """Read (consistently: :meth:`_consistent_read`) and journal the present values of
        ``names`` not saved yet; returns all saved originals.  Raises :class:`UntrustedRead`
        when a value cannot be trusted: nothing is saved then."""
        held = self.journal.originals() if self.journal is not None else {}
        missing = [n for n in names if n not in held]
        vals = {}
        for n in missing:
            vals[n] = await self._consistent_read(n)
        if vals and self.journal is not None:
            held = self.journal.save_originals(vals)
            self.journal.event("originals_saved", " ".join(f"{k}={v:g}" for k, v in vals.items()), t_s=self._t())
        return held

    # ------------------------------------------------------------------ transaction
    async def apply(self, writes: Sequence[ParamWrite] | Mapping[str, float]) -> TxnResult:
        """One retune transaction (see the module docstring)."""
        async with self._lock:
            return await self._apply(writes)

    async def _apply(self, writes) -> TxnResult:
        self.transactions += 1
        txn = f"{int(time.time())}-{next(self._ids)}"
        if isinstance(writes, Mapping):
            items = [ParamWrite(n, float(v)) for n, v in writes.items()]
        else:
            items = list(writes)
        if not items:
            return TxnResult(txn, True, "nothing to write")
        if self.pending_rollback:
            ok = await self.recover()
            if not ok:
                return TxnResult(txn, False, "an earlier rollback is still pending", rolled_back=False)
        for w in items:
            if w.name not in self.bounds and not self.cfg.allow_unlisted:
                self._journal_write(txn, "refused", w.name, None, w.value, None, False, "no bound configured")
                await self._say(f"refused {w.name}: no bound configured", "warning")
                return TxnResult(txn, False, f"{w.name} has no configured bound")
            if not math.isfinite(w.value):
                return TxnResult(txn, False, f"{w.name}: requested value {w.value!r} is not finite")
        if not self.target.connected:
            return TxnResult(txn, False, "link is down")
        if self.conflict():
            self._journal_write(txn, "refused", ",".join(w.name for w in items), None, None, None, False,
                                self.conflict())
            return TxnResult(txn, False, f"not writing: {self.conflict()}")
        gen0 = self.target.generation
        names = [w.name for w in items]
        deps = [d for n in names for d in self.dependents.get(n, ()) if d not in names]
        # 2-3: present values, originals saved before any change
        try:
            originals = await self.save_originals(names + deps)
            before = {n: await self.target.get_param(n) for n in names + deps}
        except Exception as exc:
            return TxnResult(txn, False, f"cannot read present values: {exc}")
        if self.target.generation != gen0:
            return TxnResult(txn, False, "link dropped or autopilot rebooted while reading")
        if self.conflict():
            return TxnResult(txn, False, f"not writing: {self.conflict()}")
        originals = {n: v for n, v in originals.items() if self.in_bounds(n, v)}
        untrusted = [n for n in names + deps if not self.in_bounds(n, before[n])]
        if untrusted:
            # A present value outside the bound cannot be a rollback target; touching such a
            # parameter would leave no known-good value to return to.  Report, write nothing.
            text = ", ".join(f"{n}={before[n]!r}" for n in untrusted)
            self._journal_write(txn, "refused", ",".join(untrusted), None, None, None, False,
                                f"present value outside bounds: {text}")
            await self._say(f"not writing: present value(s) outside the configured bounds ({text})", "warning")
            return TxnResult(txn, False, f"present value(s) outside bounds: {text}")
        # 4: clamp
        plan: list[tuple[ParamWrite, float]] = []
        clamped: dict[str, tuple[float, float]] = {}
        for w in items:
            b = self.bounds.get(w.name)
            v = w.value
            if b is not None:  # the core's write plan, the one the policy and replay apply
                lim = limits_of(b)
                v = plan_value(replace(lim, is_int=lim.is_int or w.is_int), w.value, before[w.name],
                               originals.get(w.name))
            elif w.is_int:
                v = float(round(v))
            if not self._close(v, w.value, w.is_int):
                clamped[w.name] = (w.value, v)
            plan.append((w, v))
        # A raised cap lifts the parameters the firmware had lowered to it back toward their
        # originals (never above the cap: the firmware would clamp them straight back).
        for w, v in list(plan):
            if v <= before[w.name]:
                continue
            for d in self.dependents.get(w.name, ()):
                o = originals.get(d)
                if d in names or o is None or before.get(d) is None:
                    continue
                target = min(o, v)
                if target > before[d] and not self._close(target, before[d]):
                    plan.append((ParamWrite(d, target, previous=before[d]), target))
        plan.sort(key=lambda wv: self._order_key(wv[0].name, before[wv[0].name], wv[1]))
        # 5: write, read back, verify
        outcomes: list[WriteOutcome] = []
        touched: list[str] = []
        present = dict(before)            # what the vehicle holds now, as far as our writes go
        failure = ""
        for w, v in plan:
            if self._close(before[w.name], v, w.is_int):
                outcomes.append(WriteOutcome(w.name, w.value, v, before[w.name], before[w.name], True, "unchanged"))
                continue
            touched.append(w.name)
            # write-ahead: the intent is committed before the value leaves, with the side effects it causes
            self._journal_write(txn, "intent", w.name, before[w.name], v, None, False, "sending")
            for d in self.dependents.get(w.name, ()):
                if d in present and present[d] > v:
                    self._journal_write(txn, "intent", d, present[d], v, None, False,
                                        f"expected side effect of {w.name}={v:g}")
            ok, after, result = await self._write_verify(w.name, v, gen0, w.is_int)
            self._journal_write(txn, "write", w.name, before[w.name], v, after, ok, result)
            outcomes.append(WriteOutcome(w.name, w.value, v, before[w.name], after, ok, result))
            if ok and after is not None:
                present[w.name] = after
            if not ok:
                failure = f"{w.name}: {result}"
                break
        if not failure and self.target.generation != gen0:
            failure = "link dropped or autopilot rebooted during the transaction"
        side: dict[str, float] = {}
        if not failure:
            side = await self._check_side_effects(txn, [n for n in touched], present)
        if not failure:
            applied = {o.name: (o.after if o.after is not None else o.value) for o in outcomes}
            applied.update(side)
            self.known_good.update(applied)
            res = TxnResult(txn, True, "verified", tuple(outcomes), clamped=clamped, applied=applied)
            if self.journal is not None:
                self.journal.event("retune", res.summary, t_s=self._t())
            return res
        # 6: roll back everything touched to the known-good values read at the start
        await self._say(f"retune failed ({failure}): rolling back {', '.join(touched)}", "warning")
        back = {n: before[n] for n in touched}
        # what the firmware lowered by itself when a touched cap went down goes back too
        back.update({d: before[d] for n in touched for d in self.dependents.get(n, ()) if d in before})
        rb_ok = await self._rollback(txn, back, bool_int={w.name: w.is_int for w in items})
        self.rollbacks += 1
        res = TxnResult(txn, False, failure, tuple(outcomes), rolled_back=True, rollback_ok=rb_ok, clamped=clamped)
        if self.journal is not None:
            self.journal.event("rollback" if rb_ok else "rollback_incomplete", res.summary, t_s=self._t())
        await self._say(("rolled back to known-good values" if rb_ok else
                         "ROLLBACK INCOMPLETE: will retry when the link is back"), "warning" if rb_ok else "critical")
        return res

    def _order_key(self, name: str, present: float | None, target: float) -> int:
        """Raised caps first, lowered caps last, the rest between (see the module docstring)."""
        if name not in self.dependents:
            return 1
        return 0 if present is None or target >= present else 2

    async def _check_side_effects(self, txn: str, written: Sequence[str], before: Mapping[str, float]
                                  ) -> dict[str, float]:
        """Read the dependents of the written caps; journal and report what the firmware changed."""
        out: dict[str, float] = {}
        for cap in written:
            for d in self.dependents.get(cap, ()):
                try:
                    now = await self.target.get_param(d)
                except Exception as exc:
                    log.warning("side effect check %s: %s", d, exc)
                    continue
                was = before.get(d)
                if was is not None and not self._close(now, was):
                    self._journal_write(txn, "side_effect", d, was, None, now, self.in_bounds(d, now),
                                        f"changed by the firmware after {cap} was written")
                    await self._say(f"the autopilot changed {d} {was:g} -> {now:g} itself (after {cap})", "notice")
                    out[d] = now
                    if self.in_bounds(d, now):
                        self.known_good[d] = now
        return out

    async def _rollback(self, txn: str, values: Mapping[str, float], *, bool_int: Mapping[str, bool] | None = None,
                        kind: str = "rollback") -> bool:
        """Write ``values`` back until each is verified and still holds after the others
        (a firmware side effect may undo an earlier one), or ``rollback_wait_s`` passes."""
        remaining = {}
        for n, v in values.items():
            if self.in_bounds(n, v):
                remaining[n] = v
            else:  # never written back: report and leave the (in-bounds) value on the vehicle
                self._journal_write(txn, kind, n, None, v, None, False, "refused: target outside bounds")
                await self._say(f"{kind}: {n}={v!r} is outside its bound; not written back", "critical")
        values = dict(remaining)
        # caps first: restoring is mostly raising, and a raised cap must precede what it clamps
        remaining = dict(sorted(remaining.items(), key=lambda kv: 0 if kv[0] in self.dependents else 1))
        deadline = time.monotonic() + self.rollback_wait_s
        rechecks = 2
        while remaining or rechecks:
            if not remaining:
                rechecks -= 1
                for n, v in values.items():     # did a later write's side effect undo an earlier one?
                    try:
                        now = await self.target.get_param(n)
                    except Exception:
                        continue
                    if not self._close(now, v, bool((bool_int or {}).get(n))):
                        self._journal_write(txn, "side_effect", n, v, None, now, self.in_bounds(n, now),
                                            f"changed by the firmware during the {kind}")
                        remaining[n] = v
                if not remaining:
                    break
            for n, v in list(remaining.items()):
                if not self.target.connected or self.conflict():
                    break
                gen = self.target.generation
                self._journal_write(txn, "intent", n, None, v, None, False, f"sending ({kind})")
                ok, after, result = await self._write_verify(n, v, gen, bool((bool_int or {}).get(n)))
                self._journal_write(txn, kind, n, None, v, after, ok, result)
                if ok:
                    remaining.pop(n)
                    self.known_good[n] = v
            if time.monotonic() > deadline:
                break
            if remaining:
                await asyncio.sleep(0.2)  # link down or write failed: wait for it to come back
        for n in values:
            if n in remaining:
                self.pending_rollback[n] = remaining[n]
            else:
                self.pending_rollback.pop(n, None)
        return not remaining

    async def recover(self) -> bool:
        """Finish a pending rollback (call when the link is back); True when none is left."""
        if not self.pending_rollback:
            return True
        txn = f"{int(time.time())}-{next(self._ids)}-recover"
        ok = await self._rollback(txn, dict(self.pending_rollback))
        if ok:
            await self._say("pending rollback completed: known-good values restored", "warning")
            if self.journal is not None:
                self.journal.event("rollback", "pending rollback completed", t_s=self._t())
        return ok

    # ------------------------------------------------------------------ restore
    async def restore(self, names: Iterable[str] | None = None) -> TxnResult:
        """Put the journal's saved originals back (verified) and mark them restored."""
        async with self._lock:
            txn = f"{int(time.time())}-{next(self._ids)}-restore"
            originals, bad = self.trusted_originals()
            if names is not None:
                originals = {n: v for n, v in originals.items() if n in set(names)}
                bad = {n: v for n, v in bad.items() if n in set(names)}
            for n, v in bad.items():
                self._journal_write(txn, "restore", n, None, v, None, False, "refused: original outside bounds")
                await self._say(f"saved original {n}={v!r} is outside its bound: not restored", "critical")
            if not originals:
                return TxnResult(txn, not bad, "no saved originals to restore" if not bad else
                                 f"{len(bad)} saved original(s) outside bounds, not restored")
            ok = await self._rollback(txn, originals, kind="restore")
            ok = ok and not bad
            done = [n for n in originals if n not in self.pending_rollback]
            if self.journal is not None and done:
                self.journal.mark_restored(done)
                self.journal.event("restore", " ".join(f"{n}={originals[n]:g}" for n in done), t_s=self._t())
            if ok:
                self.pending_rollback.clear()
            await self._say(f"restored {len(done)}/{len(originals)} original parameters",
                            "info" if ok else "critical")
            return TxnResult(txn, ok, "restored" if ok else "restore incomplete",
                             applied={n: originals[n] for n in done})
