"""The live view and the report in a real browser: Debian's Chromium, headless, driven by Playwright.

During a mock flight (``fly --view``) the page's vehicle markers move, its numbers are the run's own
(ticks.csv), it keeps updating and logs no console errors; afterwards ``report.html`` (a file, offline)
carries the run's summary and final errors. A screenshot of each goes into the run directory.

Not skipped when the browser is missing: the test fails and says how to install it (``.ci/run`` does).
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from mavswarm.linkstats import headline
from watchutil import MockFlight

pytestmark = [pytest.mark.slow]

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def browser():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("Chromium is not installed (Debian: apt-get install -y chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright is not installed (pip install -e '.[test]')")
    with sync_playwright() as p:
        # the system's browser, never one of playwright's own; launch() gives it a fresh temporary profile
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_FLAGS)
        try:
            yield b
        finally:
            b.close()


def _page(browser, errors):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return page


def _markers(page):
    """Each vehicle's marker in the formation panel: name -> (east, north) relative to the leader."""
    return page.evaluate("""() => Object.fromEntries(document.getElementById('formation').data
        .filter(t => t.mode === 'markers+text').map(t => [t.name, [t.x[0], t.y[0]]]))""")


def _csv(run_dir: Path):
    with open(run_dir / "ticks.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_live_view_during_a_mock_flight_then_the_report(browser, tmp_path):
    flight = MockFlight(tmp_path, ["--view", "127.0.0.1:0"], duration_s=30.0)
    errors: list[str] = []
    try:
        url = flight.out.wait(r"live view at (http://127\.0\.0\.1:\d+/)", 30).group(1)
        page = _page(browser, errors)
        page.goto(url)
        page.wait_for_function("window.mavswarmView.updates > 0 && window.mavswarmView.lastT !== null",
                               timeout=30_000)
        # the markers move: two looks, 1.5 s of wall time apart, while the followers assemble and run up
        a = _markers(page)
        t_a = page.evaluate("window.mavswarmView.lastT")
        page.wait_for_function(f"window.mavswarmView.lastT > {t_a} + 4.0", timeout=20_000)
        b = _markers(page)
        assert set(a) == {"leader", "follower2", "follower3"}
        assert any(abs(a[k][0] - b[k][0]) + abs(a[k][1] - b[k][1]) > 0.01 for k in ("follower2", "follower3")), (a, b)
        # it keeps updating with new records (its rate, >= 5 Hz, is a speed figure: bench/view.py measures it)
        seq = page.evaluate("window.mavswarmView.state.seqCount")
        n = page.evaluate("window.mavswarmView.updates")
        page.wait_for_function(f"window.mavswarmView.updates >= {n + 20} && window.mavswarmView.state.seqCount > {seq}",
                               timeout=30_000)
        page.wait_for_function("document.getElementById('phase').textContent === 'formation'", timeout=40_000)
        page.wait_for_function("Object.keys(window.mavswarmView.state.links).length === 4", timeout=10_000)
        page.screenshot(path=str(flight.run_dir / "live-view.png"), full_page=True)
        live = page.evaluate("() => { const s = window.mavswarmView.state; return {t: s.t, err: s.err, pos: s.pos}; }")
        assert flight.proc.poll() is None, "the flight ended before the live view was looked at"
        assert errors == [], errors  # (once the run is over the page's polls fail: the server is gone)
        page.close()
        assert flight.wait_exit() in (0, 1)
    finally:
        flight.stop()
    # the page's numbers are the run's records: every record it showed is a row of ticks.csv
    rows = {f"{float(r['t_s']):.4f}": r for r in _csv(flight.run_dir)}
    assert len(live["t"]) > 50
    for k in range(0, len(live["t"]), 7):
        r = rows[f"{live['t'][k]:.4f}"]
        assert live["err"][k][0][0] == pytest.approx(float(r["follower2_dx_m"]), abs=2e-4)
        assert live["err"][k][1][3] == pytest.approx(float(r["follower3_zy_m_s"]), abs=2e-4)
        assert live["pos"][k][1][0] == pytest.approx(float(r["follower2_n_m"]), abs=2e-4)

    # the report: a file, opened offline
    errors.clear()
    page = _page(browser, errors)
    page.goto((flight.run_dir / "report.html").as_uri())
    page.wait_for_function("window.mavswarmView.updates > 0", timeout=30_000)
    summary = json.loads((flight.run_dir / "summary.json").read_text())
    table = page.inner_text("#summarytable")
    assert summary["outcome"] in table and f"{summary['final_spacing_error_m']:.3f}" in table
    last = _csv(flight.run_dir)[-1]
    y_last = page.evaluate("document.getElementById('spacing').data.find(t => t.name === 'δ12 x').y.slice(-1)[0]")
    assert y_last == pytest.approx(float(last["follower2_dx_m"]), abs=1e-4)
    m = _markers(page)["follower3"]
    assert m[0] == pytest.approx(float(last["follower3_e_m"]) - float(last["leader_e_m"]), abs=1e-3)
    h = headline(summary["links"]["1->2"])
    row = page.inner_text("#linktable tbody tr:first-child")
    assert row.startswith("1->2") and f"{h['median_delay_s'] * 1e3:.1f} ms" in row and f"{h['within_tau']:.4f}" in row
    events = page.inner_text("#events")
    assert all(e["event"][:30] in events for e in summary["events"])
    page.screenshot(path=str(flight.run_dir / "report.png"), full_page=True)
    assert errors == [], errors
    assert (flight.run_dir / "live-view.png").stat().st_size > 10_000
