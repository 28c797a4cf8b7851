"""Log readers: tlog, DataFlash .bin, ULog, truth / plain CSV; truncated and corrupt files.

The tlogs are written here with pymavlink's MAVLink 2 encoder (the messages a
PX4 vehicle / sim_hil's endpoint sends); the real ArduPilot log comes from
../shared/data when present.
"""
from __future__ import annotations

import math
import random
import struct
from pathlib import Path

import pytest

from flightsw.adapters.logs import LogFormatError, detect_format, find_logs, open_log
from flightsw.adapters.logs.tlog import TlogWriter
from flightsw.records import Sample

REPO = Path(__file__).resolve().parents[1]
SHARED_BIN = REPO.parent / "shared" / "data" / "arducopter-3.1.3-2014-10-18.bin"
needs_bin = pytest.mark.skipif(not SHARED_BIN.exists(),
                               reason=f"public ArduPilot log not present at {SHARED_BIN} (../shared/data)")


def flight_samples(n: int = 100, dt: float = 0.1, motors: int = 4, seed: int = 3) -> list[Sample]:
    rng = random.Random(seed)
    out = []
    for k in range(n):
        t = k * dt
        out.append(Sample(
            t_s=t, battery_voltage_v=15.2 - 0.002 * k, battery_current_a=10.0 + math.sin(t) + rng.gauss(0, 0.1),
            battery_remaining_frac=0.9 - 0.001 * k, pv_current_a=2.5 + 0.5 * math.cos(t), pv_voltage_v=17.0,
            motor_duty=tuple(0.5 + 0.01 * i for i in range(motors)),
            rotor_speed_rad_s=tuple(500.0 + 10 * i for i in range(motors)),
            esc_current_a=tuple(2.0 + 0.1 * i for i in range(motors)),
            position_ned_m=(t, 2.0, -3.0), velocity_ned_m_s=(1.0, 0.0, 0.0), attitude_rpy_rad=(0.01, 0.02, 0.3)))
    return out


def write_tlog(path: Path, samples, *, params=None) -> Path:
    with TlogWriter(path) as w:
        if params:
            w.write_params(params)
        for s in samples:
            w.write_sample(s)
    return path


# ---------------------------------------------------------------- tlog


def test_tlog_round_trip_values_units_and_report(tmp_path):
    src = flight_samples()
    p = write_tlog(tmp_path / "f.tlog", src, params={"MPC_XY_VEL_MAX": 5.0, "MPC_XY_P": 0.95})
    got_params = {}
    r = open_log(p, motor_count=4, on_params=got_params.update)
    out = list(r.samples())
    assert detect_format(p) == "tlog"
    assert len(out) == len(src)
    for a, b in zip(src, out):
        assert b.t_s == pytest.approx(a.t_s, abs=1e-6)
        assert b.battery_voltage_v == pytest.approx(a.battery_voltage_v, abs=1e-3)   # mV on the wire
        assert b.battery_current_a == pytest.approx(a.battery_current_a, abs=0.006)  # cA on the wire
        assert b.battery_remaining_frac == pytest.approx(a.battery_remaining_frac, abs=0.006)
        # PV channel: BATTERY_STATUS id 1 with negative current = PV into the bus
        assert b.pv_current_a == pytest.approx(a.pv_current_a, abs=0.006)
        assert b.pv_voltage_v == pytest.approx(17.0, abs=1e-3)
        assert b.motor_duty == pytest.approx(a.motor_duty, abs=1e-3)                 # PWM us
        assert b.rotor_speed_rad_s == pytest.approx(a.rotor_speed_rad_s, abs=0.06)   # integer rpm
        assert b.esc_current_a == pytest.approx(a.esc_current_a, abs=1e-5)
        assert b.attitude_rpy_rad == pytest.approx(a.attitude_rpy_rad, abs=1e-6)
        assert b.position_ned_m == pytest.approx(a.position_ned_m, abs=1e-5)
        assert b.source == "tlog"
    rep = r.report
    assert rep.complete and rep.stop_reason == "end of file"
    assert rep.autopilot == "px4"
    assert got_params["MPC_XY_VEL_MAX"] == pytest.approx(5.0)
    assert set(rep.fields_missing) == {"airspeed_m_s", "irradiance_w_m2"}
    assert rep.sources["pv_current_a"] == ["BATTERY_STATUS[id=1]"]
    assert rep.message_counts["ESC_STATUS"] == len(src)
    assert rep.bytes_read == rep.file_size_bytes


def test_tlog_eight_escs_arrive_in_two_esc_status_messages(tmp_path):
    p = write_tlog(tmp_path / "octo.tlog", flight_samples(n=10, motors=8))
    out = list(open_log(p, motor_count=8).samples())
    assert len(out) == 10
    assert len(out[-1].rotor_speed_rad_s) == 8
    assert out[-1].rotor_speed_rad_s[7] == pytest.approx(570.0, abs=0.06)
    assert out[-1].esc_current_a[7] == pytest.approx(2.7, abs=1e-5)


def test_tlog_stale_values_are_dropped_not_carried(tmp_path):
    src = flight_samples(n=60)
    # attitude stops after 1 s of log time; battery continues
    src = [s if s.t_s < 1.0 else Sample(**{**{f: getattr(s, f) for f in s.__slots__}, "attitude_rpy_rad": None})
           for s in src]
    p = write_tlog(tmp_path / "stale.tlog", src)
    r = open_log(p, stale_after_s=0.45)  # last attitude at 0.9 s; 0.45 keeps clear of sample times
    out = list(r.samples())
    assert out[5].attitude_rpy_rad is not None
    late = [s for s in out if s.t_s > 0.9 + 0.45]
    assert late and all(s.attitude_rpy_rad is None for s in late)
    assert r.report.stale_drops["attitude_rpy_rad"] == len(late)


def test_tlog_without_pv_or_motors_reports_them_missing(tmp_path):
    src = [Sample(t_s=0.1 * k, battery_voltage_v=15.0, battery_current_a=8.0, attitude_rpy_rad=(0, 0, 0))
           for k in range(20)]
    p = write_tlog(tmp_path / "bare.tlog", src)
    r = open_log(p)
    out = list(r.samples())
    assert len(out) == 20 and all(s.pv_current_a is None and s.motor_duty is None for s in out)
    for f in ("pv_current_a", "pv_voltage_v", "motor_duty", "rotor_speed_rad_s", "velocity_ned_m_s"):
        assert f in r.report.fields_missing
    assert "no PV channel" in r.report.fields_missing["pv_current_a"]


def test_truncated_tlog_yields_what_is_readable_and_says_where(tmp_path):
    full = write_tlog(tmp_path / "full.tlog", flight_samples())
    data = full.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 7])  # ends inside a packet
    r = open_log(cut)
    out = list(r.samples())
    n_full = len(list(open_log(full).samples()))
    assert 0 < len(out) < n_full
    rep = r.report
    assert not rep.complete
    assert "truncated" in rep.stop_reason
    assert 0 < rep.bytes_read < rep.file_size_bytes
    assert f"of {rep.file_size_bytes}" in rep.stopped_at


def test_garbage_inside_a_tlog_is_skipped_and_reading_continues(tmp_path):
    data = write_tlog(tmp_path / "a.tlog", flight_samples()).read_bytes()
    mid = len(data) // 2
    rng = random.Random(7)
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(data[:mid] + bytes(rng.getrandbits(8) for _ in range(3000)) + data[mid:])
    r = open_log(bad)
    out = list(r.samples())
    assert out[-1].t_s == pytest.approx(9.9, abs=1e-6)  # read past the garbage to the end
    assert len(out) >= 95
    assert r.report.bad_messages > 0
    assert any("undecodable" in n for n in r.report.notes)


def test_pure_garbage_never_raises(tmp_path):
    rng = random.Random(11)
    blob = bytes(rng.getrandbits(8) for _ in range(20000))
    for name in ("junk.tlog", "junk.bin", "junk.ulg", "junk.csv"):
        p = tmp_path / name
        p.write_bytes(blob)
        try:
            r = open_log(p)
        except LogFormatError as exc:
            assert name in str(exc)  # refused at detection with the file named
            continue
        out = list(r.samples())
        assert len(out) == 0
        assert not r.report.complete or r.report.samples == 0
        assert r.report.stop_reason
    with pytest.raises(LogFormatError, match="unknown log format"):
        p = tmp_path / "junk.dat"
        p.write_bytes(blob)
        detect_format(p)


def test_empty_and_missing_files(tmp_path):
    e = tmp_path / "empty.tlog"
    e.write_bytes(b"")
    with pytest.raises(LogFormatError, match="empty"):
        detect_format(e)
    with pytest.raises(FileNotFoundError):
        open_log(tmp_path / "nope.tlog", fmt="tlog")


# ---------------------------------------------------------------- DataFlash


@needs_bin
def test_public_dataflash_log_reads_battery_attitude_velocity_and_lacks_pv_and_motors():
    r = open_log(SHARED_BIN, motor_count=4)
    out = list(r.samples())
    rep = r.report
    assert detect_format(SHARED_BIN) == "dataflash"
    assert rep.complete, rep.stop_reason
    assert rep.message_counts["CURR"] == 332 and len(out) == 332  # one Sample per CURR (1 Hz)
    assert rep.duration_s == pytest.approx(331.0, abs=1.0)
    first = out[0]
    assert first.battery_voltage_v == pytest.approx(16.40, abs=1e-6)  # CURR.Volt 1640 cV
    assert first.battery_current_a == pytest.approx(2.94, abs=1e-6)   # CURR.Curr 294 cA
    assert 0.9 < first.battery_remaining_frac <= 1.0                   # CurrTot vs BATT_CAPACITY
    assert all(10.0 < s.battery_voltage_v < 17.0 for s in out)
    assert max(s.battery_current_a for s in out) > 15.0                # it flew
    assert sum(1 for s in out if s.attitude_rpy_rad is not None) == len(out)
    assert sum(1 for s in out if s.velocity_ned_m_s is not None) > 300
    for f in ("pv_current_a", "pv_voltage_v", "motor_duty", "rotor_speed_rad_s", "esc_current_a"):
        assert f in rep.fields_missing, f
    assert rep.autopilot == "ardupilot"
    assert rep.params["BATT_CAPACITY"] == pytest.approx(6000.0)
    assert rep.messages_read == 45826


@needs_bin
def test_truncated_dataflash_log(tmp_path):
    data = SHARED_BIN.read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[:700001])
    r = open_log(cut)
    out = list(r.samples())
    assert 100 < len(out) < 332
    assert not r.report.complete
    assert "truncated" in r.report.stop_reason
    assert r.report.bytes_read <= 700001


@needs_bin
def test_garbage_inside_dataflash_is_counted_not_printed(tmp_path, capfd):
    data = SHARED_BIN.read_bytes()
    rng = random.Random(5)
    bad = tmp_path / "bad.bin"
    bad.write_bytes(data[:700001] + bytes(rng.getrandbits(8) for _ in range(2000)) + data[700001:])
    r = open_log(bad)
    out = list(r.samples())
    assert len(out) >= 330
    assert r.report.bad_messages >= 1000
    assert any("garbage" in n for n in r.report.notes)
    assert "bad header" not in capfd.readouterr().err


# ---------------------------------------------------------------- ULog (written here, by the spec)


def _ulog(path: Path, topics: dict[str, tuple[list[tuple[str, str]], list[tuple]]], params=None) -> Path:
    """A minimal ULog v1 file: header, parameters, formats, add-logged and data messages."""
    tsz = {"uint64_t": "Q", "float": "f", "int32_t": "i", "uint8_t": "B", "uint16_t": "H"}
    out = bytearray(b"ULog\x01\x12\x35" + b"\x01" + struct.pack("<Q", 0))

    def msg(kind: str, payload: bytes) -> None:
        out.extend(struct.pack("<HB", len(payload), ord(kind)) + payload)

    msg("B", bytes(8) + bytes(8) + bytes(8 * 3))  # flag bits: none
    for name, val in (params or {}).items():
        key = f"float {name}".encode()
        msg("P", bytes([len(key)]) + key + struct.pack("<f", val))
    for name, (fields, _) in topics.items():
        msg("F", (name + ":" + "".join(f"{t} {n};" for t, n in fields)).encode())
    for mid, name in enumerate(topics):
        msg("A", struct.pack("<BH", 0, mid) + name.encode())
    events = []
    for mid, (name, (fields, rows)) in enumerate(topics.items()):
        fmt = "<" + "".join(tsz[t.split("[")[0]] * (int(t.split("[")[1][:-1]) if "[" in t else 1) for t, _ in fields)
        for row in rows:
            flat = []
            for v in row:
                flat.extend(v if isinstance(v, (list, tuple)) else [v])
            events.append((row[0], mid, struct.pack(fmt, *flat)))
    for ts, mid, body in sorted(events):
        msg("D", struct.pack("<H", mid) + body)
    path.write_bytes(bytes(out))
    return path


def _px4_ulog(path: Path, n: int = 50) -> Path:
    bat = [("uint64_t", "timestamp"), ("float", "voltage_v"), ("float", "current_a"), ("float", "remaining")]
    att = [("uint64_t", "timestamp"), ("float[4]", "q")]
    pos = [("uint64_t", "timestamp"), ("float", "x"), ("float", "y"), ("float", "z"),
           ("float", "vx"), ("float", "vy"), ("float", "vz")]
    yaw = 0.5
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return _ulog(path, {
        "battery_status": (bat, [(1_000_000 + 100_000 * k, 15.0 - 0.01 * k, 9.0, 0.8) for k in range(n)]),
        "vehicle_attitude": (att, [(1_000_000 + 50_000 * k, q) for k in range(2 * n)]),
        "vehicle_local_position": (pos, [(1_000_000 + 100_000 * k + 10, 0.1 * k, 0.0, -5.0, 1.0, 0.0, 0.0)
                                         for k in range(n)]),
    }, params={"MPC_XY_VEL_MAX": 6.0})


def test_ulog_reader(tmp_path):
    p = _px4_ulog(tmp_path / "f.ulg")
    params = {}
    r = open_log(p, on_params=params.update)
    out = list(r.samples())
    assert detect_format(p) == "ulog"
    assert len(out) == 50
    assert out[0].t_s == pytest.approx(1.0)
    assert out[3].battery_voltage_v == pytest.approx(14.97, abs=1e-5)
    assert out[3].battery_current_a == pytest.approx(9.0)
    assert out[3].battery_remaining_frac == pytest.approx(0.8)
    assert out[10].attitude_rpy_rad[2] == pytest.approx(0.5, abs=1e-6)
    assert out[10].velocity_ned_m_s == pytest.approx((1.0, 0.0, 0.0))
    assert params["MPC_XY_VEL_MAX"] == pytest.approx(6.0)
    rep = r.report
    assert rep.autopilot == "px4" and rep.complete
    assert "pv_current_a" in rep.fields_missing and "motor_duty" in rep.fields_missing


def test_truncated_ulog_reads_the_intact_part(tmp_path):
    full = _px4_ulog(tmp_path / "f.ulg")
    data = full.read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[: int(len(data) * 0.6) + 3])
    r = open_log(cut)
    out = list(r.samples())
    assert 5 < len(out) < 50
    assert not r.report.complete
    assert "truncated" in r.report.stop_reason
    assert r.report.bytes_read < r.report.file_size_bytes


# ---------------------------------------------------------------- CSV


def test_plain_csv_documented_columns(tmp_path):
    p = tmp_path / "flight.csv"
    p.write_text(
        "# a comment line\n"
        "t_s,battery_voltage_v,battery_current_a,pv_current_a,motor_duty_0,motor_duty_1,vn_m_s,ve_m_s,vd_m_s,roll_rad,pitch_rad,yaw_rad\n"
        "0.0,15.0,10.0,2.0,0.5,0.6,1.0,0.0,0.0,0.0,0.0,0.1\n"
        "0.5,14.9,,2.1,0.5,0.6,1.0,0.0,0.0,0.0,0.0,0.1\n"
        "1.0,14.8,nan,2.2,0.5,0.6,1.0,0.0,0.0,0.0,0.0,0.1\n"
        "1.5,14.7,10.5,2.2,0.5,0.6,1.0,0.0\n")  # truncated last row
    r = open_log(p)
    out = list(r.samples())
    assert detect_format(p) == "csv"
    assert [s.t_s for s in out] == [0.0, 0.5, 1.0]
    assert out[0].motor_duty == (0.5, 0.6)
    assert out[0].velocity_ned_m_s == (1.0, 0.0, 0.0)
    assert out[1].battery_current_a is None                   # empty cell: not reported
    assert math.isnan(out[2].battery_current_a)               # nan kept: bad data stays visible
    rep = r.report
    assert not rep.complete and "line 6" in rep.stop_reason
    assert "irradiance_w_m2" in rep.fields_missing and "pv_current_a" not in rep.fields_missing


def test_csv_without_time_column_is_refused_with_reason(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("time,battery_voltage_v\n0,15\n")
    r = open_log(p, fmt="csv")
    assert list(r.samples()) == []
    assert "no time column" in r.report.stop_reason


def test_truth_log_columns_by_name(tmp_path):
    p = tmp_path / "truth.csv"
    p.write_text("t_s,true_pv_current_a,meas_pv_current_a,battery_voltage_v,battery_current_a,irradiance_w_m2\n"
                 "0.0,3.0,2.9,15.0,9.0,800\n0.1,3.1,3.0,15.0,9.1,810\n")
    assert detect_format(p) == "truth"
    r = open_log(p)
    out = list(r.samples())
    assert out[1].pv_current_a == pytest.approx(3.0)  # the measured column, not the true one
    assert out[1].irradiance_w_m2 == pytest.approx(810)
    assert r.report.format == "truth"


def test_find_logs(tmp_path):
    write_tlog(tmp_path / "a.tlog", flight_samples(n=3))
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.csv").write_text("t_s,battery_voltage_v\n0,1\n")
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in find_logs(tmp_path)] == ["a.tlog", "b.csv"]


# ---------------------------------------------------------------- a real sim_hil run through its MAVLink endpoint


@pytest.fixture(scope="module")
def sim_logs(tmp_path_factory):
    from replay_fixtures import sim_flight_logs

    return sim_flight_logs(tmp_path_factory.mktemp("sim"), duration_s=20.0)


def test_sim_hil_tlog_matches_its_truth_log(sim_logs):
    tlog, truth = sim_logs
    r = open_log(tlog, motor_count=4)
    out = list(r.samples())
    rep = r.report
    assert rep.complete and rep.autopilot == "px4"
    assert 90 <= len(out) <= 101  # SYS_STATUS / BATTERY_STATUS at 5 Hz merge into one Sample per tick
    for f in ("battery_voltage_v", "battery_current_a", "pv_current_a", "pv_voltage_v", "motor_duty",
              "rotor_speed_rad_s", "attitude_rpy_rad", "velocity_ned_m_s"):
        assert f in rep.fields_present, f
    tr = list(open_log(truth, motor_count=4, min_interval_s=1e-9).samples())  # every simulation step
    assert open_log(truth).format == "truth"
    by_t = {round(s.t_s, 3): s for s in tr}
    checked = 0
    for s in out:
        ref = by_t.get(round(s.t_s, 3))  # the endpoint stamps the tlog with simulation time
        if ref is None:
            continue
        checked += 1
        # the tlog carries the measured values (sensor noise, mV / cA quantization): close to the truth
        assert s.battery_voltage_v == pytest.approx(ref.battery_voltage_v, abs=0.2)
        assert s.pv_current_a == pytest.approx(ref.pv_current_a, abs=0.5)
    assert checked >= len(out) - 2


# ---------------------------------------------------------------- a modern DataFlash log, written here by the format spec

_DF_STRUCT = {"b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "Q": "Q", "n": "4s",
              "N": "16s", "Z": "64s", "c": "h", "C": "H"}


def _dataflash(path: Path, n: int = 30, motors: int = 4) -> Path:
    """FMT records then BAT / MPPT / RCOU / ESC / ATT / XKF1 / PARM at 10 Hz (ArduPilot 4.x layouts)."""
    fmts = {
        "PARM": (64, "QNf", "TimeUS,Name,Value"),
        "BAT": (65, "QBffffB", "TimeUS,Instance,Volt,VoltR,Curr,CurrTot,RemPct"),
        "MPPT": (66, "QBHBbffffff", "TimeUS,Inst,SN,F,Temp,InV,InC,InP,OutV,OutC,OutP"),
        "RCOU": (67, "QHHHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6,C7,C8"),
        "ESC": (68, "QBiff", "TimeUS,Instance,RPM,Volt,Curr"),
        "ATT": (69, "QccccCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw"),
        "XKF1": (70, "QBccCfffffff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD"),
    }
    out = bytearray()

    def rec(mtype: int, fmt: str, *vals) -> None:
        out.extend(b"\xa3\x95" + bytes([mtype]) + struct.pack("<" + "".join(_DF_STRUCT[c] for c in fmt), *vals))

    for name, (tid, fmt, cols) in fmts.items():
        length = 3 + struct.calcsize("<" + "".join(_DF_STRUCT[c] for c in fmt))
        rec(128, "BBnNZ", tid, length, name.encode(), fmt.encode(), cols.encode())
    rec(64, "QNf", 1000, b"BATT_CAPACITY", 5000.0)
    rec(64, "QNf", 1000, b"WPNAV_SPEED", 500.0)
    for k in range(n):
        us = 10_000_000 + 100_000 * k
        rec(69, "QccccCC", us, 0, 150, 0, -250, 9000, 9000)             # roll 1.5 deg, pitch -2.5, yaw 90
        rec(70, "QBccCfffffff", us + 10, 0, 150, -250, 9000, 2.0, 0.5, -0.1, 0.0, 0.2 * k, 0.0, -10.0)
        rec(70, "QBccCfffffff", us + 11, 1, 0, 0, 0, 99.0, 99.0, 99.0, 0.0, 99.0, 99.0, 99.0)  # core 1: ignored
        rec(67, "QHHHHHHHH", us + 20, 1500, 1510, 1520, 1530, 1000, 1000, 0, 0)
        for i in range(motors):
            rec(68, "QBiff", us + 30 + i, i, 6000 + 100 * i, 15.0, 3.0 + i)
        rec(66, "QBHBbffffff", us + 40, 0, 7, 0, 30, 18.0, 2.0, 36.0, 15.0, 2.2, 33.0)
        rec(65, "QBffffB", us + 50, 0, 15.1, 15.2, 12.5, 100.0 + k, 80)
        rec(65, "QBffffB", us + 51, 1, 11.0, 11.0, 99.0, 0.0, 10)       # a second battery: not the main one
    path.write_bytes(bytes(out))
    return path


def test_modern_dataflash_bat_mppt_rcou_esc_xkf1(tmp_path):
    p = _dataflash(tmp_path / "ap4.bin")
    params = {}
    r = open_log(p, motor_count=4, on_params=params.update)
    out = list(r.samples())
    rep = r.report
    assert rep.complete, rep.stop_reason
    assert len(out) == 30
    s = out[-1]
    assert s.t_s == pytest.approx(10.0 + 2.9 + 50e-6)
    assert s.battery_voltage_v == pytest.approx(15.1, abs=1e-5) and s.battery_current_a == pytest.approx(12.5)
    assert s.battery_remaining_frac == pytest.approx(0.80)
    assert s.pv_voltage_v == pytest.approx(18.0) and s.pv_current_a == pytest.approx(2.2)  # MPPT OutC into the bus
    assert s.motor_duty == pytest.approx((0.5, 0.51, 0.52, 0.53))
    assert s.rotor_speed_rad_s == pytest.approx(tuple((6000 + 100 * i) * 2 * math.pi / 60 for i in range(4)))
    assert s.esc_current_a == pytest.approx((3.0, 4.0, 5.0, 6.0))
    assert s.attitude_rpy_rad == pytest.approx((math.radians(1.5), math.radians(-2.5), math.radians(90.0)))
    assert s.velocity_ned_m_s == pytest.approx((2.0, 0.5, -0.1), abs=1e-6)   # EKF core 0 only
    assert s.position_ned_m == pytest.approx((0.2 * 29, 0.0, -10.0), abs=1e-5)
    assert params == {"BATT_CAPACITY": 5000.0, "WPNAV_SPEED": 500.0}
    assert set(rep.fields_missing) == {"airspeed_m_s", "irradiance_w_m2"}
    assert rep.sources["pv_current_a"] == ["MPPT"] and rep.sources["battery_voltage_v"] == ["BAT"]
