"""The bridge with the delay shim between the vehicles (issue: delay shim, closed loop)."""

from __future__ import annotations


import numpy as np
import pytest
import yaml

from mavswarm.bridge import DelayedLinks, make_links
from mavswarm.config import load_scenario_text
from mavswarm.control import simulate_formation
from mavswarm.reliability import reliability_exact

from test_bridge import REPO, in_memory, read_formation


def scenario_with_shim(shim: dict, **bridge):
    d = yaml.safe_load((REPO / "configs" / "mock.yaml").read_text())
    d["extends"] = str(REPO / "configs" / "paper-triangle.yaml")
    d["shim"] = shim
    d["bridge"].update(bridge)
    return load_scenario_text(yaml.safe_dump(d), "shim-test.yaml")


def fly(sc, tmp_path, duration=30.0, ideal=False):
    fleet, clock, bridge, tlog = in_memory("ardupilot", sc, tmp_path, ideal=ideal)
    bridge.links = make_links(sc, clock)
    bridge.setup()
    summary = bridge.run(duration)
    tlog.close()
    return bridge, summary


def test_uniform_delays_up_to_the_requirement_converge_like_fig2(tmp_path):
    sc = scenario_with_shim({"mode": "uniform", "seed": 3})  # (0, 18.2 ms), the paper's Fig. 2
    bridge, summary = fly(sc, tmp_path)
    assert isinstance(bridge.links, DelayedLinks)
    assert summary.outcome == "converged", summary.events
    t, P, V, E = read_formation(tmp_path / "ticks.csv")
    assert np.abs(E[-1]).max() < 0.05
    # every link delayed every message, uniformly in (0, 18.2 ms)
    for name, st in summary.links.items():
        assert st["count"] > 0.9 * summary.ticks
        assert 0.0 < st["mean_delay_s"] < 0.0182 and st["max_delay_s"] <= 0.0182
        assert st["mean_delay_s"] == pytest.approx(0.0091, abs=0.001)
    assert set(summary.links) == {"1->2", "1->3", "3->2", "2->3"}
    # the logged information delays are the drawn ones plus the sampling staleness (< one tick)
    import csv
    rows = [r for r in csv.DictReader(open(tmp_path / "ticks.csv")) if r["phase"] == "formation"]
    nd = np.array([float(r["follower2_neighbour_delay_s"]) for r in rows])
    assert nd.min() >= 0.0 and nd.max() < 0.0182 + 0.05 + 1e-6
    # and it matches the reference simulator driven by delays of the same law, on the vehicle response the
    # calibrated ArduPilot personality stands for (ArduCopter SITL's, as identified)
    from test_bridge import identified_response

    resp = identified_response()
    rng = np.random.default_rng(0)
    draws = rng.uniform(0, 0.0182, 100_000)
    offs = np.array([f.offset_m for f in sc.formation.followers])
    ft = simulate_formation([(f.gains_x, f.gains_y) for f in sc.formation.followers], offs,
                            np.array(sc.formation.leader_velocity_m_s), P[0, 1:], V[0, 1:], t[-1], 1e-3,
                            delay_fn=lambda tt, s, d: draws[int(tt / 0.05)], leader_pos0_m=P[0, 0],
                            accel_max_m_s2=min(sc.bridge.accel_max_m_s2, resp["accel_m_s2"]),
                            vehicle_lag_s=resp["lag_s"], vehicle_delay_s=resp["delay_s"],
                            setpoint_time_constant_s=sc.bridge.velocity_time_constant_s)
    idx = np.clip(np.round(t / 1e-3).astype(int), 0, len(ft.t_s) - 1)
    ref = np.concatenate([ft.spacing_error_m[idx], ft.velocity_error_m_s[idx]], axis=2)
    assert np.sqrt(((E - ref) ** 2).sum(axis=(1, 2)).mean()) / np.linalg.norm(E[0]) < 0.10


def test_reliability_model_at_lambda_5e_2_converges_and_reports_observed_reliability(tmp_path):
    sc = scenario_with_shim({"mode": "model", "density_per_m2": 5e-2, "seed": 11, "preserve_order": False})
    bridge, summary = fly(sc, tmp_path, duration=40.0)
    assert summary.outcome == "converged", summary.events
    link = sc.wireless.link
    for name, st in summary.links.items():
        p, se = st["observed_reliability"], st["observed_reliability_stderr"]
        lemma = st["lemma1"]
        assert lemma is not None and lemma["distance_m"] > 1.0
        # the distance varies during the run (run-up included): compare with the exact
        # form over the range of distances the link saw, plus 4 standard errors
        assert 0.0 < p < 1.0 and se > 0
        assert abs(p - lemma["exact"]) < 4 * se + 0.03, (name, p, se, lemma)
        assert lemma["approx"] >= lemma["exact"]
    # follower-follower links are short (1.41 m target): better than the 5 m leader links
    ff = summary.links["2->3"]["observed_reliability"]
    lf = summary.links["1->2"]["observed_reliability"]
    assert ff > lf
    assert summary.links["2->3"]["lemma1"]["exact"] == pytest.approx(
        float(reliability_exact(summary.links["2->3"]["mean_distance_m"], 5e-2, 0.0182, link)))


def test_constant_delay_beyond_what_the_run_tolerates_is_visible_in_the_log(tmp_path):
    """A 0.3 s constant delay (below the 454 ms certified bound of the paper's ideal vehicles) still converges on
    them, more slowly. (On the calibrated ArduCopter-like personality it does not settle: with the vehicle in the
    loop the certified bound is 259 ms (`mavswarm analyze configs/vehicle-arducopter.yaml`), and 0.3 s leaves
    a 0.14-0.18 m/s oscillation after 40-80 s; `plan` says so for such a vehicle.)"""
    sc = scenario_with_shim({"mode": "constant", "constant_delay_s": 0.3, "seed": 1}, formation_layer_m=1.5)
    bridge, summary = fly(sc, tmp_path, duration=40.0, ideal=True)
    assert summary.outcome == "converged", summary.events
    import csv
    rows = [r for r in csv.DictReader(open(tmp_path / "ticks.csv")) if r["phase"] == "formation"]
    ld = np.array([float(r["follower3_leader_delay_s"]) for r in rows])
    assert 0.3 <= np.median(ld) <= 0.3 + 0.05


class _SpikeModel:
    """A delay model for fault injection: 5 ms, except ``spike_s`` between ``t0`` and ``t1``."""

    mode = "spike"
    has_sinr = False

    def __init__(self, t0, t1, spike_s):
        self.t0, self.t1, self.spike_s = t0, t1, spike_s

    def sampler(self, rng, link=None):
        from mavswarm.shim import Draw

        model = self

        class S:
            def draw(self, now_s, distance_m):
                return Draw(model.spike_s if model.t0 <= now_s < model.t1 else 0.005)
        return S()

    def describe(self):
        return {"mode": self.mode}


def test_a_delay_spike_far_beyond_the_requirement_is_ridden_out_safely(tmp_path):
    """3 s delays on every link for 3 s mid-formation: followers hold on stale information, then recover."""
    from mavswarm.shim import DelayLine

    sc = scenario_with_shim({"mode": "uniform", "seed": 1})
    fleet, clock, bridge, tlog = in_memory("ardupilot", sc, tmp_path)
    bridge.setup()
    models = {}

    def make_links():
        # the engagement time is known once assembly ends: place the spike relative to it
        t_eng = bridge.t_engage_s
        model = _SpikeModel(t_eng + 5.0, t_eng + 8.0, 3.0)
        models["m"] = model
        lines = {(s, d): DelayLine(model, clock, rng=1, tau_max_s=0.0182, preserve_order=False, link=f"{s}->{d}")
                 for s, d in ((0, 1), (0, 2), (2, 1), (1, 2))}
        return DelayedLinks(lines, [1, 2, 3])

    class Late:  # build the lines at engagement, pass-through before (assembly and run-up)
        def __init__(self):
            self.inner = None
            from mavswarm.bridge import PassThroughLinks
            self.pt = PassThroughLinks()

        def publish(self, t, vel, pos):
            if self.inner is None and clock.now() >= bridge.t_engage_s - 1.0:
                self.inner = make_links()
            (self.inner or self.pt).publish(t, vel, pos)

        def view(self, dst, src, t):
            return (self.inner or self.pt).view(dst, src, t)

        def stats(self, model=True):
            return self.inner.stats() if self.inner else {}

    bridge.links = Late()
    summary = bridge.run(30.0)
    tlog.close()
    assert summary.outcome == "converged", summary.events
    assert summary.min_separation_m > sc.bridge.min_separation_m
    holds = [(t, e) for t, e in summary.events if "holding its velocity" in e]
    fresh = [(t, e) for t, e in summary.events if "fresh again" in e]
    assert {e.split(":")[0] for _, e in holds} == {"follower2", "follower3"}
    t_eng = bridge.t_engage_s
    for t, _ in holds:  # the guard fires within stale_info_s (+ a tick) of the spike's start
        assert t_eng + 5.0 + 1.0 <= t <= t_eng + 5.0 + 1.0 + 0.1
    assert len(fresh) == 2 and all(t > t_eng + 8.0 for t, _ in fresh)
    assert summary.stale_holds == 2
