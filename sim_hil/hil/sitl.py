"""Start a firmware's SITL binary (named by the user or FLIGHTSW_ARDUPILOT_SITL / FLIGHTSW_PX4_SITL)
against a HIL bridge, every port on 127.0.0.1.  Nothing here builds or ships firmware.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

ENV = {"ardupilot": "FLIGHTSW_ARDUPILOT_SITL", "px4": "FLIGHTSW_PX4_SITL"}
HOME = (51.5320, -0.4750, 30.0)  # near Brunel University, Uxbridge (the scenarios' home area)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def binary_from_env(firmware: str) -> Path | None:
    v = os.environ.get(ENV[firmware], "")
    p = Path(v) if v else None
    return p if p is not None and p.is_file() and os.access(p, os.X_OK) else None


@dataclass
class Sitl:
    firmware: str
    proc: subprocess.Popen
    workdir: Path
    log_path: Path
    mavlink_url: str       # the service's link (MAVSDK URL)
    gcs_port: int          # the ground station's UDP port

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)   # its own session: px4 has children
                self.proc.wait(3)
            except (subprocess.TimeoutExpired, ProcessLookupError, PermissionError):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
                self.proc.wait(5)


def ardupilot_defaults(binary: Path) -> Path:
    d = os.environ.get("FLIGHTSW_ARDUPILOT_DEFAULTS", "")
    return Path(d) if d else binary.resolve().parents[3] / "Tools/autotest/default_params/copter.parm"


def start_ardupilot(binary: Path, workdir: Path, json_port: int, vehicle_parm: Path, *,
                    service_port: int | None = None, gcs_port: int | None = None, speedup: float = 100.0,
                    rate_hz: int = 400, extra_parm: dict[str, float] | None = None) -> Sitl:
    """ArduCopter SITL ``--model JSON`` sending servo packets to 127.0.0.1:json_port.

    serial0 -> the service (udpclient), serial1 -> the ground station; copter.parm then the vehicle's file.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    defaults = [str(ardupilot_defaults(binary)), str(vehicle_parm)]
    if extra_parm:
        extra = workdir / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in extra_parm.items()))
        defaults.append(str(extra))
    service_port = service_port or free_udp_port()
    gcs_port = gcs_port or free_udp_port()
    log = workdir / "arducopter.log"
    cmd = [str(binary), "--model", "JSON:127.0.0.1", "--sim-port-out", str(json_port), "--rate", str(rate_hz), "--speedup", f"{speedup:g}",
           "--defaults", ",".join(defaults), "-I0", "--home", ",".join(f"{v:g}" for v in HOME) + ",0",
           "--serial0", f"udpclient:127.0.0.1:{service_port}", "--serial1", f"udpclient:127.0.0.1:{gcs_port}",
           "--serial2", "none", "--serial5", "none", "--serial6", "none", "--serial7", "none", "--serial8", "none"]
    proc = subprocess.Popen(cmd, cwd=workdir, stdout=log.open("wb"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    return Sitl("ardupilot", proc, workdir, log, f"udpin://127.0.0.1:{service_port}", gcs_port)


def px4_build_dir(binary: Path) -> Path:
    d = os.environ.get("FLIGHTSW_PX4_BUILD_DIR", "")
    return Path(d) if d else binary.resolve().parents[1]


#: PX4 airframe that expects an external simulator over the simulator MAVLink API (rcS: none_iris).
PX4_AIRFRAME = ("10016", "none_iris")


#: PX4 SITL connects to its simulator on TCP 4560 + instance (px4-rc.mavlinksim): not settable
PX4_SIM_PORT = 4560


def start_px4(binary: Path, workdir: Path, sim_port: int = PX4_SIM_PORT, params: dict[str, float] | None = None) -> Sitl:
    """PX4 SITL instance 0 with an external simulator on TCP 127.0.0.1:4560 (PX4 connects to it).

    PX4's fixed ports: MAVLink 14540 (offboard/service, udp remote) and 14550 (ground station).
    ``params`` (a vehicle's px4.params) are set at boot after the airframe's (PX4_PARAM_<name>).
    """
    if sim_port != PX4_SIM_PORT:
        raise ValueError(f"PX4 SITL instance 0 connects to its simulator on port {PX4_SIM_PORT}, not {sim_port}")
    workdir.mkdir(parents=True, exist_ok=True)
    build = px4_build_dir(binary)
    log = workdir / "px4.log"
    env = dict(os.environ, PX4_SYS_AUTOSTART=PX4_AIRFRAME[0], PX4_SIM_MODEL=PX4_AIRFRAME[1], HEADLESS="1",
               PX4_SIM_HOSTNAME="127.0.0.1", PX4_SIM_HOST_ADDR="127.0.0.1", PX4_SIM_PORT=str(sim_port),
               PX4_HOME_LAT=str(HOME[0]), PX4_HOME_LON=str(HOME[1]), PX4_HOME_ALT=str(HOME[2]))
    env.pop("PX4_SIMULATOR", None)
    for k, v in (params or {}).items():
        if k.startswith("HIL_ACT_"):
            continue  # HITL's output functions (a board's pwm_out_sim in HIL mode); SITL has PWM_MAIN_*
        env[f"PX4_PARAM_{k}"] = str(int(v)) if float(v).is_integer() else repr(float(v))
    rootfs = workdir / "rootfs"
    rootfs.mkdir(exist_ok=True)
    cmd = [str(binary), "-i", "0", "-d", "-w", str(rootfs), str(build / "etc")]
    proc = subprocess.Popen(cmd, cwd=rootfs, env=env, stdin=subprocess.DEVNULL, stdout=log.open("wb"),
                            stderr=subprocess.STDOUT, start_new_session=True)
    return Sitl("px4", proc, rootfs, log, "udpin://127.0.0.1:14540", 14550)


def wait_port_free(port: int, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", port))
            return True
        except OSError:
            time.sleep(0.2)
    return False
