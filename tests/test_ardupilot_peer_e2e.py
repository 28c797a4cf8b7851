"""The ArduPilot path on every CI run: MAVSDK and the service against a scripted ArduCopter-like peer.

tests/ardupilot_peer.py behaves as ArduCopter does where it differs from PX4
(no streams until asked, SERVO_OUTPUT_RAW with SERVOn_FUNCTION, denied
ACTUATOR_OUTPUT_STATUS, cm/s WPNAV_SPEED, DO_CHANGE_SPEED refused on the
ground).  Real ArduCopter SITL runs in tests/test_real_firmware.py when its
binary is given.
"""
from __future__ import annotations

import asyncio
import io

import pytest

from ardupilot_peer import ArduPilotPeer
from sim_fixtures import free_udp_port

from flightsw.adapters.config import load_settings
from flightsw.adapters.journal import JournalReader
from flightsw.adapters.mavsdk_link import MavsdkLink
from flightsw.vehicle import load_vehicle

pytestmark = pytest.mark.e2e


def test_link_asks_for_what_ardupilot_sends_and_maps_its_motors():
    port = free_udp_port()
    with ArduPilotPeer(port) as peer:
        peer.set_state(motor_pwm=(1100, 1200, 1300, 1400), current_a=7.5)

        async def body():
            link = MavsdkLink(f"udpin://127.0.0.1:{port}", system_wait_s=10.0, n_motors=4, telemetry_rate_hz=10.0)
            await link.connect()
            try:
                got = None
                for _ in range(60):
                    item = await link.next_sample(1.0)
                    if (item is not None and item[0].motor_duty is not None and item[0].battery_current_a
                            and item[0].armed is not None and item[0].landed is not None):
                        got = item[0]
                        break
                return link.autopilot, list(link.stream_errors), got
            finally:
                await link.close()

        autopilot, errors, sample = asyncio.run(asyncio.wait_for(body(), 60))
    assert autopilot == "ardupilot"
    assert 375 not in peer.requested_intervals, "ArduPilot denies ACTUATOR_OUTPUT_STATUS: do not ask"
    assert 11031 not in peer.requested_intervals, "ESC_TELEMETRY_5_TO_8 on a quad is denied"
    assert {147, 36, 30, 32}.issubset(set(peer.requested_intervals))
    assert errors == [], errors
    assert sample is not None, "no sample with motor outputs and battery current"
    # motors 1..4 are on channels 3, 1, 4, 2: the duty is in motor order, not channel order
    assert sample.motor_duty == pytest.approx((0.1, 0.2, 0.3, 0.4))
    assert sample.battery_current_a == pytest.approx(7.5, abs=0.3)      # the peer adds sensor noise
    assert sample.armed is False and sample.landed is True


def test_service_writes_cm_per_s_only_when_flying_and_restores(tmp_path):
    """On the ground (disarmed) at a power the sun cannot carry: margin reported, nothing written.
    Armed and flying: WPNAV_SPEED limited in cm/s inside its bounds, a few writes at most, the live
    speed commanded where ArduPilot honours it, everything restored at exit."""
    from flightsw.service import Service
    port = free_udp_port()
    settings = load_settings().with_overrides(
        connection={"url": f"udpin://127.0.0.1:{port}", "system_wait_s": 15.0, "pv_battery_id": 1},
        service={"mode": "active", "restore_on_exit": True, "min_write_interval_s": 0.5, "status_line": False},
        journal={"path": str(tmp_path / "ap.sqlite"), "synchronous": "NORMAL", "flush_interval_s": 0.5})
    vehicle = load_vehicle("brunel-quadrotor")
    with ArduPilotPeer(port) as peer:
        # 320 W from the battery at night-like sun: P_non far above 1 for this vehicle (P_g 94 W)
        peer.set_state(current_a=20.0, pv_current_a=1.0, motor_pwm=(1550, 1550, 1550, 1550))

        async def body():
            svc = Service(settings, vehicle, out=io.StringIO(), install_signal_handlers=False)
            task = asyncio.create_task(svc.run(duration_s=32.0))
            await asyncio.sleep(16.0)          # converged by ~10 s, a failing margin confirmed by ~12 s
            ground_sets = list(peer.param_sets)
            peer.set_state(armed=True, landed=False)
            summary = await task
            return svc, summary, ground_sets

        svc, summary, ground_sets = asyncio.run(asyncio.wait_for(body(), 90))
    assert summary.link_up and summary.steps > 50, summary.error
    assert ground_sets == [], "no parameter write while disarmed on the ground"
    flying = [(n, v) for n, v, armed in peer.param_sets if armed]
    assert any(n == "WPNAV_SPEED" for n, _ in flying), peer.param_sets
    b = settings.bounds["WPNAV_SPEED"]
    assert all(b.min <= v <= b.max for n, v in flying if n == "WPNAV_SPEED")
    # write discipline: at most a few writes per parameter, none below 2 % of change
    per = {}
    for n, v in flying:
        per.setdefault(n, []).append(v)
    for n, vals in per.items():
        assert len(vals) <= 5 + 1, (n, vals)      # + the restore at exit
        for a, c in zip(vals, vals[1:]):
            assert abs(c - a) >= 0.02 * abs(a), (n, vals)
    assert peer.params["WPNAV_SPEED"] == 1000.0, "restored at exit"
    # ArduPilot forwards each NAMED_VALUE_FLOAT: the margin's three every report period, the live
    # endurance values (issue 17) only those that are finite, at their own period
    nv = peer.named_values
    core = {"P_non", "U_bound", "I_PV"}
    assert core <= set(nv) <= core | {"EXCESS_H", "CHG_MRG_H", "NIGHT_U"}, nv
    assert min(nv[n] for n in core) >= 20, nv
    assert summary.exit_code == 0
    assert any(res == 0 for _, res in peer.speed_commands), peer.speed_commands
    r = JournalReader(tmp_path / "ap.sqlite")
    budget = [e["text"] for e in r.events() if e["kind"] == "write_budget"]
    assert budget and "WPNAV_SPEED=" in budget[-1] and summary.write_counts.get("WPNAV_SPEED", 0) >= 1
    ground = [s for s in r.steps() if s["t_s"] < 15.5]
    assert ground and all(s["action"] == "NONE" for s in ground)
    # the margin was failing there (it is computed and journalled, only not acted on)
    assert max(s["upper_bound"] for s in ground) > 0.5
