"""The live view and the report in a real browser: Debian's Chromium, headless, driven by Playwright.

During a mock flight (``fly --view``) the page's vehicle markers move, its numbers are the run's own
(ticks.csv), it keeps updating and logs no console errors; afterwards ``report.html`` (a file, offline)
carries the run's summary and final errors. A screenshot of each goes into the run directory.

The report also reads right (a synthetic run, written by the bridge's own recorders): its header's minimum
separation is the summary's, the last tick's is labelled; the event list's numbers from 10 on are whole; a run
without the delay shim gets one line about the links, not an empty chart.

Not skipped when the browser is missing: the test fails and says how to install it (``.ci/run`` does).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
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
        # the markers move while the followers assemble and run up (looked at until they have: a climb over the
        # take-off spot moves no marker of the plan view, and how long it lasts depends on the launch)
        a = _markers(page)
        assert set(a) == {"leader", "follower2", "follower3"}

        def moved(b):
            return any(abs(a[k][0] - b[k][0]) + abs(a[k][1] - b[k][1]) > 0.01 for k in ("follower2", "follower3"))

        deadline, b = time.monotonic() + 40.0, a
        while not moved(b) and time.monotonic() < deadline:
            page.wait_for_timeout(250)
            b = _markers(page)
        assert moved(b), (a, b)
        # it keeps updating with new records (its rate, >= 5 Hz, is a speed figure: bench/view.py measures it)
        seq = page.evaluate("window.mavswarmView.state.seqCount")
        n = page.evaluate("window.mavswarmView.updates")
        page.wait_for_function(f"window.mavswarmView.updates >= {n + 20} && window.mavswarmView.state.seqCount > {seq}",
                               timeout=30_000)
        page.wait_for_function("document.getElementById('phase').textContent === 'formation'", timeout=40_000)
        page.wait_for_function("Object.keys(window.mavswarmView.state.links).length === 4", timeout=10_000)
        page.wait_for_function("document.querySelector('#links .main-svg') !== null", timeout=10_000)
        assert page.evaluate("document.getElementById('links').getBoundingClientRect().height") > 200  # the chart
        assert "latest tick" in page.inner_text("#lastseplabel") and "so far" in page.inner_text("#minsepnote")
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
    assert page.inner_text("#minsep") == f"{summary['min_separation_m']:.3f}"  # the run's minimum, not the last tick's
    last = _csv(flight.run_dir)[-1]
    y_last = page.evaluate("document.getElementById('spacing').data.find(t => t.name === 'δ12 x').y.slice(-1)[0]")
    assert y_last == pytest.approx(float(last["follower2_dx_m"]), abs=1e-4)
    m = _markers(page)["follower3"]
    assert m[0] == pytest.approx(float(last["follower3_e_m"]) - float(last["leader_e_m"]), abs=1e-3)
    h = headline(summary["links"]["1->2"])
    row = page.inner_text("#linktable tbody tr:first-child")
    assert row.startswith("1->2") and f"{h['median_delay_s'] * 1e3:.1f} ms" in row and f"{h['within_tau']:.4f}" in row
    assert page.evaluate("document.getElementById('links').getBoundingClientRect().height") > 200  # shim: the chart
    events = page.inner_text("#events")
    assert all(e["event"][:30] in events for e in summary["events"])
    page.screenshot(path=str(flight.run_dir / "report.png"), full_page=True)
    assert errors == [], errors
    assert (flight.run_dir / "live-view.png").stat().st_size > 10_000


# --------------------------------------------------------------------------- #
# The report's reading: a synthetic run (the bridge's own recorders), no browser flight needed
# --------------------------------------------------------------------------- #

SYN_EVENTS = 12  # more than 9: the list's numbers reach two digits


def _synthetic_run(run_dir: Path) -> dict:
    """A short run written by :class:`mavswarm.bridge.records.TickRecorder` (the columns a real run has): the
    leader flies north at 1 m/s, follower2 and follower3 close to 1.81 m of each other mid-run, then 3.0 m apart
    at the last tick; twelve events; no delay shim (no link statistics). Returns summary.json's contents."""
    from mavswarm.bridge.records import RunSummary, TickRecorder

    names, followers = ["leader", "follower2", "follower3"], ["follower2", "follower3"]
    offsets = {"follower2": (4.0, 1.5), "follower3": (4.0, -1.5)}  # leader - follower, (north, east)
    rec = TickRecorder(run_dir)
    rec.open(names, followers)
    t_engage, seps = 10.0, []
    for k in range(301):  # 30 s at 10 Hz
        t = 0.1 * k
        phase = "assemble" if t < 5.0 else ("runup" if t < t_engage else "formation")
        squeeze = 0.5945 * math.exp(-((t - 18.0) / 1.5) ** 2)  # the followers' close approach (to 1.81 m)
        ln, le = t, 0.0
        pos = {"leader": (ln, le, 10.0)}
        for f, s in (("follower2", 1.0), ("follower3", -1.0)):
            on, oe = offsets[f]
            pos[f] = (ln - on, le - oe + s * squeeze, 10.0 + s * 0.05)
        p = [pos[n] for n in names]
        sep = min(math.dist(p[a], p[b]) for a in range(3) for b in range(a + 1, 3))
        seps.append(sep)
        row = [f"{t:.4f}", phase]
        for n in names:
            row += [f"{pos[n][0]:.4f}", f"{pos[n][1]:.4f}", f"{pos[n][2]:.4f}", "1.0000", "0.0000", "0.0500"]
        for f in followers:
            on, oe = offsets[f]
            dx, dy = ln - pos[f][0] - on, le - pos[f][1] - oe
            row += [f"{dx:.4f}", f"{dy:.4f}", "0.0000", "0.0000", "0.0000", "0.0000", "1.0000", "0.0000", "", ""]
        row.append(f"{sep:.4f}")
        rec.row(row)
    events = [(1.0, "armed"), (2.0, "take-off"), (5.0, "assembled"), (t_engage, "formation engaged")]
    events += [(10.5 + 1.5 * i, f"note {i}: follower{2 + i % 2} spacing within tolerance")
               for i in range(SYN_EVENTS - 5)]
    events.append((30.0, "duration reached"))
    rec.close(RunSummary(outcome="converged", converged=True, settling_time_s=6.25, worst_spacing_error_m=0.947,
                         final_spacing_error_m=0.0123, final_velocity_error_m_s=0.004, min_separation_m=min(seps),
                         formation_duration_s=20.0, ticks=301, events=events, links={}, counters={}))
    return json.loads((run_dir / "summary.json").read_text())


def _report_page(browser, run_dir: Path, errors: list):
    from mavswarm.report import write_report

    path = write_report(run_dir)
    page = _page(browser, errors)
    page.goto(path.as_uri())
    page.wait_for_function("window.mavswarmView.updates > 0", timeout=30_000)
    return page


def _marker_room(page, index: int) -> dict:
    """For the event list's item ``index`` (0-based): its number as the list draws it (decimal, outside), the width
    that number's marker text needs in the item's font, and the room the list leaves it (from the list's visible
    left edge, its padding box where ``overflow`` clips, to the item's text)."""
    return page.evaluate("""(i) => {
        const ol = document.getElementById('events'), li = ol.children[i], cs = getComputedStyle(li);
        const ocs = getComputedStyle(ol);
        const num = (ol.start || 1) + i;
        const c = document.createElement('canvas').getContext('2d');
        c.font = cs.fontStyle + ' ' + cs.fontWeight + ' ' + cs.fontSize + ' ' + cs.fontFamily;
        const need = c.measureText(num + '.').width;  // the digits and the dot (the space after may go)
        const inside = ocs.listStylePosition === 'inside' || cs.listStylePosition === 'inside';
        const room = li.getBoundingClientRect().left - (ol.getBoundingClientRect().left + ol.clientLeft);
        return {num: num, type: cs.listStyleType, inside: inside, need: need, room: room,
                display: cs.display, clips: ocs.overflowX !== 'visible'};
    }""", index)


def test_report_header_events_and_no_shim(browser, tmp_path):
    """The report's header gives the run's true minimum separation (the summary's) and says which figure is the
    last tick's; the event list's numbers from 10 on are whole; a run without the delay shim has no empty link
    chart, only one line saying so."""
    run = tmp_path / "run"
    summary = _synthetic_run(run)
    last = _csv(run)[-1]
    assert summary["min_separation_m"] < float(last["min_separation_m"]) - 0.5  # the minimum is not the last tick's
    errors: list[str] = []
    page = _report_page(browser, run, errors)

    # 1. the header: the true minimum, formatted as the summary table formats it; the last tick's value labelled
    assert page.inner_text("#minsep") == f"{summary['min_separation_m']:.3f}"
    assert f"{summary['min_separation_m']:.3f}" in page.inner_text("#summarytable")
    assert "whole run" in page.inner_text("#minsepnote")
    assert "last tick" in page.inner_text("#lastseplabel")
    assert page.inner_text("#lastsep") == f"{float(last['min_separation_m']):.2f}"
    assert page.evaluate("document.getElementById('lastsep').closest('#status') !== null")

    # 2. the events: all listed, numbered 1., 2., ...; from the tenth on the marker has room for both digits
    assert page.evaluate("document.getElementById('events').children.length") == SYN_EVENTS
    for i in (0, 8, 9, 10, SYN_EVENTS - 1):
        m = _marker_room(page, i)
        assert m["num"] == i + 1 and m["type"] == "decimal" and m["display"] == "list-item", m
        assert m["inside"] or m["room"] >= m["need"], (
            f"event {i + 1}: its marker '{i + 1}.' needs {m['need']:.1f} px, the list leaves {m['room']:.1f} px", m)

    # 3. no delay shim: no link chart, the panel one line high, saying why
    panel = page.evaluate("""() => { const p = document.getElementById('links').closest('.panel');
        const r = p.getBoundingClientRect();
        return {h: r.height, text: p.innerText, chart: document.getElementById('links').getBoundingClientRect().height,
                plotted: !!document.querySelector('#links .main-svg')}; }""")
    assert "no delay shim" in panel["text"], panel
    assert panel["chart"] == 0 and not panel["plotted"], panel
    line_px = page.evaluate("parseFloat(getComputedStyle(document.body).fontSize)")
    assert panel["h"] < 4 * line_px, panel
    page.screenshot(path=str(run / "report.png"), full_page=True)
    assert errors == [], errors
