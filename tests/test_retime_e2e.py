"""Mission re-timing and the live speed command, end to end over real UDP against sim_hil with MAVSDK.

* ``flightsw retime`` (in process, through the CLI) caps a 3-waypoint mission's
  speeds: the DO_CHANGE_SPEED above the cap is lowered, one is inserted before
  the first waypoint (the vehicle's default cruise is above the cap), the
  vehicle stays on its current waypoint and flies that leg at the cap; a
  second run finds nothing to change and uploads nothing;
* the service in active mode: a LIMIT_SPEED makes the simulated autopilot's
  speed set-point drop to the new cap (MAV_CMD_DO_CHANGE_SPEED), and with
  ``service.retime_mission`` the vehicle's mission is re-timed too;
* a link that goes silent in the middle of a mission upload: the vehicle keeps
  its previous mission (the MAVLink mission protocol commits only a complete
  upload), and the result says so after a check download.
"""
from __future__ import annotations

import asyncio
import io
import json
import math
import pathlib
import time

import pytest

from sim_fixtures import CutRelay, free_udp_port, run_mavsdk, sim_endpoint

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(60)]

ROOT = pathlib.Path(__file__).resolve().parents[1]
EARTH_R_M = 6378137.0
WP, DO_SPEED, FRAME_REL_INT = 16, 178, 6
MISSION_ITEM_INT = 73


def _wp(seq: int, home, north_m: float, alt_m: float):
    from flightsw.control.mission_plan import MissionRawItem
    lat = home[0] + math.degrees(north_m / EARTH_R_M)
    return MissionRawItem(seq, FRAME_REL_INT, WP, 1 if seq == 0 else 0, 1, 0.0, 0.0, 0.0, math.nan,
                          int(round(lat * 1e7)), int(round(home[1] * 1e7)), alt_m)


def three_waypoints(home, alt_m: float = 10.0, step_m: float = 40.0, do_speed_m_s: float = 4.0):
    """WP, DO_CHANGE_SPEED(do_speed), WP, WP (seq 0..3)."""
    import dataclasses
    from flightsw.control.mission_plan import change_speed_item
    items = [_wp(0, home, step_m, alt_m), change_speed_item(do_speed_m_s, 1),
             _wp(2, home, 2 * step_m, alt_m), _wp(3, home, 3 * step_m, alt_m)]
    return [dataclasses.replace(it, seq=k, current=1 if k == 0 else 0) for k, it in enumerate(items)]


def raw(items):
    from mavsdk.asyncio.plugins.mission_raw import MissionItem
    return [MissionItem(i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1, i.param2, i.param3,
                        i.param4, i.x, i.y, i.z, i.mission_type) for i in items]


def last_json(text: str) -> dict:
    """The command's JSON object (MAVSDK may print its own warning lines on stdout too)."""
    return json.loads([ln for ln in text.splitlines() if ln.startswith("{")][-1])


def content(items):
    from flightsw.control.mission_plan import MissionRawItem
    return [MissionRawItem.from_any(i).content() for i in items]


def test_flightsw_retime_caps_speeds_keeps_current_item(capsys):
    from flightsw.cli import main
    cap = 2.0
    with sim_endpoint(speed=10.0) as ep:
        original = three_waypoints(ep.sim.home)

        async def upload(s):
            await s.call(s.mission_raw.upload_mission(raw(original)))
            await s.call(s.mission_raw.set_current_mission_item(2))   # "flying" toward the second waypoint

        run_mavsdk(ep.mavsdk_url, upload)
        assert ep.vehicle.mission_current_seq == 2
        default = ep.sim.get_param("MPC_XY_CRUISE")
        assert default > cap, "the default cruise must be above the cap for an insertion"
        # a dry run plans but uploads nothing
        rc = main(["retime", "--connect", ep.mavsdk_url, "--vehicle", "section7-sphere", "--speed-m-s", str(cap),
                   "--dry-run", "--json"])
        dry = last_json(capsys.readouterr().out)
        assert rc == 0 and dry["changed"] and not dry["uploaded"]
        assert content(ep.vehicle.missions[0]) == content(original)
        # the real run
        rc = main(["retime", "--connect", ep.mavsdk_url, "--vehicle", "section7-sphere", "--speed-m-s", str(cap),
                   "--json"])
        out = last_json(capsys.readouterr().out)
        assert rc == 0, out
        assert out["ok"] and out["uploaded"] and out["vehicle_mission"] == "new" and out["resume_ok"]

        async def download(s):
            return await s.call(s.mission_raw.download_mission())

        back = run_mavsdk(ep.mavsdk_url, download)
        # a second run: nothing left to change, nothing uploaded
        rc2 = main(["retime", "--connect", ep.mavsdk_url, "--vehicle", "section7-sphere", "--speed-m-s", str(cap),
                    "--json"])
        again = last_json(capsys.readouterr().out)
        truth_items = list(ep.vehicle.missions[0])
        override = ep.sim.autopilot.speed_override
        current = ep.vehicle.mission_current_seq
    assert content(back) == content(truth_items)   # MAVSDK's download is what the vehicle holds
    speeds = [i for i in back if i.command == DO_SPEED]
    wps = [i for i in back if i.command == WP]
    # waypoints untouched, in order
    assert [(i.x, i.y, i.z) for i in wps] == [(i.x, i.y, i.z) for i in original if i.command == WP]
    # every DO_CHANGE_SPEED at or below the cap; the 4 m/s one lowered; one inserted before the first waypoint
    assert len(speeds) == 2 and all(0 < i.param2 <= cap + 1e-6 for i in speeds)
    assert back[0].command == DO_SPEED and back[0].param2 == pytest.approx(cap)
    assert back[1].command == WP and (back[1].x, back[1].y) == (original[0].x, original[0].y)
    assert out["plan"]["rewritten"] == [{"seq": 1, "old_m_s": 4.0, "new_m_s": cap}]
    # the vehicle stays on its waypoint: current is the speed item right before it
    assert back[current].command == DO_SPEED and (back[current + 1].x, back[current + 1].y) == (
        original[2].x, original[2].y)
    assert override == pytest.approx(cap)            # the resumed leg is flown at the cap now
    assert out["plan"]["legs"] and all(leg["speed_m_s"] <= cap + 1e-9 for leg in out["plan"]["legs"])
    assert out["plan"]["accel_limit_m_s2"] > 0
    assert rc2 == 0 and again["ok"] and not again["changed"] and not again["uploaded"]


def _scenario(tmp_path) -> str:
    """demo-clouds with the cloud bank from t = 3 s on (P_non > 1 at 2.8 m/s)."""
    src = (ROOT / "sim_hil/scenarios/demo-clouds.toml").read_text()
    assert "t_start_s = 60.0" in src and "ramp_s = 10.0" in src
    p = tmp_path / "early-clouds.toml"
    p.write_text(src.replace("t_start_s = 60.0", "t_start_s = 3.0").replace("ramp_s = 10.0", "ramp_s = 1.0")
                 .replace("duration_s = 90.0", "duration_s = 600.0"))
    return str(p)


def test_service_limit_speed_commands_live_speed_and_retimes(tmp_path):
    from flightsw.adapters.config import load_settings
    from flightsw.adapters.journal import JournalReader
    from flightsw.service import Service
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation

    sim = Simulation(None, _scenario(tmp_path))
    assert sim.autopilot.mode == "MISSION"
    log: list[tuple[float, float | None, float, float | None]] = []

    def hook(v):
        tr = v.sim.truth()
        log.append((v.t_s, tr.speed_setpoint_m_s, v.sim.params.get("MPC_XY_VEL_MAX"), v.sim.autopilot.speed_override))

    port = free_udp_port()
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=10.0, step_hook=hook)
    url = f"udpin://127.0.0.1:{port}"
    settings = load_settings().with_overrides(
        connection={"url": url, "system_wait_s": 15.0, "pv_battery_id": 1, "pv_current_sign": -1.0},
        service={"mode": "active", "restore_on_exit": False, "min_write_interval_s": 0.3, "status_line": False,
                 "retime_mission": True},
        journal={"path": str(tmp_path / "svc.sqlite"), "synchronous": "NORMAL", "flush_interval_s": 0.5},
        policy={"min_action_interval_s": 3.0, "recover_dwell_s": 600.0},
        bounds={"MPC_XY_VEL_MAX": {"min": 1.0, "max": 12.0, "max_step": 6.0}})
    mv.start()
    try:
        # the mission the vehicle flies: 3 waypoints north at its altitude, 2.8 m/s set by a DO_CHANGE_SPEED
        alt = -sim.truth().position_ned_m[2]
        original = three_waypoints(sim.home, alt_m=alt, step_m=150.0, do_speed_m_s=2.8)

        async def upload(s):
            await s.call(s.mission_raw.upload_mission(raw(original)))

        run_mavsdk(url, upload)
        assert sim.autopilot.mode == "MISSION" and len(mv.missions[0]) == 4
        svc = Service(settings, sim.vehicle, out=io.StringIO(), install_signal_handlers=False)
        summary = asyncio.run(asyncio.wait_for(svc.run(duration_s=20, until_t_s=sim.t_s + 25.0), 45))
        final_items = list(mv.missions[0])
    finally:
        mv.close()
    ok_cmds = [(v, why) for v, ok, why in summary.speed_commands if ok]
    assert ok_cmds, (summary.speed_commands, list(summary.events)[-5:], summary.error)
    speed = ok_cmds[0][0]
    assert 1.0 <= speed < 2.8
    # the DO_CHANGE_SPEED reached the autopilot: its speed override is the commanded speed,
    # never above the cap (MPC_XY_VEL_MAX) confirmed at that moment
    t_cmd, cap = next((t, vmax) for t, sp, vmax, ov in log if ov is not None and abs(ov - speed) < 1e-6)
    assert speed <= cap + 1e-9 and speed == pytest.approx(cap, abs=2e-3)
    before = [sp for t, sp, vmax, ov in log if t < t_cmd - 1.0 and sp is not None]
    after = [(sp, vmax) for t, sp, vmax, ov in log if t >= t_cmd]
    assert before and max(before) == pytest.approx(2.8, abs=1e-6)       # the mission's 2.8 m/s before
    # from then on the set-point is at the cap, never above it (the mission re-timing included)
    assert after and all(sp is not None and sp <= vmax + 1e-6 for sp, vmax in after)
    assert all(sp == pytest.approx(vmax, abs=2e-3) for sp, vmax in after)
    assert max(sp for sp, _ in after) <= cap + 1e-6
    # journal: the command and the re-timing are recorded
    r = JournalReader(tmp_path / "svc.sqlite")
    kinds = [e["kind"] for e in r.events()]
    assert "speed_command" in kinds
    assert summary.retimes and summary.retimes[0][0], summary.retimes
    assert "retime" in kinds
    speeds = [i.param2 for i in final_items if i.command == DO_SPEED]
    assert speeds and max(speeds) <= cap + 1e-6     # the 2.8 m/s item now at (or below) the cap
    assert [(i.x, i.y) for i in final_items if i.command == WP] == [(i.x, i.y) for i in original if i.command == WP]


def test_link_drop_during_upload_keeps_original_mission(tmp_path):
    from flightsw.adapters.journal import Journal, JournalReader
    from flightsw.adapters.mavsdk_link import MavsdkLink
    from flightsw.adapters.mission import retime_vehicle_mission
    from flightsw.control.retiming import limits_for_vehicle
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation

    sim = Simulation(None, "clear-sky")
    mport = free_udp_port()
    relay = CutRelay(mport, cut_s=3.0)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{relay.vehicle_port}", speed=5.0)
    mv.start()
    journal = Journal(tmp_path / "j.sqlite", synchronous="NORMAL")
    original = three_waypoints(sim.home)
    limits = limits_for_vehicle(sim.vehicle, certified_speed_m_s=2.0)

    async def body():
        link = MavsdkLink(f"udpin://127.0.0.1:{mport}", system_wait_s=10, heartbeat_timeout_s=1.0,
                          param_timeout_s=2.0, command_timeout_s=2.0, mission_timeout_s=8.0, telemetry_rate_hz=2)
        await link.connect()
        try:
            await link.upload_mission(original)
            relay.cut_after(MISSION_ITEM_INT, 2)   # the vehicle gets the count and two items, then nothing either way
            t0 = time.monotonic()
            res = await retime_vehicle_mission(link, limits, default_speed_m_s=5.0, verify_wait_s=10.0,
                                               journal=journal)
            return res, time.monotonic() - t0, link.link_losses
        finally:
            assert await link.close(grace_s=10.0), "a MAVSDK call was still stuck at close"

    try:
        res, took, losses = asyncio.run(asyncio.wait_for(body(), 40))
        held = list(mv.missions[0])
        cancelled = mv.stats["mission_upload_timeouts"]
    finally:
        mv.close()
        relay.close()
        journal.close()
    assert relay.cuts == 1
    assert not res.ok and not res.uploaded and res.changed
    assert res.vehicle_mission == "original", res.reason
    assert "upload failed" in res.reason and "keeps its previous mission" in res.reason
    assert content(held) == content(original)           # the vehicle's own store, not just the report
    assert losses >= 1
    assert any(e["kind"] == "retime_failed" for e in JournalReader(tmp_path / "j.sqlite").events())
    print(f"upload cut: reported after {took:.1f} s ({res.reason}); sim cancelled partial uploads: {cancelled}")
