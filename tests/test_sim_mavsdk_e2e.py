"""End to end: real MAVSDK 4.x over real UDP against sim_hil's simulated PX4 vehicle.

Each test starts S's Simulation behind a MavlinkVehicle on its own free port
(paced at 10-20x), connects MAVSDK with timeouts, and tears down through
tests/sim_fixtures.py (in-flight calls drained before destroy()).
"""
from __future__ import annotations

import math

from flightsw.telemetry.conventions import ned_to_geodetic
import pytest

from sim_fixtures import run_mavsdk, sim_endpoint

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(90)]

from mavsdk.asyncio.plugins.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.asyncio.plugins.offboard import PositionNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamError  # noqa: E402

FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_CMD_NAV_WAYPOINT = 16


def _north_item(seq: int, home, north_m: float, alt_m: float, current: int = 0) -> RawItem:
    lat = ned_to_geodetic((home[0], home[1], 0.0), north_m, 0.0, 0.0)[0]
    return RawItem(seq, FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT, current, 1,
                   0.0, 0.0, 0.0, math.nan, int(round(lat * 1e7)), int(round(home[1] * 1e7)), alt_m, 0)


async def _take_off(s, min_alt_m: float):
    await s.call(s.action.arm())
    await s.call(s.action.takeoff())
    await s.first(s.telemetry.subscribe_position(), lambda p: p.relative_altitude_m > min_alt_m, 30)


def test_mavsdk_sees_autopilot_reads_telemetry_and_sets_params():
    with sim_endpoint(speed=10.0) as ep:
        names = ep.sim.params.names()

        async def body(s):
            tel, par = s.telemetry, s.param
            # SET_MESSAGE_INTERVAL through MAVSDK: battery at 5 Hz
            await s.call(tel.set_rate_battery(5.0))
            main = await s.first(tel.subscribe_battery(),
                                 lambda b: b.id == 0 and math.isfinite(b.current_battery_a), 10)
            pv = await s.first(tel.subscribe_battery(), lambda b: b.id == 1, 10)
            pos = await s.first(tel.subscribe_position(), lambda p: math.isfinite(p.latitude_deg), 10)
            health = await s.first(tel.subscribe_health(),
                                   lambda h: h.is_global_position_ok and h.is_home_position_ok, 10)
            # parameters: float gain set and read back, an INT32, the full list
            before = await s.call(par.get_param_float("MPC_XY_VEL_P_ACC"))
            await s.call(par.set_param_float("MPC_XY_VEL_P_ACC", 2.75))
            after = await s.call(par.get_param_float("MPC_XY_VEL_P_ACC"))
            await s.call(par.set_param_int("COM_OBL_RC_ACT", 2))
            as_int = await s.call(par.get_param_int("COM_OBL_RC_ACT"))
            refused = None
            try:
                await s.call(par.set_param_float("MPC_XY_P", -1.0), 20)
            except ParamError as exc:
                refused = exc
            every = await s.call(par.get_all_params(), 20)
            return main, pv, pos, health, before, after, as_int, refused, every

        main, pv, pos, health, before, after, as_int, refused, every = run_mavsdk(ep.mavsdk_url, body)
        truth = ep.sim.truth()
        assert main.voltage_v == pytest.approx(truth.battery_voltage_v, rel=0.05)
        assert 0.0 < main.remaining_percent <= 100.0
        # the PV/MPPT instance reports negative current: power flowing into the bus
        assert pv.current_battery_a < 0 and truth.pv_current_a > 0
        assert abs(pos.latitude_deg - ep.vehicle.home_lat_deg) < 1e-4
        assert abs(pos.relative_altitude_m) < 0.5
        assert health.is_home_position_ok and health.is_global_position_ok
        assert before == pytest.approx(ep.sim.params.spec("MPC_XY_VEL_P_ACC").default)
        assert after == pytest.approx(2.75) and ep.sim.get_param("MPC_XY_VEL_P_ACC") == pytest.approx(2.75)
        assert as_int == 2 and ep.sim.get_param("COM_OBL_RC_ACT") == 2
        assert refused is not None and ep.sim.get_param("MPC_XY_P") >= 0.0  # a negative gain is refused
        got = {p.name for p in every.float_params} | {p.name for p in every.int_params}
        assert got == set(names)


def test_mavsdk_arms_takes_off_flies_offboard_and_mission_raw_legs():
    with sim_endpoint(speed=15.0) as ep:
        home = ep.sim.home

        async def body(s):
            tel = s.telemetry
            await s.call(tel.set_rate_position_velocity_ned(10.0))
            await _take_off(s, 2.0)
            # offboard leg: 8 m north at the takeoff altitude
            alt = -ep.sim.truth().position_ned_m[2]
            await s.call(s.offboard.set_position_ned(PositionNedYaw(8.0, 0.0, -alt, 0.0)))
            await s.call(s.offboard.start())
            active = await s.call(s.offboard.is_active())
            await s.first(tel.subscribe_position_velocity_ned(), lambda p: p.position.north_m > 7.0, 40)
            # mission_raw leg: two waypoints further north, uploaded and downloaded
            items = [_north_item(0, home, 16.0, 3.0, current=1), _north_item(1, home, 22.0, 3.0)]
            await s.call(s.mission_raw.upload_mission(items))
            back = await s.call(s.mission_raw.download_mission())
            await s.call(s.mission_raw.start_mission())
            mode = await s.first(tel.subscribe_flight_mode(), lambda m: m.name == "MISSION", 10)
            done = await s.first(s.mission_raw.subscribe_mission_progress(),
                                 lambda p: p.total == 2 and p.current == p.total, 60)
            end = await s.first(tel.subscribe_position_velocity_ned(), lambda p: True, 5)
            await s.call(s.action.land())
            await s.first(tel.subscribe_landed_state(), lambda ls: ls.name == "ON_GROUND", 40)
            return active, back, mode, done, end

        active, back, mode, done, end = run_mavsdk(ep.mavsdk_url, body, timeout_s=80)
        assert active
        assert [(i.seq, i.command, i.x, i.y) for i in back] == [
            (0, MAV_CMD_NAV_WAYPOINT, _north_item(0, home, 16.0, 3.0).x, _north_item(0, home, 16.0, 3.0).y),
            (1, MAV_CMD_NAV_WAYPOINT, _north_item(1, home, 22.0, 3.0).x, _north_item(1, home, 22.0, 3.0).y)]
        assert mode.name == "MISSION"
        assert done.current == 2
        assert end.position.north_m == pytest.approx(22.0, abs=3.0)
        assert ep.vehicle.tx_by_type["MISSION_ITEM_REACHED"] >= 2
        assert ep.vehicle.stats["rx_handler_errors"] == 0


def _step_response(vel_p_acc: float, step_m: float = 10.0, record_s: float = 20.0):
    """Set MPC_XY_VEL_P_ACC through MAVSDK, fly an offboard position step, return telemetry samples."""
    with sim_endpoint(speed=20.0) as ep:

        async def body(s):
            tel = s.telemetry
            await s.call(s.param.set_param_float("MPC_XY_VEL_P_ACC", vel_p_acc))
            await s.call(tel.set_rate_position_velocity_ned(20.0))
            await _take_off(s, 2.0)
            p0 = await s.first(tel.subscribe_position_velocity_ned(), lambda p: True, 5)
            await s.call(s.offboard.set_position_ned(PositionNedYaw(p0.position.north_m + step_m, p0.position.east_m,
                                                                    p0.position.down_m, 0.0)))
            await s.call(s.offboard.start())
            t0 = ep.sim.t_s
            samples = []
            agen = tel.subscribe_position_velocity_ned()
            try:
                async for p in agen:
                    samples.append((ep.sim.t_s - t0, p.position.north_m - p0.position.north_m, p.velocity.north_m_s))
                    if ep.sim.t_s - t0 > record_s:
                        break
            finally:
                await agen.aclose()
            await s.call(s.offboard.stop())
            return samples

        return run_mavsdk(ep.mavsdk_url, body, timeout_s=60)


def test_flight_changes_with_the_velocity_gain():
    """Two flights, two MPC_XY_VEL_P_ACC values, same offboard step: the response differs."""
    soft = _step_response(0.6)
    stiff = _step_response(4.0)
    for samples in (soft, stiff):
        assert len(samples) > 100
        assert samples[-1][1] == pytest.approx(10.0, abs=2.0)  # both end near the target
    over = {k: max(x for _, x, _ in s) - 10.0 for k, s in (("soft", soft), ("stiff", stiff))}
    # a low velocity gain lags the velocity set-point and overshoots; PX4's default-range gain does not
    assert over["soft"] > over["stiff"] + 1.0, over
    assert over["stiff"] < 0.5, over


def test_mavsdk_over_tcp():
    with sim_endpoint(speed=10.0, transport="tcp") as ep:

        async def body(s):
            await s.call(s.param.set_param_float("MPC_Z_VEL_P_ACC", 5.5))
            return await s.call(s.param.get_param_float("MPC_Z_VEL_P_ACC"))

        assert run_mavsdk(ep.mavsdk_url, body) == pytest.approx(5.5)
        assert ep.sim.get_param("MPC_Z_VEL_P_ACC") == pytest.approx(5.5)
