"""The control model: M1/M2 from the law, the typo, and the two reference simulators."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from mavswarm.control import (
    FollowerGains,
    control_accel,
    error_matrices,
    printed_error_matrices,
    simulate_error_dynamics,
    simulate_formation,
)

from paperdata import PAPER_GAINS


def test_matrices_match_eq9_for_table1(paper_matrices):
    m1, m2, p1 = paper_matrices
    expected_m1 = np.array(
        [[0, 0, -1, 0], [0, 0, 0, -1], [2.5, -1.5, -2.5, 0], [-1.5, 2.5, 0, -2.5]], float
    )
    expected_m2 = np.zeros((4, 4))
    expected_m2[2, 3] = expected_m2[3, 2] = 1.5
    np.testing.assert_array_equal(m1, expected_m1)
    np.testing.assert_array_equal(m2, expected_m2)
    # printed matrix differs only at row 4, column 1: -a3 instead of -a_hat3
    diff = p1 - m1
    assert np.count_nonzero(diff) == 1 and diff[3, 0] == pytest.approx(-1.0 + 1.5)


def test_heterogeneous_gains_land_in_the_right_rows():
    g2 = FollowerGains(0.7, 1.1, 1.3, 0.4)
    g3 = FollowerGains(2.0, 0.5, 0.9, 1.7)
    m1, m2 = error_matrices([g2, g3])
    assert m1[2].tolist() == pytest.approx([0.7 + 1.3, -1.3, -(1.1 + 0.4), 0.0])
    assert m1[3].tolist() == pytest.approx([-0.9, 2.0 + 0.9, 0.0, -(0.5 + 1.7)])
    assert m2[2, 3] == 0.4 and m2[3, 2] == 1.7
    p1, _ = printed_error_matrices([g2, g3])
    assert p1[3, 0] == -2.0  # the typo: -a3


def test_control_law_reproduces_error_dynamics_rows(rng):
    """u_i from the law equals row n+i of M1 e + M2 e_delayed for random states."""
    g = [FollowerGains(*rng.uniform(0.2, 3, 4)), FollowerGains(*rng.uniform(0.2, 3, 4))]
    m1, m2 = error_matrices(g)
    offsets = rng.normal(size=2)  # xbar_12, xbar_13 on one axis
    vbar = 5.0
    for _ in range(20):
        x1, x2, x3 = rng.normal(scale=5, size=3)
        v2, v3, v2d, v3d = vbar + rng.normal(size=4)  # current and delayed velocities
        d12, d13 = x1 - x2 - offsets[0], x1 - x3 - offsets[1]
        xbar23 = offsets[1] - offsets[0]
        d32 = x3 - x2 - (-xbar23)
        d23 = x2 - x3 - xbar23
        u2 = control_accel(g[0], d12, [d32], vbar, [v3d], v2)
        u3 = control_accel(g[1], d13, [d23], vbar, [v2d], v3)
        e = np.array([d12, d13, v2 - vbar, v3 - vbar])
        ed = np.array([0, 0, v2d - vbar, v3d - vbar])
        rhs = m1 @ e + m2 @ ed
        assert u2 == pytest.approx(rhs[2]) and u3 == pytest.approx(rhs[3])
        assert rhs[0] == pytest.approx(-(v2 - vbar)) and rhs[1] == pytest.approx(-(v3 - vbar))


def test_error_simulator_without_delay_matches_matrix_exponential(paper_matrices):
    m1, m2, _ = paper_matrices
    e0 = np.array([2.0, -1.5, -1.0, 1.5])
    tr = simulate_error_dynamics(m1, m2, e0, 5.0, dt_s=1e-3)
    exact = np.array([sla.expm((m1 + m2) * t) @ e0 for t in tr.t_s[::500]])
    np.testing.assert_allclose(tr.e[::500], exact, atol=1e-9)


def test_error_simulator_constant_delay_matches_method_of_steps(paper_matrices):
    """Against an independent integrator: scipy solve_ivp on the method of steps."""
    from scipy.integrate import solve_ivp

    m1, m2, _ = paper_matrices
    tau = 0.3
    e0 = np.array([1.0, -0.5, 0.5, -1.0])
    tr = simulate_error_dynamics(m1, m2, e0, 3 * tau, dt_s=1e-3, delay_fn=lambda t: tau)
    # method of steps: on [k tau, (k+1) tau] the delayed term is the previous piece
    pieces = []
    prev = lambda t: e0  # noqa: E731 - constant pre-history
    y = e0
    for k in range(3):
        sol = solve_ivp(
            lambda t, x, p=prev: m1 @ x + m2 @ p(t - tau),
            (k * tau, (k + 1) * tau), y, rtol=1e-11, atol=1e-12, dense_output=True,
        )
        pieces.append(sol.sol)
        prev = sol.sol
        y = sol.y[:, -1]
    for t_check in (0.25, 0.55, 0.85):
        k = min(int(t_check / tau), 2)
        ref = pieces[k](t_check)
        got = tr.e[int(round(t_check / 1e-3))]
        np.testing.assert_allclose(got, ref, atol=1e-6)


def test_formation_simulator_agrees_with_error_model(paper, paper_matrices):
    """Position-level simulation with per-link delays vs the error equation."""
    m1, m2, _ = paper_matrices
    tau = 0.0182
    offsets = np.array([f.offset_m for f in paper.formation.followers])
    vbar = np.array(paper.formation.leader_velocity_m_s)
    ex, ey = paper.initial_error_state("x"), paper.initial_error_state("y")
    # follower positions from spacing errors: x_i = x_1 - xbar_1i - delta_1i (leader at 0)
    pos0 = -offsets - np.array([[ex[0], ey[0]], [ex[1], ey[1]]])
    vel0 = vbar + np.array([[ex[2], ey[2]], [ex[3], ey[3]]])
    dt = 1e-3
    ft = simulate_formation(
        [(f.gains_x, f.gains_y) for f in paper.formation.followers],
        offsets, vbar, pos0, vel0, 20.0, dt_s=dt, delay_fn=lambda t, s, d: tau,
    )
    tx = simulate_error_dynamics(m1, m2, ex, 20.0, dt_s=dt, delay_fn=lambda t: tau)
    ty = simulate_error_dynamics(m1, m2, ey, 20.0, dt_s=dt, delay_fn=lambda t: tau)
    err = np.abs(ft.spacing_error_m[:, :, 0] - tx.e[:, :2]).max()
    err_y = np.abs(ft.spacing_error_m[:, :, 1] - ty.e[:, :2]).max()
    verr = np.abs(ft.velocity_error_m_s[:, :, 0] - tx.e[:, 2:]).max()
    scale = np.abs(ex).max()
    assert err < 5e-3 * scale and err_y < 5e-3 * scale and verr < 5e-3 * scale
    # and it converges: the paper's Fig. 2
    assert np.abs(ft.spacing_error_m[-1]).max() < 1e-3
    assert np.abs(ft.velocity_error_m_s[-1]).max() < 1e-3


def test_formation_simulator_leader_velocity_change_is_tracked():
    g = [(PAPER_GAINS[0], PAPER_GAINS[0]), (PAPER_GAINS[1], PAPER_GAINS[1])]
    offsets = np.array([[3.0, 4.0], [4.0, 3.0]])
    leg = lambda t: np.array([5.0, 5.0]) if t < 10 else np.array([-2.0, 3.0])  # noqa: E731
    ft = simulate_formation(g, offsets, leg, -offsets, np.array([[5.0, 5.0], [5.0, 5.0]]), 30.0,
                            dt_s=2e-3, delay_fn=lambda t, s, d: 0.01)
    assert np.abs(ft.spacing_error_m[-1]).max() < 1e-3
    np.testing.assert_allclose(ft.vel_m_s[-1, 1:], [[-2.0, 3.0], [-2.0, 3.0]], atol=1e-3)
    # the step disturbed the formation: it did something measurable in between
    assert np.abs(ft.spacing_error_m[int(12 / 2e-3)]).max() > 0.1


def test_paper_initial_conditions_keep_the_uavs_apart(paper):
    """The configured initial errors never bring two UAVs closer than the followers' target spacing."""
    offsets = np.array([f.offset_m for f in paper.formation.followers])
    vbar = np.array(paper.formation.leader_velocity_m_s)
    ex, ey = paper.initial_error_state("x"), paper.initial_error_state("y")
    pos0 = -offsets - np.array([[ex[0], ey[0]], [ex[1], ey[1]]])
    vel0 = vbar + np.array([[ex[2], ey[2]], [ex[3], ey[3]]])
    ft = simulate_formation([(f.gains_x, f.gains_y) for f in paper.formation.followers], offsets, vbar,
                            pos0, vel0, 20.0, dt_s=5e-3, delay_fn=lambda t, s, d: 0.0182)
    p = ft.pos_m
    dmin = min(np.hypot(*(p[:, a] - p[:, b]).T).min() for a, b in ((0, 1), (0, 2), (1, 2)))
    assert dmin > paper.formation.follower_spacing_m() - 1e-3
    assert np.abs(ex[:2]).max() > 1.0 and np.abs(ey[2:]).max() > 0.5  # genuinely off target


def test_vectorised_law_equals_the_scalar_law(rng):
    """FormationLaw (what the bridge evaluates) against control_accel, 4 followers, sparse neighbours."""
    from mavswarm.control import FormationLaw

    n = 4
    nb = [[1], [0, 2], [1, 3], [2]]
    gains = [(FollowerGains(*rng.uniform(0.2, 3, 4)), FollowerGains(*rng.uniform(0.2, 3, 4))) for _ in range(n)]
    offs = rng.normal(scale=4, size=(n, 2))
    law = FormationLaw.build(gains, offs, nb)
    for _ in range(10):
        p1 = rng.normal(size=2)
        pos = rng.normal(scale=5, size=(n, 2))
        vel = rng.normal(size=(n, 2))
        v1v = rng.normal(size=(n, 2))
        vjv = rng.normal(size=(n, n, 2))
        u = law.accel(p1, pos, vel, v1v, vjv)
        for i in range(n):
            for ax in (0, 1):
                d1 = p1[ax] - pos[i, ax] - offs[i, ax]
                dji = [pos[j, ax] - pos[i, ax] - (offs[i, ax] - offs[j, ax]) for j in nb[i]]
                ref = control_accel(gains[i][ax], d1, dji, v1v[i, ax], [vjv[i, j, ax] for j in nb[i]], vel[i, ax])
                assert u[i, ax] == pytest.approx(float(ref), abs=1e-12)


def test_the_vehicle_response_in_the_reference_simulator():
    """vehicle_lag_s: a lag equal to the bridge's T with no delay is the double integrator again
    (the set-point rule's premise); a pure delay makes the same loop ring longer, and a T that
    covers lag + delay brings it back (what the SITL profiles set)."""
    from mavswarm.config import load_scenario
    from pathlib import Path

    sc = load_scenario(Path(__file__).resolve().parents[1] / "configs" / "paper-triangle.yaml")
    g = [(f.gains_x, f.gains_y) for f in sc.formation.followers]
    offs = np.array([f.offset_m for f in sc.formation.followers])
    ics = {c.follower_id: c for c in sc.simulation.initial_conditions}
    p0 = np.array([-np.array(f.offset_m) - ics[f.id].spacing_error_m for f in sc.formation.followers])
    vbar = np.array(sc.formation.leader_velocity_m_s)
    v0 = np.array([vbar + ics[f.id].velocity_error_m_s for f in sc.formation.followers])

    def run(**kw):
        return simulate_formation(g, offs, vbar, p0, v0, 20.0, 1e-3, accel_max_m_s2=1.6, **kw)

    def settle(ft):
        bad = (np.abs(ft.spacing_error_m).max(axis=(1, 2)) >= 0.2) | (np.abs(ft.velocity_error_m_s).max(axis=(1, 2)) >= 0.1)
        return float(ft.t_s[np.flatnonzero(bad)[-1]])

    ideal = run()
    same = run(vehicle_lag_s=0.6)
    assert np.abs(ideal.pos_m - same.pos_m).max() < 1e-9
    delayed = run(vehicle_lag_s=0.5, vehicle_delay_s=0.29, setpoint_time_constant_s=0.6)
    matched = run(vehicle_lag_s=0.5, vehicle_delay_s=0.29, setpoint_time_constant_s=0.8)
    assert settle(delayed) > settle(ideal) + 1.5
    assert settle(matched) < settle(delayed) - 1.0
