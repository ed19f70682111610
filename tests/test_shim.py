"""Delay shim: model fidelity (KS, Lemma 1), delay-line semantics, statistics, config, closed loop."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mavswarm.config import ConfigError, Node
from mavswarm.control import control_accel
from mavswarm.reliability import delay_cdf, reliability_approx, reliability_exact
from mavswarm.shim import (
    DelayLine,
    VirtualClock,
    formation_delay_lines,
    load_delay_trace,
    load_shim_model,
    make_delay_model,
    parse_shim_section,
)

TAU = 0.0182
LAM = 5e-2


def _draw(line: DelayLine, n: int, distance_m: float) -> np.ndarray:
    due = [line.push(None, 0.0, distance_m) for _ in range(n)]
    return np.array([math.inf if d is None else d for d in due])


# --------------------------------------------------------------------------- #
# Fidelity to the analytic model
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("distance_m", [4.0, 10.0])
def test_sampled_delays_match_the_analytic_cdf_ks(link, distance_m):
    model = make_delay_model("model", params=link, density_per_m2=LAM)
    line = DelayLine(model, rng=2026, preserve_order=False, tau_max_s=TAU)  # fixed seed; p is uniform over seeds
    d = _draw(line, 10_000, distance_m)
    assert np.all(np.isfinite(d)) and np.all(d > 0)
    res = stats.kstest(d, lambda x: delay_cdf(x, distance_m, LAM, link, exact=True))
    assert res.pvalue > 0.01, res


@pytest.mark.parametrize("distance_m,lam", [(4.0, 5e-2), (10.0, 5e-2), (10.0, 1e-2)])
def test_observed_reliability_matches_lemma1_exact_within_3se(link, distance_m, lam):
    model = make_delay_model("model", params=link, density_per_m2=lam)
    line = DelayLine(model, rng=11, preserve_order=False, tau_max_s=TAU)
    _draw(line, 10_000, distance_m)
    p, se = line.stats.reliability()
    exact = float(reliability_exact(distance_m, lam, TAU, link))
    assert abs(p - exact) <= 3 * se, (p, se, exact)
    s = line.stats.summary()
    assert s["lemma1"]["exact"] == pytest.approx(exact)
    assert s["lemma1"]["approx"] == pytest.approx(float(reliability_approx(distance_m, lam, TAU, link)))
    assert s["lemma1"]["distance_m"] == pytest.approx(distance_m)


def test_delay_follows_the_live_distance(link):
    """Same draws, longer link: SINR scales by d^-alpha, so every delay grows."""
    model = make_delay_model("model", params=link, density_per_m2=LAM)
    near = _draw(DelayLine(model, rng=3, preserve_order=False), 500, 2.0)
    far = _draw(DelayLine(model, rng=3, preserve_order=False), 500, 20.0)
    assert np.all(far > near)


def test_uniform_mode_is_uniform_on_0_tau():
    line = DelayLine(make_delay_model("uniform", uniform_max_s=TAU), rng=5, preserve_order=False)
    d = _draw(line, 10_000, 1.0)
    assert d.min() > 0 and d.max() <= TAU
    assert stats.kstest(d, "uniform", args=(0.0, TAU)).pvalue > 0.01


def test_constant_mode():
    line = DelayLine(make_delay_model("constant", constant_delay_s=0.03), tau_max_s=0.05)
    assert line.push("a", 1.0) == pytest.approx(1.03)
    assert line.pop_due(1.0299) == [] and line.pop_due(1.03) == ["a"]
    assert line.stats.reliability()[0] == 1.0


def test_seed_reproduces_a_run_and_links_differ(link):
    model = make_delay_model("model", params=link, density_per_m2=LAM)
    from mavswarm.shim import make_rng

    a = _draw(DelayLine(model, rng=make_rng(42, "2->3"), preserve_order=False), 100, 5.0)
    b = _draw(DelayLine(model, rng=make_rng(42, "2->3"), preserve_order=False), 100, 5.0)
    c = _draw(DelayLine(model, rng=make_rng(42, "3->2"), preserve_order=False), 100, 5.0)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_coherence_time_holds_the_channel_then_redraws(link):
    model = make_delay_model("model", params=link, density_per_m2=LAM, coherence_time_s=0.1)
    line = DelayLine(model, rng=1, preserve_order=False)
    t = (np.arange(100) + 0.5) * 0.01  # away from the interval boundaries k * 0.1
    delays = np.array([line.push(None, ti, 5.0) - ti for ti in t])
    blocks = delays.reshape(10, 10)  # 10 coherence intervals of 10 packets
    assert np.allclose(blocks, blocks[:, :1])  # constant within an interval
    assert len(np.unique(np.round(blocks[:, 0], 12))) == 10  # redrawn across intervals


# --------------------------------------------------------------------------- #
# Delay-line semantics
# --------------------------------------------------------------------------- #


def test_drop_late_drops_exactly_the_late_ones(link):
    model = make_delay_model("model", params=link, density_per_m2=1e-1)
    ref = _draw(DelayLine(model, rng=9, preserve_order=False), 2000, 10.0)
    line = DelayLine(model, rng=9, policy="drop_late", tau_max_s=TAU, preserve_order=False)
    got = _draw(line, 2000, 10.0)
    late = ref > TAU
    assert late.any() and (~late).any()
    assert np.all(np.isinf(got[late])) and np.array_equal(got[~late], ref[~late])
    s = line.stats
    assert s.dropped["late"] == late.sum() and s.count == 2000
    line.pop_due(10.0)
    assert s.delivered == (~late).sum()
    assert s.summary()["delivered_within_tau_max"] == 1.0


def test_drop_below_sinr_floor(link):
    model = make_delay_model("model", params=link, density_per_m2=1e-1)
    floor_db = 5.0
    line = DelayLine(model, rng=2, policy="drop_below_sinr_floor", sinr_floor_db=floor_db, preserve_order=False)
    got = _draw(line, 2000, 10.0)
    # SINR >= floor  <=>  delay <= S / (W log2(1 + floor))
    tau_floor = link.packet_size_bits / (link.bandwidth_hz * math.log2(1 + 10 ** (floor_db / 10)))
    kept = np.isfinite(got)
    assert np.all(got[kept] <= tau_floor * (1 + 1e-9))
    assert line.stats.dropped["sinr_floor"] == (~kept).sum() > 0


def test_sinr_floor_needs_the_wireless_model():
    with pytest.raises(ValueError, match="needs mode 'model'"):
        DelayLine(make_delay_model("uniform", uniform_max_s=0.01), policy="drop_below_sinr_floor", sinr_floor_db=0.0)
    with pytest.raises(ValueError, match="unknown policy"):
        DelayLine(make_delay_model("constant", constant_delay_s=0.0), policy="nope")


def test_preserve_order_never_reorders_and_holds_behind_a_late_message():
    # overtaken="hold": the ordered link's head-of-line blocking (the default, "drop", is in test_shim_order.py)
    line = DelayLine(make_delay_model("uniform", uniform_max_s=0.05), rng=4, preserve_order=True, overtaken="hold")
    clock_t = np.arange(0, 2.0, 0.002)
    for i, t in enumerate(clock_t):
        line.push(i, t)
    out = line.pop_due(10.0)
    assert out == list(range(len(clock_t)))
    assert line.stats.summary()["mean_order_hold_s"] > 0


def test_unordered_line_lets_messages_overtake():
    line = DelayLine(make_delay_model("uniform", uniform_max_s=0.05), rng=4, preserve_order=False)
    for i, t in enumerate(np.arange(0, 2.0, 0.002)):
        line.push(i, t)
    out = line.pop_due(10.0)
    assert sorted(out) == list(range(1000)) and out != list(range(1000))


def test_latest_is_the_freshest_delivered_state_with_a_clock():
    clock = VirtualClock()
    line = DelayLine(make_delay_model("trace", trace=_trace_obj([0.0, 0.01, 0.02], [0.05, 0.001, 0.001])),
                     clock, preserve_order=False)
    assert line.latest() is None
    line.push("old")          # t = 0, delivered at 0.05
    clock.advance(0.01)
    line.push("new")          # t = 0.01, delivered at 0.011
    clock.advance(0.005)
    assert line.latest() == "new"
    clock.advance(0.05)       # "old" arrives late: must not replace "new"
    assert line.latest() == "new"
    assert line.stats.delivered == 2


def _trace_obj(t, d):
    from mavswarm.shim import DelayTrace

    return DelayTrace(np.array(t, float), np.array(d, float), None)


def test_histogram_counts_every_message(link):
    line = DelayLine(make_delay_model("model", params=link, density_per_m2=LAM), rng=0, preserve_order=False,
                     tau_max_s=TAU)
    _draw(line, 3000, 8.0)
    bins = line.stats.summary()["histogram"]["bins"]
    assert sum(b["count"] for b in bins) == 3000
    assert all(b["lo_s"] < b["hi_s"] for b in bins)


# --------------------------------------------------------------------------- #
# Trace replay
# --------------------------------------------------------------------------- #


def test_trace_replay_step_lookup_and_links(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("t_s,delay_s,link\n0,0.010,a\n0.5,0.020,a\n0,0.001,b\n1.0,0.030,a\n")
    tr = load_delay_trace(p)
    la = DelayLine(make_delay_model("trace", trace=tr), link="a", preserve_order=False)
    lb = DelayLine(make_delay_model("trace", trace=tr), link="b", preserve_order=False)
    got = [la.push(None, 100.0 + t) - (100.0 + t) for t in (0.0, 0.2, 0.5, 0.9, 1.0, 5.0)]
    assert got == pytest.approx([0.010, 0.010, 0.020, 0.020, 0.030, 0.030])
    assert lb.push(None, 3.0) - 3.0 == pytest.approx(0.001)
    with pytest.raises(ValueError, match="no rows for link 'c'"):
        DelayLine(make_delay_model("trace", trace=tr), link="c")


@pytest.mark.parametrize(
    "text,needle",
    [
        ("t_s,delay_s\n0,0.01\n1,x\n", "line 3: expected two numbers"),
        ("t_s,delay_s\n0,0.01\n1,-0.01\n", "line 3: expected delay_s >= 0"),
        ("t_s,delay_s\n1,0.01\n0,0.01\n", "line 3: t_s goes backwards"),
        ("t_s,delay_s\n0,0.01,7\n", "line 2: expected 2 columns"),
        ("time,delay\n0,0.01\n", "line 1: expected the header"),
        ("t_s,delay_s\n0,nan\n", "line 2: expected finite"),
        ("t_s,delay_s\n", "no data rows"),
    ],
)
def test_malformed_trace_rows_name_file_and_line(tmp_path, text, needle):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_delay_trace(p)
    assert str(p) in str(ei.value) and needle in str(ei.value)


# --------------------------------------------------------------------------- #
# Configuration
# --------------------------------------------------------------------------- #


def test_shim_section_defaults_come_from_the_scenario(paper):
    cfg = parse_shim_section(Node(None, "x.yaml", "shim"), paper)
    assert cfg.mode == "model" and cfg.tau_max_s == paper.stability.delay_requirement_s
    assert cfg.density_per_m2 == paper.wireless.interferer_densities_per_m2[0]
    assert cfg.policy == "deliver_late" and cfg.preserve_order and cfg.redraw == "per_packet"
    assert cfg.distance_m == pytest.approx(math.sqrt(2.0))
    line = cfg.delay_line(VirtualClock(), link="2->3")
    assert line.tau_max_s == cfg.tau_max_s and line.default_distance_m == cfg.distance_m


def test_shim_section_full(paper, tmp_path):
    (tmp_path / "tr").mkdir()
    (tmp_path / "tr" / "d.csv").write_text("t_s,delay_s\n0,0.004\n")
    sec = {"mode": "trace", "trace_csv": "tr/d.csv", "policy": "drop_late", "tau_max_s": 0.01,
           "preserve_order": False, "seed": 3}
    cfg = parse_shim_section(Node(sec, str(tmp_path / "m.yaml"), "shim"), paper)
    assert cfg.trace_csv == tmp_path / "tr" / "d.csv" and cfg.seed == 3 and not cfg.preserve_order
    assert cfg.delay_line().push(None, 0.0) == pytest.approx(0.004)


@pytest.mark.parametrize(
    "sec,needle",
    [
        ({"mode": "fast"}, "shim.mode: expected one of model, constant, uniform, trace"),
        ({"policy": "drop_below_sinr_floor"}, "shim.sinr_floor_db: policy drop_below_sinr_floor needs"),
        ({"mode": "uniform", "policy": "drop_below_sinr_floor", "sinr_floor_db": 1.0}, "shim.policy:"),
        ({"mode": "constant"}, "shim.constant_delay_s: mode constant needs"),
        ({"uniform_max_s": 0.01}, "shim.uniform_max_s: uniform_max_s is only used with mode: uniform"),
        ({"redraw": "coherence_time"}, "shim.coherence_time_s: redraw: coherence_time needs"),
        ({"tau_max_s": -1}, "shim.tau_max_s: expected a number > 0"),
        ({"density": 1}, "shim.density: unknown key"),
        ({"mode": "trace", "trace_csv": "missing.csv"}, "shim.trace_csv: no such file conf/missing.csv"),
        ([1, 2], "shim: expected a mapping"),
    ],
)
def test_shim_section_errors_name_file_and_key(paper, sec, needle):
    with pytest.raises(ConfigError) as ei:
        parse_shim_section(Node(sec, "conf/m.yaml", "shim"), paper)
    assert needle in str(ei.value)
    assert "m.yaml" in str(ei.value)


def test_load_shim_model_variants(tmp_path):
    from mavswarm.config import default_scenario_path

    only = tmp_path / "only.yaml"
    only.write_text("shim:\n  mode: uniform\n  uniform_max_s: 0.0182\n")
    sc, cfg = load_shim_model(only)
    assert sc.name == "paper-triangle" and cfg.mode == "uniform"
    both = tmp_path / "both.yaml"
    both.write_text(Path(default_scenario_path()).read_text() + "\nshim:\n  density_per_m2: 0.05\n  seed: 1\n")
    sc, cfg = load_shim_model(both)
    assert cfg.density_per_m2 == 0.05 and cfg.seed == 1
    sc, cfg = load_shim_model(default_scenario_path())
    assert cfg.mode == "model"
    bad = tmp_path / "bad.yaml"
    bad.write_text("shim:\n  policy: later\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: shim.policy: expected one of"):
        load_shim_model(bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_shim_model(tmp_path / "nope.yaml")
    typo = tmp_path / "typo.yaml"
    typo.write_text("formation: {}\nshim: {}\n")
    with pytest.raises(ConfigError, match=r"typo.yaml: formation"):
        load_shim_model(typo)


# --------------------------------------------------------------------------- #
# Closed loop: the paper's follower law on delay-line-delivered states
# --------------------------------------------------------------------------- #


def _closed_loop(paper, cfg_section: dict, duration_s: float = 25.0, dt_s: float = 0.002):
    """Leader + followers as double integrators; each follower acts on the freshest state
    delivered by its delay lines (leader 1 -> i and neighbour j -> i), the spacing by radar."""
    cfg = parse_shim_section(Node(cfg_section, "<test>", "shim"), paper)
    clock = VirtualClock()
    fs = paper.formation.followers
    n = len(fs)
    ids = [1] + [f.id for f in fs]
    offsets = np.array([f.offset_m for f in fs])
    vl = np.array(paper.formation.leader_velocity_m_s)
    pos = np.zeros((n + 1, 2))
    vel = np.zeros((n + 1, 2))
    vel[0] = vl
    for i, f in enumerate(fs):
        ic = next(c for c in paper.simulation.initial_conditions if c.follower_id == f.id)
        pos[i + 1] = -offsets[i] - np.array(ic.spacing_error_m)  # delta = x1 - xi - xbar
        vel[i + 1] = vl + np.array(ic.velocity_error_m_s)
    links = formation_delay_lines(cfg, paper, clock)
    assert set(links) == {(1, 2), (1, 3), (3, 2), (2, 3)}
    idx = {vid: k for k, vid in enumerate(ids)}
    steps = int(duration_s / dt_s)
    err = np.zeros((steps, n, 2))
    for k in range(steps):
        t = clock.now()
        for (src, dst), line in links.items():
            dist = float(np.linalg.norm(pos[idx[src]] - pos[idx[dst]]))
            line.push(vel[idx[src]].copy(), t, dist)
        acc = np.zeros((n, 2))
        for i, f in enumerate(fs):
            me = i + 1
            v1 = links[(1, f.id)].latest(t)
            v1 = vel[me] if v1 is None else v1
            d1 = pos[0] - pos[me] - offsets[i]
            dji, vj = [], []
            for j in f.neighbours:
                jj = idx[j]
                dji.append(pos[jj] - pos[me] - (offsets[i] - offsets[jj - 1]))
                v = links[(j, f.id)].latest(t)
                vj.append(vel[me] if v is None else v)
            for ax, g in ((0, f.gains_x), (1, f.gains_y)):
                acc[i, ax] = control_accel(g, d1[ax], [d[ax] for d in dji], v1[ax], [v[ax] for v in vj],
                                           vel[me, ax])
            err[k, i] = d1
        vel[1:] += dt_s * acc
        pos[1:] += dt_s * vel[1:]
        pos[0] += dt_s * vel[0]
        clock.advance(dt_s)
    return err, links


def test_closed_loop_converges_with_uniform_delays(paper):
    err, links = _closed_loop(paper, {"mode": "uniform", "uniform_max_s": 0.0182, "seed": 1})
    e0 = np.abs(err[0]).max()
    assert e0 > 1.0
    assert np.abs(err[-500:]).max() < 1e-3 * e0  # converged as in Fig. 2
    for line in links.values():
        s = line.stats.summary()
        assert s["observed_reliability"] == 1.0 and s["count"] == len(err)


@pytest.mark.parametrize("section", [
    {"preserve_order": False},                      # freshest state wins, late ones still delivered
    {"policy": "drop_late", "preserve_order": True},  # ordered link, deadline enforced
])
def test_closed_loop_converges_with_the_wireless_model_and_reports_reliability(paper, link, section):
    err, links = _closed_loop(paper, {"mode": "model", "density_per_m2": 5e-2, "seed": 2, **section})
    assert np.abs(err[-500:]).max() < 1e-3 * np.abs(err[0]).max()
    s = links[(2, 3)].stats.summary()
    assert 0.5 < s["observed_reliability"] <= 1.0 and s["lemma1"] is not None
    # follower-to-follower links end at the target spacing sqrt(2) m
    assert s["mean_distance_m"] == pytest.approx(math.sqrt(2.0), rel=0.2)
    p, se = s["observed_reliability"], s["observed_reliability_stderr"]
    exact = float(reliability_exact(s["mean_distance_m"], 5e-2, TAU, link))
    assert abs(p - exact) < 5 * se + 0.02  # distance varies early on: Lemma 1 at the mean is indicative


@pytest.mark.parametrize("modname", ["mavswarm.shim", "mavswarm.shim_proxy"])
def test_shim_api_is_documented(modname):
    import importlib
    import inspect

    mod = importlib.import_module(modname)
    assert mod.__doc__ and len(mod.__doc__) > 200
    for name in mod.__all__:
        obj = getattr(mod, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert obj.__doc__, f"{modname}.{name} has no docstring"
            if inspect.isclass(obj):
                for meth, fn in vars(obj).items():
                    if inspect.isfunction(fn) and not meth.startswith("_"):
                        assert fn.__doc__, f"{modname}.{name}.{meth} has no docstring"


def test_shim_logic_never_sleeps():
    import inspect

    import mavswarm.shim as shim
    import mavswarm.shim_proxy as proxy

    for mod in (shim, proxy):
        assert "time.sleep" not in inspect.getsource(mod)


def test_format_link_summary_shows_reliability_beside_lemma1_and_a_histogram(link):
    from mavswarm.shim import format_link_summary

    line = DelayLine(make_delay_model("model", params=link, density_per_m2=LAM), rng=0, preserve_order=False,
                     tau_max_s=TAU)
    _draw(line, 1000, 4.0)
    text = format_link_summary("2->3", line.stats.summary())
    assert "2->3: n 1000" in text and "Lemma 1 at 4.00 m" in text and "observed 0." in text
    counts = [int(x) for x in text.split("delays:")[1].split()[1::2]]
    assert sum(counts) == 1000
    empty = DelayLine(make_delay_model("constant", constant_delay_s=0.0)).stats.summary()
    assert "n/a" in format_link_summary("x", empty)
