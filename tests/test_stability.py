"""Stability bounds: Corollary 1 as printed, exact constant-delay margin, certified bound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavswarm.control import FollowerGains, error_matrices, simulate_error_dynamics
from mavswarm.stability import (
    characteristic_det,
    constant_delay_margin,
    corollary1_bound,
    hinf_norm_delay_loop,
    lyapunov_c,
    rightmost_root,
    time_varying_delay_bound,
)

# Heterogeneous gains whose formation loses stability at a finite constant
# delay (found by a random search; margin ~0.418 s).
FRAGILE = [FollowerGains(10.121, 0.118, 5.9, 2.306), FollowerGains(10.513, 0.022, 19.299, 1.205)]


def test_corollary1_as_printed_gives_34_80_and_40_17_ms(paper_matrices):
    m1, m2, p1 = paper_matrices
    assert corollary1_bound(m1, m2, 1.01) * 1e3 == pytest.approx(34.80, abs=0.005)
    assert corollary1_bound(p1, m2, 1.01) * 1e3 == pytest.approx(40.17, abs=0.005)
    # and not the 18.2 ms the paper states
    assert abs(corollary1_bound(m1, m2, 1.01) - 0.0182) > 0.01


def test_lyapunov_matrix_is_positive_definite_and_solves_the_equation(paper_matrices):
    m1, m2, _ = paper_matrices
    c = lyapunov_c(m1, m2)
    a = m1 + m2
    np.testing.assert_allclose(c @ a + a.T @ c, -np.eye(4), atol=1e-12)
    assert np.linalg.eigvalsh(c).min() > 0


def test_corollary1_rejects_unstable_and_bad_k(paper_matrices):
    m1, m2, _ = paper_matrices
    with pytest.raises(ValueError, match="k > 1"):
        corollary1_bound(m1, m2, 1.0)
    with pytest.raises(ValueError, match="not Hurwitz"):
        corollary1_bound(-m1, m2, 1.01)


def test_paper_gains_are_stable_for_every_constant_delay(paper_matrices):
    m1, m2, p1 = paper_matrices
    for mm in (m1, p1):
        dm = constant_delay_margin(mm, m2)
        assert dm.delay_independent and math.isinf(dm.margin_s)
        assert dm.min_z_modulus >= 5.0 / 3.0 - 1e-6 or mm is p1
    assert constant_delay_margin(m1, m2).min_z_modulus == pytest.approx(5.0 / 3.0, rel=1e-5)
    # independent check: the rightmost root stays in the left half-plane for long delays
    for tau in (0.0182, 0.5, 2.0, 8.0):
        assert rightmost_root(m1, m2, tau).real < 0


def test_finite_margin_is_where_the_rightmost_root_crosses():
    m1, m2 = error_matrices(FRAGILE)
    dm = constant_delay_margin(m1, m2)
    assert not dm.delay_independent
    assert 0.3 < dm.margin_s < 0.6
    # at the margin a root sits on the imaginary axis at the reported frequency
    s = 1j * dm.crossing_omega_rad_s
    scale = abs(np.linalg.det(s * np.eye(4) - m1))
    assert abs(characteristic_det(m1, m2, s, dm.margin_s)) < 1e-6 * scale
    assert rightmost_root(m1, m2, 0.97 * dm.margin_s).real < 0
    assert rightmost_root(m1, m2, 1.03 * dm.margin_s).real > 0


def test_simulation_agrees_with_the_finite_margin():
    m1, m2 = error_matrices(FRAGILE)
    tau = constant_delay_margin(m1, m2).margin_s
    e0 = np.array([0.5, -0.5, 0.2, 0.1])

    def growth(t_s):
        tr = simulate_error_dynamics(m1, m2, e0, 60.0, dt_s=2e-3, delay_fn=lambda t: t_s)
        n = np.linalg.norm(tr.e, axis=1)
        return n[-2500:].max() / n[:2500].max()

    assert growth(0.85 * tau) < 0.5  # decays
    assert growth(1.25 * tau) > 2.0  # grows


def test_rightmost_root_solves_the_characteristic_equation(paper_matrices):
    m1, m2, _ = paper_matrices
    for tau in (0.0, 0.0182, 0.2, 1.0, 5.0):
        s = rightmost_root(m1, m2, tau)
        assert abs(characteristic_det(m1, m2, s, tau)) < 1e-8
    # at zero delay: eigenvalues of M1 + M2, the rightmost -0.5 ± 0.866j
    assert rightmost_root(m1, m2, 0.0) == pytest.approx(complex(-0.5, math.sqrt(3) / 2), abs=1e-9)


def test_rightmost_root_against_brute_force_grid(paper_matrices):
    """No root of the characteristic function lies right of the reported one."""
    m1, m2, _ = paper_matrices
    tau = 0.5
    s0 = rightmost_root(m1, m2, tau)
    # argument principle on a rectangle right of s0: winding number 0
    re_lo, re_hi, im_hi = s0.real + 1e-3, 5.0, 20.0
    path = np.concatenate([
        re_lo + 1j * np.linspace(-im_hi, im_hi, 4000),
        np.linspace(re_lo, re_hi, 2000) + 1j * im_hi,
        re_hi + 1j * np.linspace(im_hi, -im_hi, 4000),
        np.linspace(re_hi, re_lo, 2000) - 1j * im_hi,
    ])
    vals = np.array([characteristic_det(m1, m2, s, tau) for s in path])
    winding = np.sum(np.diff(np.unwrap(np.angle(vals)))) / (2 * np.pi)
    assert abs(winding) < 0.1


def test_certified_time_varying_bound_454_and_424_ms(paper_matrices):
    m1, m2, p1 = paper_matrices
    assert time_varying_delay_bound(m1, m2) * 1e3 == pytest.approx(454, abs=1.0)
    assert time_varying_delay_bound(p1, m2) * 1e3 == pytest.approx(424, abs=1.0)
    norm, w = hinf_norm_delay_loop(m1, m2)
    # the peak is a true maximum of the sweep: a fine local grid does not beat it
    a = m1 + m2
    ws = np.linspace(max(w - 0.5, 0), w + 0.5, 2001)
    sv = [np.linalg.svd(1j * x * np.linalg.solve(1j * x * np.eye(4) - a, m2), compute_uv=False)[0] for x in ws]
    assert max(sv) <= norm * (1 + 1e-9)
    # and the certified bound is below every constant-delay requirement it must cover
    assert time_varying_delay_bound(m1, m2) > 0.0182


def test_simulator_converges_for_random_delays_below_the_certified_bound(paper_matrices, rng):
    m1, m2, _ = paper_matrices
    h = time_varying_delay_bound(m1, m2)
    e0 = np.array([2.0, -1.5, -1.0, 1.5])
    for trial in range(3):
        # a fresh uniform draw in (0, 0.98 h) every 10 ms: fast-varying delays
        draws = rng.uniform(0.0, 0.98 * h, size=10_000)
        tr = simulate_error_dynamics(m1, m2, e0, 40.0, dt_s=2e-3,
                                     delay_fn=lambda t, d=draws: d[int(t / 0.01)])
        assert tr.delay_s.max() < h
        assert np.linalg.norm(tr.e[-1]) < 1e-3 * np.linalg.norm(e0)


def test_fragile_gains_certified_bound_is_below_their_margin():
    m1, m2 = error_matrices(FRAGILE)
    assert time_varying_delay_bound(m1, m2) < constant_delay_margin(m1, m2).margin_s
