"""Stability with the vehicles in the loop (issue 14): the paper's law, the bridge's set-point rule
v_cmd = v + T u, each follower's identified velocity response and the inter-follower delay."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavswarm.control import FollowerGains, error_matrices
from mavswarm.stability import (
    analyze_axes_with_vehicles,
    constant_delay_margin,
    lag_interval_s,
    max_vehicle_delay_s,
    rightmost_root,
    simulate_vehicle_loop,
    steady_spacing_error_m,
    system_delay_margin,
    system_rightmost_root,
    system_time_varying_bound,
    time_varying_delay_bound,
    vehicle_loop_system,
)
from mavswarm.vehicle_model import VehicleModel as V

T = 0.6  # the bridge's velocity_time_constant_s in every shipped config
REQ = 0.0182
FRAGILE = [FollowerGains(10.121, 0.118, 5.9, 2.306), FollowerGains(10.513, 0.022, 19.299, 1.205)]
E0 = np.array([0.5, -0.3, 0.2, 0.1])


def growth_rate(m1, m2, vehicles, tau_s, duration_s=60.0, dt_s=2e-3):
    """Log-slope of the simulated error envelope between [20, 30] s and the last 10 s."""
    t, e = simulate_vehicle_loop(m1, m2, vehicles, T, E0, duration_s, dt_s, delay_fn=lambda _t: tau_s)
    a = np.abs(e[(t > 20) & (t < 30)]).max()
    b = np.abs(e[t > duration_s - 10]).max()
    return math.log(b / a) / (duration_s - 35.0)


# ------------------------------------------------------------------ the zero-lag limit


@pytest.mark.parametrize("gains", ["paper", "fragile"])
def test_ideal_vehicle_is_exactly_the_papers_system(paper_matrices, gains):
    m1, m2 = paper_matrices[:2] if gains == "paper" else error_matrices(FRAGILE)
    sys = vehicle_loop_system(m1, m2, [V.ideal(T)] * 2, T)
    a, b = sys.delay_free()
    np.testing.assert_allclose(a, m1, atol=1e-12)
    np.testing.assert_allclose(b, m2, atol=1e-12)
    assert system_time_varying_bound(sys) == pytest.approx(time_varying_delay_bound(m1, m2), rel=1e-9)
    want = constant_delay_margin(m1, m2).margin_s
    got = system_delay_margin(sys).margin_s
    assert (math.isinf(want) and math.isinf(got)) or got == pytest.approx(want, rel=1e-6)
    for tau in (0.0, REQ, 0.3):
        assert system_rightmost_root(sys, tau) == pytest.approx(rightmost_root(m1, m2, tau), abs=1e-8)


def test_vanishing_vehicle_delay_tends_to_todays_numbers(paper_matrices):
    m1, m2, _ = paper_matrices
    ideal = time_varying_delay_bound(m1, m2)  # 454.17 ms
    prev = None
    for d in (0.1, 0.01, 1e-3, 1e-5):
        h = system_time_varying_bound(vehicle_loop_system(m1, m2, [V(T, d)] * 2, T))
        assert h < ideal + 1e-9
        if prev is not None:
            assert h > prev  # monotone towards the paper's number
        prev = h
    assert prev == pytest.approx(ideal, rel=1e-3)
    assert ideal * 1e3 == pytest.approx(454.17, abs=0.01)


def test_a_lag_the_bridge_does_not_know_only_rescales_the_gains(paper_matrices):
    # v_cmd = v + T u through a first-order lag tau (no delay): dv/dt = (T / tau) u, gains scaled by T / tau
    m1, m2, _ = paper_matrices
    tau = 0.9
    sys = vehicle_loop_system(m1, m2, [V(tau)] * 2, T)
    a, b = sys.delay_free()
    scaled1, scaled2 = m1.copy(), m2.copy()
    scaled1[2:] *= T / tau
    scaled2[2:] *= T / tau
    np.testing.assert_allclose(a, scaled1, atol=1e-12)
    np.testing.assert_allclose(b, scaled2, atol=1e-12)


# ------------------------------------------------------------------ each margin bracketed by simulation


def test_constant_delay_margin_is_bracketed_by_simulation(paper_matrices):
    m1, m2, _ = paper_matrices
    vs = [V(0.3, 0.3)] * 2
    sys = vehicle_loop_system(m1, m2, vs, T)
    dm = system_delay_margin(sys)
    assert 0.2 < dm.margin_s < 0.26  # 230.7 ms: the paper's gains are no longer delay-independent
    # a root on the imaginary axis at the margin
    s = 1j * dm.crossing_omega_rad_s
    c = sys.char_matrix(s, dm.margin_s)
    assert abs(np.linalg.det(c)) < 1e-6 * abs(np.linalg.det(sys.char_matrix(s, 0.0)))
    assert growth_rate(m1, m2, vs, 0.9 * dm.margin_s) < -0.01
    assert growth_rate(m1, m2, vs, 1.1 * dm.margin_s) > 0.01


def test_certified_bound_is_below_the_exact_margin_and_holds_for_a_switching_delay(paper_matrices):
    m1, m2, _ = paper_matrices
    vs = [V(0.3, 0.3)] * 2
    sys = vehicle_loop_system(m1, m2, vs, T)
    h = system_time_varying_bound(sys)
    assert 0.05 < h < system_delay_margin(sys).margin_s
    # a delay jumping between 0 and 0.95 h every 0.37 s: decays
    t, e = simulate_vehicle_loop(m1, m2, vs, T, E0, 40.0, 2e-3,
                                 delay_fn=lambda tt: 0.95 * h * (int(tt / 0.37) % 2))
    assert np.abs(e[t > 35]).max() < 0.05 * np.abs(e[t < 5]).max()


def test_largest_vehicle_delay_is_bracketed_by_simulation(paper_matrices):
    m1, m2, _ = paper_matrices
    vs = [V(0.3, 0.3)] * 2
    dmax = max_vehicle_delay_s(m1, m2, vs, T, REQ)
    assert 0.4 < dmax < 0.5  # 461 ms
    for f, sign in ((0.9, -1), (1.1, +1)):
        vv = [dataclasses.replace(v, delay_s=dmax * f) for v in vs]
        assert sign * growth_rate(m1, m2, vv, REQ) > 0.01


def test_smallest_vehicle_lag_is_bracketed_by_simulation(paper_matrices):
    m1, m2, _ = paper_matrices
    vs = [V(0.3, 0.3)] * 2
    lo, hi = lag_interval_s(m1, m2, vs, T, REQ)
    assert 0.14 < lo < 0.18 and math.isinf(hi)  # 162 ms; slower vehicles only slow the formation down
    for f, sign in ((1.15, -1), (0.85, +1)):
        vv = [dataclasses.replace(v, lag_s=lo * f) for v in vs]
        assert sign * growth_rate(m1, m2, vv, REQ, duration_s=45.0) > 0.01


# ------------------------------------------------------------------ heterogeneous followers


def test_heterogeneous_followers_root_matches_simulation_and_margin_is_bracketed(paper_matrices):
    m1, m2, _ = paper_matrices
    vs = [V(0.3, 0.3), V(0.3, 0.35, gain=0.9, slow_fraction=0.2, slow_lag_s=3.0)]
    sys = vehicle_loop_system(m1, m2, vs, T)
    assert sys.dim == 2 + 1 + 2  # delta x2, one lag state, two states for the slow-part vehicle
    assert len(sys.terms) == 2  # two distinct vehicle delays
    dm = system_delay_margin(sys)
    assert 0.35 < dm.margin_s < 0.45  # 401 ms
    lo_rate = growth_rate(m1, m2, vs, 0.85 * dm.margin_s)
    hi_rate = growth_rate(m1, m2, vs, 1.15 * dm.margin_s)
    assert lo_rate < -0.01 and hi_rate > 0.01
    # the rightmost root is the simulated envelope's rate
    assert lo_rate == pytest.approx(system_rightmost_root(sys, 0.85 * dm.margin_s).real, abs=0.01)
    assert hi_rate == pytest.approx(system_rightmost_root(sys, 1.15 * dm.margin_s).real, abs=0.01)
    # not the margin of either vehicle flying both slots
    for v in vs:
        assert system_delay_margin(vehicle_loop_system(m1, m2, [v, v], T)).margin_s != pytest.approx(
            dm.margin_s, rel=0.02)


def test_loop_unstable_without_link_delay_has_zero_margin():
    # FRAGILE gains with these vehicles are unstable at tau = 0 (and, oddly, stabilised by ~0.1 s of delay):
    # the margin of a loop that is not stable to begin with is 0, and so is the certified bound
    m1, m2 = error_matrices(FRAGILE)
    sys = vehicle_loop_system(m1, m2, [V(0.25, 0.05), V(0.4, 0.02, gain=0.9, slow_fraction=0.2, slow_lag_s=3.0)], T)
    assert system_rightmost_root(sys, 0.0).real > 0
    assert system_delay_margin(sys).margin_s == 0.0
    assert system_time_varying_bound(sys) == 0.0


def test_steady_spacing_error_of_a_gain_shortfall(paper_matrices):
    m1, _, _ = paper_matrices
    d = steady_spacing_error_m(m1, [V(0.6, gain=0.95)] * 2, T, 5.0)
    # u* = (1 - K) v / (K T) = 0.4386 m/s^2; spacing gains [[2.5, -1.5], [-1.5, 2.5]] -> delta* = u*
    np.testing.assert_allclose(d, [0.05 * 5.0 / (0.95 * 0.6)] * 2, rtol=1e-12)
    assert np.all(steady_spacing_error_m(m1, [V(0.6)] * 2, T, 5.0) == 0)


def test_analysis_of_both_axes(paper_matrices):
    from mavswarm.config import load_scenario

    sc = load_scenario()
    rep = analyze_axes_with_vehicles(sc.axis_matrices(), [V(0.45, 0.15, accel_max_m_s2=2.0)] * 2, T, REQ)
    assert rep.stable_at_requirement and rep.delay_independent
    assert rep.requirement_s < rep.time_varying_bound_s < time_varying_delay_bound(*sc.axis_matrices()["x"])
    assert rep.lag_interval_s[0] < 0.45 < rep.lag_interval_s[1]
    assert 0.15 < rep.max_vehicle_delay_s < 2.0


def test_bad_input():
    m1, m2 = error_matrices(FRAGILE)
    with pytest.raises(ValueError, match="vehicle models for 2 followers"):
        vehicle_loop_system(m1, m2, [V(0.5)], T)
    with pytest.raises(ValueError, match="velocity_time_constant_s"):
        vehicle_loop_system(m1, m2, [V(0.5)] * 2, 0.0)
    with pytest.raises(ValueError, match="tau_s"):
        system_rightmost_root(vehicle_loop_system(m1, m2, [V(0.5)] * 2, T), math.inf)


def test_an_integrating_setpoint_rule_loses_stability_near_one_second_of_lag(paper_matrices):
    # the naive rule v_cmd' = u (the paper's velocity integrated and handed over) is what lag destabilises:
    # the 4-state simulation (unstable at 1 s); the bridge's v + T u cancels the lag instead
    m1, m2, _ = paper_matrices
    near_ideal = vehicle_loop_system(m1, m2, [V(1e-4)] * 2, T, "integral")
    assert system_rightmost_root(near_ideal, REQ) == pytest.approx(rightmost_root(m1, m2, REQ), abs=1e-4)
    lo, hi = lag_interval_s(m1, m2, [V(0.5)] * 2, T, REQ, setpoint_rule="integral")
    assert lo <= 1e-3 and 0.9 < hi < 1.0
    assert math.isinf(lag_interval_s(m1, m2, [V(0.5)] * 2, T, REQ)[1])
    with pytest.raises(ValueError, match="setpoint_rule"):
        vehicle_loop_system(m1, m2, [V(0.5)] * 2, T, "bogus")
