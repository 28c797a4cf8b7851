"""What a flight log says about the flight, beside the Samples: firmware, vehicle, batteries, timeline, track.

:func:`read_flight_info` reads, from any log format the readers know:

* firmware (the autopilot's own words: "ArduCopter V3.1.3 (92cdd2a3)", PX4 ``ver_sw_release``,
  MAVLink AUTOPILOT_VERSION), autopilot ("ardupilot" / "px4" / ""), board, vehicle type, rotor count
  and battery cell count, each with where it came from (``sources``);
* every battery instance as its own (t, V, I) series, so the measured energy is per battery;
* flight modes, arming, failsafe and battery-warning events as one timeline;
* the GPS track (latitude, longitude, altitude).

This is a pass of its own over the file (the Sample readers assemble telemetry; this module only
collects what a user reads off a log), with the same time base as the reader of the format:
DataFlash boot time, ULog boot time, tlog seconds since the first record, the text log's row times.
Nothing is invented: what a log does not say stays None / empty and ``notes`` says so.
"""
from __future__ import annotations

import math
import re
import copy
from dataclasses import dataclass, field, fields
from typing import Any, Iterable, Sequence

from flightsw.adapters.logs.dataflash import _centi_scale

#: ArduCopter / ArduPilot flight mode numbers (Copter's ``mode_reason`` independent numbering)
COPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                7: "CIRCLE", 8: "POSITION", 9: "LAND", 10: "OF_LOITER", 11: "DRIFT", 13: "SPORT", 14: "FLIP",
                15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS",
                21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE",
                27: "AUTO_RTL", 28: "TURTLE"}
#: ArduPilot EV ids (AP_Logger LogEvent / ArduCopter 3.x DATA_*): the ones a user reads
ARDUPILOT_EVENTS = {10: ("arm", "armed"), 11: ("disarm", "disarmed"), 15: ("arm", "auto-armed"),
                    16: ("flight", "takeoff"), 17: ("flight", "land complete maybe"),
                    18: ("flight", "land complete"), 19: ("failsafe", "lost GPS"), 25: ("info", "set home"),
                    28: ("flight", "not landed"), 54: ("failsafe", "motors emergency stopped"),
                    55: ("info", "motors emergency stop cleared"), 62: ("info", "EKF yaw reset")}
#: ArduPilot ERR subsystems (LogErrorSubsystem); ECode 0 means resolved
ARDUPILOT_ERR_SUBSYS = {1: "main", 2: "radio", 3: "compass", 4: "optical flow", 5: "radio failsafe",
                        6: "battery failsafe", 7: "GPS failsafe", 8: "GCS failsafe", 9: "fence failsafe",
                        10: "flight mode", 11: "GPS", 12: "crash check", 13: "flip", 14: "autotune",
                        15: "parachute", 16: "EKF check", 17: "EKF/INAV failsafe", 18: "barometer", 19: "CPU",
                        20: "ADSB failsafe", 21: "terrain", 22: "navigation", 23: "terrain failsafe",
                        24: "EKF primary", 25: "thrust loss check", 26: "sensor failsafe", 27: "leak failsafe",
                        28: "pilot input", 29: "vibration failsafe"}
#: PX4 vehicle_status.nav_state (current uORB numbering)
PX4_NAV_STATES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER", 5: "AUTO_RTL",
                  10: "ACRO", 12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STAB", 17: "AUTO_TAKEOFF",
                  18: "AUTO_LAND", 19: "AUTO_FOLLOW_TARGET", 20: "AUTO_PRECLAND", 21: "ORBIT",
                  22: "AUTO_VTOL_TAKEOFF"}
#: PX4 battery_status.warning
PX4_BATTERY_WARNING = {1: "low", 2: "critical", 3: "emergency", 4: "failed", 5: "unhealthy", 6: "charging"}
#: MAV_TYPE -> rotor count, for the multirotor types that fix it
MAV_TYPE_ROTORS = {2: 4, 3: 2, 13: 6, 14: 8, 15: 3, 29: 12, 35: 10}
#: a LiPo cell is at most this full [V]; more cells than V_max / this is a fact, not a guess
CELL_FULL_MAX_V = 4.25


@dataclass
class BatterySeries:
    """One battery instance as the log reported it (t [s], V [V], I [A], discharging positive)."""

    instance: int
    source: str
    t_s: list[float] = field(default_factory=list)
    voltage_v: list[float] = field(default_factory=list)
    current_a: list[float] = field(default_factory=list)
    remaining_frac: list[float] = field(default_factory=list)
    #: the autopilot's own consumed charge at the first / last row [mAh] (CurrTot, discharged_mah)
    reported_mah: tuple[float, float] | None = None
    #: the autopilot's own consumed energy at the first / last row [Wh] (BAT.EnrgTot)
    reported_wh: tuple[float, float] | None = None
    #: the lowest per-cell voltage the log reported (cell voltages), when it did [V]
    min_cell_v_reported: float | None = None
    cells: int | None = None
    capacity_mah: float | None = None
    charging: bool = False

    def add(self, t: float, v: float, i: float, rem: float = math.nan) -> None:
        self.t_s.append(float(t))
        self.voltage_v.append(float(v))
        self.current_a.append(float(i))
        self.remaining_frac.append(float(rem))


@dataclass
class FlightInfo:
    """What the log says about the vehicle and the flight (see module doc)."""

    format: str = ""
    autopilot: str = ""
    firmware: str = ""
    firmware_version: str = ""
    board: str = ""
    vehicle_type: str = ""
    rotor_count: int | None = None
    cells: int | None = None
    capacity_mah: float | None = None
    sources: dict[str, str] = field(default_factory=dict)
    modes: list[tuple[float, str]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    track: dict[str, list[float]] = field(default_factory=lambda: {"t_s": [], "lat_deg": [], "lon_deg": [],
                                                                   "alt_m": []})
    batteries: list[BatterySeries] = field(default_factory=list)
    messages: list[tuple[float, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def event(self, t: float, kind: str, text: str) -> None:
        self.events.append({"t_s": float(t), "kind": kind, "text": text})

    def mode(self, t: float, name: str) -> None:
        if not self.modes or self.modes[-1][1] != name:
            self.modes.append((float(t), name))

    def battery(self, instance: int, source: str) -> BatterySeries:
        for b in self.batteries:
            if b.instance == instance:
                return b
        b = BatterySeries(instance, source)
        self.batteries.append(b)
        return b

    def fix(self, t: float, lat: float, lon: float, alt: float) -> None:
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0.0 and lon == 0.0):
            return
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return
        tr = self.track
        tr["t_s"].append(float(t))
        tr["lat_deg"].append(float(lat))
        tr["lon_deg"].append(float(lon))
        tr["alt_m"].append(float(alt) if math.isfinite(alt) else math.nan)

    def finish(self) -> None:
        """Cell counts from the highest voltage where the log did not say; notes for what is unknown."""
        for b in self.batteries:
            if b.cells is None:
                vmax = max((v for v in b.voltage_v if math.isfinite(v) and v > 0), default=None)
                if vmax is not None:
                    b.cells = max(1, math.ceil(vmax / CELL_FULL_MAX_V - 1e-9))
                    self.sources.setdefault(f"cells[{b.instance}]",
                                            f"estimated: highest voltage {vmax:.2f} V / {CELL_FULL_MAX_V} V per cell")
        bus = [b for b in self.batteries if not b.charging]
        main = self.main_battery()
        if self.cells is None and main is not None and main.cells:
            self.cells = main.cells
            src = self.sources.get(f"cells[{main.instance}]", f"battery instance {main.instance}")
            self.sources.setdefault("cells", src if len(bus) < 2 else
                                    f"battery {main.instance}, the main bus battery ({self._main_why}): {src}")
        if self.capacity_mah is None and main is not None and main.capacity_mah:
            self.capacity_mah = main.capacity_mah
            self.sources.setdefault("capacity_mah", self.sources.get(f"capacity_mah[{main.instance}]",
                                                                     f"battery instance {main.instance}"))
        if self.rotor_count is None:
            self.notes.append("rotor count: the log does not say")
        if not self.firmware:
            self.notes.append("firmware: the log does not say")
        if not self.track["t_s"]:
            self.notes.append("GPS track: no position with a 3D fix in the log")
        self.events.sort(key=lambda e: e["t_s"])

    _main_why = "the lowest instance"

    def main_battery(self) -> BatterySeries | None:
        """The battery the Sample reader takes as the bus's: a ULog's bus instance with the largest mean V I
        (the ULog reader's rule), else the lowest bus instance (DataFlash BAT instance 0, the tlog's main
        BATTERY_STATUS id)."""
        bus = sorted((b for b in self.batteries if not b.charging), key=lambda b: b.instance)
        if not bus:
            return None
        if self.format != "ulog" or len(bus) == 1:
            return bus[0]

        def mean_power(b: BatterySeries) -> float:
            p = [v * i for v, i in zip(b.voltage_v, b.current_a) if math.isfinite(v) and math.isfinite(i)]
            return sum(p) / len(p) if p else 0.0

        self._main_why = "the largest mean V I, as the ULog reader's battery_voltage_v"
        return max(bus, key=lambda b: (mean_power(b), -b.instance))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, without the series (batteries' rows, the track): those are not copied at all."""
        series = ("t_s", "voltage_v", "current_a", "remaining_frac")
        d = {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self) if f.name not in ("batteries", "track")}
        d["batteries"] = [{f.name: copy.deepcopy(getattr(b, f.name)) for f in fields(b) if f.name not in series}
                          for b in self.batteries]
        d["track_points"] = len(self.track["t_s"])
        return d


# ---------------------------------------------------------------------------
# firmware strings

_AP_FW = re.compile(r"^(?:APM:|Ardu)(Copter|Plane|Rover|Sub|Tracker|Blimp|Heli)?\S*\s+V?(\d+\.\d+(?:\.\d+)?[-\w.]*)",
                    re.IGNORECASE)


def parse_firmware_text(text: str) -> dict[str, str] | None:
    """An autopilot's firmware line -> {autopilot, firmware, version, vehicle, board}, or None.

    ArduPilot: "ArduCopter V3.1.3 (92cdd2a3)", "APM:Copter V3.4.4-rc1 (...)", "ArduPlane V4.5.1".
    On a Pixhawk ArduPilot also writes "PX4: 0a59f216 NuttX: a6686464" (the git hashes of the
    PX4 *middleware* it is built on) and "PX4v2 ..." (the board): neither makes the firmware PX4.
    """
    s = text.strip().strip("\x00")
    m = _AP_FW.match(s)
    if m:
        veh = (m.group(1) or ("Copter" if s.lower().startswith("arducopter") else "")).lower()
        return {"autopilot": "ardupilot", "firmware": s, "version": m.group(2), "vehicle": veh}
    if re.match(r"^PX4: [0-9a-f]+ NuttX", s) or re.match(r"^ChibiOS: ", s):
        return {"middleware": s}
    if re.match(r"^(PX4v\d|PX4 FMU|Pixhawk|Cube|fmuv|CubeOrange|CubeBlack|MatekH|APM ?2)", s, re.IGNORECASE):
        return {"board": s}
    m = re.match(r"^Frame:\s*(\S+)", s)
    if m:
        return {"frame": m.group(1)}
    return None


_FRAME_ROTORS = {"QUAD": 4, "HEXA": 6, "OCTA": 8, "OCTAQUAD": 8, "Y6": 6, "TRI": 3, "DODECAHEXA": 12,
                 "DECA": 10, "BICOPTER": 2, "COAX": 2, "SINGLE": 1}
#: ArduPilot FRAME_CLASS (Copter 3.5+)
_FRAME_CLASS_ROTORS = {1: 4, 2: 6, 3: 8, 4: 8, 5: 6, 7: 3, 12: 12, 14: 10}


def _ap_text(info: FlightInfo, t: float, text: str) -> None:
    """One ArduPilot MSG (or text-log header line) into firmware fields, events, messages."""
    p = parse_firmware_text(text)
    if p:
        if "autopilot" in p and not info.firmware:
            info.autopilot = "ardupilot"
            info.firmware = p["firmware"]
            info.firmware_version = p["version"]
            info.vehicle_type = f"Ardu{p['vehicle'].capitalize()}" if p["vehicle"] else "ArduPilot"
            info.sources["firmware"] = "MSG / log header"
        elif "board" in p and not info.board:
            info.board = p["board"]
        elif "frame" in p and info.rotor_count is None:
            n = _FRAME_ROTORS.get(p["frame"].split("/")[0].upper())
            if n:
                info.rotor_count = n
                info.sources["rotor_count"] = f"MSG 'Frame: {p['frame']}'"
        return
    low = text.lower()
    if "battery" in low and any(w in low for w in ("low", "critical", "failsafe")):
        info.event(t, "battery", text.strip())
    elif "failsafe" in low:
        info.event(t, "failsafe", text.strip())
    elif "arm" in low:
        info.event(t, "arm" if "disarm" not in low else "disarm", text.strip())
    info.messages.append((t, text.strip()))


# ---------------------------------------------------------------------------
# ArduPilot (DataFlash binary and text)


class ArduPilotInfo:
    """Collects FlightInfo from ArduPilot DataFlash records (binary or text), in file order."""

    TYPES = frozenset({"MSG", "VER", "MODE", "EV", "ERR", "ARM", "GPS", "CURR", "BAT", "BATT", "PARM", "BCL"})

    def __init__(self, fmt: str) -> None:
        self.info = FlightInfo(format=fmt)
        self._have_bat = False
        self._params: dict[str, float] = {}
        #: motor columns of the log's MOT format (Mot1..MotN), 0 when it has none
        self.motor_columns = 0

    def formats(self, fmts: Iterable[tuple[str, Sequence[str]]]) -> None:
        """The log's message formats (name, columns): the MOT format's MotN columns give the rotor count."""
        for name, cols in fmts:
            if name == "MOT":
                self.motor_columns = sum(1 for c in cols if re.fullmatch(r"Mot\d+", str(c)))

    def observe(self, t: float, r) -> None:
        info = self.info
        d = r.__dict__
        mt = r.mtype
        if mt == "MSG":
            _ap_text(info, t, str(d.get("Message", "")))
        elif mt == "VER":
            # AP 4.x: APJ board id, BU build type, Maj/Min/Pat/FWT, FWS firmware string
            fws = str(d.get("FWS", "") or "")
            if fws:
                _ap_text(info, t, fws)
            if not info.firmware_version and "Maj" in d:
                info.firmware_version = f"{d['Maj']}.{d['Min']}.{d['Pat']}"
            info.autopilot = "ardupilot"
        elif mt == "MODE":
            m = d.get("Mode")
            num = d.get("ModeNum", m)
            name = m if isinstance(m, str) else COPTER_MODES.get(int(num), f"mode {num}") if num is not None else "?"
            info.mode(t, name)
        elif mt == "EV":
            k = d.get("Id")
            if isinstance(k, (int, float)):
                kind, text = ARDUPILOT_EVENTS.get(int(k), ("info", f"event {int(k)}"))
                info.event(t, kind, text)
        elif mt == "ERR":
            sub, code = d.get("Subsys"), d.get("ECode")
            if isinstance(sub, (int, float)):
                name = ARDUPILOT_ERR_SUBSYS.get(int(sub), f"subsystem {int(sub)}")
                failsafe = "failsafe" in name
                if failsafe:
                    kind = "battery" if int(sub) == 6 else "failsafe"
                    text = f"{name} {'cleared' if code == 0 else 'triggered'}" + (f" (code {code})" if code else "")
                else:
                    kind = "error"
                    text = f"{name} error {'resolved' if code == 0 else code}"
                info.event(t, kind, text)
        elif mt == "ARM":
            st = d.get("ArmState")
            if st is not None:
                info.event(t, "arm" if st else "disarm", "armed" if st else "disarmed")
        elif mt == "GPS":
            if d.get("Status", 3) >= 3 and "Lat" in d:
                alt = d.get("Alt", d.get("RelAlt", math.nan))
                info.fix(t, float(d["Lat"]), float(d.get("Lng", d.get("Lon", math.nan))), float(alt))
        elif mt == "CURR" or mt in ("BAT", "BATT"):
            if mt == "CURR" and self._have_bat:
                return
            if mt != "CURR":
                self._have_bat = True
            inst = int(d.get("Instance", d.get("Inst", 0)) or 0)
            b = info.battery(inst, mt)
            scale_v = _centi_scale(r.fmt, "Volt")
            scale_i = _centi_scale(r.fmt, "Curr")
            v = float(d["Volt"]) * scale_v
            i = float(d.get("Curr", math.nan)) * scale_i
            rem = d.get("RemPct")
            b.add(t, v, i, rem / 100.0 if isinstance(rem, (int, float)) and 0 <= rem <= 100 else math.nan)
            tot = d.get("CurrTot")
            if isinstance(tot, (int, float)) and math.isfinite(tot):
                b.reported_mah = (b.reported_mah[0] if b.reported_mah else float(tot), float(tot))
            e = d.get("EnrgTot")
            if isinstance(e, (int, float)) and math.isfinite(e):
                b.reported_wh = (b.reported_wh[0] if b.reported_wh else float(e), float(e))
        elif mt == "BCL":
            cells = [d[k] for k in sorted(d) if re.fullmatch(r"V\d+", k) and isinstance(d[k], (int, float))]
            cells = [c / 1000.0 for c in cells if 0 < c < 65535]
            if cells:
                b = info.battery(int(d.get("Instance", 0) or 0), "BCL")
                lo = min(cells)
                b.min_cell_v_reported = lo if b.min_cell_v_reported is None else min(lo, b.min_cell_v_reported)
        elif mt == "PARM":
            name, val = d.get("Name"), d.get("Value")
            if isinstance(val, (int, float)):
                self._params[str(name)] = float(val)

    def finish(self) -> FlightInfo:
        info, p = self.info, self._params
        if not info.autopilot and (p or info.modes):
            info.autopilot = "ardupilot"
        cap = p.get("BATT_CAPACITY")
        if cap and cap > 0:
            info.capacity_mah = cap
            info.sources["capacity_mah"] = "parameter BATT_CAPACITY"
            for b in info.batteries:
                if b.instance == 0:
                    b.capacity_mah = cap
        if info.rotor_count is None and self.motor_columns:
            info.rotor_count = self.motor_columns
            info.sources["rotor_count"] = (f"the log's MOT format: {self.motor_columns} motor columns (old "
                                           "ArduCopter logs one per motor of the frame it was built for)")
        fc = p.get("FRAME_CLASS")
        if info.rotor_count is None and fc is not None and int(fc) in _FRAME_CLASS_ROTORS:
            info.rotor_count = _FRAME_CLASS_ROTORS[int(fc)]
            info.sources["rotor_count"] = f"parameter FRAME_CLASS = {int(fc)}"
        sw = p.get("SYSID_SW_TYPE")
        if not info.vehicle_type and sw is not None:
            info.vehicle_type = {0: "ArduPlane", 10: "ArduCopter", 20: "ArduRover", 40: "AntennaTracker"}.get(
                int(sw), f"SYSID_SW_TYPE {int(sw)}")
        if info.rotor_count is None and info.vehicle_type == "ArduCopter":
            info.notes.append("ArduCopter before 3.5 fixes the frame (quad, hexa, octo...) when the firmware is built "
                              "and logs neither FRAME_CLASS nor a 'Frame:' message")
        info.finish()
        return info


def _dataflash_time(r) -> float | None:
    d = r.__dict__
    tus = d.get("TimeUS")
    if isinstance(tus, (int, float)):
        return tus * 1e-6
    tms = d.get("T") if r.mtype == "GPS" else d.get("TimeMS")
    if isinstance(tms, (int, float)):
        return tms * 1e-3
    return None


def info_dataflash(path: str) -> FlightInfo:
    """FlightInfo of a DataFlash .bin (its own index of the file, the wanted types decoded)."""
    import contextlib
    import io

    from flightsw.adapters.logs.dataflash import _resync_reader_class

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
        df = _resync_reader_class()(path, zero_time_base=False)
    try:
        return info_from_dataflash_index(df)
    finally:
        try:
            df.close()
        except Exception:
            pass


def info_from_dataflash_index(df) -> FlightInfo:
    """FlightInfo from a DataFlash reader's index of the file (the wanted types decoded from it)."""
    from flightsw.adapters.logs.dataflash import _indexed_messages

    col = ArduPilotInfo("dataflash")
    col.formats((f.name, f.columns) for f in df.formats.values())
    last = None
    waiting = []  # old MODE / EV / MSG carry no time: they take the time of the next timed record
    for r in _indexed_messages(df, set(ArduPilotInfo.TYPES)):
        if r is None:
            continue
        t = _dataflash_time(r)
        if t is None:
            if last is None:
                waiting.append(r)
                continue
            t = last
        elif waiting:
            for w in waiting:
                col.observe(t, w)
            waiting.clear()
        last = t
        col.observe(t, r)
    for w in waiting:
        col.observe(0.0, w)
    return col.finish()


def info_dataflash_text(path: str) -> FlightInfo:
    from flightsw.adapters.logs.dataflash_text import parse_text_log, row_times

    log = parse_text_log(path)
    times, _, _ = row_times(log)
    return info_from_text_log(log, times)


def info_from_text_log(log, times) -> FlightInfo:
    """FlightInfo from a parsed text log and its row times."""
    col = ArduPilotInfo("dataflash-text")
    col.formats((f.name, f.columns) for f in log.formats.values())
    for line in log.header:
        _ap_text(col.info, 0.0, line)
    for t, r in zip(times, log.rows):
        if r.mtype in ArduPilotInfo.TYPES:
            col.observe(t, r)
    return col.finish()


# ---------------------------------------------------------------------------
# PX4 ULog

ULOG_TOPICS = ["battery_status", "vehicle_status", "vehicle_gps_position", "sensor_gps"]


def px4_version(release: int) -> str:
    """PX4 ``ver_sw_release`` (0xMMmmppTT) -> "1.16.1 rc" style."""
    major, minor, patch, typ = (release >> 24) & 0xFF, (release >> 16) & 0xFF, (release >> 8) & 0xFF, release & 0xFF
    kind = "release" if typ == 255 else "rc" if typ >= 192 else "beta" if typ >= 128 else "alpha" if typ >= 64 \
        else "dev"
    return f"{major}.{minor}.{patch} {kind}"


def info_ulog(path: str, ulog=None) -> FlightInfo:
    """FlightInfo of a PX4 ULog (``ulog``: an already parsed pyulog.ULog holding ULOG_TOPICS, or None)."""
    import numpy as np

    if ulog is None:
        import contextlib
        import io

        from pyulog import ULog

        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            ulog = ULog(path, message_name_filter_list=ULOG_TOPICS)
    info = FlightInfo(format="ulog", autopilot="px4")
    mi = ulog.msg_info_dict
    params = ulog.initial_parameters
    rel = mi.get("ver_sw_release")
    info.firmware = f"{mi.get('sys_name', 'PX4')} {px4_version(int(rel)) if isinstance(rel, int) and rel else ''}".strip()
    if mi.get("ver_sw"):
        info.firmware += f" ({str(mi['ver_sw'])[:8]})"
    if mi.get("ver_sw_branch"):
        info.firmware += f", branch {mi['ver_sw_branch']}"
    info.firmware_version = px4_version(int(rel)) if isinstance(rel, int) and rel else ""
    info.sources["firmware"] = "ULog info sys_name / ver_sw_release / ver_sw"
    info.board = str(mi.get("ver_hw", ""))
    mav_type = params.get("MAV_TYPE")
    if mav_type is not None:
        info.vehicle_type = _mav_type_name(int(mav_type))
        info.sources["vehicle_type"] = f"parameter MAV_TYPE = {int(mav_type)}"
    rc = params.get("CA_ROTOR_COUNT")
    if rc is not None and int(rc) > 0:
        info.rotor_count = int(rc)
        info.sources["rotor_count"] = f"parameter CA_ROTOR_COUNT = {int(rc)}"
    elif mav_type is not None and int(mav_type) in MAV_TYPE_ROTORS:
        info.rotor_count = MAV_TYPE_ROTORS[int(mav_type)]
        info.sources["rotor_count"] = f"parameter MAV_TYPE = {int(mav_type)}"
    for d in ulog.data_list:
        data = d.data
        ts = np.asarray(data.get("timestamp", []), dtype=np.int64) * 1e-6
        if d.name == "battery_status":
            b = info.battery(int(d.multi_id), "battery_status")
            v = np.asarray(data.get("voltage_v"), dtype=float)
            i = np.asarray(data.get("current_a"), dtype=float)
            i = np.where((i == -1.0) | ~np.isfinite(i), np.nan, i)
            rem = np.asarray(data.get("remaining", np.full(ts.size, np.nan)), dtype=float)
            b.t_s, b.voltage_v, b.current_a = ts.tolist(), v.tolist(), i.tolist()
            b.remaining_frac = np.where((rem >= 0) & (rem <= 1), rem, np.nan).tolist()
            fin = i[np.isfinite(i)]
            b.charging = bool(fin.size and float(np.median(fin)) < -0.05)
            n = params.get(f"BAT{d.multi_id + 1}_N_CELLS")
            if n is not None and int(n) > 0:
                b.cells = int(n)
                info.sources[f"cells[{d.multi_id}]"] = f"parameter BAT{d.multi_id + 1}_N_CELLS"
            cap = params.get(f"BAT{d.multi_id + 1}_CAPACITY")
            if cap is not None and cap > 0:
                b.capacity_mah = float(cap)
                info.sources[f"capacity_mah[{d.multi_id}]"] = f"parameter BAT{d.multi_id + 1}_CAPACITY"
            dis = data.get("discharged_mah")
            if dis is not None and len(dis):
                b.reported_mah = (float(dis[0]), float(dis[-1]))
            cells = [np.asarray(data[f"voltage_cell_v[{k}]"], dtype=float) for k in range(14)
                     if f"voltage_cell_v[{k}]" in data]
            if cells and b.cells:
                cv = np.column_stack(cells[: b.cells])
                cv = cv[np.all(np.isfinite(cv) & (cv > 0.5), axis=1)]
                if cv.size:
                    b.min_cell_v_reported = float(cv.min())
            w = np.asarray(data.get("warning", []), dtype=int)
            worst = 0  # each warning level once, when first reached (the flag flickers at the threshold)
            for k in range(w.size):
                if w[k] > worst and w[k] in PX4_BATTERY_WARNING:
                    info.event(ts[k], "battery", f"battery {d.multi_id} warning: {PX4_BATTERY_WARNING[int(w[k])]}")
                    worst = int(w[k])
        elif d.name == "vehicle_status" and d.multi_id == 0:
            nav = np.asarray(data.get("nav_state", []), dtype=int)
            arm = np.asarray(data.get("arming_state", []), dtype=int)
            fs = np.asarray(data.get("failsafe", []), dtype=int)
            for k in range(ts.size):
                if nav.size:
                    info.mode(ts[k], PX4_NAV_STATES.get(int(nav[k]), f"nav_state {int(nav[k])}"))
                if arm.size and (k == 0 or arm[k] != arm[k - 1]) and (k > 0 or arm[k] == 2):
                    info.event(ts[k], "arm" if arm[k] == 2 else "disarm", "armed" if arm[k] == 2 else "disarmed")
                if fs.size and k > 0 and fs[k] != fs[k - 1]:
                    info.event(ts[k], "failsafe", "failsafe " + ("on" if fs[k] else "off"))
        elif d.name in ("vehicle_gps_position", "sensor_gps") and d.multi_id == 0:
            if info.track["t_s"] and d.name == "sensor_gps":
                continue
            if "latitude_deg" in data:
                lat, lon = np.asarray(data["latitude_deg"], float), np.asarray(data["longitude_deg"], float)
                alt = np.asarray(data.get("altitude_msl_m", np.full(ts.size, np.nan)), float)
            elif "lat" in data:
                lat, lon = np.asarray(data["lat"], float) * 1e-7, np.asarray(data["lon"], float) * 1e-7
                alt = np.asarray(data.get("alt", np.full(ts.size, np.nan)), float) * 1e-3
            else:
                continue
            fix = np.asarray(data.get("fix_type", np.full(ts.size, 3)), dtype=int)
            for k in range(ts.size):
                if fix[k] >= 3:
                    info.fix(ts[k], lat[k], lon[k], alt[k])
    for m in getattr(ulog, "logged_messages", []):
        text = str(m.message).strip()
        t = m.timestamp * 1e-6
        low = text.lower()
        if "battery" in low and any(w in low for w in ("low", "critical", "emergency")):
            info.event(t, "battery", text)
        elif "failsafe" in low:
            info.event(t, "failsafe", text)
        elif "takeoff detected" in low or "landing detected" in low:
            info.event(t, "flight", text)
        info.messages.append((t, text))
    info.finish()
    return info


#: MAV_TYPE values MAVLink's common.xml has named since older pymavlink dialects called them reserved
#: (pymavlink 2.4.50: 22 "VTOL_RESERVED2"); PX4 sets 22 on a standard VTOL (hover rotors + a pusher)
MAV_TYPE_NAMES_NEWER = {22: "vtol fixedrotor", 23: "vtol tailsitter", 24: "vtol tiltwing"}


def _mav_type_name(t: int) -> str:
    """A MAV_TYPE in words: MAVLink's own enum name, lower case (common dialect of the installed pymavlink;
    the names it still calls reserved from :data:`MAV_TYPE_NAMES_NEWER`)."""
    name = None
    try:
        from pymavlink.dialects.v20 import common

        e = common.enums["MAV_TYPE"].get(t)
        if e is not None:
            name = e.name.replace("MAV_TYPE_", "").lower().replace("_", " ")
    except Exception:
        pass
    if (name is None or "reserved" in name) and t in MAV_TYPE_NAMES_NEWER:
        name = MAV_TYPE_NAMES_NEWER[t]
    return f"{name} (MAV_TYPE {t})" if name else f"MAV_TYPE {t}"


# ---------------------------------------------------------------------------
# MAVLink telemetry log

_TLOG_INFO_IDS = {0, 24, 33, 147, 148, 253}  # HEARTBEAT GPS_RAW_INT GLOBAL_POSITION_INT
#                                             BATTERY_STATUS AUTOPILOT_VERSION STATUSTEXT


def _tlog_records(data: bytes) -> Iterable[tuple[int, int, bytes]]:
    """(timestamp us, msgid, frame) of the info messages of a tlog, skipping the others undecoded."""
    size = len(data)
    ofs = 0
    while ofs + 8 + 8 <= size:
        magic = data[ofs + 8]
        if magic == 0xFD:
            n = data[ofs + 9]
            flen = 12 + n + (13 if data[ofs + 10] & 1 else 0)
            msgid = data[ofs + 15] | (data[ofs + 16] << 8) | (data[ofs + 17] << 16)
        elif magic == 0xFE:
            n = data[ofs + 9]
            flen = 8 + n
            msgid = data[ofs + 13]
        else:
            ofs += 1  # not a record start: look one byte on (the reader itself counts and reports damage)
            continue
        end = ofs + 8 + flen
        if end > size:
            return
        if msgid in _TLOG_INFO_IDS:
            yield int.from_bytes(data[ofs:ofs + 8], "big"), msgid, data[ofs + 8:end]
        ofs = end


class TlogInfo:
    """Collects FlightInfo from a tlog's decoded messages in file order (``observe``), for
    :func:`info_tlog`'s own pass or the tlog reader's (the file then read once for both)."""

    #: the message ids it reads
    IDS = _TLOG_INFO_IDS

    def __init__(self, pv_battery_id: int | None = 1) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self.mav2 = mav2
        #: BATTERY_STATUS id of the PV / MPPT channel (the tlog reader's ``pv_battery_id``); None: none
        self.pv_battery_id = pv_battery_id
        self.info = FlightInfo(format="tlog")
        self.armed_prev = None
        self.mode_prev = None
        self.vehicle_sysid = None
        self.have_global = False

    def observe(self, t: float, msgid: int, msg) -> None:
        """One decoded message at ``t`` [s since the first record]."""
        info, mav2 = self.info, self.mav2
        src = msg.get_srcSystem()
        if msgid == 0:
            if msg.autopilot == mav2.MAV_AUTOPILOT_INVALID:
                return  # a GCS or companion
            if self.vehicle_sysid is None:
                self.vehicle_sysid = src
                info.autopilot = {3: "ardupilot", 12: "px4"}.get(int(msg.autopilot), "")
                info.vehicle_type = _mav_type_name(int(msg.type))
                info.sources["vehicle_type"] = f"HEARTBEAT type {int(msg.type)}"
                if int(msg.type) in MAV_TYPE_ROTORS:
                    info.rotor_count = MAV_TYPE_ROTORS[int(msg.type)]
                    info.sources["rotor_count"] = f"HEARTBEAT type {int(msg.type)}"
            if src != self.vehicle_sysid:
                return
            armed = bool(msg.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED)
            if armed != self.armed_prev and (self.armed_prev is not None or armed):
                info.event(t, "arm" if armed else "disarm", "armed" if armed else "disarmed")
            self.armed_prev = armed
            mode = _tlog_mode_name(info.autopilot, int(msg.custom_mode))
            if mode != self.mode_prev:
                info.mode(t, mode)
                self.mode_prev = mode
        elif self.vehicle_sysid is not None and src != self.vehicle_sysid:
            return
        elif msgid == 148:
            v = int(msg.flight_sw_version)
            info.firmware_version = px4_version(v)
            name = {"ardupilot": "ArduPilot", "px4": "PX4"}.get(info.autopilot, "autopilot")
            info.firmware = f"{name} {info.firmware_version}"
            info.sources["firmware"] = "AUTOPILOT_VERSION flight_sw_version"
        elif msgid == 253:
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
            if info.autopilot == "ardupilot" or parse_firmware_text(text):
                _ap_text(info, t, text)
            else:
                info.messages.append((t, text))
                if "battery" in text.lower():
                    info.event(t, "battery", text)
                elif "failsafe" in text.lower():
                    info.event(t, "failsafe", text)
        elif msgid == 147:
            b = info.battery(int(msg.id), "BATTERY_STATUS")
            cells = [c for c in list(msg.voltages) + list(getattr(msg, "voltages_ext", []) or [])
                     if c not in (0, 65535)]
            v = sum(cells) / 1000.0 if cells else math.nan
            i = msg.current_battery * 0.01 if msg.current_battery != -1 else math.nan
            rem = msg.battery_remaining / 100.0 if 0 <= msg.battery_remaining <= 100 else math.nan
            b.add(t, v, i, rem)
            if msg.current_consumed >= 0:
                b.reported_mah = (b.reported_mah[0] if b.reported_mah else float(msg.current_consumed),
                                  float(msg.current_consumed))
            if len(cells) > 1:
                lo = min(cells) / 1000.0
                b.min_cell_v_reported = lo if b.min_cell_v_reported is None else min(lo, b.min_cell_v_reported)
                b.cells = len(cells)
            cs = getattr(msg, "charge_state", 0)
            if cs in (2, 3, 4, 5):
                label = {2: "low", 3: "critical", 4: "emergency", 5: "failed"}[cs]
                if not info.events or info.events[-1]["text"] != f"battery {msg.id}: {label}":
                    info.event(t, "battery", f"battery {msg.id}: {label}")

        elif msgid == 33:
            self.have_global = True
            info.fix(t, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
        elif msgid == 24 and not self.have_global and msg.fix_type >= 3:
            info.fix(t, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)

    def finish(self) -> FlightInfo:
        # only the PV / MPPT channel (the reader's pv_battery_id) can be a source, when its current is mostly
        # negative (into the bus): a bus battery that PV charges on net (a solar vehicle in sun) stays one
        for b in self.info.batteries:
            if b.instance == self.pv_battery_id and len(b.current_a) > 10:
                fin = sorted(x for x in b.current_a if math.isfinite(x))
                b.charging = bool(fin) and fin[len(fin) // 2] < -0.05
        self.info.finish()
        return self.info


def info_tlog(path: str, pv_battery_id: int | None = 1) -> FlightInfo:
    """FlightInfo of a .tlog: HEARTBEAT (autopilot, type, mode, armed), AUTOPILOT_VERSION, STATUSTEXT,
    BATTERY_STATUS per id (``pv_battery_id``'s a PV / MPPT source when it charges), GPS_RAW_INT /
    GLOBAL_POSITION_INT; t = 0 at the first record."""
    col = TlogInfo(pv_battery_id)
    with open(path, "rb") as fh:
        data = fh.read()
    parser = col.mav2.MAVLink(None)
    parser.robust_parsing = True
    t0 = int.from_bytes(data[:8], "big") if len(data) >= 8 else 0
    for ts, msgid, frame in _tlog_records(data):
        try:
            msg = parser.decode(bytearray(frame))
        except Exception:
            continue
        col.observe((ts - t0) * 1e-6, msgid, msg)
    return col.finish()


def _tlog_mode_name(autopilot: str, custom_mode: int) -> str:
    if autopilot == "ardupilot":
        return COPTER_MODES.get(custom_mode, f"mode {custom_mode}")
    if autopilot == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        names = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
        subs = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                9: "PRECLAND"}
        n = names.get(main, f"main {main}")
        return f"{n}_{subs.get(sub, sub)}" if main == 4 else n
    return f"mode {custom_mode}"


# ---------------------------------------------------------------------------


def read_flight_info(path: str, fmt: str, *, ulog=None, pv_battery_id: int | None = 1) -> FlightInfo:
    """FlightInfo for ``path`` in reader format ``fmt``; never raises (a failure is a note)."""
    try:
        if fmt == "dataflash":
            return info_dataflash(path)
        if fmt == "dataflash-text":
            return info_dataflash_text(path)
        if fmt == "ulog":
            return info_ulog(path, ulog)
        if fmt == "tlog":
            return info_tlog(path, pv_battery_id)
    except Exception as exc:  # the replay goes on without it
        info = FlightInfo(format=fmt)
        info.notes.append(f"flight information not read: {type(exc).__name__}: {exc}")
        return info
    info = FlightInfo(format=fmt)
    info.notes.append(f"{fmt} logs carry no firmware, mode or track information")
    return info
