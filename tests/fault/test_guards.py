"""The two pure guards: one time base (ClockGuard) and one autopilot (SourceGuard).

Each is tested on what an honest vehicle does that looks suspicious (a
reboot, a log gap, a mode change, PX4 announcing a side effect, a late
duplicate echo) and on what a hostile or broken one does.
"""
from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from flightsw.adapters.source_guard import SourceGuard
from flightsw.estimation.clock_guard import ClockGuard, ClockVerdict as V

CAMPAIGN = ('tracebacks', 'nan')  # checked invariants: tests/fault/conftest.py


def verdicts(g, ts, locals_=None):
    return [g.check(t, None if locals_ is None else locals_[i]).verdict for i, t in enumerate(ts)]


def test_one_glitch_is_held_and_forgotten():
    g = ClockGuard(max_forward_jump_s=5.0, confirm_samples=3)
    ts = [0.0, 0.1, 0.2, 4294967.295, 0.3, 0.4]
    assert verdicts(g, ts) == [V.ACCEPT, V.ACCEPT, V.ACCEPT, V.HOLD, V.ACCEPT, V.ACCEPT]
    assert g.last_t_s == 0.4


def test_reboot_is_a_new_base_after_confirmation():
    g = ClockGuard(confirm_samples=3)
    vs = verdicts(g, [100.0, 100.1, 100.2, 0.5, 0.6, 0.7, 0.8])
    assert vs == [V.ACCEPT, V.ACCEPT, V.ACCEPT, V.HOLD, V.HOLD, V.NEW_BASE, V.ACCEPT]
    g2 = ClockGuard(confirm_samples=3)
    g2.check(100.0)
    for t in (0.5, 0.6):
        g2.check(t)
    assert g2.check(0.7).backward


def test_long_log_gap_is_believed_after_confirmation():
    g = ClockGuard(max_forward_jump_s=5.0, confirm_samples=3)
    assert verdicts(g, [0.0, 1.0, 600.0, 600.1, 600.2]) == [V.ACCEPT, V.ACCEPT, V.HOLD, V.HOLD, V.NEW_BASE]


def test_paced_mode_follows_the_local_clock():
    g = ClockGuard(tol_s=1.0, confirm_samples=3)
    # the vehicle's boot time runs with the companion's clock; a sim paced 1x
    assert verdicts(g, [26.0, 26.5, 27.0], [0.0, 0.5, 1.0]) == [V.ACCEPT] * 3
    # a timestamp 25 s ahead of the prediction is held, not believed
    assert g.check(52.0, 1.1).verdict is V.HOLD
    assert g.check(27.2, 1.2).verdict is V.ACCEPT


def test_alternating_clocks_never_confirm():
    g = ClockGuard(confirm_samples=3)
    out = [g.check(t).verdict for i in range(50) for t in (10.0 + 0.1 * i, 500.0 + 0.1 * i)]
    assert V.NEW_BASE not in out and out.count(V.HOLD) == 50


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=60))
def test_property_one_sample_never_moves_the_base(ts):
    """Whatever the stream, the accepted base moves by at most max_forward_jump_s per
    accepted sample unless confirm_samples consecutive samples agreed."""
    g = ClockGuard(max_forward_jump_s=5.0, confirm_samples=3)
    last = None
    for t in ts:
        c = g.check(t)
        if c.verdict is V.ACCEPT and last is not None:
            assert last <= g.last_t_s <= last + 5.0
        if c.verdict is not V.HOLD:
            last = g.last_t_s
        assert g.last_t_s is None or math.isfinite(g.last_t_s)


# ---- SourceGuard -------------------------------------------------------------

def test_honest_parameter_traffic_is_no_conflict():
    g = SourceGuard()
    now = 0.0
    for i in range(20):
        now += 1.0
        g.param_request("MPC_XY_VEL_MAX", now)          # get
        g.param_value("MPC_XY_VEL_MAX", 12.0 - i * 0.1, now + 0.001)
        g.param_done("MPC_XY_VEL_MAX", now + 0.002)
        g.param_request("MPC_XY_VEL_MAX", now + 0.01, set_value=11.9 - i * 0.1)   # set: echo of the new value
        g.param_value("MPC_XY_VEL_MAX", 12.0 - i * 0.1, now + 0.0105)   # late duplicate of the get answer
        g.param_value("MPC_XY_VEL_MAX", 11.9 - i * 0.1, now + 0.011)
        g.param_done("MPC_XY_VEL_MAX", now + 0.012)
        # PX4 announces its side effect on a name we did not ask for, even one we just read
        g.param_value("MPC_XY_CRUISE", 5.0 - i * 0.1, now + 0.013)
    # a retried read answered twice, the second answer late, after our next request
    for i in range(5):
        now += 1.0
        g.param_request("MPC_XY_P", now)
        g.param_value("MPC_XY_P", 0.95, now + 0.001)
        g.param_done("MPC_XY_P", now + 0.002)
        g.param_request("MPC_XY_P", now + 0.01, set_value=0.8)
        g.param_value("MPC_XY_P", 0.95, now + 0.011)      # the late duplicate
        g.param_value("MPC_XY_P", 0.8, now + 0.012)
        g.param_done("MPC_XY_P", now + 0.013)
        g.param_request("MPC_XY_P", now + 0.02)           # read-back
        g.param_value("MPC_XY_P", 0.8, now + 0.021)
        g.param_value("MPC_XY_P", 0.95, now + 0.022)      # another late one
        g.param_done("MPC_XY_P", now + 0.023)
        g.param_request("MPC_XY_P", now + 0.5, set_value=0.95)
        g.param_value("MPC_XY_P", 0.95, now + 0.501)
        g.param_done("MPC_XY_P", now + 0.502)
    g.side_effects = {"MPC_XY_VEL_MAX": ("MPC_XY_CRUISE",)}
    for i in range(5):
        now += 1.0
        g.param_request("MPC_XY_CRUISE", now)
        g.param_value("MPC_XY_CRUISE", 5.0, now + 0.001)
        g.param_done("MPC_XY_CRUISE", now + 0.002)
        g.param_request("MPC_XY_VEL_MAX", now + 0.003, set_value=2.0)
        g.param_value("MPC_XY_VEL_MAX", 2.0, now + 0.004)
        g.param_value("MPC_XY_CRUISE", 2.0, now + 0.005)   # clamped by PX4, 3 ms after our read
        g.param_done("MPC_XY_VEL_MAX", now + 0.006)
    assert g.conflict(now) == ""


def test_false_echoes_are_a_conflict_that_lasts():
    g = SourceGuard(hold_s=15.0)
    for i, now in enumerate((1.0, 2.0)):
        g.param_request("MPC_XY_P", now)
        g.param_value("MPC_XY_P", 19.0, now + 0.001)    # the false echo first
        g.param_value("MPC_XY_P", 0.95, now + 0.002)    # then the real one
        g.param_done("MPC_XY_P", now + 0.003)
    assert "second MAVLink source" in g.conflict(2.1)
    assert g.conflict(2.1 + 14.0) != "" and g.conflict(2.1 + 16.0) == ""


def test_mode_changes_are_no_conflict_but_interleaved_heartbeats_are():
    g = SourceGuard()
    states = [("STAB",)] * 5 + [("POSCTL",)] * 5 + [("AUTO",)] * 5 + [("POSCTL",)] * 5
    for i, s in enumerate(states):
        g.heartbeat(s, float(i))
    assert g.conflict(20.0) == ""
    for i in range(10):
        g.heartbeat(("A",) if i % 2 else ("B",), 30.0 + 0.5 * i)
    assert "HEARTBEAT" in g.conflict(35.0)


def test_clock_jumps_back_and_forth_are_a_conflict_one_reboot_is_not():
    g = SourceGuard()
    g.clock_jump(1.0)
    g.clock_jump(1.1)                                   # a reboot's two held samples
    assert g.conflict(1.2) == ""
    g.clock_jump(1.3)
    assert "boot time" in g.conflict(1.4)
