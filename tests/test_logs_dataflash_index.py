"""The DataFlash .bin index from pymavlink's compiled indexer (a clean file) is the resync indexer's own (issue 18).

The reader indexes a clean file with dfindexer (several times cheaper than the resync walk in Python) and a
damaged one with the resync walk: on every file here, clean or damaged, the index (offsets, counts, formats
with their units and multipliers, what was skipped) must be the one the resync walk gives, and dfindexer's
own prints of bad headers must not reach the console.
"""
from __future__ import annotations

import contextlib
import io
import random
import struct
from pathlib import Path

import pytest

from flightsw.adapters.logs import dataflash

pytest.importorskip("pymavlink.dfindexer")
from pymavlink import dfindexer  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "arducopter-3.1.3-2014-10-18.bin"
_S = {"Q": "Q", "B": "B", "b": "b", "H": "H", "f": "f", "d": "d", "n": "4s", "N": "16s", "Z": "64s", "c": "h"}


def _rec(mtype: int, fmt: str, *vals) -> bytes:
    return b"\xa3\x95" + bytes([mtype]) + struct.pack("<" + "".join(_S[c] for c in fmt), *vals)


def _fmt(tid: int, name: str, fmt: str, cols: str) -> bytes:
    length = 3 + struct.calcsize("<" + "".join(_S[c] for c in fmt))
    return _rec(128, "BBnNZ", tid, length, name.encode(), fmt.encode(), cols.encode())


def modern_log(n: int = 40) -> bytes:
    """FMT, UNIT, MULT, FMTU (units and multipliers of BAT), then BAT / ATT / PARM records."""
    out = _fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")
    out += _fmt(64, "PARM", "QNf", "TimeUS,Name,Value") + _fmt(65, "BAT", "QBfffc", "TimeUS,Instance,Volt,Curr,CurrTot,Temp")
    out += _fmt(69, "ATT", "Qcc", "TimeUS,Roll,Pitch")
    out += _fmt(71, "UNIT", "QbZ", "TimeUS,Id,Label") + _fmt(72, "MULT", "Qbd", "TimeUS,Id,Mult")
    out += _fmt(73, "FMTU", "QBNN", "TimeUS,FmtType,UnitIds,MultIds")
    out += _rec(71, "QbZ", 0, ord("v"), b"V") + _rec(71, "QbZ", 0, ord("A"), b"A")
    out += _rec(72, "Qbd", 0, ord("B"), 0.01) + _rec(72, "Qbd", 0, ord("F"), 1e-6) + _rec(72, "Qbd", 0, ord("-"), 0.0)
    out += _rec(73, "QBNN", 0, 65, b"s#vAa", b"F----B") + _rec(73, "QBNN", 0, 69, b"sdd", b"FBB")
    out += _rec(64, "QNf", 1000, b"BATT_CAPACITY", 5000.0)
    for k in range(n):
        us = 1_000_000 + 100_000 * k
        out += _rec(69, "Qcc", us, 150, -250) + _rec(65, "QBfffc", us + 50, 0, 15.1, 12.5, 100.0 + k, 2512)
    return out


def _state(path: Path, fast: bool, monkeypatch):
    used = []
    real = dataflash._clean_index

    def spy(df, m):
        r = real(df, m) if fast else False
        used.append(r)
        return r

    monkeypatch.setattr(dataflash, "_clean_index", spy)
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        df = dataflash._resync_reader_class()(str(path))
    monkeypatch.setattr(dataflash, "_clean_index", real)
    fm = {k: (f.name, f.len, f.format, f.columns, f.msg_struct, list(getattr(f, "msg_mults", []) or []),
              getattr(f, "units", None)) for k, f in df.formats.items()}
    st = {"offsets": [list(o) for o in df.offsets], "counts": list(df.counts), "count": df._count, "formats": fm,
          "name_to_id": dict(df.name_to_id), "id_to_name": dict(df.id_to_name),
          "skipped": dict(df.resync_skipped), "resyncs": df.resync_count, "first": df.resync_first,
          "units": dict(df.unit_lookup), "mults": dict(df.mult_lookup), "messages": sorted(df.messages),
          "params": dict(df.params)}
    df.close()
    return st, used == [True]


def _variants(src: bytes, seed: int = 5):
    rng = random.Random(seed)
    yield "clean", src, True
    yield "padded 0xFF x100", src + b"\xff" * 100, True
    yield "padded 0x00 x2", src + b"\x00\x00", True
    yield "padded 0x00 x300 (garbage, not padding)", src + b"\x00" * 300, False
    yield "a header at the end", src + b"\xa3\x95", False
    for i in range(4):
        yield f"cut {i}", src[: rng.randrange(3, len(src))], None
    for i in range(4):
        b = bytearray(src)
        for _ in range(rng.choice([1, 3, 10])):
            b[rng.randrange(len(b))] = rng.randrange(256)
        yield f"flipped {i}", bytes(b), None
    for i in range(3):
        j = rng.randrange(len(src))
        yield f"junk {i}", src[:j] + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))) + src[j:], False


def _sources():
    yield "modern", modern_log()
    if REAL.is_file():
        yield "arducopter-3.1.3", REAL.read_bytes()


@pytest.mark.parametrize("name,src", list(_sources()), ids=[n for n, _ in _sources()])
def test_dfindexer_index_is_the_resync_indexers_on_clean_and_damaged_files(name, src, tmp_path, monkeypatch):
    fast_used = 0
    clean = None
    for label, data, expect_fast in _variants(src):
        p = tmp_path / "v.bin"
        p.write_bytes(data)
        slow, _ = _state(p, False, monkeypatch)
        fast, was_fast = _state(p, True, monkeypatch)
        diff = [k for k in slow if slow[k] != fast[k]]
        assert not diff, f"{name}, {label}: the dfindexer index differs from the resync walk in {diff}"
        if expect_fast is not None:
            assert was_fast == expect_fast, f"{name}, {label}: dfindexer path taken {was_fast}, expected {expect_fast}"
        fast_used += was_fast
        clean = fast if clean is None else clean
    assert fast_used >= 3
    if name == "modern":  # the units and multipliers of FMTU applied on the dfindexer path too
        assert clean["units"] and clean["mults"] and clean["formats"][65][5][5] == 0.01  # BAT.Temp in centi-degrees


def test_dfindexer_bad_header_prints_do_not_reach_the_console(tmp_path, capfd):
    rng = random.Random(1)
    data = modern_log(400)
    data = data[:9001] + bytes(rng.randrange(256) for _ in range(30)) + data[9001:]  # 30 bytes of garbage
    p = tmp_path / "junk.bin"
    p.write_bytes(data)
    import mmap

    with open(p, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        with memoryview(mm) as mv:
            dfindexer.build_offsets(mv, 0x80, 89, 3, 4, 0xA3, 0x95)
    assert "bad header" in capfd.readouterr().err  # dfindexer itself prints on this file...
    r = dataflash.DataflashReader(p)
    list(r.samples())
    out = capfd.readouterr()
    assert "bad header" not in out.err and "bad header" not in out.out  # ...the reader does not
    assert any("garbage" in k for k in r.report.skipped)  # counted by the resync indexer instead
