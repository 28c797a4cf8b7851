"""Log fuzzer over every reader, and the five measured reader faults of issue 16 (item 5).

Small logs are written here (tlog with pymavlink's MAVLink 2 encoder through
``TlogWriter``, DataFlash and ULog by their format specs with the writers of
``tests/test_logs.py``, CSV as text); the public logs in ../shared/data are
fuzzed too when present.  Every case is seeded, so a failure names its seed
and mutation and reproduces exactly.

Invariants checked on every case:
  * no exception other than the readers' documented ``LogFormatError`` (at open);
  * no hang: each case has a deadline (SIGALRM);
  * log time finite and non-decreasing; every value finite, NaN, or None, and
    inside ``PLAUSIBLE_RANGE``; ``report.samples`` equals the Samples yielded;
  * samples kept >= what an ideal resynchronisation would keep, minus a small
    tolerance: damage at byte b never loses what the prefix before b gives, and
    a local damage (one flipped timestamp bit, a clock step, inserted junk, one
    flipped byte) in the tlog, DataFlash and CSV readers costs at most a couple
    of Samples.

The CI run is about 180 cases in a few seconds; ``FLIGHTSW_FAULT_FULL=1`` runs
about 4,400 (about a minute).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import struct
import time
from pathlib import Path

import pytest

from flightsw.adapters.logs import LogFormatError, detect_format, open_log
from flightsw.adapters.logs.base import PLAUSIBLE_RANGE, SAMPLE_FIELDS
from flightsw.adapters.logs.tlog import TlogWriter
from flightsw.records import Sample
from test_logs import _dataflash, _px4_ulog, flight_samples

CAMPAIGN = ('tracebacks', 'hangs', 'nan')  # checked invariants: tests/fault/conftest.py

FULL = os.environ.get("FLIGHTSW_FAULT_FULL") == "1"
SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"
REAL_LOGS = sorted(p for p in SHARED.glob("*") if p.suffix in (".bin", ".ulg")) if SHARED.is_dir() else []
CASE_DEADLINE_S = 20
N = 21  # Samples in the small logs (the measurements used 21)


# ---------------------------------------------------------------- helpers


@contextlib.contextmanager
def deadline(seconds: int, what: str):
    """Fail (not hang) when the body runs longer than ``seconds``."""
    def expired(signum, frame):
        raise TimeoutError(f"hang: {what} still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def read(path: Path, what: str = ""):
    """(Samples, report) or (None, error text) when open_log refused the file with LogFormatError."""
    with deadline(CASE_DEADLINE_S, what or str(path)):
        try:
            r = open_log(path, motor_count=4)
        except LogFormatError as exc:
            return None, str(exc)
        out = list(r.samples())
    check_invariants(out, r.report, what)
    return out, r.report


def check_invariants(out: list[Sample], rep, what: str) -> None:
    assert rep.samples == len(out), what
    assert rep.stop_reason, what
    prev = -math.inf
    for s in out:
        assert math.isfinite(s.t_s) and s.t_s >= prev, f"{what}: log time {s.t_s} after {prev}"
        prev = s.t_s
        for name in SAMPLE_FIELDS:
            v = getattr(s, name)
            if v is None:
                continue
            lo, hi = PLAUSIBLE_RANGE[name]
            for x in (v if isinstance(v, tuple) else (v,)):
                assert math.isnan(x) or lo <= x <= hi, f"{what}: {name} = {x!r} passed the reader"


def tlog_bytes(tmp: Path, n: int = N, *, step_after_s: float | None = None, step_s: float = 0.0,
               junk_value: float | None = None) -> bytes:
    """A PX4-like .tlog of ``n`` Samples at 10 Hz (a clock step of ``step_s`` after ``step_after_s``)."""
    p = tmp / "gen.tlog"
    with TlogWriter(p) as w:
        w.write_params({"MPC_XY_VEL_MAX": 5.0})
        for s in flight_samples(n=n):
            if step_after_s is not None and s.t_s > step_after_s:
                w.t0_unix_s = 1_700_000_000.0 + step_s
            if junk_value is not None and abs(s.t_s - 1.0) < 1e-9:
                m = w._m
                w.write_message(m.MAVLink_named_value_float_message(0, b"PV_I", junk_value), s.t_s)
                w.write_message(m.MAVLink_attitude_message(0, junk_value, 0.0, 0.0, 0.0, 0.0, 0.0), s.t_s)
            w.write_sample(s)
    return p.read_bytes()


def tlog_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, length, msgid) of each record of a clean tlog."""
    out, ofs = [], 0
    while ofs + 9 < len(data):
        plen = data[ofs + 9]
        flen = 12 + plen + (13 if data[ofs + 10] & 1 else 0)
        msgid = data[ofs + 15] | (data[ofs + 16] << 8) | (data[ofs + 17] << 16)
        out.append((ofs, 8 + flen, msgid))
        ofs += 8 + flen
    return out


def csv_text(n: int = N, *, bad_row: int | None = None, value: str = "1e308") -> str:
    rows = ["t_s,battery_voltage_v,battery_current_a,pv_current_a,roll_rad,pitch_rad,yaw_rad"]
    for k in range(n):
        v = value if k == bad_row else f"{15.2 - 0.01 * k:.3f}"
        rows.append(f"{0.1 * k:.1f},{v},{10.0 + 0.1 * k:.2f},2.5,0.01,0.02,0.3")
    return "\n".join(rows) + "\n"


def write(tmp: Path, name: str, data: bytes) -> Path:
    p = tmp / name
    p.write_bytes(data)
    return p


def kept(path: Path, what: str = "") -> int:
    out, _ = read(path, what)
    return 0 if out is None else len(out)


# ---------------------------------------------------------------- the five measured faults (each failed before)


def test_flipped_bit_in_the_first_tlog_timestamp_costs_at_most_one_sample(tmp_path):
    data = bytearray(tlog_bytes(tmp_path))
    for bit in (0x10, 0x01):  # bit 60 / 56 of the microseconds: years away; then bit 20
        bad = bytearray(data)
        bad[0] ^= bit
        out, rep = read(write(tmp_path, "flip.tlog", bytes(bad)))
        assert len(out) >= N - 1, (len(out), rep.stop_reason)  # was 0 of 21
        assert out[0].t_s == pytest.approx(0.0, abs=0.2) and out[-1].t_s == pytest.approx(2.0, abs=0.2)
        assert rep.timestamps_repaired == 1 and rep.segments == 1 and rep.complete
    bad = bytearray(data)
    bad[5] ^= 0x10  # bit 20: the first record 1.05 s early, as plausible as a real pause: kept as one
    out, rep = read(write(tmp_path, "flip20.tlog", bytes(bad)))
    assert len(out) >= N - 1 and out[-1].t_s - out[0].t_s == pytest.approx(2.0, abs=0.2)


@pytest.mark.parametrize("step_s", [4 * 86400.0, -4 * 86400.0, -3600.0])
def test_clock_step_mid_tlog_splits_it_into_two_segments_and_keeps_every_sample(tmp_path, step_s):
    p = write(tmp_path, "step.tlog", tlog_bytes(tmp_path, step_after_s=1.0, step_s=step_s))
    out, rep = read(p)
    assert len(out) == N  # a 4-day step kept 11 of 21 (the issue measured 3 of 21 on its log)
    assert rep.segments == 2 and len(rep.clock_steps) == 1
    step = rep.clock_steps[0]
    assert step["step_s"] == pytest.approx(step_s, abs=0.2)
    assert 0 < step["spliced_gap_s"] < 0.2  # recording went on: the step is not a gap
    assert step["at_s"] == pytest.approx(1.0, abs=0.15)
    # log time stays continuous across the step: the replay sees the flight as the vehicle flew it
    assert [round(s.t_s, 1) for s in out] == pytest.approx([round(0.1 * k, 1) for k in range(N)], abs=0.11)
    assert any("clock step" in n for n in rep.notes)


def test_a_real_gap_in_a_tlog_stays_a_gap(tmp_path):
    p = write(tmp_path, "gap.tlog", tlog_bytes(tmp_path, step_after_s=1.0, step_s=120.0))
    out, rep = read(p)
    assert len(out) == N and rep.segments == 1
    assert out[-1].t_s == pytest.approx(122.0, abs=1e-3)


def test_csv_with_a_utf8_bom_reads(tmp_path):
    p = write(tmp_path, "bom.csv", b"\xef\xbb\xbf" + csv_text().encode())
    assert detect_format(p) == "csv"  # was "unknown format"
    out, rep = read(p)
    assert len(out) == N and rep.complete
    assert out[3].battery_voltage_v == pytest.approx(15.17)


def test_one_bad_byte_in_a_csv_skips_its_row_only(tmp_path):
    data = bytearray(csv_text().encode())
    line5 = data.index(b"\n0.4,") + 3
    data[line5] = 0xFF  # not UTF-8
    p = write(tmp_path, "byte.csv", bytes(data))
    out, rep = read(p)  # was LogFormatError: the whole CSV lost
    assert len(out) == N - 1
    assert rep.skipped == {"lines that are not UTF-8 text": 1} and rep.bad_messages == 1
    assert 0.4 not in [round(s.t_s, 1) for s in out]


def test_a_1e308_volt_row_is_masked_and_the_replay_writes_plots_and_summary(tmp_path):
    from flightsw.cli import main as cli_main

    p = write(tmp_path, "huge.csv", csv_text(bad_row=10).encode())
    o = tmp_path / "out"
    assert cli_main(["replay", str(p), "--vehicle", "brunel-quadrotor", "--out", str(o), "--png"]) == 0  # was 1, no summary
    out, rep = read(p)
    assert len(out) == N and math.isnan(out[10].battery_voltage_v)
    assert rep.masked_values == {"battery_voltage_v": 1}
    s = json.loads((o / "summary.json").read_text())
    assert s["samples"] == N and s["masked_values"] == {"battery_voltage_v": 1}
    for png in ("pc.png", "pg_ipv.png", "pnon_ouq.png", "battery.png", "decisions.png"):
        assert (o / png).stat().st_size > 1000, png
    assert (o / "summary.md").exists() and (o / "report.html").exists()


def test_plots_survive_absurd_columns_the_reader_did_not_mask(tmp_path):
    """The plots must not rely on the readers: feed them 1e308, inf and NaN straight."""
    from flightsw.replay import ReplayOptions, replay_log, write_outputs

    res = replay_log(write(tmp_path, "ok.csv", csv_text().encode()), "brunel-quadrotor",
                     options=ReplayOptions())
    for col in ("battery_voltage_v", "battery_power_w", "pc_w", "pc_std_w", "pg_w", "pnon", "upper_bound"):
        vals = res.columns[col]
        vals[3], vals[4], vals[5] = 1e308, math.inf, -1e308
    files = write_outputs(res, tmp_path / "o", png=True)
    assert "report.html" in files
    assert {"pc.png", "pg_ipv.png", "pnon_ouq.png", "battery.png", "decisions.png"} <= set(files)
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["steps"] == N
    assert not any("not drawn" in n for n in res.summary.get("notes", []))


def test_absurd_values_in_a_tlog_are_masked_not_believed(tmp_path):
    p = write(tmp_path, "junk.tlog", tlog_bytes(tmp_path, junk_value=1e30))
    out, rep = read(p)
    assert len(out) == N
    assert rep.masked_values.get("pv_current_a") == 1 and rep.masked_values.get("attitude_rpy_rad") == 1


# ---------------------------------------------------------------- the fuzzer


def _flip(rng, data: bytes, lo: int = 0, k: int = 1) -> tuple[bytes, int]:
    b = bytearray(data)
    first = len(b)
    for _ in range(k):
        i = rng.randrange(lo, len(b))
        b[i] ^= 1 << rng.randrange(8)
        first = min(first, i)
    return bytes(b), first


def mutate(rng: random.Random, data: bytes, lo: int = 0) -> tuple[str, bytes, int]:
    """(what, mutated bytes, first damaged byte); ``lo``: leave the bytes before it alone."""
    kind = rng.choice(["flip", "flips", "truncate", "junk", "duplicate", "delete", "zeros"])
    n = len(data)
    i = rng.randrange(lo, n)
    if kind == "flip":
        out, i = _flip(rng, data, lo)
    elif kind == "flips":
        out, i = _flip(rng, data, lo, k=rng.randint(2, 8))
    elif kind == "truncate":
        out = data[:i]
    elif kind == "junk":
        out = data[:i] + bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 600))) + data[i:]
    elif kind == "duplicate":
        j = min(n, i + rng.randint(1, 2000))
        out = data[:j] + data[i:j] + data[j:]
    elif kind == "delete":
        j = min(n, i + rng.randint(1, 300))
        out = data[:i] + data[j:]
    else:
        j = min(n, i + rng.randint(1, 300))
        out = data[:i] + b"\x00" * (j - i) + data[j:]
    return f"{kind}@{i}", out, i


def _fuzz(tmp: Path, name: str, clean: bytes, cases: int, seed: int, *, lo: int = 0, local_tol: int | None = None):
    """Fuzz one clean log; returns the number of cases run."""
    base = read(write(tmp, name, clean), name)[0]
    assert base, f"{name}: the clean log must read"
    n_clean = len(base)
    for case in range(cases):
        rng = random.Random(seed * 100_003 + case)
        what, data, at = mutate(rng, clean, lo)
        label = f"{name} seed={seed} case={case} {what}"
        p = write(tmp, "fuzz-" + name, data)
        t0 = time.perf_counter()
        out, rep = read(p, label)
        assert time.perf_counter() - t0 < CASE_DEADLINE_S, label
        got = 0 if out is None else len(out)
        # never lose what comes before the damage (an ideal reader keeps the prefix)
        prefix = kept(write(tmp, "prefix-" + name, clean[:at]), label + " prefix")
        assert got >= prefix - 1, f"{label}: kept {got}, the prefix before the damage gives {prefix}"
        if local_tol is not None and what.split("@")[0] in ("flip", "junk", "zeros", "delete"):
            # a local damage costs a few Samples, not the rest of the log
            lost_span = 1 if what.startswith(("flip", "junk")) else math.ceil(len(clean) and (300 / len(clean)) * n_clean)
            assert got >= n_clean - local_tol - lost_span, f"{label}: kept {got} of {n_clean}"
    return cases


CI_CASES = 200 if FULL else 12


@pytest.mark.parametrize("seed", [1, 2] if not FULL else list(range(1, 6)))
def test_fuzz_tlog(tmp_path, seed):
    clean = tlog_bytes(tmp_path)
    _fuzz(tmp_path, "f.tlog", clean, CI_CASES, seed, local_tol=2)


@pytest.mark.parametrize("seed", [1, 2] if not FULL else list(range(1, 6)))
def test_fuzz_dataflash(tmp_path, seed):
    clean = _dataflash(tmp_path / "src.bin", n=N).read_bytes()
    fmt_end = clean.rfind(b"\xa3\x95\x80") + 89  # FMT records: a damaged format costs its whole type
    _fuzz(tmp_path, "f.bin", clean, CI_CASES, seed, lo=fmt_end, local_tol=2)


@pytest.mark.parametrize("seed", [1, 2] if not FULL else list(range(1, 6)))
def test_fuzz_csv(tmp_path, seed):
    clean = csv_text().encode()
    header_end = clean.index(b"\n") + 1
    _fuzz(tmp_path, "f.csv", clean, CI_CASES, seed, lo=header_end, local_tol=2)


@pytest.mark.parametrize("seed", [1] if not FULL else list(range(1, 6)))
def test_fuzz_ulog(tmp_path, seed):
    clean = _px4_ulog(tmp_path / "src.ulg", n=N).read_bytes()
    _fuzz(tmp_path, "f.ulg", clean, CI_CASES, seed, lo=clean.index(b"D"))


def test_fuzz_timestamps_of_tlog_records(tmp_path):
    """One flipped timestamp bit, in any record, any bit: at most one Sample lost."""
    clean = tlog_bytes(tmp_path)
    recs = tlog_records(clean)
    rng = random.Random(16)
    for case in range(200 if FULL else 25):
        ofs, _, msgid = rng.choice(recs)
        bit = rng.randrange(64)
        b = bytearray(clean)
        b[ofs + 7 - bit // 8] ^= 1 << (bit % 8)
        label = f"timestamp bit {bit} of record at {ofs} (msgid {msgid})"
        out, rep = read(write(tmp_path, "ts.tlog", bytes(b)), label)
        assert len(out) >= N - 1, f"{label}: kept {len(out)} of {N}"
        assert out[-1].t_s <= 2.0 + 1.1, label  # a bad timestamp does not stretch the log


@pytest.mark.parametrize("kind", ["csv", "tlog"])
def test_fuzz_clock_steps_both_ways(tmp_path, kind):
    rng = random.Random(7)
    for case in range(30 if FULL else 6):
        step = rng.choice([-1, 1]) * 10 ** rng.uniform(3.7, 9)  # 1.4 h .. 30 years, either way
        after = rng.choice([0.35, 1.0, 1.65])
        if kind == "tlog":
            p = write(tmp_path, "s.tlog", tlog_bytes(tmp_path, step_after_s=after, step_s=step))
        else:
            lines = csv_text().splitlines()
            shifted = [lines[0]] + [
                (f"{float(ln.split(',')[0]) + step:.6f}," + ln.split(",", 1)[1]) if float(ln.split(",")[0]) > after
                else ln for ln in lines[1:]]
            p = write(tmp_path, "s.csv", ("\n".join(shifted) + "\n").encode())
        label = f"{kind} step {step:+.4g} s after {after} s"
        out, rep = read(p, label)
        assert len(out) >= N - 1, f"{label}: kept {len(out)}"
        assert rep.segments == 2, f"{label}: {rep.clock_steps}"
        assert out[-1].t_s - out[0].t_s == pytest.approx(2.0, abs=0.25), label


@pytest.mark.skipif(not REAL_LOGS, reason=f"public logs not present in {SHARED}")
@pytest.mark.parametrize("log", REAL_LOGS, ids=lambda p: p.name)
def test_fuzz_public_logs(tmp_path, log):
    clean = log.read_bytes()
    rng = random.Random(log.name)
    cases = 25 if FULL else 2
    base = read(log, log.name)[0]
    for case in range(cases):
        what, data, at = mutate(rng, clean, lo=min(len(clean) - 1, 20_000))  # past the formats / definitions
        label = f"{log.name} case={case} {what}"
        out, rep = read(write(tmp_path, log.name, data), label)
        got = 0 if out is None else len(out)
        if what.startswith(("flip", "junk", "zeros")):
            # nothing after a local damage is lost wholesale
            assert got >= 0.9 * len(base) - 3, f"{label}: kept {got} of {len(base)}"


def test_huge_and_non_finite_values_never_reach_the_samples(tmp_path):
    rows = csv_text().splitlines()
    rng = random.Random(3)
    for value in ("1e308", "-1e308", "inf", "-inf", "1e309", "nan", "3.4e38", "65535"):
        k = rng.randrange(1, len(rows))
        cells = rows[k].split(",")
        cells[rng.randrange(1, len(cells))] = value
        rows[k] = ",".join(cells)
    out, rep = read(write(tmp_path, "v.csv", ("\n".join(rows) + "\n").encode()), "values")
    assert len(out) == N
    assert sum(rep.masked_values.values()) >= 6
