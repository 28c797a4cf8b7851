"""The replay report opened in a real browser (issue 18): every real log's report.html and the fleet
index.html, as a folder replay of ../shared/data writes them, loaded in headless Chromium (Debian's
package; ``make test`` installs it when it is missing and it can).  Each page records its own script
errors and what BokehJS drew on ``<html>`` (``data-js-errors``, ``data-bokeh-plots``,
``data-bokeh-plots-drawn``); the test reads them from the DOM Chromium dumps.

Skipped only when the real logs folder is missing or Chromium cannot be had (the reason is given);
with ``CI`` set in the environment a missing Chromium is a failure, not a skip.
"""
from __future__ import annotations

import csv
import os
import re
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from flightsw.cli import main as cli_main

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
REAL = ("arducopter-3.0.1-octo-text.log", "arducopter-3.1.3-2014-10-18.bin", "px4-cubeorange-two-batteries.ulg",
        "px4-quadrotor-fmuv6c-8s-lowbatt.ulg")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync")
#: virtual time Chromium lets the page run before dumping it (the probe polls until the document is idle)
BUDGET_MS = 20000


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    why = ("chromium is not installed: `make test` installs Debian's package when run as root "
           "(apt-get install -y chromium); otherwise install it to run the browser test")
    if os.environ.get("CI"):
        pytest.fail(why + " (CI: not skipped)")
    pytest.skip(why)


def dump_dom(url: str) -> str:
    """The DOM of ``url`` after the page ran, from headless Chromium with a throwaway profile."""
    exe = _chromium()
    with tempfile.TemporaryDirectory(prefix="flightsw-chromium-") as profile:
        out = subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={BUDGET_MS}",
                              "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "<html" in out.stdout, out.stderr[-2000:]
    return out.stdout


def html_attrs(dom: str) -> dict[str, str]:
    tag = re.search(r"<html\b([^>]*)>", dom).group(1)
    return dict(re.findall(r'([\w-]+)="([^"]*)"', tag))


def page_url(path: Path, fragment: str = "") -> str:
    return path.resolve().as_uri() + fragment


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """A folder replay of the real logs (reports and index written), and each page's dumped DOM."""
    if not DATA.is_dir():
        pytest.skip(f"real logs folder {DATA} is missing")
    _chromium()
    out = tmp_path_factory.mktemp("fleet")
    assert cli_main(["replay", str(DATA), "--out", str(out), "--quiet"]) == 0
    reports = {name: out / f"{Path(name).stem}_{Path(name).suffix[1:]}" / "report.html" for name in REAL}
    pages = {name: page_url(p) for name, p in reports.items()}
    pages["index"] = page_url(out / "index.html", "#sort=-measured_energy_wh")
    # the probe's own check: a copy of one report with a thrown error and its plots hidden
    html = reports["px4-cubeorange-two-batteries.ulg"].read_text(encoding="utf-8")
    broken = out / "broken.html"
    broken.write_text(html.replace("</body>", "<script>throw new Error('boom in the report')</script></body>", 1)
                      .replace("</head>", "<style>div[data-root-id] {display: none !important}</style></head>", 1),
                      encoding="utf-8")
    pages["broken"] = page_url(broken)
    with ThreadPoolExecutor(max_workers=2) as pool:  # two cores: two browsers at a time
        doms = dict(zip(pages, pool.map(dump_dom, pages.values())))
    return out, reports, doms


@pytest.mark.parametrize("name", REAL)
def test_report_renders_every_plot_with_no_script_error(fleet, name):
    _, reports, doms = fleet
    html = reports[name].read_text(encoding="utf-8")
    a = html_attrs(doms[name])
    assert a.get("data-js-errors") == "0", a.get("data-js-error-text")
    assert a.get("data-bokeh-docs") == "1" and a.get("data-bokeh-idle") == "1", a
    # the plots the Python side put in the page (counted in its embedded document), all drawn by BokehJS
    figures = html.count('"type":"object","name":"Figure"')
    assert figures >= 8
    assert int(a["data-bokeh-plots"]) == figures
    assert int(a["data-bokeh-plots-drawn"]) == figures
    # self-contained: no script or stylesheet fetched from anywhere
    assert not re.search(r'<(script|link)[^>]+(src|href)="(https?:)?//', html)
    assert "Measured by the log" in doms[name] and "Estimated by flightsw" in doms[name]


def test_index_links_every_report_with_its_measured_energy_and_sorts(fleet):
    out, reports, doms = fleet
    dom = doms["index"]
    a = html_attrs(dom)
    assert a.get("data-js-errors") == "0", a.get("data-js-error-text")
    assert a.get("data-sorted-by") == "measured_energy_wh descending"
    body = re.search(r"<tbody>(.*)</tbody>", dom, re.S).group(1)
    links = re.findall(r'<a href="([^"]+)">([^<]+)</a>', body)
    assert sorted(n for _, n in links) == sorted(REAL)
    for href, name in links:
        assert (out / href).resolve() == reports[name].resolve()
    with open(out / "fleet.csv", newline="") as fh:
        energy = {Path(r["log"]).name: float(r["measured_energy_wh"]) for r in csv.DictReader(fh)}
    assert [n for _, n in links] == sorted(energy, key=energy.get, reverse=True)  # the order the browser sorted
    for name, wh in energy.items():
        assert f"{wh:.2f}" in body


def test_the_probe_reports_a_script_error_and_an_undrawn_plot(fleet):
    """The page's own probe is what the tests above read: it must see a thrown error and hidden plots."""
    a = html_attrs(fleet[2]["broken"])
    assert a.get("data-js-errors") == "1" and "boom in the report" in a.get("data-js-error-text", "")
    assert int(a["data-bokeh-plots-drawn"]) < int(a["data-bokeh-plots"])


def test_report_with_the_endurance_plots_renders(tmp_path):
    """The endurance figures (the Step records' excess time, charge margin and night certificate) drawn by
    BokehJS with no script error, on a real log with those columns filled in."""
    import math

    from flightsw.replay import replay_log
    from flightsw.replay.report import write_report

    if not DATA.is_dir():
        pytest.skip(f"real logs folder {DATA} is missing")
    _chromium()
    res = replay_log(DATA / "px4-quadrotor-fmuv6c-8s-lowbatt.ulg", None)
    n = len(res.columns["t_s"])
    res.columns["excess_time_s"] = [7200.0 - 10 * k for k in range(n)]
    res.columns["charge_margin_s"] = [math.nan if k < 10 else 1800.0 for k in range(n)]
    res.columns["night_certificate_u"] = [0.02 + k / (10 * n) for k in range(n)]
    path = write_report(res, tmp_path / "report.html")
    html = path.read_text(encoding="utf-8")
    assert "Endurance margins" in html and "Night certificate" in html
    a = html_attrs(dump_dom(page_url(path)))
    assert a.get("data-js-errors") == "0", a.get("data-js-error-text")
    figures = html.count('"type":"object","name":"Figure"')
    assert int(a["data-bokeh-plots"]) == figures == int(a["data-bokeh-plots-drawn"])
