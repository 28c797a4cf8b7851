"""The fault campaign's table (``make fault``; also printed after any run that includes tests/fault).

Each test module of the campaign names the invariants it checks in
``CAMPAIGN`` (a tuple of the column names below).  A failed test counts
against every invariant its module checks, so the table can only show 0 when
every check passed; a column a module does not check shows "-".  Cases are
the test items run plus what a test adds through the ``fault_cases`` fixture
(Hypothesis examples, fuzzed files, kill trials).
"""
from __future__ import annotations

import collections

import pytest

COLUMNS = ("tracebacks", "hangs", "out_of_bounds_writes", "nan", "lost_journal_records")
_cases: collections.Counter = collections.Counter()
_failed: collections.Counter = collections.Counter()
_checks: dict[str, tuple[str, ...]] = {}


@pytest.fixture
def fault_cases(request):
    """``fault_cases(n)``: this test tried n hostile cases (default: the test item counts as one)."""
    mod = request.module.__name__.rsplit(".", 1)[-1]

    def add(n: int) -> None:
        _cases[mod] += max(0, int(n) - 1)

    return add


def pytest_runtest_logreport(report):
    if report.when != "call" and not (report.when == "setup" and report.failed):
        return
    path = report.nodeid.split("::", 1)[0]
    if "/fault/" not in "/" + path:
        return
    mod = path.rsplit("/", 1)[-1].removesuffix(".py")
    if report.when == "call" and not report.skipped:
        _cases[mod] += 1
    if report.failed:
        _failed[mod] += 1


def pytest_collection_modifyitems(items):
    for it in items:
        m = it.module
        if m is not None and "/fault/" in str(getattr(m, "__file__", "")):
            _checks[m.__name__.rsplit(".", 1)[-1]] = tuple(getattr(m, "CAMPAIGN", ()))


def pytest_terminal_summary(terminalreporter):
    if not _cases and not _failed:
        return
    tr = terminalreporter
    w = max(len(m) for m in list(_checks) + ["total"]) + 2
    tr.write_sep("=", "fault campaign")
    tr.write_line("module".ljust(w) + "cases".rjust(7) + "".join(c.rjust(len(c) + 2) for c in COLUMNS))
    totals = collections.Counter()
    for mod in sorted(_checks):
        row = mod.ljust(w) + str(_cases[mod]).rjust(7)
        totals["cases"] += _cases[mod]
        for c in COLUMNS:
            if c in _checks[mod]:
                row += str(_failed[mod]).rjust(len(c) + 2)
                totals[c] += _failed[mod]
            else:
                row += "-".rjust(len(c) + 2)
        tr.write_line(row)
    tr.write_line("total".ljust(w) + str(totals["cases"]).rjust(7)
                  + "".join(str(totals[c]).rjust(len(c) + 2) for c in COLUMNS))
