"""Retune transaction against the sim autopilot's real parameter store, with link faults.

The target below is the sim's ParamStore behind the ParamTarget interface; the
faults are injected where a real link shows them: a set whose reply is lost
after the autopilot applied it, a link that drops (and comes back), an
autopilot that reboots (parameters persist, as PX4's do), an autopilot that
stores something other than what was asked.  The same transaction over real
UDP + MAVSDK is exercised in tests/test_service_e2e.py.
"""
from __future__ import annotations

import asyncio
import math

import pytest

from flightsw.adapters.config import Bound, WriteConfig, load_settings
from flightsw.adapters.journal import Journal, JournalReader
from flightsw.adapters.mavsdk_link import ParamCallError
from flightsw.adapters.param_writer import ParamWriter
from flightsw.control.autopilot_params import ParamMap
from flightsw.records import ParamWrite
from sim_hil.params import ParamStore


class StoreTarget:
    def __init__(self):
        self.store = ParamStore()
        self.generation = 0
        self.connected = True
        self.faults: dict[str, str] = {}   # name -> fault on its next set
        self.link_back_after_s = 0.3
        self.sets = []

    async def get_param(self, name):
        if not self.connected:
            raise ParamCallError(name, "get", "TIMEOUT")
        await asyncio.sleep(0)
        return self.store.get(name)

    async def _link_back(self):
        if self.link_back_after_s is None:
            return  # the test brings the link back itself
        await asyncio.sleep(self.link_back_after_s)
        self.connected = True

    async def set_param(self, name, value):
        if not self.connected:
            raise ParamCallError(name, "set", "TIMEOUT")
        self.sets.append((name, value))
        fault = self.faults.pop(name, None)
        if fault == "reply_lost":          # applied on the vehicle, the echo never arrives
            self.store.set(name, value)
            raise ParamCallError(name, "set", "TIMEOUT")
        if fault == "link_drop":           # applied, then the link goes away for a while
            self.store.set(name, value)
            self.connected = False
            self.generation += 1
            asyncio.get_running_loop().create_task(self._link_back())
            raise ParamCallError(name, "set", "TIMEOUT")
        if fault == "reboot":              # applied, autopilot reboots (PX4 keeps params)
            self.store.set(name, value)
            self.generation += 1
            return self.store.get(name)
        if fault == "stores_other":        # echo fine, read-back shows another value
            self.store.set(name, value * 0.5)
            return self.store.get(name)
        self.store.set(name, value)
        return self.store.get(name)


BOUNDS = {"MPC_XY_VEL_MAX": Bound(1.0, 12.0, max_step=4.0),
          "MPC_XY_VEL_P_ACC": Bound(0.5, 5.0, max_step=1.0),
          "MPC_XY_P": Bound(0.2, 2.0, max_step=0.5, max_frac=0.5),
          # PX4 lowers these to MPC_XY_VEL_MAX by itself (sim_hil does as PX4): the writer restores them
          "MPC_XY_CRUISE": Bound(1.0, 12.0, max_step=4.0),
          "MPC_VEL_MANUAL": Bound(0.5, 20.0, max_step=4.0)}
DEPENDENTS = ParamMap("px4").firmware_clamps()


def run(coro):
    return asyncio.run(coro)


def make(tmp_path, **kw):
    t = StoreTarget()
    j = Journal(tmp_path / "j.sqlite", synchronous="NORMAL")
    said = []
    w = ParamWriter(t, j, BOUNDS, WriteConfig(retries=0), say=lambda s, sev: said.append((sev, s)),
                    rollback_wait_s=2.0, dependents=DEPENDENTS, **kw)
    return t, j, w, said


def test_verified_write_clamped_and_journalled(tmp_path):
    t, j, w, _ = make(tmp_path)
    orig = t.store.as_dict()

    async def go():
        r1 = await w.apply([ParamWrite("MPC_XY_VEL_MAX", 0.1), ParamWrite("MPC_XY_VEL_P_ACC", 2.5)])
        mid = t.store.get("MPC_XY_VEL_MAX")
        r2 = await w.apply({"MPC_XY_VEL_MAX": 0.1})
        return r1, r2, mid

    r1, r2, mid = run(go())
    assert r1.ok and r1.reason == "verified"
    # step limit 4 around 12 (PX4 default MPC_XY_VEL_MAX) -> 8, not 0.1
    assert mid == pytest.approx(orig["MPC_XY_VEL_MAX"] - 4.0)
    assert "MPC_XY_VEL_MAX" in r1.clamped
    assert t.store.get("MPC_XY_VEL_P_ACC") == pytest.approx(min(2.5, orig["MPC_XY_VEL_P_ACC"] + 1.0))
    assert r2.ok and t.store.get("MPC_XY_VEL_MAX") == pytest.approx(max(1.0, orig["MPC_XY_VEL_MAX"] - 8.0))
    j.flush()
    r = JournalReader(tmp_path / "j.sqlite")
    # originals saved once, the true originals (with those PX4 lowers to MPC_XY_VEL_MAX by itself)
    assert r.originals() == {n: orig[n] for n in ("MPC_XY_VEL_MAX", "MPC_XY_VEL_P_ACC", "MPC_XY_CRUISE",
                                                  "MPC_VEL_MANUAL")}
    rows = r.param_writes()
    # write-ahead: every write row follows an intent row for the same name and value
    # (expected side effects of a cap are journalled as intents right after the cap's own)
    for i, p in enumerate(rows):
        if p["kind"] == "write":
            prev = [q for q in rows[:i] if q["name"] == p["name"]]
            assert prev and prev[-1]["kind"] == "intent" and prev[-1]["requested"] == p["requested"]
    pw = [p for p in rows if p["kind"] == "write"]
    # the lowered cap goes after the gain in its transaction (PX4 clamps what it caps)
    assert [p["name"] for p in pw] == ["MPC_XY_VEL_P_ACC", "MPC_XY_VEL_MAX", "MPC_XY_VEL_MAX"]
    assert all(p["ok"] == 1 and p["result"] == "verified" for p in pw)
    assert pw[1]["before"] == orig["MPC_XY_VEL_MAX"] and pw[1]["after"] == pytest.approx(8.0)
    for p in pw:
        b = BOUNDS[p["name"]]
        assert b.min <= p["after"] <= b.max


def test_fraction_limit_and_refusal(tmp_path):
    t, j, w, said = make(tmp_path)
    p0 = t.store.get("MPC_XY_P")

    async def go():
        a = await w.apply({"MPC_XY_P": p0 - 0.45})
        b = await w.apply({"MPC_XY_P": 0.2})       # would be below 50 % of the original
        c = await w.apply({"MPC_Z_VEL_MAX_UP": 1.0})   # no bound configured -> refused
        return a, b, c

    a, b, c = run(go())
    assert a.ok and b.ok
    assert t.store.get("MPC_XY_P") == pytest.approx(p0 * 0.5)
    assert not c.ok and "no configured bound" in c.reason
    assert t.store.get("MPC_Z_VEL_MAX_UP") == ParamStore().get("MPC_Z_VEL_MAX_UP")


@pytest.mark.parametrize("fault", ["reply_lost", "link_drop", "reboot", "stores_other"])
def test_failure_mid_transaction_rolls_back_to_known_good(tmp_path, fault):
    t, j, w, said = make(tmp_path)
    before = t.store.as_dict()
    # A lowered speed cap is written last (PX4 clamps what it caps), so the order is
    # MPC_XY_VEL_P_ACC, MPC_XY_P, MPC_XY_VEL_MAX: the second write fails
    t.faults["MPC_XY_P"] = fault

    async def go():
        return await w.apply([ParamWrite("MPC_XY_VEL_MAX", 9.0), ParamWrite("MPC_XY_VEL_P_ACC", 2.2),
                              ParamWrite("MPC_XY_P", 0.8)])

    r = run(go())
    assert not r.ok and r.rolled_back and r.rollback_ok, r
    # the vehicle is exactly back on the values it had before the transaction
    assert t.store.as_dict() == before
    # the lowered cap after it was never attempted
    assert "MPC_XY_VEL_MAX" not in [n for n, _ in t.sets]
    assert any("rolling back" in s for _, s in said) and any("rolled back" in s for _, s in said)
    j.flush()
    rd = JournalReader(tmp_path / "j.sqlite")
    kinds = [(p["name"], p["kind"], p["ok"]) for p in rd.param_writes()]
    assert ("MPC_XY_P", "write", 0) in kinds
    assert ("MPC_XY_VEL_P_ACC", "rollback", 1) in kinds and ("MPC_XY_P", "rollback", 1) in kinds
    assert any(e["kind"] == "rollback" for e in rd.events())


def test_pending_rollback_finished_when_link_returns(tmp_path):
    t, j, w, said = make(tmp_path)
    w.rollback_wait_s = 0.1
    t.link_back_after_s = None         # stays down longer than the rollback wait
    before = t.store.as_dict()
    t.faults["MPC_XY_VEL_MAX"] = "link_drop"

    async def go():
        r = await w.apply({"MPC_XY_VEL_MAX": 9.0})
        # pending: the cap, and what the firmware may have lowered with it
        assert not r.rollback_ok and w.pending_rollback == {
            n: before[n] for n in ("MPC_XY_VEL_MAX", "MPC_XY_CRUISE", "MPC_VEL_MANUAL")}
        # a new retune is refused while the rollback is pending and the link is down
        r2 = await w.apply({"MPC_XY_VEL_P_ACC": 2.0})
        assert not r2.ok
        t.connected = True             # the link is back
        ok = await w.recover()
        return r, ok

    r, ok = run(go())
    assert ok and w.pending_rollback == {}
    assert t.store.as_dict() == before
    assert any("ROLLBACK INCOMPLETE" in s for _, s in said)


def test_restore_originals_after_several_retunes(tmp_path):
    t, j, w, _ = make(tmp_path)
    orig = t.store.as_dict()

    async def go():
        for v in (10.0, 8.0, 6.0):
            assert (await w.apply({"MPC_XY_VEL_MAX": v, "MPC_XY_VEL_P_ACC": 2.0})).ok
        # a second writer (service restart) must not overwrite the saved originals
        w2 = ParamWriter(t, j, BOUNDS, WriteConfig())
        assert (await w2.apply({"MPC_XY_VEL_MAX": 5.0})).ok
        return await w2.restore()

    res = run(go())
    assert res.ok
    assert t.store.as_dict() == orig
    assert j.originals() == {}   # marked restored


def test_default_config_bounds_contain_px4_defaults():
    """The shipped bounds must accept the PX4 defaults, or a first retune would jump."""
    s = load_settings(check_core=False)
    st = ParamStore()
    for name, b in s.bounds.items():
        if name in st:
            assert b.min <= st.get(name) <= b.max, name
            assert math.isfinite(b.max_step)


def test_firmware_side_effects_are_saved_ordered_journalled_and_restored(tmp_path):
    """PX4 lowers MPC_XY_CRUISE and MPC_VEL_MANUAL to MPC_XY_VEL_MAX by itself (sim_hil does as PX4):
    the field case left the cruise at 1 m/s and MPC_VEL_MANUAL at 1 after a 'complete' restore."""
    t = StoreTarget()
    bounds = {"MPC_XY_VEL_MAX": Bound(1.0, 12.0, max_step=4.0, step_limits_raise_only=True),
              "MPC_XY_CRUISE": Bound(1.0, 12.0, max_step=4.0, step_limits_raise_only=True),
              "MPC_VEL_MANUAL": Bound(0.5, 20.0, max_step=4.0)}
    j = Journal(tmp_path / "j.sqlite", synchronous="NORMAL")
    w = ParamWriter(t, j, bounds, WriteConfig(retries=0), rollback_wait_s=2.0,
                    dependents=ParamMap("px4").firmware_clamps())
    orig = {n: t.store.get(n) for n in bounds}
    assert orig["MPC_XY_CRUISE"] > 2.0 and orig["MPC_VEL_MANUAL"] > 2.0

    async def go():
        res = await w.apply({"MPC_XY_VEL_MAX": 2.0})
        mid = {n: t.store.get(n) for n in bounds}
        rest = await w.restore()
        return res, mid, rest

    res, mid, rest = run(go())
    assert res.ok and mid == {"MPC_XY_VEL_MAX": 2.0, "MPC_XY_CRUISE": 2.0, "MPC_VEL_MANUAL": 2.0}
    assert res.applied["MPC_XY_CRUISE"] == 2.0          # the service learns what the firmware did
    assert rest.ok and {n: t.store.get(n) for n in bounds} == orig
    # the cap went up before what it clamps, so nothing had to be written twice
    sets = [n for n, _ in t.sets]
    assert sets.index("MPC_XY_VEL_MAX", 1) < sets.index("MPC_XY_CRUISE")
    rows = JournalReader(tmp_path / "j.sqlite").param_writes()
    assert {r["name"] for r in rows if r["kind"] == "side_effect"} == {"MPC_XY_CRUISE", "MPC_VEL_MANUAL"}
    intents = [(r["name"], r["requested"]) for r in rows if r["kind"] == "intent"]
    assert ("MPC_XY_CRUISE", 2.0) in intents and ("MPC_VEL_MANUAL", 2.0) in intents
    j.close()


def test_own_writes_are_not_reported_as_firmware_side_effects(tmp_path):
    t, j, w, said = make(tmp_path)

    async def go():
        return await w.apply([ParamWrite("MPC_XY_CRUISE", 2.0), ParamWrite("MPC_XY_VEL_MAX", 2.0)])

    res = run(go())
    assert res.ok
    rows = JournalReader(tmp_path / "j.sqlite").param_writes()
    assert [r["name"] for r in rows if r["kind"] == "side_effect"] == ["MPC_VEL_MANUAL"]
    assert not any("MPC_XY_CRUISE" in text and "itself" in text for _, text in said)
    j.close()


def test_raising_a_cap_lifts_what_the_firmware_lowered_to_it(tmp_path):
    t, j, w, said = make(tmp_path)
    orig = {n: t.store.get(n) for n in ("MPC_XY_VEL_MAX", "MPC_XY_CRUISE", "MPC_VEL_MANUAL")}

    async def go():
        a1 = await w.apply({"MPC_XY_VEL_MAX": 8.0})         # PX4 lowers manual (10) to 8
        a2 = await w.apply({"MPC_XY_VEL_MAX": 4.0})         # and cruise (5) and manual to 4
        low = {n: t.store.get(n) for n in orig}
        b = await w.apply({"MPC_XY_VEL_MAX": 8.0})          # RESTORE part way (max_step 4)
        return a1, a2, low, b

    a1, a2, low, b = run(go())
    assert a1.ok and a2.ok and b.ok
    assert low == {"MPC_XY_VEL_MAX": 4.0, "MPC_XY_CRUISE": 4.0, "MPC_VEL_MANUAL": 4.0}
    assert t.store.get("MPC_XY_VEL_MAX") == 8.0
    # back toward their originals, never above the cap
    assert t.store.get("MPC_XY_CRUISE") == min(orig["MPC_XY_CRUISE"], 8.0)
    assert t.store.get("MPC_VEL_MANUAL") == min(orig["MPC_VEL_MANUAL"], 8.0)
    sets = [n for n, _ in t.sets]
    assert sets[-3:][0] == "MPC_XY_VEL_MAX" and set(sets[-3:]) == set(orig)   # the cap first
    j.close()
