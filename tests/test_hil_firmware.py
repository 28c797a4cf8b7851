"""Real firmware flying sim_hil's plant through the HIL bridges (issue 15).

Skipped unless the binaries are named (built outside the repository; never committed):

* ``FLIGHTSW_ARDUPILOT_SITL``: ArduCopter SITL (``build/sitl/bin/arducopter``), run with
  ``--model JSON`` against :mod:`sim_hil.hil.ardupilot_json`;
* ``FLIGHTSW_PX4_SITL``: PX4 SITL (``build/px4_sitl_default/bin/px4``), airframe none_iris with an
  external simulator on TCP, served by :mod:`sim_hil.hil.px4_simulator`;
* ``FLIGHTSW_FIRMWARE_LONG=1`` adds the cloud scenario with ``flightsw hil`` (a 300 s flight).

The sphere takes off, holds 10 m for 30 s within 1 m of the hold point, flies a 200 m leg and lands;
every figure is measured on the plant's truth, not on the firmware's estimate.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import pytest

from sim_hil.hil.sitl import ENV, binary_from_env

WHAT = {"ardupilot": "ArduCopter SITL (./waf configure --board sitl && ./waf copter: build/sitl/bin/arducopter)",
        "px4": "PX4 SITL (make px4_sitl_default: build/px4_sitl_default/bin/px4)"}


def _binary(firmware: str) -> Path:
    b = binary_from_env(firmware)
    if b is None:
        v = os.environ.get(ENV[firmware], "")
        why = f"{ENV[firmware]}={v!r} is not an executable file" if v else f"{ENV[firmware]} not set"
        pytest.skip(f"{firmware} firmware not available ({why}): set {ENV[firmware]} to the {WHAT[firmware]} binary")
    return b


@pytest.mark.timeout(900)
@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_sphere_takes_off_holds_flies_a_leg_and_lands(firmware, tmp_path):
    from sim_hil.hil.flight import fly
    binary = _binary(firmware)
    rep, fig = fly(firmware, binary, "section7-sphere", tmp_path / firmware, seed=0)
    print(rep.summary())
    print({k: fig[k] for k in ("sim_s", "wall_s", "realtime_factor")}, fig["stats"])
    assert rep.armed, rep.notes
    assert rep.hold_s >= 30.0 - 1e-6 and rep.hold_max_error_m <= 1.0, rep.summary()
    assert rep.leg_north_m >= 198.0, rep.summary()
    assert rep.landed and rep.disarmed, rep.summary()
    st = fig["stats"]
    assert st.get("restarts", 0) == 0 and st.get("bad_packets", st.get("bad_data", 0)) == 0


@pytest.mark.timeout(1200)
@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_hil_command_clouds_lower_speed_and_restore(firmware, tmp_path, capsys):
    binary = _binary(firmware)
    if os.environ.get("FLIGHTSW_FIRMWARE_LONG") != "1":
        pytest.skip("the 300 s cloud flight runs with FLIGHTSW_FIRMWARE_LONG=1")
    from flightsw.commands import hil
    p = argparse.ArgumentParser()
    hil.add_arguments(p)
    args = p.parse_args(["--firmware", firmware, "--binary", str(binary), "--scenario", "demo-clouds", "--quiet",
                         "--journal", str(tmp_path / "journal.sqlite")])
    rc = hil.run(args)
    out = capsys.readouterr().out
    print(out)
    assert "originals restored at exit: yes" in out
    # a lower speed limit was written and verified (the sphere's HIL profile, buoyancy 0.9, is
    # solar-powered in clear sky: the limit comes with the clouds, 60-150 s)
    assert any(k in out for k in ("MPC_XY_CRUISE=", "WPNAV_SPEED=")), out[-2000:]
    assert "retune transactions (verified/all): 0/0" not in out
    assert rc == 0
