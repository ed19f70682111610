"""The report, the live view's page and the figures for a swarm (issue 21, point 4): a 10-vehicle run's records.

A V of ten (configs/v-10.yaml) flown in memory on sitl_mock's ideal vehicles on the virtual clock through the delay
shim (18 links: the leader's and each follower's nearest neighbour's), written by the bridge's own recorders. The
report reads it: every vehicle with a colour of its own, one legend entry per follower (not per axis), the target
slots as :mod:`mavswarm.formations` lays them out; the link panel leads with the weakest links (by the summary's
observed reliability, sorted here independently), charts the weakest eight and maps every link in a
receiver-by-sender matrix. A page of 30 vehicles keeps 30 distinct colours and gives its markers their ids
instead of a 30-line legend. The figures name followers, not axes, and switch to a colour bar beyond 12.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mavswarm.linkstats import headline
from test_view_browser import browser  # noqa: F401 (the fixture: the system's Chromium under Playwright)

REPO = Path(__file__).resolve().parents[1]
WEAKEST = 8  # view.js's LINK_BARS


@pytest.fixture(scope="module")
def swarm_run(tmp_path_factory):
    """The 10-vehicle run's directory (ticks.csv, summary.json) and its scenario."""
    from mavswarm.bridge import Bridge, make_links
    from mavswarm.clock import VirtualClock
    from mavswarm.config import Node, load_scenario
    from mavswarm.shim import parse_shim_section
    from mavswarm.vehicle import MemoryTransport, Vehicle
    from sitl_mock import Fleet, MockConfig
    from sitl_mock import VirtualClock as MockClock

    sc = load_scenario(REPO / "configs" / "v-10.yaml")
    shim = Node({"mode": "model", "density_per_m2": 1e-2, "seed": 3, "preserve_order": False}, "test", "shim")
    sc = dataclasses.replace(sc, shim=parse_shim_section(shim, sc))
    n = 1 + len(sc.formation.followers)
    fleet = Fleet(count=n, personality="ardupilot", clock=MockClock(), config=MockConfig(ideal=True))
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    names = ["leader"] + [f"follower{f.id}" for f in sc.formation.followers]
    vs = [Vehicle(names[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1) for i in range(n)]
    out = tmp_path_factory.mktemp("swarm-run")
    bridge = Bridge(sc, vs, clock, links=make_links(sc, clock), log_dir=out)
    assert bridge.try_setup() is None
    summary = bridge.run(10.0)
    assert summary.min_separation_m >= sc.bridge.min_separation_m
    return out, sc


def _weakest_first(links: dict) -> list[str]:
    def key(name):
        w = headline(links[name])["within_tau"]
        return (-1.0 if math.isnan(w) else w, name)

    return sorted(links, key=key)


def test_the_report_data_of_ten_vehicles(swarm_run):
    from mavswarm.formations import slot_positions_m
    from mavswarm.report import run_data

    run, sc = swarm_run
    d = run_data(run)
    m = d["meta"]
    assert m["names"] == ["leader"] + [f"follower{i}" for i in range(2, 11)]
    assert m["follower_ids"] == list(range(2, 11))
    # the slots recovered from the records are the V's (formations' layout along the leader's velocity, 45 deg)
    want = slot_positions_m("v", 10, 6.0, 45.0)
    np.testing.assert_allclose(np.array(m["slots_m"]), want, atol=2e-3)
    summary = json.loads((run / "summary.json").read_text())
    assert set(d["links"]) == set(summary["links"]) == {lk.name for lk in sc.formation.links()}
    assert len(d["links"]) == 18 and all(len(p) == 10 for p in d["ticks"]["pos"])


def test_figures_of_a_swarm_name_followers_not_axes(swarm_run, tmp_path, monkeypatch):
    import csv

    import matplotlib.pyplot as plt

    from mavswarm import figures

    run, sc = swarm_run
    with open(run / "ticks.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["phase"] == "formation"]
    names = ["leader"] + [f"follower{i}" for i in range(2, 11)]
    t = np.array([float(r["t_s"]) for r in rows])
    pos = np.array([[[float(r[f"{n}_n_m"]), float(r[f"{n}_e_m"])] for n in names] for r in rows])
    err = np.array([[[float(r[f"{n}_{k}"]) for k in ("dx_m", "dy_m", "zx_m_s", "zy_m_s")] for n in names[1:]]
                    for r in rows])
    seen = []
    monkeypatch.setattr(plt, "close", lambda fig: seen.append(fig))  # look at each figure before it goes

    figures.fig2(t, err, list(range(2, 11)), tmp_path / "fig2.png")
    top, bottom = seen[-1].axes[:2]
    assert [tx.get_text() for tx in top.get_legend().get_texts()] == [f"δ1{i}" for i in range(2, 11)]
    assert [tx.get_text() for tx in bottom.get_legend().get_texts()] == [f"z{i}" for i in range(2, 11)]
    colors = [ln.get_color() for ln in top.get_lines() if ln.get_linestyle() == "-" and len(ln.get_xdata()) > 2]
    assert len(colors) == 9 and len(set(colors)) == 9  # a colour per follower, x and y of one follower share it

    figures.trajectories(pos, names, tmp_path / "traj.png")
    ax = seen[-1].axes[0]
    assert len(ax.get_legend().get_texts()) == 10
    assert len({ln.get_color() for ln in ax.get_lines() if ln.get_linestyle() == "-"}) == 10  # the tracks

    summary = json.loads((run / "summary.json").read_text())
    observed = [(k, s["mean_distance_m"], s["observed_reliability"], s["observed_reliability_stderr"])
                for k, s in summary["links"].items()]
    figures.fig3(sc.wireless.link, [1e-2], sc.stability.delay_requirement_s, tmp_path / "fig3.png",
                 target=0.9, observed=observed, spacing_max_m=35.0)
    named = {tx.get_text() for tx in seen[-1].axes[0].texts}
    assert named == set(_weakest_first(summary["links"])[:figures.OBSERVED_NAMED])
    assert "the weakest 6 named" in seen[-1].axes[0].get_title()

    # thirty: distinct colours, a colour bar instead of a 30-line legend
    rng = np.random.default_rng(0)
    figures.fig2(np.arange(50.0), rng.normal(size=(50, 29, 4)), list(range(2, 31)), tmp_path / "fig2-30.png")
    fig = seen[-1]
    assert fig.axes[0].get_legend() is None and len(fig.axes) == 3  # two panels and the colour bar
    assert len(set(map(str, figures.vehicle_colors(30)))) == 30
    for p in ("fig2.png", "traj.png", "fig3.png", "fig2-30.png"):
        assert (tmp_path / p).stat().st_size > 10_000


def test_the_live_view_server_serves_every_link_of_ten_vehicles():
    """``/api/state`` during a 10-vehicle run: ten names, the V's slots, all 18 links, each with Lemma 1 at its own
    live mean distance (the links fed as the bridge feeds them, the formation at its slots)."""
    import urllib.request

    from mavswarm.bridge import make_links
    from mavswarm.config import Node, load_scenario
    from mavswarm.formations import slot_positions_m
    from mavswarm.reliability import reliability_exact
    from mavswarm.shim import parse_shim_section
    from mavswarm.taps import TickRecord
    from mavswarm.view import LiveView, meta_of
    from mockutil import wait_for

    sc = load_scenario(REPO / "configs" / "v-10.yaml")
    shim = Node({"mode": "model", "density_per_m2": 1e-2, "seed": 1, "preserve_order": False}, "test", "shim")
    sc = dataclasses.replace(sc, shim=parse_shim_section(shim, sc))
    links = make_links(sc)
    fm = sc.formation
    names = ["leader"] + [f"follower{i}" for i in fm.follower_ids]
    slots = np.vstack([[0.0, 0.0], slot_positions_m("v", 10, 6.0, 45.0)])
    vel = np.tile(fm.leader_velocity_m_s, (10, 1))
    lv = LiveView("127.0.0.1", 0, meta_of(names, list(fm.follower_ids), [f.offset_m for f in fm.followers],
                                          sc.stability.delay_requirement_s, "ten"), links)
    try:
        for k in range(200):
            t = 0.05 * k
            pos = slots + vel * t
            links.publish(t, vel, pos)
            links.view(1, 0, t)  # the bridge reads what was delivered
            lv.on_tick(TickRecord(t, "formation", 0.0, pos.tolist(), vel.tolist(), [[0.0, 0.0]] * 9,
                                  [[0.0, 0.0]] * 9, [[0.0, 0.0]] * 9, 6.0))

        def state():
            body = json.load(urllib.request.urlopen(lv.url + "api/state?since=0", timeout=10))
            return body if len(body["links"]) == 18 and body["ticks"]["t"] else None

        body = wait_for(state, 30, "the server to have every link")
    finally:
        lv.close()
    assert body["meta"]["names"] == names
    np.testing.assert_allclose(body["meta"]["slots_m"], slots[1:], atol=1e-9)
    want = {lk.name: lk.distance_m for lk in fm.links()}
    assert set(body["links"]) == set(want)
    for name, h in body["links"].items():
        lem = h["lemma1"]
        assert lem["distance_m"] == pytest.approx(round(want[name], 1)), name
        assert lem["exact"] == pytest.approx(float(reliability_exact(lem["distance_m"], 1e-2,
                                                                     sc.stability.delay_requirement_s,
                                                                     sc.wireless.link)))


# --------------------------------------------------------------------------- #
# In the browser (the report's page is the live view's)
# --------------------------------------------------------------------------- #


def _page(browser, errors):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return page


@pytest.mark.slow
def test_the_report_of_ten_vehicles_in_the_browser(browser, swarm_run):
    from mavswarm.report import write_report

    run, _ = swarm_run
    summary = json.loads((run / "summary.json").read_text())
    errors: list[str] = []
    page = _page(browser, errors)
    page.goto(write_report(run).as_uri())
    page.wait_for_function("window.mavswarmView.updates > 0", timeout=30_000)
    fm = page.evaluate("""() => document.getElementById('formation').data.filter(t => t.mode === 'markers+text')
        .map(t => ({name: t.name, color: t.marker.color, legend: t.showlegend}))""")
    assert [t["name"] for t in fm] == ["leader"] + [f"follower{i}" for i in range(2, 11)]
    assert len({t["color"] for t in fm}) == 10  # eight colours would repeat two
    sp = page.evaluate("""() => document.getElementById('spacing').data
        .map(t => ({name: t.name, legend: t.showlegend !== false, group: t.legendgroup, color: t.line.color}))""")
    assert len(sp) == 18 and [t["name"] for t in sp if t["legend"]] == [f"δ1{i}" for i in range(2, 11)]
    assert all(sp[2 * k]["color"] == sp[2 * k + 1]["color"] == fm[k + 1]["color"] for k in range(9))
    # links: the table weakest first, all 18; the chart the weakest eight; the matrix every link
    order = _weakest_first(summary["links"])
    rows = page.evaluate("() => [...document.querySelectorAll('#linktable tbody tr')].map(r => r.cells[0].innerText)")
    assert rows == order
    bars = page.evaluate("() => document.getElementById('links').data[0].x")
    assert bars == order[:WEAKEST]
    assert f"weakest {WEAKEST} of 18 links" in page.evaluate(
        "() => document.getElementById('links').layout.title.text")
    mx = page.evaluate("""() => { const t = document.getElementById('linkmatrix').data[0];
        return {x: t.x, y: t.y, z: t.z}; }""")
    ids = [str(i) for i in range(1, 11)]
    assert mx["x"] == ids and mx["y"] == ids
    for name, s in summary["links"].items():
        src, dst = name.split("->")
        assert mx["z"][ids.index(dst)][ids.index(src)] == pytest.approx(s["observed_reliability"], abs=1e-9)
    assert sum(v is not None for row in mx["z"] for v in row) == 18  # blank where nobody listens
    assert page.evaluate("document.getElementById('linkmatrix').getBoundingClientRect().height") > 200
    page.screenshot(path=str(run / "report.png"), full_page=True)
    assert errors == [], errors


@pytest.mark.slow
def test_a_page_of_thirty_vehicles_keeps_them_apart(browser, tmp_path):
    from mavswarm.formations import slot_offsets_m
    from mavswarm.view import meta_of, page_html

    n = 30
    offsets = slot_offsets_m("grid", n, 4.0)
    names = ["leader"] + [f"follower{i}" for i in range(2, n + 1)]
    pos = [[[0.0, 0.0]] + [[-o[0], -o[1]] for o in offsets]]
    data = {"live": False, "meta": meta_of(names, list(range(2, n + 1)), offsets.tolist(), 0.0182, "thirty"),
            "ticks": {"t": [0.0], "phase": ["formation"], "t_engage_s": 0.0, "pos": pos,
                      "err": [[[0.0, 0.0, 0.0, 0.0]] * (n - 1)], "min_sep": [4.0]},
            "events": [], "links": {}, "summary": None, "separation": None}
    path = tmp_path / "thirty.html"
    path.write_text(page_html("thirty", data, inline_plotly=True), encoding="utf-8")
    errors: list[str] = []
    page = _page(browser, errors)
    page.goto(path.as_uri())
    page.wait_for_function("window.mavswarmView.updates > 0", timeout=30_000)
    fm = page.evaluate("""() => document.getElementById('formation').data.filter(t => t.mode === 'markers+text')
        .map(t => ({name: t.name, color: t.marker.color, legend: t.showlegend, text: t.text[0]}))""")
    assert len(fm) == n and len({t["color"] for t in fm}) == n
    assert not any(t["legend"] for t in fm)  # no 30-line legend: each marker carries its id
    assert [t["text"] for t in fm] == ["leader"] + [str(i) for i in range(2, n + 1)]
    assert errors == [], errors
