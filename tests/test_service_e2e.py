"""End to end over real UDP: sim_hil's MAVLink vehicle <-> MAVSDK <-> the service.

* a cloud scenario where, without the service, the vehicle's true electrical
  P_non exceeds 1 while the clouds pass; with the service in active mode it
  limits speed / gains and P_non stays <= 1 (or the margin U <= epsilon);
  every written parameter is within bounds and the journal holds each step;
* a link drop in the middle of a parameter write (a real UDP relay that goes
  silent right after forwarding a PARAM_SET) ends with the vehicle on the
  known-good values, verified on the simulator's own parameter store.
"""
from __future__ import annotations

import asyncio
import io
import math
import pathlib
import socket
import time

import pytest

from sim_fixtures import CutRelay, cloud_scenario, free_udp_port

PARAM_SET = 23  # MAVLink message id
from flightsw.adapters.config import load_settings
from flightsw.adapters.journal import JournalReader
from flightsw.adapters.mavsdk_link import MavsdkLink
from flightsw.adapters.param_writer import ParamWriter
from flightsw.records import ParamWrite

pytestmark = pytest.mark.e2e

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLOUD_START_S, CLOUD_END_S = 60.0, 150.0


def baseline_pnon(scenario: str, until_s: float) -> list[tuple[float, float]]:
    """The same scenario without any service: truth electrical P_non every second."""
    from sim_hil.simulation import Simulation
    sim = Simulation(None, scenario)
    out = []
    while sim.t_s < until_s:
        sim.run_until(sim.t_s + 1.0)
        tr = sim.truth()
        if tr.pnon_elec is not None:
            out.append((sim.t_s, tr.pnon_elec))
    return out


def test_link_drop_mid_write_ends_on_known_good(tmp_path):
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation
    from flightsw.adapters.journal import Journal

    sim = Simulation(None, "clear-sky")
    mport = free_udp_port()
    relay = CutRelay(mport)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{relay.vehicle_port}", speed=1.0)
    mv.start()
    s = load_settings(check_core=False)
    journal = Journal(tmp_path / "j.sqlite", synchronous="NORMAL")
    names = ["MPC_XY_VEL_MAX", "MPC_XY_VEL_P_ACC", "MPC_XY_P"]
    before = {n: sim.params.get(n) for n in names}

    async def body():
        link = MavsdkLink(f"udpin://127.0.0.1:{mport}", system_wait_s=10, heartbeat_timeout_s=1.5,
                          param_timeout_s=2.0, telemetry_rate_hz=5)
        await link.connect()
        try:
            w = ParamWriter(link, journal, s.bounds, s.write, rollback_wait_s=15.0)
            relay.cut_after(PARAM_SET, 2)   # the second write of the transaction
            t0 = time.monotonic()
            res = await w.apply([ParamWrite("MPC_XY_VEL_MAX", before["MPC_XY_VEL_MAX"] - 3.0),
                                 ParamWrite("MPC_XY_VEL_P_ACC", before["MPC_XY_VEL_P_ACC"] + 0.5),
                                 ParamWrite("MPC_XY_P", before["MPC_XY_P"] - 0.2)])
            took = time.monotonic() - t0
            losses = link.link_losses
            # after it: a normal transaction works again on the same link
            res2 = await w.apply({"MPC_XY_VEL_MAX": before["MPC_XY_VEL_MAX"] - 1.0})
            return res, res2, took, losses
        finally:
            assert await link.close(grace_s=10.0)

    try:
        res, res2, took, losses = asyncio.run(asyncio.wait_for(body(), 90))
    finally:
        mv.close()
        relay.close()
    assert relay.cuts == 1
    assert not res.ok and res.rolled_back and res.rollback_ok, res
    assert losses >= 1, "the relay's silence should have been seen as a link loss"
    # the vehicle's own store: the touched parameters are back on the known-good values
    after = {n: sim.params.get(n) for n in names}
    assert after["MPC_XY_VEL_P_ACC"] == pytest.approx(before["MPC_XY_VEL_P_ACC"], rel=1e-6)
    assert after["MPC_XY_P"] == pytest.approx(before["MPC_XY_P"], rel=1e-6)   # never written
    assert res2.ok and after["MPC_XY_VEL_MAX"] == pytest.approx(before["MPC_XY_VEL_MAX"] - 1.0, rel=1e-6)
    journal.close()
    rows = JournalReader(tmp_path / "j.sqlite").param_writes()
    assert any(r["kind"] == "rollback" and r["ok"] and r["name"] == "MPC_XY_VEL_P_ACC" for r in rows)
    assert any(r["kind"] == "write" and not r["ok"] for r in rows)


def test_service_keeps_pnon_below_one_through_clouds(tmp_path):
    from sim_hil.can_feed import CanFeed
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation
    from flightsw.service import Service

    scenario = cloud_scenario(tmp_path)
    until = CLOUD_END_S
    base = baseline_pnon(scenario, until)
    base_cloud = [p for t, p in base if CLOUD_START_S + 20 <= t <= until]
    assert max(base_cloud) > 1.0, "the scenario must overload the vehicle without the service"

    sim = Simulation(None, scenario)
    truth: list[tuple[float, float]] = []
    nxt = [0.0]

    def hook(v):
        if v.t_s >= nxt[0]:
            nxt[0] += 1.0
            tr = v.sim.truth()
            if tr.pnon_elec is not None:
                truth.append((v.t_s, tr.pnon_elec, math.hypot(*tr.velocity_ned_m_s[:2]),
                              v.sim.params.get("MPC_XY_VEL_MAX")))

    port = free_udp_port()
    chan = f"virtual:e2e-{port}"
    feed = CanFeed(chan, rate_hz=5.0)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=10.0, can_feed=feed, step_hook=hook)
    settings = load_settings().with_overrides(
        connection={"url": f"udpin://127.0.0.1:{port}", "system_wait_s": 15.0, "pv_battery_id": 1,
                    "pv_current_sign": -1.0},
        can={"channel": chan},
        service={"mode": "active", "restore_on_exit": False, "min_write_interval_s": 0.3,
                 "status_line": False},
        # the shipped policy and bounds: no tuning for this scenario
        journal={"path": str(tmp_path / "svc.sqlite"), "synchronous": "NORMAL", "flush_interval_s": 0.5})
    originals = {n: sim.params.get(n) for n in settings.bounds if n in sim.params}
    mv.start()
    try:
        svc = Service(settings, sim.vehicle, out=io.StringIO(), install_signal_handlers=False)
        # the service stops itself at the vehicle's t = until; a hang fails the test instead of blocking it
        summary = asyncio.run(asyncio.wait_for(svc.run(duration_s=until / 10.0 * 2 + 20, until_t_s=until), 150))
    finally:
        mv.close()
        feed.close()
    assert summary.steps > 100, summary.error
    assert summary.conflicts == 0, "one honest vehicle must never look like two sources"
    # PX4 republishes only the last NAMED_VALUE_FLOAT it received: one name per period, in rotation
    nv = mv.named_values
    # issue 17: the live endurance numbers go too (when the pipeline has them)
    assert {"P_non", "U_bound", "I_PV"} <= set(nv) <= {"P_non", "U_bound", "I_PV", "EXCESS_H", "CHG_MRG_H", "NIGHT_U"}, nv
    assert max(nv.values()) - min(nv.values()) <= 1, nv
    # the journal holds each step, and every parameter write is within its bound
    r = JournalReader(tmp_path / "svc.sqlite")
    assert r.integrity_check() == "ok"
    assert r.counts()["samples"] == summary.steps == r.counts()["decisions"]
    writes = [w for w in r.param_writes() if w["kind"] == "write"]
    assert writes, "the service never wrote a parameter"
    for w in writes:
        b = settings.bounds[w["name"]]
        assert b.min - 1e-9 <= w["requested"] <= b.max + 1e-9
        if w["ok"]:
            assert b.min - 1e-6 <= w["after"] <= b.max + 1e-6
    for n, v in sim.params.as_dict().items():
        if n in settings.bounds and v != originals.get(n):
            assert settings.bounds[n].contains(v), (n, v)
    # the service lowered gains or speed
    lowered = [w for w in writes if w["ok"] and w["after"] < w["before"]]
    assert lowered
    # outcome: P_non <= 1 through the clouds (after the reaction time), or the margin recovered
    (tmp_path / "truth.csv").write_text("t_s,pnon_elec,speed_m_s,MPC_XY_VEL_MAX\n" + "".join(
        ",".join(f"{x:.4g}" for x in row) + "\n" for row in truth))   # for diagnosis
    svc_cloud = [p for t, p, *_ in truth if CLOUD_START_S + 20 <= t <= until]
    steps = r.steps()
    eps = steps[-1]["epsilon"]
    late_u = [s["upper_bound"] for s in steps if s["t_s"] >= until - 20]
    assert max(svc_cloud) <= 1.0 or max(late_u) <= eps, (max(svc_cloud), max(late_u))


def test_flightsw_run_sigterm_clean_exit_with_sd_notify(tmp_path):
    """`flightsw run` as systemd would start it: READY/WATCHDOG over NOTIFY_SOCKET, SIGTERM -> clean exit."""
    import os
    import signal
    import subprocess
    import sys
    from sim_fixtures import sim_endpoint

    sock_path = str(tmp_path / "notify.sock")
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(sock_path)
    ns.settimeout(0.5)
    got: list[str] = []
    with sim_endpoint(vehicle="section7-sphere", scenario="clear-sky", speed=1.0) as ep:
        env = dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="1000000")
        env.pop("WATCHDOG_PID", None)
        proc = subprocess.Popen([sys.executable, "-m", "flightsw", "run", "--connect", ep.mavsdk_url,
                                 "--mode", "monitor", "--journal", str(tmp_path / "run.sqlite"),
                                 "--vehicle", "section7-sphere"],
                                cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline and (sum(m == "WATCHDOG=1" for m in got) < 2
                                                   or not any(m.startswith("STATUS=") for m in got)):
                try:
                    got.append(ns.recv(4096).decode())
                except socket.timeout:
                    assert proc.poll() is None, proc.communicate()
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
            while True:
                try:
                    got.append(ns.recv(4096).decode())
                except (socket.timeout, OSError):
                    break
        finally:
            if proc.poll() is None:
                proc.kill()
            ns.close()
    assert proc.returncode == 0, err[-2000:]
    assert "READY=1" in got and got.count("WATCHDOG=1") >= 2 and "STOPPING=1" in got
    assert any(m.startswith("STATUS=") for m in got)
    r = JournalReader(tmp_path / "run.sqlite")
    kinds = [e["kind"] for e in r.events()]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    assert r.counts()["samples"] > 0 and r.integrity_check() == "ok"
