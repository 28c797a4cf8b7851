"""kill -9 at random points of a retune: the journal explains every value on the vehicle.

Each trial: sim_hil's vehicle (in this process, loopback UDP) flies the cloud
scenario; ``flightsw run`` (a real subprocess, active mode, shipped bounds)
starts retuning when the clouds arrive; after a random number of PARAM_SETs
have reached the vehicle, plus a random delay, the service gets SIGKILL.
Then, on the journal the killed process left and the simulator's own
parameter store:

* the journal opens and passes SQLite's integrity check;
* every value that differs from the vehicle's original has an ``intent`` row
  (committed before the value was sent) whose requested value it is;
* every intent row has an executed decision committed before it;
* ``flightsw restore`` on that journal puts every original back.

CI runs a few seeded trials; ``FLIGHTSW_FAULT_FULL=1`` runs 100.
"""
from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from sim_fixtures import cloud_scenario, free_udp_port

CAMPAIGN = ('tracebacks', 'hangs', 'out_of_bounds_writes', 'lost_journal_records')  # checked invariants: tests/fault/conftest.py

pytestmark = pytest.mark.e2e
TRIALS = 100 if os.environ.get("FLIGHTSW_FAULT_FULL") else 3
SPEED = 20.0


def _config(tmp_path, port: int) -> str:
    p = tmp_path / "svc.toml"
    p.write_text(f"""
[connection]
url = "udpin://127.0.0.1:{port}"
system_wait_s = 15.0
pv_battery_id = 1
pv_current_sign = -1.0
[service]
mode = "active"
min_write_interval_s = 0.3
status_line = false
[journal]
path = "{tmp_path / 'j.sqlite'}"
synchronous = "NORMAL"
flush_interval_s = 0.5
""")
    return str(p)


def _explained(db: str, sim_params: dict[str, float], originals: dict[str, float]) -> list[str]:
    """Problems with the journal's account of the vehicle's values ([] = none)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        problems = []
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        intents = con.execute("SELECT name, requested, wall_s FROM param_writes WHERE kind='intent'").fetchall()
        for name, value in sim_params.items():
            if name not in originals or abs(value - originals[name]) <= 1e-6 * max(1.0, abs(value)):
                continue
            if not any(n == name and abs(r - value) <= 1e-5 * max(1.0, abs(value)) for n, r, _ in intents):
                problems.append(f"{name} = {value} on the vehicle has no intent row")
        decided = [w for (w,) in con.execute(
            "SELECT s.wall_s FROM decisions d JOIN samples s USING (step_id) WHERE d.executed = 1")]
        for name, value, wall in intents:
            if not any(d <= wall for d in decided):
                problems.append(f"intent {name} = {value} has no executed decision committed before it")
        return problems
    finally:
        con.close()


@pytest.mark.parametrize("trial", range(TRIALS))
def test_kill9_mid_retune_leaves_an_explaining_journal(tmp_path, trial):
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation

    rng = random.Random(1000 + trial)
    sim = Simulation(None, cloud_scenario(tmp_path))
    port = free_udp_port()
    cfg = _config(tmp_path, port)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=SPEED)
    originals = sim.params.as_dict()
    kill_after_sets = rng.choice([1, 1, 2, 3])    # the cloud scenario gives about 3 retunes
    mv.start()
    proc = subprocess.Popen([sys.executable, "-m", "flightsw", "run", "--config", cfg, "--vehicle",
                             "section7-sphere"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60.0
        while mv.rx_by_type["PARAM_SET"] < 1 and proc.poll() is None:
            if time.monotonic() > deadline:
                pytest.fail("the service sent no PARAM_SET within 60 s")
            time.sleep(0.002)
        # later retunes depend on timing: kill at the k-th set, or at a random moment if it never comes
        deadline = time.monotonic() + rng.uniform(5.0, 15.0)
        while mv.rx_by_type["PARAM_SET"] < kill_after_sets and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        time.sleep(rng.uniform(0.0, 0.2))
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        time.sleep(0.2)                      # in-flight datagrams land on the vehicle
        on_vehicle = sim.params.as_dict()
        problems = _explained(str(tmp_path / "j.sqlite"), on_vehicle, originals)
        assert problems == [], problems
        # the next operator step: restore from that journal
        r = subprocess.run([sys.executable, "-m", "flightsw", "restore", "--config", cfg], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        time.sleep(0.2)
        after = sim.params.as_dict()
        changed = {n: (originals[n], v) for n, v in after.items()
                   if n in originals and abs(v - originals[n]) > 1e-5 * max(1.0, abs(v))}
        assert changed == {}, changed
        # a live DO_CHANGE_SPEED that the killed service had sent is undone too (issue 14)
        con = sqlite3.connect(f"file:{tmp_path / 'j.sqlite'}?mode=ro", uri=True)
        commanded = con.execute("SELECT COUNT(*) FROM events WHERE kind = 'speed_command'").fetchone()[0]
        con.close()
        override = sim.autopilot.speed_override
        if commanded:
            cruise = min(originals["MPC_XY_CRUISE"], originals["MPC_XY_VEL_MAX"])
            assert override is not None and abs(override - cruise) < 1e-3, (override, cruise, r.stdout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        mv.close()


def test_sigterm_with_the_link_gone_exits_non_zero(tmp_path):
    """The field case: with the link gone, SIGTERM exited 0 after "[critical] restored 0/1"."""
    from sim_hil.mavlink import MavlinkVehicle
    from sim_hil.simulation import Simulation

    sim = Simulation(None, cloud_scenario(tmp_path))
    port = free_udp_port()
    cfg = _config(tmp_path, port)
    mv = MavlinkVehicle(sim, f"udpout:127.0.0.1:{port}", speed=SPEED)
    mv.start()
    proc = subprocess.Popen([sys.executable, "-m", "flightsw", "run", "--config", cfg, "--vehicle",
                             "section7-sphere"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while mv.rx_by_type["PARAM_SET"] < 1 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert mv.rx_by_type["PARAM_SET"] >= 1, "no retune to leave unrestored"
        time.sleep(1.0)
        mv.close()                                  # the vehicle (and the link) is gone
        time.sleep(4.0)                             # past connection.heartbeat_timeout_s
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        mv.close()
    assert proc.returncode == 3, (proc.returncode, out[-1500:], err[-1500:])
    assert "not restored" in err
