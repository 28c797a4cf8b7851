"""``flightsw run`` against real autopilot firmware (issue 14): ArduCopter SITL and PX4 SITL (SIH).

The service has otherwise only met ``sim_hil``.  These tests start the firmware's
own SITL binary, fly it through a ground link (a small pymavlink driver: arm,
take off, a square of position legs, land), run ``flightsw run --mode active``
with the shipped config and ``--vehicle brunel-quadrotor`` on the API link, and
check issue 14's acceptance criteria from the journal, the service output, a
full parameter list read before and after, and what the ground link received.

They are skipped unless the binaries are named (the firmware is built outside
the repository; its sources and binaries never go into it):

* ``FLIGHTSW_ARDUPILOT_SITL``: ArduCopter SITL (``build/sitl/bin/arducopter``);
  ``FLIGHTSW_ARDUPILOT_DEFAULTS``: its defaults file (default: the tree's
  ``Tools/autotest/default_params/copter.parm`` next to the binary's build dir);
* ``FLIGHTSW_PX4_SITL``: PX4 SITL (``build/px4_sitl_default/bin/px4``);
  ``FLIGHTSW_PX4_BUILD_DIR``: its build dir (default: the binary's ``..``),
  which holds ``etc/`` (ROMFS);
* ``FLIGHTSW_FIRMWARE_LONG=1`` adds the 10-minute flights of the acceptance
  criteria (each short test flies about 90 s).

Everything is on loopback: ArduPilot's serial ports are UDP *clients* to
127.0.0.1 (no TCP listener on 0.0.0.0), PX4 SITL sends only to localhost
(``MAV_{i}_BROADCAST`` off, checked in its log).  Each firmware runs in a
temporary directory (eeprom, parameters, logs).
"""
from __future__ import annotations

import math
import os
import signal
import socket
import sqlite3
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import pytest

from sim_hil.hil.ground import Ground

LONG = os.environ.get("FLIGHTSW_FIRMWARE_LONG", "") == "1"
SHORT_FLIGHT_S = 90.0
LONG_FLIGHT_S = 600.0

#: Parameters the firmware itself changes during a flight (bookkeeping, learned values), with why.
#: A difference in any other parameter between the lists read before and after a run is a failure.
FIRMWARE_OWN = {
    "ardupilot": {
        "STAT_": "flight statistics (run time, flight time, boot count)",
        "GND_ABS_PRESS": "barometer ground pressure, re-learned at arming",
        "BARO1_GND_PRESS": "barometer ground pressure, re-learned at arming",
        "BARO2_GND_PRESS": "barometer ground pressure, re-learned at arming",
        "BARO3_GND_PRESS": "barometer ground pressure, re-learned at arming",
        "GND_TEMP": "barometer ground temperature",
        "COMPASS_DEC": "declination learned from the GPS position",
        "MIS_TOTAL": "mission count: home becomes mission item 0 when it is set at arming",
    },
    "px4": {
        "LND_FLIGHT_T_": "flight time bookkeeping",
        "COM_FLIGHT_UUID": "flight counter",
        "CAL_": "sensor calibration learned in flight",
        "EKF2_MAGBIAS_": "learned magnetometer bias",
        "EKF2_GYRBIAS_": "learned gyro bias",
        "EKF2_ACCBIAS_": "learned accelerometer bias",
        "SENS_BOARD_": "board offsets",
        "MPC_THR_HOVER": "hover thrust estimate (MPC_USE_HTE)",
        "EKF2_SENS_EN": "sensor-enable mask PX4 (v1.16, SIH) sets itself after start; flightsw never writes EKF2_*",
    },
}


# ---------------------------------------------------------------------------
# helpers


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _f32(v: float) -> bytes:
    return struct.pack("<f", v)


class GroundLink(Ground):
    """A minimal ground station on a loopback UDP port (pymavlink codec, its own socket).

    Receives everything the autopilot's ground link sends, counts NAMED_VALUE_FLOAT and
    STATUSTEXT by source, keeps the last message of each type from the autopilot (1, 1),
    answers with a GCS HEARTBEAT at 1 Hz and sends commands / parameter requests.
    """

    def __init__(self, port: int, *, sysid: int = 255, compid: int = 190):
        self.port = port
        super().__init__(port, sysid=sysid, compid=compid)

    def _init_state(self) -> None:
        self.params: dict[str, tuple[float, int]] = {}           # name -> (value, type)
        self.param_index: dict[int, str] = {}
        self.param_count: int | None = None
        self.param_unsolicited: list[tuple[float, str, float]] = []
        self.named_values: Counter = Counter()                   # (name, sysid, compid)
        self.named_first: dict[str, float] = {}
        self.statustext: list[tuple[float, int, int, int, str]] = []
        self.heartbeats: Counter = Counter()                     # (sysid, compid)
        self.rx = 0

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        now = time.monotonic()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        with self.cond:
            self.rx += 1
            if t == "BAD_DATA":
                return
            if t == "HEARTBEAT":
                self.heartbeats[src] += 1
            if t == "NAMED_VALUE_FLOAT":
                name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
                name = name.rstrip("\x00")
                self.named_values[(name, *src)] += 1
                self.named_first.setdefault(name, now)
            elif t == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self.statustext.append((now, *src, int(msg.severity), text.rstrip("\x00")))
            if src == (1, 1):
                self.last[t] = msg
                if t == "COMMAND_ACK":
                    self.acks.append((now, int(msg.command), int(msg.result)))
                elif t == "PARAM_VALUE":
                    name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
                    name = name.rstrip("\x00")
                    self.params[name] = (float(msg.param_value), int(msg.param_type))
                    if 0 <= msg.param_index < 65535:
                        self.param_index[int(msg.param_index)] = name
                        self.param_count = int(msg.param_count)
                    else:
                        self.param_unsolicited.append((now, name, float(msg.param_value)))
            self.cond.notify_all()

    # wait_for, msg, armed and command (COMMAND_LONG to (1, 1)) are Ground's

    def command_int(self, cmd: int, frame: int, p1: float, p2: float, p3: float, p4: float, x: int, y: int,
                    z: float, timeout_s: float = 3.0) -> int | None:
        for _ in range(3):
            t0 = time.monotonic()
            self.send("command_int", 1, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z)
            self.wait_for(lambda: any(a[0] >= t0 and a[1] == cmd for a in self.acks), timeout_s)
            res = next((a[2] for a in reversed(self.acks) if a[0] >= t0 and a[1] == cmd), None)
            if res is not None:
                return res
        return None

    def param_list(self, timeout_s: float = 90.0) -> dict[str, tuple[float, int]]:
        """The full parameter list (PARAM_REQUEST_LIST, then missing indices one by one)."""
        with self.cond:
            self.params.clear()
            self.param_index.clear()
            self.param_count = None
        deadline = time.monotonic() + timeout_s
        self.send("param_request_list", 1, 1)
        last_n, quiet_since = -1, time.monotonic()
        while time.monotonic() < deadline:
            time.sleep(0.5)
            with self.cond:
                n, count = len(self.param_index), self.param_count
            if count is not None and n >= count:
                break
            if n != last_n:
                last_n, quiet_since = n, time.monotonic()
                continue
            if time.monotonic() - quiet_since > 2.0:
                if count is None:
                    self.send("param_request_list", 1, 1)
                else:
                    for i in [i for i in range(count) if i not in self.param_index][:50]:
                        self.send("param_request_read", 1, 1, b"", i)
                quiet_since = time.monotonic()
        with self.cond:
            count = self.param_count
            got = {self.param_index[i]: self.params[self.param_index[i]] for i in self.param_index}
        assert count is not None and len(got) >= count, f"parameter list incomplete: {len(got)} of {count}"
        return got


def param_diff(before: dict[str, tuple[float, int]], after: dict[str, tuple[float, int]],
               autopilot: str) -> tuple[dict[str, tuple], dict[str, tuple]]:
    """(differences the firmware explains itself, every other difference) between two lists."""
    own, other = {}, {}
    for name in sorted(set(before) | set(after)):
        b, a = before.get(name), after.get(name)
        if b is not None and a is not None and _f32(b[0]) == _f32(a[0]):
            continue
        entry = (None if b is None else b[0], None if a is None else a[0])
        if any(name.startswith(p) for p in FIRMWARE_OWN[autopilot]):
            own[name] = entry
        else:
            other[name] = entry
    return own, other


# ---------------------------------------------------------------------------
# the firmware


@dataclass
class Firmware:
    name: str                   # "ardupilot" | "px4"
    proc: subprocess.Popen
    workdir: Path
    api_url: str                # what flightsw connects to
    gcs: GroundLink
    log_path: Path
    extra: dict[str, Any] = field(default_factory=dict)
    booted_at: float = field(default_factory=time.monotonic)

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.gcs.close()


def _binary(var: str, what: str, how: str) -> Path:
    """The executable named by ``var``, or a skip that says why there is none."""
    binary = os.environ.get(var, "")
    if not binary:
        pytest.skip(f"{what} not available: set {var} to the binary (built outside the repo: {how})")
    b = Path(binary)
    if not (b.is_file() and os.access(b, os.X_OK)):
        pytest.skip(f"{var}={binary} is not an executable file")
    return b


def _ardupilot_paths() -> tuple[Path, Path]:
    b = _binary("FLIGHTSW_ARDUPILOT_SITL", "ArduCopter SITL", "./waf configure --board sitl && ./waf copter")
    defaults = os.environ.get("FLIGHTSW_ARDUPILOT_DEFAULTS", "")
    d = Path(defaults) if defaults else b.resolve().parents[3] / "Tools/autotest/default_params/copter.parm"
    if not d.is_file():
        pytest.skip(f"ArduCopter defaults file {d} not found: set FLIGHTSW_ARDUPILOT_DEFAULTS to copter.parm")
    return b, d


def _px4_paths() -> tuple[Path, Path]:
    b = _binary("FLIGHTSW_PX4_SITL", "PX4 SITL", "make px4_sitl_default; FLIGHTSW_PX4_BUILD_DIR if not ../")
    build = Path(os.environ.get("FLIGHTSW_PX4_BUILD_DIR", "") or b.resolve().parents[1])
    if not (build / "etc" / "init.d-posix" / "rcS").is_file():
        pytest.skip(f"PX4 build dir {build} has no etc/init.d-posix/rcS: set FLIGHTSW_PX4_BUILD_DIR")
    return b, build


def start_ardupilot(tmp: Path, *, extra_params: dict[str, float] | None = None,
                    scripts: dict[str, str] | None = None, instance: int = 0) -> Firmware:
    """ArduCopter SITL in ``tmp``; ``extra_params`` as a second defaults file, ``scripts`` (name -> Lua)
    in ``tmp/scripts`` (set SCR_ENABLE 1 for them); ``instance`` moves its RC-input UDP port."""
    binary, defaults = _ardupilot_paths()
    if extra_params:
        extra = tmp / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in extra_params.items()))
        defaults = f"{defaults},{extra}"
    for name, text in (scripts or {}).items():
        (tmp / "scripts").mkdir(exist_ok=True)
        (tmp / "scripts" / name).write_text(text)
    api, gcs_port = _free_udp_port(), _free_udp_port()
    gcs = GroundLink(gcs_port)
    log_path = tmp / "arducopter.log"
    cmd = [str(binary), "--model", "+", "--speedup", "1", "--defaults", str(defaults), f"-I{instance}",
           "--home", "51.5320,-0.4750,30,0",   # near Brunel University, Uxbridge
           "--serial0", f"udpclient:127.0.0.1:{api}", "--serial1", f"udpclient:127.0.0.1:{gcs_port}",
           "--serial2", "none", "--serial5", "none", "--serial6", "none", "--serial7", "none",
           "--serial8", "none"]
    proc = subprocess.Popen(cmd, cwd=tmp, stdout=log_path.open("wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    fw = Firmware("ardupilot", proc, tmp, f"udpin://127.0.0.1:{api}", gcs, log_path)
    if not gcs.wait_for(lambda: gcs.heartbeats[(1, 1)] > 0, 30.0):
        fw.stop()
        pytest.fail(f"no HEARTBEAT from ArduCopter SITL on the ground port in 30 s; log:\n{fw.log_text()[-2000:]}")
    # ArduPilot streams nothing on a link until asked: the ground station asks for its own streams
    gcs.send("request_data_stream", 1, 1, gcs.mavlink.MAV_DATA_STREAM_ALL, 4, 1)
    return fw


def start_px4(tmp: Path) -> Firmware:
    binary, build = _px4_paths()
    for p in (14540, 14550):
        if not _udp_port_free(p):
            pytest.skip(f"UDP port {p} on 127.0.0.1 is in use (PX4 SITL instance 0 needs 14540 and 14550)")
    gcs = GroundLink(14550)
    log_path = tmp / "px4.log"
    env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx",
               HEADLESS="1")
    work = tmp / "rootfs"
    work.mkdir()
    cmd = [str(binary), "-i", "0", "-d", "-w", str(work), str(build / "etc")]
    proc = subprocess.Popen(cmd, cwd=work, env=env, stdin=subprocess.DEVNULL, stdout=log_path.open("wb"),
                            stderr=subprocess.STDOUT, start_new_session=True)
    fw = Firmware("px4", proc, work, "udpin://127.0.0.1:14540", gcs, log_path)
    if not gcs.wait_for(lambda: gcs.heartbeats[(1, 1)] > 0, 40.0):
        fw.stop()
        pytest.fail(f"no HEARTBEAT from PX4 SITL on 14550 in 40 s; log:\n{fw.log_text()[-3000:]}")
    return fw


# ---------------------------------------------------------------------------
# flying


def _dist_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    k = 111_320.0
    return math.hypot((lat2 - lat1) * k, (lon2 - lon1) * k * math.cos(math.radians(lat1)))


@dataclass
class FlightLog:
    armed_at: float | None = None
    airborne_at: float | None = None
    landed_at: float | None = None
    legs: int = 0
    notes: list[str] = field(default_factory=list)


def _arm(gcs: GroundLink, log: FlightLog, timeout_s: float, before: Callable[[], None] = lambda: None) -> None:
    deadline = time.monotonic() + timeout_s
    res = None
    while time.monotonic() < deadline:
        before()
        res = gcs.command(400, 1)          # MAV_CMD_COMPONENT_ARM_DISARM
        if res == 0 and gcs.wait_for(lambda: gcs.armed(), 3.0):
            log.armed_at = time.monotonic()
            return
        time.sleep(2.0)
    texts = [s[4] for s in gcs.statustext[-8:]]
    raise AssertionError(f"not armed within {timeout_s:.0f} s (last result {res}; STATUSTEXT {texts})")


def fly_ardupilot(fw: Firmware, flight_s: float) -> FlightLog:
    """GUIDED, arm, take off to 20 m, square legs of 120 m until ``flight_s`` after take-off, LAND."""
    gcs, log = fw.gcs, FlightLog()
    guided = lambda: gcs.command(176, 1, 4)   # MAV_CMD_DO_SET_MODE custom GUIDED
    _arm(gcs, log, 150.0, before=guided)
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, 20.0) == 0, "NAV_TAKEOFF refused"
    ok = gcs.wait_for(lambda: (m := gcs.msg("GLOBAL_POSITION_INT")) is not None and m.relative_alt > 15_000, 60.0)
    assert ok, "did not climb to 15 m"
    log.airborne_at = time.monotonic()
    corners = [(60.0, 60.0), (60.0, -60.0), (-60.0, -60.0), (-60.0, 60.0)]
    end = log.airborne_at + flight_s
    k = 0
    while time.monotonic() < end:
        n, e = corners[k % 4]
        t_leg = time.monotonic()
        while time.monotonic() < min(end, t_leg + 45.0):
            gcs.send("set_position_target_local_ned", 0, 1, 1, 1, 0b110111111000, n, e, -20.0,
                     0, 0, 0, 0, 0, 0, 0, 0)
            lp = gcs.msg("LOCAL_POSITION_NED")
            if lp is not None and math.hypot(lp.x - n, lp.y - e) < 3.0:
                break
            time.sleep(0.5)
        k += 1
        log.legs += 1
    gcs.command(176, 1, 9)                  # LAND
    if not gcs.wait_for(lambda: gcs.armed() is False, 90.0):
        log.notes.append("still armed 90 s after LAND")
    log.landed_at = time.monotonic()
    return log


def fly_px4(fw: Firmware, flight_s: float) -> FlightLog:
    """Arm, take off to 20 m, DO_REPOSITION square legs of ~130 m until ``flight_s`` after take-off, land."""
    gcs, log = fw.gcs, FlightLog()
    gp = gcs.wait_for(lambda: gcs.msg("GLOBAL_POSITION_INT"), 30.0)
    assert gp is not None, "no GLOBAL_POSITION_INT on the ground link"
    _arm(gcs, log, 90.0)
    home = gcs.msg("GLOBAL_POSITION_INT")
    lat0, lon0, alt0 = home.lat * 1e-7, home.lon * 1e-7, home.alt * 1e-3
    assert gcs.command(22, math.nan, 0, 0, math.nan, math.nan, math.nan, alt0 + 20.0) == 0, "NAV_TAKEOFF refused"
    ok = gcs.wait_for(lambda: (m := gcs.msg("GLOBAL_POSITION_INT")) is not None and m.relative_alt > 15_000, 60.0)
    assert ok, "did not climb to 15 m"
    log.airborne_at = time.monotonic()
    dlat, dlon = 60.0 / 111_320.0, 60.0 / (111_320.0 * math.cos(math.radians(lat0)))
    corners = [(lat0 + dlat, lon0 + dlon), (lat0 + dlat, lon0 - dlon), (lat0 - dlat, lon0 - dlon),
               (lat0 - dlat, lon0 + dlon)]
    end = log.airborne_at + flight_s
    k = 0
    while time.monotonic() < end:
        la, lo = corners[k % 4]
        # MAV_CMD_DO_REPOSITION in MAV_FRAME_GLOBAL_INT (the only frame PX4 takes for COMMAND_INT)
        res = gcs.command_int(192, 5, -1.0, 1.0, 0.0, math.nan, int(la * 1e7), int(lo * 1e7), alt0 + 20.0)
        if res not in (0, None):
            log.notes.append(f"DO_REPOSITION result {res}")
        t_leg = time.monotonic()
        while time.monotonic() < min(end, t_leg + 45.0):
            m = gcs.msg("GLOBAL_POSITION_INT")
            if m is not None and _dist_m(m.lat * 1e-7, m.lon * 1e-7, la, lo) < 3.0:
                break
            time.sleep(0.5)
        k += 1
        log.legs += 1
    gcs.command(21, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)   # MAV_CMD_NAV_LAND here
    if not gcs.wait_for(lambda: gcs.armed() is False, 90.0):
        log.notes.append("still armed 90 s after NAV_LAND")
    log.landed_at = time.monotonic()
    return log


# ---------------------------------------------------------------------------
# the service and what it left


@dataclass
class Run:
    exit_code: int
    out: str
    journal: Path
    flight: FlightLog
    before: dict[str, tuple[float, int]]
    after: dict[str, tuple[float, int]]
    started_at: float = 0.0             # time.monotonic() when the service was started


def run_service_flight(fw: Firmware, tmp: Path, fly: Callable[[Firmware, float], FlightLog],
                       flight_s: float, settle_s: float = 15.0, config: Path | None = None,
                       after_before: Callable[[], Any] = lambda: None,
                       before_after: Callable[[], Any] = lambda: None, args: tuple[str, ...] = (),
                       env: dict[str, str] | None = None, start_airborne_s: float | None = None) -> Run:
    """Parameter list, ``after_before()``, the service during the flight, ``before_after()``, list.

    ``start_airborne_s``: start the service that long after take-off (a vehicle already flying)
    instead of ``settle_s`` before arming; ``Run.started_at`` is when it was started.
    """
    before = fw.gcs.param_list()
    after_before()
    journal = tmp / "journal.sqlite"
    out_path = tmp / "flightsw.out"
    cmd = [sys.executable, "-m", "flightsw", "run", "--connect", fw.api_url, "--vehicle", "brunel-quadrotor",
           "--mode", "active", "--journal", str(journal), "--duration", str(flight_s + 400.0), "-v", *args]
    if config is not None:
        cmd += ["--config", str(config)]
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    flight = FlightLog()
    svc: subprocess.Popen | None = None

    def start() -> subprocess.Popen:
        return subprocess.Popen(cmd, cwd=tmp, env=env, stdout=out_path.open("wb"), stderr=subprocess.STDOUT)

    started_at = time.monotonic()
    try:
        if start_airborne_s is None:
            svc = start()
            time.sleep(settle_s)        # on the ground, disarmed: the service must not write
            assert svc.poll() is None, f"flightsw run ended early:\n{out_path.read_text(errors='replace')[-3000:]}"
            flight = fly(fw, flight_s)
        else:
            box: dict[str, Any] = {}

            def flying() -> None:
                try:
                    box["log"] = fly(fw, flight_s)
                except BaseException as exc:   # re-raised below, in the test's thread
                    box["exc"] = exc

            th = threading.Thread(target=flying, daemon=True, name="fly")
            th.start()
            gcs = fw.gcs
            gcs.wait_for(lambda: "exc" in box or ((m := gcs.msg("GLOBAL_POSITION_INT")) is not None
                                                  and m.relative_alt > 15_000), 240.0)
            time.sleep(start_airborne_s)
            started_at = time.monotonic()
            svc = start()
            th.join(flight_s + 600.0)
            if "exc" in box:
                raise box["exc"]
            flight = box.get("log", flight)
        time.sleep(5.0)                 # landed and disarmed, still running
    finally:
        rc = -999
        if svc is not None:
            if svc.poll() is None:
                svc.send_signal(signal.SIGINT)
            try:
                rc = svc.wait(90)
            except subprocess.TimeoutExpired:
                svc.kill()
                rc = svc.wait(10)
    before_after()
    after = fw.gcs.param_list()
    return Run(rc, out_path.read_text(errors="replace"), journal, flight, before, after, started_at)


@dataclass
class JournalFacts:
    writes: list[dict[str, Any]]
    restores: list[dict[str, Any]]
    executed: list[dict[str, Any]]       # executed decision steps with their sample and estimate
    says: list[str]
    originals_left: dict[str, float]
    side_effects: list[dict[str, Any]] = field(default_factory=list)   # values the firmware changed itself

    def per_param(self) -> Counter:
        return Counter(w["name"] for w in self.writes)


def read_journal(path: Path) -> JournalFacts:
    import json
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    con.row_factory = sqlite3.Row
    pw = [dict(r) for r in con.execute("SELECT * FROM param_writes ORDER BY id")]
    ex = []
    for r in con.execute("SELECT d.step_id, d.t_s, d.action, d.reason, s.json AS sj, e.json AS ej "
                         "FROM decisions d JOIN samples s USING(step_id) JOIN estimates e USING(step_id) "
                         "WHERE d.executed = 1 ORDER BY d.step_id"):
        ex.append({"t_s": r["t_s"], "action": r["action"], "reason": r["reason"],
                   "sample": json.loads(r["sj"]), "estimate": json.loads(r["ej"])})
    says = [r[0] for r in con.execute("SELECT text FROM events WHERE kind = 'say' ORDER BY id")]
    left = dict(con.execute("SELECT name, value FROM originals WHERE restored_wall_s IS NULL").fetchall())
    con.close()
    return JournalFacts(writes=[w for w in pw if w["kind"] == "write"],
                        restores=[w for w in pw if w["kind"] == "restore"], executed=ex, says=says,
                        originals_left=left, side_effects=[w for w in pw if w["kind"] == "side_effect"])


def report(fw: Firmware, run: Run, facts: JournalFacts) -> str:
    gcs = fw.gcs
    own, other = param_diff(run.before, run.after, fw.name)
    nv = {f"{k[0]}@{k[1]},{k[2]}": v for k, v in sorted(gcs.named_values.items())}
    flightsw_texts = [s for s in gcs.statustext if "flightsw" in s[4]]
    lines = [f"== {fw.name}: exit code {run.exit_code}; flight legs {run.flight.legs} {run.flight.notes}",
             f"retune writes per parameter: {dict(facts.per_param())}",
             f"restores: {[(w['name'], w['requested'], bool(w['ok'])) for w in facts.restores]}",
             f"executed decisions: {len(facts.executed)}; originals left: {facts.originals_left}",
             f"parameters before/after: {len(run.before)}/{len(run.after)}; firmware-own diffs {own}; "
             f"other diffs {other}",
             f"ground NAMED_VALUE_FLOAT: {nv}",
             f"ground STATUSTEXT from flightsw: {len(flightsw_texts)} of {len(facts.says)} said "
             f"(sources {Counter((s[1], s[2]) for s in flightsw_texts)})"]
    rel = [abs(w["requested"] - w["before"]) / max(abs(w["before"]), 1e-9) for w in facts.writes
           if w["before"] is not None and w["requested"] is not None]
    lines.append(f"min relative change {min(rel):.1%}" if rel else "min relative change: no writes")
    for w in facts.writes:
        lines.append(f"  write {w['name']}: {w['before']} -> {w['requested']} (read back {w['after']}, ok {w['ok']})")
    for w in facts.side_effects:
        lines.append(f"  firmware side effect {w['name']}: {w['before']} -> {w['after']} (in bounds {bool(w['ok'])})")
    for e in facts.executed:
        s, est = e["sample"], e["estimate"]
        lines.append(f"  executed t={e['t_s']:.1f} {e['action']} armed={s.get('armed')} landed={s.get('landed')} "
                     f"converged={est.get('converged')} degraded={est.get('degraded_reason')!r}: {e['reason'][:120]}")
    return "\n".join(lines)


def check_acceptance(fw: Firmware, run: Run, facts: JournalFacts) -> None:
    """Issue 14's acceptance criteria (those the code meets; see the README for the others)."""
    from flightsw.adapters.config import load_settings
    from flightsw.service import effective_bounds
    text = report(fw, run, facts)
    print(text)
    (fw.workdir / "report.txt").write_text(text)
    assert "connected to" in run.out, f"the service never connected:\n{run.out[-3000:]}"
    # writes per parameter per flight <= 5; none below 2 % of the value; never the same value twice
    for name, n in facts.per_param().items():
        assert n <= 5, f"{name} written {n} times in one flight\n{text}"
    last: dict[str, float] = {}
    for w in facts.writes:
        b, r = w["before"], w["requested"]
        if b is not None and r is not None:
            rel = abs(r - b) / max(abs(b), 1e-9)
            assert rel >= 0.02, f"{w['name']} {b} -> {r}: a {rel:.2%} change\n{text}"
        assert last.get(w["name"]) != r, f"{w['name']} written {r} twice in a row\n{text}"
        last[w["name"]] = r
    # zero writes while disarmed or landed, before convergence, or on a prior-only / degraded estimate
    for e in facts.executed:
        s, est = e["sample"], e["estimate"]
        assert s.get("armed") is not False and s.get("landed") is not True, f"write while disarmed/landed\n{text}"
        assert est.get("converged") is True, f"write before convergence ({est.get('convergence_reason')})\n{text}"
        assert not est.get("degraded"), f"write on a degraded estimate ({est.get('degraded_reason')})\n{text}"
    # every write within bounds and read back
    bounds = effective_bounds(load_settings(None), fw.name)
    for w in facts.writes:
        b = bounds[w["name"]]
        assert b.min - 1e-6 <= w["requested"] <= b.max + 1e-6, f"{w['name']}={w['requested']} outside bounds\n{text}"
        assert w["ok"] and w["after"] is not None and abs(w["after"] - w["requested"]) <= 1e-4 * max(
            1.0, abs(w["requested"])), f"{w['name']} not read back\n{text}"
    # restored at exit, exit code 0 only then, and the firmware's parameter list as it was
    assert not facts.originals_left, f"originals not restored: {facts.originals_left}\n{text}"
    assert run.exit_code == 0, f"flightsw run exit code {run.exit_code}\n{run.out[-3000:]}"
    _, other = param_diff(run.before, run.after, fw.name)
    assert not other, f"parameters changed by the run: {other}\n{text}"
    # no false second-source alarm from a single real autopilot
    assert "second MAVLink source" not in run.out, f"SourceGuard false positive on {fw.name}:\n{text}\n{run.out}"


# ---------------------------------------------------------------------------
# tests


def _flight_seconds(long: bool) -> float:
    return LONG_FLIGHT_S if long else SHORT_FLIGHT_S


@pytest.fixture
def ardupilot(tmp_path):
    fw = start_ardupilot(tmp_path)
    yield fw
    fw.stop()


@pytest.fixture
def px4(tmp_path):
    fw = start_px4(tmp_path)
    yield fw
    fw.stop()


def _ardupilot_ground_checks(fw: Firmware, facts: JournalFacts) -> None:
    gcs = fw.gcs
    # every reported value reaches a ground station on the autopilot's other link, from the companion
    for name in ("P_non", "U_bound", "I_PV"):
        assert gcs.named_values[(name, 1, 195)] > 0, f"{name} not seen on ArduPilot's ground link"
    got = [s for s in gcs.statustext if "flightsw" in s[4]]
    assert got, "no flightsw STATUSTEXT on ArduPilot's ground link"


def _px4_ground_checks(fw: Firmware, facts: JournalFacts) -> None:
    assert "MAVLink only on localhost" in fw.log_text(), "PX4 MAVLink may broadcast beyond loopback"
    gcs = fw.gcs
    # PX4 forwards the companion's messages between its links and republishes the last NAMED_VALUE_FLOAT
    # it received as its own (1, 1): each name must arrive on the ground link in one of the two ways
    for name in ("P_non", "U_bound", "I_PV"):
        assert gcs.named_values[(name, 1, 195)] + gcs.named_values[(name, 1, 1)] > 0, \
            f"{name} not seen on PX4's ground link: {dict(gcs.named_values)}"
    assert [s for s in gcs.statustext if "flightsw" in s[4]], "no flightsw STATUSTEXT on PX4's ground link"


def check_started_flying(fw: Firmware, run: Run, facts: JournalFacts, booted_at: float) -> str:
    """The service started on a vehicle in the air: vehicle time from its first sample (no local-time
    start and jump, issue 14), and no action before the estimate converged and the margin confirmed."""
    con = sqlite3.connect(f"file:{run.journal}?mode=ro", uri=True)
    ts = [r[0] for r in con.execute("SELECT t_s FROM samples ORDER BY step_id")]
    armed = [r[0] for r in con.execute("SELECT json_extract(json, '$.armed') FROM samples ORDER BY step_id")]
    con.close()
    assert len(ts) > 100, f"only {len(ts)} samples journaled"
    uptime_s = run.started_at - booted_at
    jumps = [(a, b) for a, b in zip(ts, ts[1:]) if not 0.0 < b - a < 2.0]
    assert ts[0] > uptime_s - 20.0, f"first sample at t = {ts[0]:.2f} s, the vehicle had been up {uptime_s:.0f} s"
    assert not jumps, f"sample time jumps or goes back: {jumps[:5]}"
    assert armed[0] == 1, "the vehicle was not armed when the service started"
    first = facts.executed[0]["t_s"] - ts[0] if facts.executed else None
    if first is not None:
        assert first >= 5.0 + 2.0, f"first action {first:.2f} s after the first sample (convergence 5 s + 2 s)"
    return (f"started {uptime_s:.0f} s after boot (airborne); first sample t = {ts[0]:.2f} s, "
            f"{len(ts)} samples, no jump; executed decisions {len(facts.executed)}, first "
            f"{'none' if first is None else f'{first:.1f} s'} after the first sample")


def _fly_and_check(fw: Firmware, tmp_path: Path, fly: Callable[[Firmware, float], FlightLog],
                   ground_checks: Callable[[Firmware, JournalFacts], None], long: bool) -> None:
    run = run_service_flight(fw, tmp_path, fly, _flight_seconds(long))
    facts = read_journal(run.journal)
    try:
        check_acceptance(fw, run, facts)
        ground_checks(fw, facts)
    finally:
        print(run.out[-4000:])


#: about 90 s of flight in each run of the suite; the acceptance criteria's 10 minutes on request
LENGTHS = [pytest.param(False, id="90s", marks=pytest.mark.timeout(420)),
           pytest.param(True, id="10min", marks=[
               pytest.mark.skipif(not LONG, reason="10-minute flight: set FLIGHTSW_FIRMWARE_LONG=1"),
               pytest.mark.timeout(1200)])]


@pytest.mark.parametrize("long", LENGTHS)
def test_ardupilot_sitl_active_flight(ardupilot, tmp_path, long):
    _fly_and_check(ardupilot, tmp_path, fly_ardupilot, _ardupilot_ground_checks, long)


@pytest.mark.parametrize("long", LENGTHS)
def test_px4_sitl_sih_active_flight(px4, tmp_path, long):
    _fly_and_check(px4, tmp_path, fly_px4, _px4_ground_checks, long)


#: A PV/MPPT for a copter that has none: ArduPilot's scripting battery backend as battery instance 2
#: (BATTERY_STATUS id 1), current positive into the bus, sun with a 30 s cloud every 2 minutes.
PV_LUA = """
local t0 = millis()
function update()
  local t = (millis() - t0):tofloat() * 0.001
  local amps = 5.0
  if (t % 120.0) > 60.0 and (t % 120.0) < 90.0 then amps = 1.0 end
  local s = BattMonitorScript_State()
  s:healthy(true)
  s:voltage(18.0 + 0.2 * math.sin(t * 0.5))
  s:cell_count(1)
  s:capacity_remaining_pct(100)
  s:current_amps(amps + 0.05 * math.sin(t * 1.7))
  s:consumed_mah(0)
  s:temperature(25)
  battery:handle_scripting(1, s)
  return update, 100
end
return update, 1000
"""


@pytest.mark.timeout(1200 if LONG else 420)   # its flight is 10 minutes with FLIGHTSW_FIRMWARE_LONG
def test_ardupilot_sitl_with_pv_feed(tmp_path):
    """The write path on real firmware: a PV current the estimator can converge on (shipped config
    plus the PV battery id).  The "+" frame's SITL battery holds SIM_BATT_VOLTAGE (12.6 V) bit-identical:
    the estimator holds it with a growing variance instead of calling the estimate degraded."""
    fw = start_ardupilot(tmp_path, extra_params={"SCR_ENABLE": 1, "BATT2_MONITOR": 29},
                         scripts={"pv.lua": PV_LUA}, instance=1)
    cfg = tmp_path / "pv.toml"
    cfg.write_text("[connection]\npv_battery_id = 1\npv_current_sign = 1.0\n")
    try:
        run = run_service_flight(fw, tmp_path, fly_ardupilot, _flight_seconds(LONG), config=cfg)
        facts = read_journal(run.journal)
        try:
            check_acceptance(fw, run, facts)
            assert facts.writes, "no retune on a converged estimate with a PV feed"
        finally:
            print(run.out[-4000:])
    finally:
        fw.stop()


# ---------------------------------------------------------------------------
# a PV feed for PX4 SITL: a DroneCAN MPPT on a CAN bus served by a socketcand-like TCP server on
# loopback (python-can's ``socketcand`` interface, the service's ``--can socketcand:can0`` with the
# server's host and port in CAN_CONFIG, python-can's own environment configuration)


class SocketcandMppt:
    """A one-client socketcand server (rawmode) on 127.0.0.1 sending ``mppt.Stream`` at 10 Hz:
    5 A into the bus in sun, 1 A in a 30 s cloud every 2 minutes (as PV_LUA)."""

    def __init__(self, node_id: int = 51):
        from flightsw.adapters.can_bus import DroneCanEncoder
        self.enc = DroneCanEncoder(node_id)
        self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.srv.settimeout(0.5)
        self.port = self.srv.getsockname()[1]
        self.sent = 0
        self.clients = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True, name="socketcand")
        self._thread.start()

    @property
    def env(self) -> dict[str, str]:
        import json
        return {"CAN_CONFIG": json.dumps({"host": "127.0.0.1", "port": self.port})}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(3.0)
        self.srv.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except (socket.timeout, OSError):
                continue
            self.clients += 1
            try:
                self._session(conn)
            except OSError:
                pass
            finally:
                conn.close()

    def _expect(self, conn: socket.socket, word: str) -> None:
        buf = b""
        while b">" not in buf:
            chunk = conn.recv(256)
            if not chunk:
                raise OSError("client left")
            buf += chunk
        assert word in buf.decode("ascii", "replace"), buf

    def _session(self, conn: socket.socket) -> None:
        conn.settimeout(5.0)
        conn.sendall(b"< hi >")
        self._expect(conn, "open")
        conn.sendall(b"< ok >")
        self._expect(conn, "rawmode")
        conn.sendall(b"< ok >")
        conn.settimeout(None)
        t0 = time.monotonic()
        while not self._stop.wait(0.1):
            t = time.monotonic() - t0
            amps = 1.0 if 60.0 < t % 120.0 < 90.0 else 5.0
            amps += 0.05 * math.sin(t * 1.7)
            v_bus = 16.0 + 0.2 * math.sin(t * 0.5)
            out = b""
            for f in self.enc.mppt_stream(array_voltage_v=20.0, array_current_a=amps * v_bus / 20.0 / 0.97,
                                          array_power_w=amps * v_bus / 0.97, bus_voltage_v=v_bus,
                                          pv_current_a=amps, output_power_w=amps * v_bus):
                out += f"< frame {f.arbitration_id:08X} {time.time():.6f} {bytes(f.data).hex().upper()} >".encode()
            conn.sendall(out)
            self.sent += 1


@pytest.mark.timeout(1200 if LONG else 480)   # its flight is 10 minutes with FLIGHTSW_FIRMWARE_LONG
def test_px4_sitl_with_pv_feed(px4, tmp_path):
    """The write path on real PX4: a DroneCAN MPPT (socketcand on loopback) gives the estimator the PV
    current SIH lacks; MPC_* writes, read-backs, PX4's MPC_XY_CRUISE / MPC_VEL_MANUAL clamp to
    MPC_XY_VEL_MAX and the restore order are checked on the firmware itself (full list before = after)."""
    mppt = SocketcandMppt()
    try:
        run = run_service_flight(px4, tmp_path, fly_px4, _flight_seconds(LONG), args=("--can", "socketcand:can0"),
                                 env=mppt.env)
    finally:
        mppt.close()
    facts = read_journal(run.journal)
    try:
        check_acceptance(px4, run, facts)
        _px4_ground_checks(px4, facts)
        assert mppt.clients >= 1 and mppt.sent > 100, f"MPPT feed: {mppt.clients} clients, {mppt.sent} sent"
        assert "socketcand:can0" in run.out, "the service did not read the CAN bus"
        assert facts.writes, "no retune on a converged estimate with a PV feed"
        names = {w["name"] for w in facts.writes}
        print(f"PX4 write path: wrote {sorted(names)}; MPPT transfers sent {mppt.sent}")
    finally:
        print(run.out[-4000:])


# ---------------------------------------------------------------------------
# starting the service on a vehicle already flying (issue 14's start-up jump, on real firmware)


@pytest.mark.timeout(480)
def test_ardupilot_sitl_service_started_in_flight(ardupilot, tmp_path):
    run = run_service_flight(ardupilot, tmp_path, fly_ardupilot, SHORT_FLIGHT_S, start_airborne_s=20.0)
    _check_started_in_flight(ardupilot, run, _ardupilot_ground_checks)


def _check_started_in_flight(fw: Firmware, run: Run, ground_checks: Callable[[Firmware, JournalFacts], None]) -> None:
    facts = read_journal(run.journal)
    try:
        check_acceptance(fw, run, facts)
        print(check_started_flying(fw, run, facts, fw.booted_at))
        ground_checks(fw, facts)
    finally:
        print(run.out[-3000:])


@pytest.mark.timeout(480)
def test_px4_sitl_service_started_in_flight(px4, tmp_path):
    """On PX4 with the MPPT feed, so that a converged margin exists and may ask for an action."""
    mppt = SocketcandMppt()
    try:
        run = run_service_flight(px4, tmp_path, fly_px4, SHORT_FLIGHT_S, start_airborne_s=20.0,
                                 args=("--can", "socketcand:can0"), env=mppt.env)
    finally:
        mppt.close()
    _check_started_in_flight(px4, run, _px4_ground_checks)
