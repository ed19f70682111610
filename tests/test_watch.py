"""The watchers' parts: the taps interface on a real (in-memory) flight, link statistics led by median and p95,
the report from a run's records, the live view's never-wait rule, the options and config keys, Fig. 3's title."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from mavswarm.bridge import Bridge, link_lines, make_links
from mavswarm.clock import VirtualClock
from mavswarm.config import ConfigError, load_scenario, load_scenario_text
from mavswarm.linkstats import headline, headline_line, quantile_from_bins
from mavswarm.report import ReportError, run_data, write_report
from mavswarm.taps import TickRecord
from mavswarm.vehicle import MemoryTransport, TlogWriter, Vehicle
from mavswarm.view import LiveView, meta_of, parse_view_address
from mockutil import wait_for
from sitl_mock import Fleet
from sitl_mock import VirtualClock as MockClock

REPO = Path(__file__).resolve().parents[1]
NAMES = ["leader", "follower2", "follower3"]


class Recorder:
    def __init__(self):
        self.ticks, self.events, self.packets = [], [], {0: 0, 1: 0, 2: 0}

    def on_tick(self, r):
        self.ticks.append(r)

    def on_event(self, t_s, text):
        self.events.append((t_s, text))

    def on_packet(self, k, raw):
        assert raw[0] in (0xFD, 0xFE)
        self.packets[k] += 1


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A short formation flight on in-memory mocks, virtual clock, delayed links, one recording tap."""
    out = tmp_path_factory.mktemp("run")
    text = (REPO / "configs" / "mock.yaml").read_text().replace(
        "extends: paper-triangle.yaml", f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}")
    text = text.replace("runup_s: 20", "runup_s: 8")
    text += "shim: {mode: model, density_per_m2: 0.05, seed: 1, preserve_order: false}\n"
    sc = load_scenario_text(text, "watch")
    fleet = Fleet(count=3, personality="ardupilot", clock=MockClock())
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    tlog = TlogWriter(str(out / "flight.tlog"))
    vs = [Vehicle(NAMES[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1, tlog=tlog)
          for i in range(3)]
    rec = Recorder()
    b = Bridge(sc, vs, clock, links=make_links(sc, clock), log_dir=out, taps=[rec])
    b.setup()
    summary = b.run(10.0)
    tlog.close()
    return sc, b, rec, summary, out


def test_taps_see_every_tick_event_and_frame(flown):
    sc, b, rec, summary, out = flown
    with open(out / "ticks.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rec.ticks) == len(rows) == summary.ticks
    for r, row in zip(rec.ticks[::50], rows[::50]):
        assert f"{r.t_s:.4f}" == row["t_s"] and r.phase == row["phase"]
        assert r.spacing_error_m[0][0] == pytest.approx(float(row["follower2_dx_m"]), abs=1e-4)
        assert r.velocity_error_m_s[1][1] == pytest.approx(float(row["follower3_zy_m_s"]), abs=1e-4)
        assert r.pos_m[2][1] == pytest.approx(float(row["follower3_e_m"]), abs=1e-4)
    assert [e for _, e in rec.events] == [e for _, e in summary.events]
    assert all(n > 100 for n in rec.packets.values())  # every vehicle's frames, each to its own index
    assert len(b.taps.cost_s) == summary.ticks  # the cost the taps put on the bridge's thread, per tick


def test_link_statistics_lead_with_median_p95_within_tau(flown):
    _, _, _, summary, _ = flown
    lines = link_lines(summary.to_dict()["links"])
    assert len(lines) == 4
    for line in lines:
        assert line.index("median") < line.index("p95") < line.index("within") < line.index("dropped") \
            < line.index("late") < line.index("worst")
        assert "mean" not in line
    s = summary.links["1->2"]
    h = headline(s)
    # the histogram's quantiles bracket the truth: at least half of the states within the median's bin edge
    bins = s["histogram"]["bins"]
    below = sum(b["count"] for b in bins if b["hi_s"] <= h["median_delay_s"] * 1.26)
    assert below >= 0.5 * s["count"]
    assert h["median_delay_s"] <= h["p95_delay_s"] <= h["worst_delay_s"]
    assert h["late"] == round(s["delivered"] * (1 - s["delivered_within_tau_max"]))


def test_quantiles_from_a_histogram():
    bins = [{"lo_s": 0.001, "hi_s": 0.01, "count": 50}, {"lo_s": 0.01, "hi_s": 0.1, "count": 40},
            {"lo_s": 10.0, "hi_s": math.inf, "count": 10}]
    assert quantile_from_bins(bins, 0.5) == pytest.approx(0.01)
    assert quantile_from_bins(bins, 0.25) == pytest.approx(0.001 * 10 ** 0.5)  # geometric inside the bin
    assert quantile_from_bins(bins, 0.95) == math.inf
    assert math.isnan(quantile_from_bins([], 0.5))
    line = headline_line("1->3", {"count": 100, "delivered": 100, "delivered_within_tau_max": 0.78,
                                  "observed_reliability": 0.78, "observed_reliability_stderr": 0.04,
                                  "tau_max_s": 0.0182, "dropped_total": 0, "max_delay_s": 18.5,
                                  "histogram": {"bins": bins}})
    assert "median 10.0 ms" in line and "p95 inf" in line and "late 22" in line and line.endswith("worst 18.50 s")


def test_report_from_the_run_records(flown):
    sc, _, _, summary, out = flown
    path = write_report(out)
    html = path.read_text()
    assert path.name == "report.html" and "<script src=" not in html and "Plotly" in html  # plotly.js inlined
    d = run_data(out)
    # the target slots, recovered from the records: minus the configured offsets
    for slot, f in zip(d["meta"]["slots_m"], sc.formation.followers):
        assert slot == pytest.approx([-f.offset_m[0], -f.offset_m[1]], abs=1e-3)
    assert d["summary"]["outcome"] == summary.outcome and d["meta"]["names"] == NAMES
    assert set(d["links"]) == set(summary.links) and d["events"][-1][1] == summary.events[-1][1]
    assert d["ticks"]["t_engage_s"] == pytest.approx(json.loads((out / "summary.json").read_text())["events"][
        [e["event"] for e in summary.to_dict()["events"]].index("formation engaged")]["t_s"], abs=0.06)


def test_report_cli_and_bad_directories(tmp_path, flown):
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "report", str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such directory" in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(ReportError, match="no ticks.csv"):
        write_report(tmp_path)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "report", str(flown[4])], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "report.html" in r.stdout


def _rec(t):
    return TickRecord(t, "formation", 0.0, [[0, 0], [-3, -4], [-4, -3]], [[7, 0]] * 3, [[0.1, 0.2], [0.3, 0.4]],
                      [[0.0, 0.0], [0.0, 0.0]], [[0.01, 0.0], [0.01, 0.0]], 1.4)


def test_a_stalled_view_server_drops_records_never_ticks():
    import os
    import signal

    lv = LiveView("127.0.0.1", 0, meta_of(NAMES, [2, 3], [(3, 4), (4, 3)], 0.0182, "t"), keep_hz=10.0, history_s=10.0)
    try:
        os.kill(lv.pid, signal.SIGSTOP)  # the server is stuck (a slow client, swapped out, ...)
        try:
            t0 = time.monotonic()
            for k in range(40_000):  # the bridge's thread goes on: every call returns at once
                lv.on_tick(_rec(k * 0.05))
            assert time.monotonic() - t0 < 20.0
            assert lv.dropped > 10_000 and lv.sent < 2_000  # the pipe took what it holds; the rest was dropped
        finally:
            os.kill(lv.pid, signal.SIGCONT)
        for k in range(40_000, 40_010):
            lv.on_tick(_rec(k * 0.05))

        def latest():
            body = json.load(urllib.request.urlopen(lv.url + "api/state?since=0", timeout=10))
            return body if body["ticks"]["t"] and body["ticks"]["t"][-1] >= 40_000 * 0.05 else None  # new ones again
        body = wait_for(latest, 20, "the server to catch up")
        assert len(body["ticks"]["t"]) == 100  # its ring: 10 s at 10 records a second
        page = urllib.request.urlopen(lv.url, timeout=10).read().decode()
        assert '<script src="/plotly.min.js">' in page
        js = urllib.request.urlopen(lv.url + "plotly.min.js", timeout=10).read()
        assert len(js) > 1_000_000  # plotly.js from the plotly package, nothing from the internet
    finally:
        lv.close()
    assert lv._proc.poll() is not None  # the server process is gone with the view


def test_view_port_in_use_is_a_clear_error():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(OSError, match=r"cannot listen on 127\.0\.0\.1:\d+"):
            LiveView("127.0.0.1", s.getsockname()[1], meta_of(NAMES, [2, 3], [(3, 4), (4, 3)], None, "t"))


def test_view_address_and_config_keys(tmp_path):
    assert parse_view_address("8080") == ("127.0.0.1", 8080)
    assert parse_view_address("0.0.0.0:8080") == ("0.0.0.0", 8080)
    with pytest.raises(ValueError, match=r"\[HOST:\]PORT"):
        parse_view_address("localhost:http")
    text = (REPO / "configs" / "mock.yaml").read_text().replace(
        "extends: paper-triangle.yaml", f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}")
    sc = load_scenario_text(text.replace("  on_exit: hold", "  on_exit: hold\n  gcs: udpout:127.0.0.1:14550\n"
                                                           "  view: 8080"), "cfg")
    assert sc.bridge.gcs == "udpout:127.0.0.1:14550" and sc.bridge.view == "8080"
    with pytest.raises(ConfigError, match="bridge.gcs"):
        load_scenario_text(text.replace("  on_exit: hold", "  on_exit: hold\n  gcs: [1]"), "cfg")


@pytest.mark.parametrize("opt, frag", [(["--view", "127.0.0.1:http"], "--view expects [HOST:]PORT"),
                                       (["--gcs", "udpfoo:1"], "--gcs")])
def test_bad_watch_options_exit_2(tmp_path, opt, frag):
    text = (REPO / "configs" / "mock.yaml").read_text().replace(
        "extends: paper-triangle.yaml", f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}")
    cfg = tmp_path / "fly.yaml"
    cfg.write_text(text)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--log-dir", str(tmp_path), *opt],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert frag in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_fig3_title_names_only_what_it_draws(tmp_path, monkeypatch):
    from mavswarm import figures

    titles = []
    orig = figures.plt.Axes.set_title
    monkeypatch.setattr(figures.plt.Axes, "set_title", lambda ax, t, **kw: (titles.append(t), orig(ax, t, **kw)))
    sc = load_scenario()
    args = (sc.wireless.link, [0.05], sc.stability.delay_requirement_s)
    figures.fig3(*args, tmp_path / "a.png")
    figures.fig3(*args, tmp_path / "b.png", mc_points={0.05: [(4.0, 0.9, 0.01)]})
    figures.fig3(*args, tmp_path / "c.png", observed=[("1->2", 5.2, 0.79, 0.015)])
    assert "dots" not in titles[0] and "Monte Carlo" not in titles[0]
    assert "dots: Monte Carlo ± 3σ" in titles[1]
    assert "squares: this run's links ± 3σ" in titles[2] and "Monte Carlo" not in titles[2]


def test_a_failing_tap_is_dropped_and_the_others_go_on():
    from mavswarm.taps import Taps

    class Bad:
        def on_tick(self, r):
            raise RuntimeError("broken watcher")

        def on_event(self, t, e):
            pass

        def on_packet(self, k, raw):
            pass

    good, bad = Recorder(), Bad()
    taps = Taps([bad, good])
    for k in range(3):
        taps.tick(_rec(k * 0.05))
    taps.event(1.0, "hold: run complete")
    assert len(good.ticks) == 3 and good.events == [(1.0, "hold: run complete")]
    assert taps.taps == [good] and taps.failed[0][0] is bad and "broken" in str(taps.failed[0][1])
    assert len(taps.cost_s) == 3
