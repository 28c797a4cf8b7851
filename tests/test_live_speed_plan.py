"""The live speed (DO_CHANGE_SPEED) after verified speed writes: flightsw.service.actuation.live_speed_plan.

Field case (HIL, PX4 SITL, demo-clouds): the clouds came while the vehicle hovered at 0.01 m/s; the
limit was not commanded live (already slower), yet the RESTORE commanded "live speed 0.01 m/s" and
the vehicle hovered for the rest of the mission.
"""
import math
import random

from flightsw.records import Action
from flightsw.service.actuation import LiveLimit, live_speed_plan

FLOOR = 1.0


def test_hovering_when_limited_then_restore_commands_nothing():
    lim = live_speed_plan(Action.LIMIT_SPEED, 1.5, FLOOR, 0.01, None)
    assert lim.speed_m_s is None and lim.reason == "already slower" and lim.live_limit is None
    res = live_speed_plan(Action.RESTORE, 2.8, FLOOR, 0.01, lim.live_limit)
    assert res.speed_m_s is None, res        # was 0.01 m/s: the vehicle was parked


def test_limit_then_restore_goes_back_to_the_speed_flown_before():
    lim = live_speed_plan(Action.LIMIT_SPEED, 1.5679, FLOOR, 2.8, None)
    assert lim.speed_m_s == 1.567 and lim.live_limit == LiveLimit(2.8)   # rounded down, never above the cap
    lower = live_speed_plan(Action.LIMIT_SPEED, 1.2, FLOOR, 1.567, lim.live_limit)
    assert lower.speed_m_s == 1.2 and lower.live_limit == LiveLimit(2.8)  # the first limit's "before" kept
    res = live_speed_plan(Action.RESTORE, 12.0, FLOOR, 1.2, lower.live_limit)
    assert res.speed_m_s == 2.8 and res.live_limit is None                # not the 12 m/s parameter cap


def test_unknown_ground_speed_restores_to_the_cap():
    lim = live_speed_plan(Action.LIMIT_SPEED, 1.5, FLOOR, None, None)
    assert lim.speed_m_s == 1.5 and lim.live_limit == LiveLimit(None)
    assert live_speed_plan(Action.RESTORE, 2.4, FLOOR, None, lim.live_limit).speed_m_s == 2.4


def test_nothing_below_the_floor_nothing_above_the_cap():
    rnd = random.Random(7)
    live = None
    for _ in range(5000):
        act = rnd.choice([Action.LIMIT_SPEED, Action.RESTORE])
        cap = rnd.uniform(0.0, 6.0)
        gs = rnd.choice([None, rnd.uniform(0.0, 6.0)])
        plan = live_speed_plan(act, cap, FLOOR, gs, live)
        if plan.speed_m_s is not None:
            assert FLOOR <= plan.speed_m_s <= cap + 1e-12, (act, cap, gs, live, plan)
            if act == Action.LIMIT_SPEED:
                assert gs is None or gs > cap
            else:
                assert live is not None and (live.before_m_s is None or plan.speed_m_s <= live.before_m_s)
            live = plan.live_limit
        elif plan.warn:
            assert "below service.speed_floor_m_s" in plan.reason and not math.isnan(cap)
