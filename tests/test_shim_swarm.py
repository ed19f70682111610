"""The shim for N vehicles (issue 21, point 4): one delay line per directed link the neighbour graph uses, each
drawn from the reliability model at its own live distance, for any graph.

A 10-vehicle V (configs/v-10.yaml) with two nearest neighbours per follower and one follower's neighbours given by
hand, its links built as the bridge builds them (:func:`mavswarm.bridge.make_links`) and fed as the bridge feeds
them (``publish`` of every vehicle's state with its position): each link's drawn delays are compared with the delay
distribution :func:`mavswarm.reliability.delay_cdf` computes (the exact Nakagami form, by numerical derivatives of the
interference's Laplace transform: not the shim's sampler) at that link's distance.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mavswarm.bridge import make_links
from mavswarm.config import Node, load_scenario_text
from mavswarm.formations import directed_links
from mavswarm.reliability import delay_cdf, reliability_exact
from mavswarm.shim import parse_shim_section

REPO = Path(__file__).resolve().parents[1]
DENSITY = 1e-2  # configs/v-10.yaml's field
PUSHES = 3000  # states per link


def _scenario():
    text = (REPO / "configs" / "v-10.yaml").read_text().replace(
        "# nearest_neighbours: 1", "nearest_neighbours: 2").replace(
        "# neighbours: {4: [2]}", "neighbours: {7: [2, 10, 3]}")
    sc = load_scenario_text(text, "v-10 (2 nearest)", REPO / "configs")
    shim = parse_shim_section(Node({"mode": "model", "density_per_m2": DENSITY, "seed": 7, "preserve_order": False},
                                   "test", "shim"), sc)
    return dataclasses.replace(sc, shim=shim)


@pytest.fixture(scope="module")
def drawn():
    """Per link (its name): its distance and the delays its line drew, the formation held at its slots."""
    sc = _scenario()
    links = make_links(sc)
    ids = [1] + [f.id for f in sc.formation.followers]
    # the vehicles at their slots, moving with the leader (positions relative to the leader: -offset)
    slots = np.vstack([[0.0, 0.0], [[-f.offset_m[0], -f.offset_m[1]] for f in sc.formation.followers]])
    vel = np.tile(sc.formation.leader_velocity_m_s, (len(ids), 1))
    dt = 0.02
    for k in range(PUSHES):
        t = k * dt
        links.publish(t, vel, slots + vel * t)
    out = {}
    for (s, d), line in links.lines.items():
        delays = [due_minus_sent for _, due_minus_sent, _ in line.pop_due_timed(math.inf)]
        dropped = line.stats.summary(model=False)["dropped_total"]  # SINR 0: infinite delay
        out[f"{ids[s]}->{ids[d]}"] = (float(np.hypot(*(slots[s] - slots[d]))), np.array(delays), dropped, line)
    return sc, out


def test_every_directed_link_of_the_graph_has_its_own_line(drawn):
    sc, out = drawn
    fm = sc.formation
    want = {lk.name for lk in fm.links()}
    assert set(out) == want
    # the derived graph: 9 leader links, two nearest neighbours each, follower 7's three given by hand
    assert len(want) == 9 + 2 * 8 + 3
    assert {"2->7", "10->7", "3->7"} <= want
    # the distances the lines saw are the slot-to-slot distances of formations.directed_links
    offsets = np.array([f.offset_m for f in fm.followers])
    for lk in directed_links(offsets, fm.neighbour_indices(), fm.follower_ids):
        d, _, _, line = out[lk.name]
        assert d == pytest.approx(lk.distance_m, abs=1e-9)
        assert line.stats.summary(model=False)["mean_distance_m"] == pytest.approx(lk.distance_m, rel=1e-9)
    # own random streams: two links of one length (the first two followers, 6 m from the leader) draw differently
    a, b = out["1->2"][1], out["1->3"][1]
    assert out["1->2"][0] == pytest.approx(out["1->3"][0]) and not np.allclose(a[:50], b[:50])


def test_each_link_is_drawn_at_its_own_distance_as_the_reliability_model_says(drawn):
    sc, out = drawn
    params, tau = sc.wireless.link, sc.stability.delay_requirement_s
    distances = sorted({round(v[0], 6) for v in out.values()})
    assert len(distances) >= 5 and distances[0] == pytest.approx(6.0) and distances[-1] == pytest.approx(30.0)
    medians = {}
    for name, (d, delays, dropped, line) in out.items():
        n = len(delays) + dropped
        assert n == PUSHES, name
        # P[delay <= tau]: the observed reliability against the exact form at the link's distance
        p, se = line.stats.reliability()
        exact = float(reliability_exact(d, DENSITY, tau, params))
        assert abs(p - exact) <= 4 * max(se, math.sqrt(exact * (1 - exact) / n)) + 2e-3, (name, d, p, exact)
        # the whole distribution: at the sample's quartiles the exact CDF is 1/4, 1/2, 3/4 (within 4 sigma)
        full = np.concatenate([delays, np.full(dropped, math.inf)])
        for q in (0.25, 0.5, 0.75):
            t_q = float(np.quantile(full, q))
            f = float(delay_cdf(t_q, d, DENSITY, params))
            assert abs(f - q) <= 4 * math.sqrt(q * (1 - q) / n) + 5e-3, (name, d, q, t_q, f)
        medians[name] = (d, float(np.median(full)))
    # the median delay grows with the link's distance as the model's does (by more than the sampling noise)
    by_d: dict[float, list[float]] = {}
    for d, m in medians.values():
        by_d.setdefault(round(d, 6), []).append(m)
    mean_median = [float(np.mean(by_d[d])) for d in distances]
    want = []
    for d in distances:  # the model's median: where the exact CDF crosses 1/2 (bisection in log delay)
        lo, hi = 1e-6, 1e3
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if delay_cdf(mid, d, DENSITY, params) < 0.5 else (lo, mid)
        want.append(math.sqrt(lo * hi))
    assert all(b > a for a, b in zip(want, want[1:]))
    assert all(b > a for a, b in zip(mean_median, mean_median[1:])), list(zip(distances, mean_median))
    np.testing.assert_allclose(mean_median, want, rtol=0.12)


def test_a_complete_graph_has_a_line_per_directed_link_at_its_distance():
    """Every follower listening to every other (nearest_neighbours = count - 2): (N - 1)^2 lines for N = 10 — the
    leader's nine and the followers' 9 x 8 — each pushed at the live distance of its two vehicles."""
    text = (REPO / "configs" / "v-10.yaml").read_text().replace("# nearest_neighbours: 1", "nearest_neighbours: 8")
    sc = load_scenario_text(text, "v-10 (complete)", REPO / "configs")
    sc = dataclasses.replace(sc, shim=parse_shim_section(Node({"mode": "model", "seed": 1}, "test", "shim"), sc))
    links = make_links(sc)
    ids = [1] + list(sc.formation.follower_ids)
    assert len(links.lines) == 81 and {(ids[s], ids[d]) for s, d in links.lines} == {
        (s, d) for d in ids[1:] for s in ids if s != d}
    rng = np.random.default_rng(5)
    pos = rng.uniform(-40.0, 40.0, (10, 2))  # any live positions, not the slots
    links.publish(0.0, np.zeros((10, 2)), pos)
    for (s, d), line in links.lines.items():
        st = line.stats.summary(model=False)
        assert st["count"] == 1 and st["mean_distance_m"] == pytest.approx(float(np.hypot(*(pos[s] - pos[d]))))
