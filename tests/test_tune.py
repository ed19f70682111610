"""``mavswarm tune``, the reference simulator of the bridge's loop, the with-vehicle analysis and plan check."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavswarm.analysis import analyze_scenario, binding_limit
from mavswarm.config import ConfigError, load_scenario
from mavswarm.control import simulate_formation
from mavswarm.plan import vehicle_margin_check
from mavswarm.tune import evaluate_gains, simulate_bridge_loop, tune_gains
from mavswarm.vehicle_model import VehicleModel as V

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "paper-triangle.yaml"


def scenario_with(tmp_path, body: str, name="sc.yaml"):
    p = tmp_path / name
    p.write_text(f"extends: {PAPER}\n" + body)
    return load_scenario(p)


def test_bridge_loop_with_the_ideal_vehicle_is_the_papers_formation():
    sc = load_scenario()
    n = 2
    d0 = np.stack([sc.initial_error_state(a)[:n] for a in ("x", "y")], axis=1)
    z0 = np.stack([sc.initial_error_state(a)[n:] for a in ("x", "y")], axis=1)
    g = [f.gains_x for f in sc.formation.followers]
    r = simulate_bridge_loop(g, sc.formation.neighbour_indices(), [V.ideal(0.6)] * 2, 0.6, 1e9,
                             sc.formation.leader_velocity_m_s, d0, z0, link_delay_s=0.0, rate_hz=1000.0,
                             duration_s=10.0, dt_s=1e-3)
    offs = np.array([f.offset_m for f in sc.formation.followers])
    vbar = np.array(sc.formation.leader_velocity_m_s)
    ref = simulate_formation([(f.gains_x, f.gains_y) for f in sc.formation.followers], offs, vbar,
                             -offs - d0, vbar + z0, 10.0, 1e-3, neighbours=sc.formation.neighbour_indices())
    np.testing.assert_allclose(r.spacing_error_m[::500], ref.spacing_error_m[::500], atol=5e-3)
    np.testing.assert_allclose(r.velocity_error_m_s[::500], ref.velocity_error_m_s[::500], atol=5e-3)


def test_a_gain_shortfall_leaves_the_predicted_standing_error(tmp_path):
    sc = scenario_with(tmp_path, "vehicle_model: {lag_s: 0.6, gain: 0.95}\n")
    e = evaluate_gains(sc, sc.formation.followers[0].gains_x, duration_s=40.0)
    assert e.standing_spacing_error_m == pytest.approx(0.05 * 5 / (0.95 * 0.6), rel=1e-9)
    r = simulate_bridge_loop([sc.formation.followers[0].gains_x] * 2, sc.formation.neighbour_indices(),
                             sc.vehicle_model, 0.6, 1e9, (5.0, 5.0), np.zeros((2, 2)), np.zeros((2, 2)), 0.0182,
                             duration_s=40.0)
    assert r.final_spacing_error_m == pytest.approx(e.standing_spacing_error_m, rel=0.02)


def test_tune_does_not_do_worse_than_the_configured_gains(tmp_path):
    sc = scenario_with(tmp_path, "vehicle_model: {lag_s: 0.45, delay_s: 0.15, accel_max_m_s2: 2.0}\n")
    rep = tune_gains(sc, "settling", max_evals=14)
    assert rep.tuned.settling_time_s <= rep.configured.settling_time_s
    assert rep.tuned.time_varying_bound_s >= 2 * sc.stability.delay_requirement_s
    assert rep.tuned.rightmost_root_real < 0
    rep2 = tune_gains(sc, "margin", max_evals=14)
    assert rep2.tuned.time_varying_bound_s >= rep2.configured.time_varying_bound_s
    assert rep2.tuned.settling_time_s <= rep2.configured.settling_time_s + 1e-9
    json.dumps(rep.to_dict())


def test_analyze_shows_the_with_vehicle_numbers_beside_the_papers(tmp_path):
    ideal = analyze_scenario(scenario_with(tmp_path, "vehicle_model: {lag_s: 0.6}\n", "a.yaml"))
    s, w = ideal.stability, ideal.vehicle
    assert w.loop.time_varying_bound_s == pytest.approx(s.time_varying_bound_s, rel=1e-9)
    assert w.loop.rightmost_root_at_requirement == pytest.approx(s.rightmost_root_at_requirement, abs=1e-9)
    real = analyze_scenario(scenario_with(tmp_path, "vehicle_model: {lag_s: 0.45, delay_s: 0.15}\n", "b.yaml"))
    d = real.to_dict()["with_vehicle"]
    assert d["time_varying_bound_s"] < ideal.stability.time_varying_bound_s
    assert d["stable_at_requirement"] and d["requirement_met"]["time_varying_bound"]
    assert analyze_scenario(load_scenario()).vehicle is None
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "analyze", str(tmp_path / "b.yaml")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "With the vehicles in the loop" in r.stdout


def test_plan_check_says_which_limit_binds(tmp_path):
    slow = scenario_with(tmp_path, "vehicle_model: {lag_s: 0.3, delay_s: 0.7}\n", "slow.yaml")
    chk = vehicle_margin_check(slow, "time_varying")
    assert not chk.ok and chk.binds == "vehicle response" and "binds" in chk.detail
    fine = scenario_with(tmp_path, "vehicle_model: {lag_s: 0.6, delay_s: 0.05}\n", "fine.yaml")
    chk = vehicle_margin_check(fine, "time_varying")
    assert chk.ok and chk.radio_factor > 10
    # a requirement beyond the bound: the radio delay binds
    far = dataclasses.replace(fine, stability=dataclasses.replace(fine.stability, delay_requirement_s=0.5))
    chk = binding_limit(far)
    assert not chk.ok and chk.binds == "radio delay" and chk.radio_factor < 1
    assert vehicle_margin_check(load_scenario(), "time_varying") is None


@pytest.mark.parametrize("body, where", [
    ("vehicle_model: {delay_s: 0.1}\n", "vehicle_model.lag_s"),
    ("vehicle_model: {lag_s: -1}\n", "vehicle_model.lag_s"),
    ("vehicle_model: {lag_s: 0.5, lagg_s: 1}\n", "vehicle_model.lagg_s"),
    ("vehicle_model: {lag_s: 0.5, followers: {7: {lag_s: 1}}}\n", "vehicle_model.followers.7"),
    ("vehicle_model: {lag_s: 0.5, followers: {3: {gain: 0}}}\n", "vehicle_model.followers.3.gain"),
    ("vehicle_model: {lag_s: 0.5, slow_fraction: 1.5}\n", "vehicle_model.slow_fraction"),
])
def test_vehicle_model_section_errors_name_the_key(tmp_path, body, where):
    with pytest.raises(ConfigError) as exc:
        scenario_with(tmp_path, body)
    assert f": {where}" in str(exc.value) and str(tmp_path) in str(exc.value)


def test_vehicle_model_section_per_follower(tmp_path):
    sc = scenario_with(tmp_path, "vehicle_model:\n  lag_s: 0.5\n  accel_max_m_s2: null\n"
                                 "  followers: {3: {lag_s: 0.9, slow_fraction: 0.1, slow_lag_s: 5}}\n")
    a, b = sc.vehicle_model
    assert a.lag_s == 0.5 and math.isinf(a.accel_max_m_s2) and not a.has_slow_part
    assert b.lag_s == 0.9 and b.has_slow_part and b.slow_lag_s == 5


def test_tune_cli(tmp_path):
    def run(*a):
        return subprocess.run([sys.executable, "-m", "mavswarm.cli", "tune", *a], capture_output=True, text=True,
                              timeout=300)

    r = run(str(PAPER))
    assert r.returncode == 2 and "no vehicle_model" in r.stderr and "Traceback" not in r.stderr
    cfg = tmp_path / "v.yaml"
    cfg.write_text(f"extends: {PAPER}\nvehicle_model: {{lag_s: 0.45, delay_s: 0.15, accel_max_m_s2: 2.0}}\n")
    r = run(str(cfg), "--evals", "2")
    assert r.returncode == 2 and "--evals" in r.stderr
    r = run(str(cfg), "--evals", "6", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["tuned"]["settling_time_s"] <= d["configured"]["settling_time_s"]
