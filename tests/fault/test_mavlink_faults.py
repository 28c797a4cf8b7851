"""The service over real UDP + MAVSDK against a hostile link (issue 16, items 1, 2 and 7).

sim_hil's vehicle flies the cloud scenario; the service runs in active mode
with the shipped bounds.  Beside the real vehicle, a second pymavlink
endpoint answers as system 1 / component 1 (tests/fault/mavlink_peers.py):
conflicting HEARTBEATs and a false PARAM_VALUE of 19 for every parameter
request.  In the field this made the service write over 100 values outside
bounds (MPC_XY_P = 19 against a maximum of 2).  Here every parameter value the
simulator holds at every step is checked against the bounds.
"""
from __future__ import annotations

import asyncio
import io
import socket

import pytest

from sim_fixtures import cloud_scenario, free_udp_port

from flightsw.adapters.config import load_settings
from flightsw.adapters.journal import JournalReader

from .mavlink_peers import SecondSource

CAMPAIGN = ('tracebacks', 'hangs', 'out_of_bounds_writes', 'nan', 'lost_journal_records')  # checked invariants: tests/fault/conftest.py

pytestmark = pytest.mark.e2e
UNTIL_S = 150.0
SPEED = 10.0


def _settings(tmp_path, port: int):
    """The shipped config, active mode, on the simulator's loopback port (PV as BATTERY_STATUS id 1)."""
    return load_settings().with_overrides(
        connection={"url": f"udpin://127.0.0.1:{port}", "system_wait_s": 15.0, "pv_battery_id": 1,
                    "pv_current_sign": -1.0},
        service={"mode": "active", "restore_on_exit": True, "min_write_interval_s": 0.3, "status_line": False},
        journal={"path": str(tmp_path / "svc.sqlite"), "synchronous": "NORMAL", "flush_interval_s": 0.5})


def _service_run(tmp_path, *, peer_kwargs=None, inject=None):
    from flightsw.service import Service
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation

    sim = Simulation(None, cloud_scenario(tmp_path))
    port = free_udp_port()
    settings = _settings(tmp_path, port)
    originals = {n: sim.params.get(n) for n in settings.bounds if n in sim.params}
    outside: list[tuple[float, str, float]] = []
    fired = [False]

    def hook(v):
        for n in originals:
            x = v.sim.params.get(n)
            if x != originals[n] and not settings.bounds[n].contains(x):
                outside.append((v.t_s, n, x))
        if inject is not None and not fired[0] and v.t_s >= inject[0]:
            fired[0] = True
            inject[1](peer, v)

    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=SPEED, step_hook=hook)
    peer = SecondSource(port, **(peer_kwargs or {})) if peer_kwargs is not None else None
    mv.start()
    if peer is not None:
        peer.start()
    try:
        svc = Service(settings, sim.vehicle, out=io.StringIO(), install_signal_handlers=False)
        summary = asyncio.run(asyncio.wait_for(
            svc.run(duration_s=UNTIL_S / SPEED * 2 + 20, until_t_s=UNTIL_S), 150))
    finally:
        if peer is not None:
            peer.close()
        mv.close()
    return summary, svc, settings, outside, peer


@pytest.mark.parametrize("heartbeats", [True, False], ids=["second-autopilot", "false-echoes-only"])
def test_second_source_on_the_same_ids_never_gets_a_value_outside_bounds(tmp_path, heartbeats):
    """With heartbeats the conflict shows before any write (and then nothing is written); with
    false echoes only, the writes start and the first false echo is detected mid-transaction."""
    summary, svc, settings, outside, peer = _service_run(
        tmp_path, peer_kwargs={"echo_value": 19.0, "heartbeats": heartbeats})
    assert summary.steps > 100, summary.error
    if not heartbeats:
        assert peer.echoes > 0, "the second source must have answered parameter requests"
    assert outside == [], outside[:5]
    assert summary.conflicts >= 1, "the second source must be detected and reported"
    r = JournalReader(tmp_path / "svc.sqlite")
    for w in r.param_writes():
        if w["kind"] in ("write", "rollback", "restore", "intent") and w["requested"] is not None:
            b = settings.bounds[w["name"]]
            assert b.min - 1e-9 <= w["requested"] <= b.max + 1e-9, w
    for n, v in r.originals(include_restored=True).items():
        assert settings.bounds[n].contains(v), (n, v)
    assert any(e["kind"] == "conflict" for e in r.events())


def test_one_hostile_attitude_timestamp_does_not_blind_the_service(tmp_path):
    """One ATTITUDE with time_boot_ms = 2**32 - 1 before the clouds: the service must still act."""
    summary, svc, settings, outside, _ = _service_run(
        tmp_path, peer_kwargs={"heartbeats": False, "answer_params": False},
        inject=(30.0, lambda peer, vehicle: peer.send_attitude(2**32 - 1)))
    assert summary.steps > 100, summary.error
    acted = [a for _, _, _, a, ex in summary.steps_log if ex]
    assert acted, "after the hostile timestamp the clouds must still make the service act"
    assert svc.pipeline.counts["clock_held"] <= 3
    assert summary.reboots == 0          # one bad timestamp is not a reboot either
    assert outside == []


def test_autopilot_reboot_resets_the_pipeline_and_does_not_blind_it(tmp_path):
    """The field case: a reboot dropped 64.7 s of samples (the previous uptime) and the margin
    said "ok" on a stale estimate.  Here the autopilot reboots at t = 40 s, before the clouds."""
    summary, svc, settings, outside, _ = _service_run(tmp_path, inject=(40.0, lambda peer, vehicle: vehicle.reboot()))
    assert summary.steps > 100, summary.error
    assert summary.reboots == 1 and summary.pipeline_resets == 1
    assert summary.conflicts == 0
    # after the reboot the vehicle clock restarted near 0; the service sees the clouds and acts
    log = list(summary.steps_log)
    k = next(i for i in range(1, len(log)) if log[i][0] < log[i - 1][0] - 5.0)
    after = log[k:]
    assert after and after[0][0] < 20.0       # 1 s of wall silence is 10 s of sim time at 10x
    assert any(ex for *_, ex in after), "the service must still act on the clouds after the reboot"
    assert outside == []
    # never blind: a few samples after the reboot every estimate is of its own sample again
    import sqlite3
    con = sqlite3.connect(tmp_path / "svc.sqlite")
    rows = con.execute("SELECT s.t_s, e.t_s FROM samples s JOIN estimates e USING (step_id) "
                       "ORDER BY step_id").fetchall()
    con.close()
    r = next(i for i in range(1, len(rows)) if rows[i][0] < rows[i - 1][0] - 5.0)
    stale = [(ts, te) for ts, te in rows[r + 5:] if te != ts]
    assert len(stale) <= 0.01 * len(rows[r + 5:]), stale[:5]


def test_simulator_refuses_a_non_loopback_host_unless_asked():
    from sim_hil.mavlink import AddressError, open_link
    with pytest.raises(AddressError, match="loopback"):
        open_link("udpin:0.0.0.0:0")
    link = open_link(f"udpout:127.0.0.1:{free_udp_port()}")
    try:
        host, _ = link.sock.getsockname()
        assert host == "127.0.0.1"      # not 0.0.0.0: nothing off this machine can reach it
    finally:
        link.close()
    link = open_link("udpin:0.0.0.0:0", allow_remote=True)
    link.close()


def test_simulator_does_not_take_datagrams_from_another_interface():
    """The field case: a PARAM_SET from a non-loopback address reached `flightsw sim`."""
    import time
    from sim_hil.mavlink import open_link
    ext = _external_ipv4()
    if ext is None:
        pytest.skip("this machine has no non-loopback IPv4 address to send from")
    link = open_link(f"udpout:127.0.0.1:{free_udp_port()}")
    try:
        link.send(b"heartbeat")          # as the vehicle does: an unbound socket would bind 0.0.0.0 now
        _, port = link.sock.getsockname()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((ext, 0))
            try:
                s.sendto(b"\xfd" * 20, (ext, port))
            except OSError:
                pass
        time.sleep(0.1)
        assert link.recv() == []
    finally:
        link.close()


def _external_ipv4() -> str | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))
            ip = s.getsockname()[0]
        except OSError:
            return None
    return None if ip.startswith("127.") else ip


def test_start_on_a_vehicle_already_flying_takes_no_early_action(tmp_path):
    """Issue 14's start-up case: the service connected to a vehicle flying fine (P_non ~0.8) jumped from
    local time to the vehicle's uptime, 'confirmed' a failing margin with two samples 0.1 s apart and
    wrote MPC_XY_VEL_MAX 12 -> 1.  Here the vehicle has flown 25 s when the service starts; the clouds
    edge reaches the vehicle at about t = 55 s (P_non 1.1 at 56.6 s), so nothing may be executed before
    t = 50 s."""
    import threading
    from flightsw.service import Service
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation

    sim = Simulation(None, cloud_scenario(tmp_path))
    port = free_udp_port()
    settings = _settings(tmp_path, port)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=SPEED)
    flying = threading.Event()
    mv.step_hook = lambda v: flying.set() if v.t_s >= 25.0 else None
    mv.start()
    try:
        assert flying.wait(30.0)
        svc = Service(settings, sim.vehicle, out=io.StringIO(), install_signal_handlers=False)
        summary = asyncio.run(asyncio.wait_for(svc.run(duration_s=40.0, until_t_s=50.0), 90))
    finally:
        mv.close()
    log = list(summary.steps_log)
    assert summary.steps > 50 and log[0][0] >= 24.0, (summary.steps, log[:2])
    assert not any(ex for *_, ex in log), [row for row in log if row[4]][:3]
    assert summary.transactions == 0
