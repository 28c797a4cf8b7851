"""The HIL command lines (issue 15): ``python -m sim_hil --ardupilot-json / --px4-hil`` and
``flightsw hil`` without firmware."""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_hil.hil.ardupilot_json import encode_servo_packet
from sim_hil.hil.profile import load_profile
from sim_hil.hil.sitl import free_tcp_port, free_udp_port

ROOT = Path(__file__).resolve().parents[1]


def _sim_hil(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sim_hil", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_sim_hil_ardupilot_json_serves_a_peer_until_the_duration():
    port = free_udp_port()
    proc = _sim_hil("--ardupilot-json", f"127.0.0.1:{port}", "--duration", "0.5", "--json")
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.settimeout(0.5)
    # the bridge steps at the vehicle's SIM_RATE_HZ (the default vehicle, section7-sphere: 200 Hz)
    frames = int(round(0.5 * load_profile("section7-sphere").firmware_params("ardupilot")["SIM_RATE_HZ"]))
    try:
        got, k, deadline = 0, 0, time.monotonic() + 30
        while got < frames and time.monotonic() < deadline and proc.poll() is None:
            peer.sendto(encode_servo_packet(400, k, [1000] * 4), ("127.0.0.1", port))
            try:
                json.loads(peer.recvfrom(4096)[0])
                got, k = got + 1, k + 1
            except (socket.timeout, ConnectionRefusedError):
                pass   # not bound yet (interpreter starting): send frame k again
        out, err = proc.communicate(timeout=20)
    finally:
        peer.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["firmware"] == "ardupilot" and summary["stats"]["steps"] == got == frames
    assert summary["sim_s"] == pytest.approx(0.5)


def test_sim_hil_px4_hil_boots_a_connecting_px4():
    port = free_tcp_port()
    proc = _sim_hil("--px4-hil", f"tcp:127.0.0.1:{port}", "--duration", "0.2", "--json")
    try:
        deadline = time.monotonic() + 30
        s = None
        while s is None and time.monotonic() < deadline:
            try:
                s = socket.create_connection(("127.0.0.1", port), timeout=1)
            except OSError:
                time.sleep(0.1)
        assert s is not None, proc.stderr.read() if proc.poll() is not None else "no listener"
        s.settimeout(5)
        data = s.recv(65536)
        out, err = proc.communicate(timeout=20)
        s.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert data and proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["firmware"] == "px4" and summary["stats"]["free_steps"] >= 40   # 0.2 s at 250 Hz
    assert summary["stats"]["steps"] == 0 and summary["stats"]["actuator_msgs"] == 0


@pytest.mark.parametrize("argv, msg", [
    (["--udp", "udpout:127.0.0.1:14540", "--px4-hil", "tcp:127.0.0.1:4560"], "exactly one of"),
    ([], "exactly one of"),
    (["--ardupilot-json", "0.0.0.0:9002"], "loopback only"),
    (["--px4-hil", "udp:127.0.0.1:4560"], "expected tcp:HOST:PORT or serial:DEVICE:BAUD"),
])
def test_sim_hil_bad_options_exit_2(argv, msg, capsys):
    from sim_hil.__main__ import main
    assert main(argv) == 2 and msg in capsys.readouterr().err


def _hil(argv, capsys):
    from flightsw.commands import hil
    p = argparse.ArgumentParser()
    hil.add_arguments(p)
    rc = hil.run(p.parse_args(argv))
    return rc, capsys.readouterr()


def test_flightsw_hil_without_firmware_says_what_is_missing(capsys, monkeypatch):
    for fw, env in (("ardupilot", "FLIGHTSW_ARDUPILOT_SITL"), ("px4", "FLIGHTSW_PX4_SITL")):
        monkeypatch.delenv(env, raising=False)
        rc, cap = _hil(["--firmware", fw], capsys)
        assert rc == 2 and f"no {fw} firmware: set {env}" in cap.err and "--external" in cap.err
    monkeypatch.setenv("FLIGHTSW_PX4_SITL", "/nonexistent/px4")
    rc, cap = _hil(["--firmware", "px4"], capsys)
    assert rc == 2 and "'/nonexistent/px4' (from FLIGHTSW_PX4_SITL) is not an executable file" in cap.err


def test_flightsw_hil_external_firmware_that_never_comes(capsys):
    port = free_udp_port()
    rc, cap = _hil(["--firmware", "ardupilot", "--external", "--bridge", f"127.0.0.1:{port}", "--wait", "0.5"],
                   capsys)
    assert rc == 2 and f"no actuator packets from the firmware on ('127.0.0.1', {port})" in cap.err


def test_flightsw_cli_lists_hil():
    from flightsw.cli import COMMANDS
    assert COMMANDS["hil"] == "hil"
    assert os.path.exists(ROOT / "flightsw/commands/hil.py")


def test_flightsw_hil_external_px4_is_relayed_and_the_relay_closed(capsys):
    bridge, link = free_tcp_port(), free_udp_port()
    rc, cap = _hil(["--firmware", "px4", "--external", "--bridge", f"tcp:127.0.0.1:{bridge}",
                    "--url", f"udpin://127.0.0.1:{link}", "--wait", "0.5"], capsys)
    assert rc == 2 and f"(the firmware's link relayed from port {link})" in cap.out
    assert "no actuator packets from the firmware" in cap.err
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", link))   # the relay let the port go
    finally:
        s.close()


def test_flightsw_hil_external_url_must_be_a_udp_port(capsys):
    rc, cap = _hil(["--firmware", "px4", "--external", "--bridge", f"tcp:127.0.0.1:{free_tcp_port()}",
                    "--url", "serial:///dev/ttyACM0:921600", "--wait", "0.5"], capsys)
    assert rc == 2 and "--url serial:///dev/ttyACM0:921600: with --external the service listens on a UDP port" \
        in cap.err
