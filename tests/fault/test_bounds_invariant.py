"""Bounds as an invariant of the parameter writer, against a hostile autopilot side.

The target here is a real parameter store (sim_hil's ParamStore, PX4's
defaults) behind a "link" that a second MAVLink source can poison the way it
did in the field (issue 16): a false PARAM_VALUE echo answering a read or a
write's read-back with 19, non-finite or absurd values, a read-back that
disagrees with the next read, and a journal whose saved originals were
poisoned by an earlier run.  Whatever it says, no value outside the effective
bounds may ever be sent (decision, rollback, restore, recovery), and no
untrusted value may become a saved original.
"""
from __future__ import annotations

import asyncio
import math
import random

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightsw.adapters.config import Bound, WriteConfig
from flightsw.adapters.journal import Journal, JournalReader
from flightsw.adapters.mavsdk_link import ParamCallError
from flightsw.adapters.param_writer import ParamWriter
from sim_hil.params import ParamStore

CAMPAIGN = ('tracebacks', 'out_of_bounds_writes', 'lost_journal_records')  # checked invariants: tests/fault/conftest.py

BOUNDS = {"MPC_XY_VEL_MAX": Bound(1.0, 12.0, max_step=4.0, step_limits_raise_only=True),
          "MPC_XY_CRUISE": Bound(1.0, 12.0, max_step=4.0, step_limits_raise_only=True),
          "MPC_XY_P": Bound(0.2, 2.0, max_step=0.5),
          "MPC_XY_VEL_P_ACC": Bound(0.5, 5.0, max_step=1.0)}
POISON = (19.0, math.nan, math.inf, -math.inf, 1e308, -1e308, -5.0, 0.0)


class HostileTarget:
    """A real ParamStore; ``rng`` decides per call whether a false echo answers first."""

    def __init__(self, rng: random.Random, p_poison: float, p_fail: float = 0.0):
        self.store = ParamStore()
        self.rng = rng
        self.p_poison = p_poison
        self.p_fail = p_fail
        self.generation = 0
        self.connected = True
        self.conflict = ""
        self.sent: list[tuple[str, float]] = []

    def _answer(self, name: str) -> float:
        if self.rng.random() < self.p_poison:
            return self.rng.choice(POISON)
        return self.store.get(name)

    async def get_param(self, name: str) -> float:
        await asyncio.sleep(0)
        if self.rng.random() < self.p_fail:
            raise ParamCallError(name, "get", "TIMEOUT")
        return self._answer(name)

    async def set_param(self, name: str, value: float) -> float:
        await asyncio.sleep(0)
        self.sent.append((name, value))
        if self.rng.random() < self.p_fail:
            raise ParamCallError(name, "set", "TIMEOUT")
        self.store.set(name, value)
        return self._answer(name)


def inside(name: str, v: float) -> bool:
    b = BOUNDS[name]
    return math.isfinite(v) and b.min - 1e-6 <= v <= b.max + 1e-6


def _writer(tmp_path, target, tag: str = "j") -> tuple[ParamWriter, Journal]:
    j = Journal(tmp_path / f"{tag}.sqlite", synchronous="NORMAL")
    return ParamWriter(target, j, BOUNDS, WriteConfig(retries=1), rollback_wait_s=0.3), j


def test_false_echo_of_19_is_never_written_back(tmp_path):
    """The field case: a second source echoes 19 for every read and read-back."""
    t = HostileTarget(random.Random(1), p_poison=1.0)   # every answer is poison
    w, j = _writer(tmp_path, t)

    async def go():
        res = [await w.apply({"MPC_XY_VEL_MAX": 5.0, "MPC_XY_P": 0.8}) for _ in range(5)]
        return res, await w.restore()

    res, restored = asyncio.run(go())
    assert all(not r.ok for r in res)
    assert all(inside(n, v) for n, v in t.sent), t.sent
    assert j.originals() == {}                      # nothing untrusted was saved
    assert t.store.get("MPC_XY_VEL_MAX") <= 12.0 and t.store.get("MPC_XY_P") <= 2.0
    j.close()


def test_poisoned_original_in_journal_is_not_restored(tmp_path):
    """An earlier run's journal says the original was 19 (out of bounds): report, never write it."""
    j = Journal(tmp_path / "j.sqlite", synchronous="NORMAL")
    j.save_originals({"MPC_XY_VEL_MAX": 19.0, "MPC_XY_P": 0.9})
    j.close()
    t = HostileTarget(random.Random(2), p_poison=0.0)
    w, j = _writer(tmp_path, t)
    said = []
    w.say_cb = lambda text, sev: said.append((sev, text))
    res = asyncio.run(w.restore())
    assert ("MPC_XY_VEL_MAX", 19.0) not in t.sent
    assert all(inside(n, v) for n, v in t.sent)
    assert t.store.get("MPC_XY_P") == 0.9           # the trusted one is restored
    assert not res.ok                                # and the run says it is incomplete
    assert any("outside its bound" in text for sev, text in said if sev == "critical")
    j.close()


def test_no_write_while_the_link_reports_a_second_source(tmp_path):
    t = HostileTarget(random.Random(3), p_poison=0.0)
    t.conflict = "two autopilots answer as (1, 1)"
    w, j = _writer(tmp_path, t)
    res = asyncio.run(w.apply({"MPC_XY_VEL_MAX": 5.0}))
    assert not res.ok and "two autopilots" in res.reason
    assert t.sent == []
    t.conflict = ""
    res = asyncio.run(w.apply({"MPC_XY_VEL_MAX": 5.0}))
    assert res.ok and t.sent == [("MPC_XY_VEL_MAX", 5.0)]
    j.close()


def test_write_ahead_intent_precedes_every_sent_value(tmp_path):
    t = HostileTarget(random.Random(4), p_poison=0.0)
    w, j = _writer(tmp_path, t)
    asyncio.run(w.apply({"MPC_XY_VEL_MAX": 6.0, "MPC_XY_P": 0.7}))
    rows = JournalReader(tmp_path / "j.sqlite").param_writes()
    intents = [(r["name"], r["requested"]) for r in rows if r["kind"] == "intent"]
    assert [(n, v) for n, v in t.sent] == intents


requests = st.dictionaries(st.sampled_from(sorted(BOUNDS)),
                           st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=1, max_size=4)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), p_poison=st.sampled_from([0.0, 0.05, 0.3, 1.0]),
       p_fail=st.sampled_from([0.0, 0.2]), batches=st.lists(requests, min_size=1, max_size=6),
       poisoned_journal=st.booleans())
def test_property_nothing_outside_bounds_is_ever_sent(tmp_path_factory, seed, p_poison, p_fail, batches,
                                                      poisoned_journal):
    tmp = tmp_path_factory.mktemp("inv")
    if poisoned_journal:
        with Journal(tmp / "j.sqlite", synchronous="NORMAL") as j0:
            j0.save_originals({"MPC_XY_CRUISE": 19.0, "MPC_XY_VEL_P_ACC": 77.0})
    t = HostileTarget(random.Random(seed), p_poison, p_fail)
    w, j = _writer(tmp, t)

    async def go():
        for b in batches:
            await w.apply(b)
            await w.recover()
        await w.restore()

    asyncio.run(go())
    bad = [(n, v) for n, v in t.sent if not inside(n, v)]
    assert not bad, bad
    planted = {"MPC_XY_CRUISE", "MPC_XY_VEL_P_ACC"} if poisoned_journal else set()
    assert all(inside(n, v) for n, v in j.originals().items() if n not in planted)
    j.close()
