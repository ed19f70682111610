"""Lemma 1 (approximation), the exact Nakagami form, Monte Carlo, delays, spacing rule."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate, special, stats

from mavswarm.reliability import (
    LinkParams,
    dbm_to_w,
    delay_cdf,
    laplace_interference,
    max_spacing_m,
    monte_carlo_reliability,
    reliability_approx,
    reliability_exact,
    sample_delay_s,
    sample_sinr,
    sinr_threshold,
)
from paperdata import REQUIREMENT_S as TAU


def test_paper_section_iv_numbers(link):
    # λ = 5e-2: 90.1 % at 4 m, "around 35 %" at 10 m (Lemma 1 with d^{+α})
    assert reliability_approx(4.0, 5e-2, TAU, link) == pytest.approx(0.9010, abs=5e-5)
    assert reliability_approx(10.0, 5e-2, TAU, link) == pytest.approx(0.3544, abs=5e-5)
    assert reliability_exact(4.0, 5e-2, TAU, link) == pytest.approx(0.8967, abs=5e-5)
    assert reliability_exact(10.0, 5e-2, TAU, link) == pytest.approx(0.3281, abs=5e-5)


@pytest.mark.parametrize(
    "density, approx_m, exact_m",
    [(1e-1, 2.84, 2.79), (5e-2, 4.02, 3.94), (1e-2, 8.98, 8.81)],
)
def test_paper_90_percent_spacing_rule(link, density, approx_m, exact_m):
    a = max_spacing_m(0.9, density, TAU, link)
    e = max_spacing_m(0.9, density, TAU, link, exact=True)
    assert a == pytest.approx(approx_m, abs=0.005)
    assert e == pytest.approx(exact_m, abs=0.005)
    assert reliability_approx(a, density, TAU, link) == pytest.approx(0.9, abs=1e-9)
    assert reliability_exact(e, density, TAU, link) == pytest.approx(0.9, abs=1e-9)


def test_printed_exponent_d_minus_alpha_does_not_reproduce_fig3(link):
    """With d^{-α} (as printed) the reliability would *rise* with spacing."""
    m = link.nakagami_m
    eta = m * math.factorial(m) ** (-1 / m)
    theta = sinr_threshold(link, TAU)

    def printed(d):
        return sum(
            (-1) ** (k + 1) * math.comb(m, k)
            * np.exp(-k * eta * theta * d ** -3 * link.noise_w / link.tx_power_w)
            * laplace_interference(k * eta * theta * d ** -3 / link.tx_power_w, 5e-2, link)
            for k in range(1, m + 1)
        )

    assert printed(10.0) > printed(4.0) > 0.99  # nothing like 90.1 % / 35 %


def test_laplace_closed_form_matches_the_integral_of_eq13(link):
    for alpha in (2.5, 3.0, 4.0):
        p = dataclasses.replace(link, path_loss_exponent=alpha)
        for s_times_p in (1e-3, 0.05, 2.0):
            n = s_times_p / p.tx_power_w
            c = n * p.tx_power_w
            # 1 - 1/(1 + c r^-α) written without cancellation
            f = lambda r: c * r / (r ** alpha + c)  # noqa: E731
            val = sum(integrate.quad(f, lo, hi, limit=400, epsabs=1e-14, epsrel=1e-12)[0]
                      for lo, hi in ((0, 1), (1, 100), (100, np.inf)))
            numeric = math.exp(-2 * math.pi * 0.05 * val)
            assert laplace_interference(n, 0.05, p) == pytest.approx(numeric, rel=1e-7)


def test_exact_form_without_interference_is_the_gamma_survival(link):
    """λ = 0 and a noise-limited link: P[h >= θ d^α σ²/P] = Q(m, m θ d^α σ²/P)."""
    p = dataclasses.replace(link, tx_power_w=float(dbm_to_w(-95.0)))
    for m in (1, 2, 3, 5):
        pm = dataclasses.replace(p, nakagami_m=m)
        d = np.array([5.0, 20.0, 40.0, 80.0])
        x = sinr_threshold(pm, TAU) * d ** 3 * pm.noise_w / pm.tx_power_w
        np.testing.assert_allclose(reliability_exact(d, 0.0, TAU, pm), special.gammaincc(m, m * x), rtol=1e-10, atol=1e-15)


def test_exact_equals_approx_for_rayleigh(link):
    p1 = dataclasses.replace(link, nakagami_m=1)
    d = np.linspace(0.5, 20, 40)
    np.testing.assert_allclose(reliability_exact(d, 5e-2, TAU, p1), reliability_approx(d, 5e-2, TAU, p1), rtol=1e-12)


def test_interference_limited_claim(link):
    """Interference-limited: < 1e-4 change for P_t >= -55 dBm, < 2.5e-4 at -60 dBm."""
    d = np.array([1.41, 2.84, 4.0, 8.98, 10.0])
    for lam in (1e-2, 5e-2, 1e-1):
        ref = reliability_exact(d, lam, TAU, link)
        ref_a = reliability_approx(d, lam, TAU, link)
        for dbm, tol in ((-60.0, 2.5e-4), (-55.0, 1e-4), (0.0, 1e-6), (30.0, 1e-6)):
            p = dataclasses.replace(link, tx_power_w=float(dbm_to_w(dbm)))
            assert np.abs(reliability_exact(d, lam, TAU, p) - ref).max() < tol
            assert np.abs(reliability_approx(d, lam, TAU, p) - ref_a).max() < tol
    # and noise does matter once the power is low enough: the check can fail
    weak = dataclasses.replace(link, tx_power_w=float(dbm_to_w(-90.0)))
    assert reliability_exact(10.0, 5e-2, TAU, weak) < reliability_exact(10.0, 5e-2, TAU, link) - 0.01


def test_broadcasting_over_grids(link):
    d = np.linspace(1, 15, 7)[:, None]
    lam = np.array([1e-2, 5e-2, 1e-1])[None, :]
    g = reliability_exact(d, lam, TAU, link)
    assert g.shape == (7, 3)
    assert np.all(np.diff(g, axis=0) < 0)  # decreasing in spacing
    assert np.all(np.diff(g, axis=1) < 0)  # decreasing in density
    assert g[2, 1] == pytest.approx(float(reliability_exact(d[2, 0], 5e-2, TAU, link)))


@pytest.mark.parametrize("spacing, density", [(4.0, 5e-2), (10.0, 5e-2), (2.84, 1e-1), (8.98, 1e-2), (6.0, 1e-1)])
def test_monte_carlo_within_three_standard_errors_of_exact(link, spacing, density):
    mc = monte_carlo_reliability(spacing, density, TAU, link, n=300_000, seed=2026)
    exact = float(reliability_exact(spacing, density, TAU, link))
    assert abs(mc.p - exact) < 3 * mc.stderr, (mc, exact)
    # and it sees the gap to the approximation where that gap is large
    if spacing == 10.0:
        assert abs(mc.p - float(reliability_approx(spacing, density, TAU, link))) > 10 * mc.stderr


def test_monte_carlo_far_field_truncation_is_negligible(link):
    """K = 48 nearest interferers + mean far field vs K = 400."""
    from mavswarm.reliability import _sample_interference_w

    a = _sample_interference_w(np.random.default_rng(1), 200_000, 5e-2, link, 48)
    b = _sample_interference_w(np.random.default_rng(2), 200_000, 5e-2, link, 400)
    theta_p = sinr_threshold(link, TAU) * 4.0 ** 3 / link.tx_power_w  # success iff h >= s I
    pa = special.gammaincc(3, 3 * theta_p * a).mean()
    pb = special.gammaincc(3, 3 * theta_p * b).mean()
    assert abs(pa - pb) < 2e-3
    assert pa == pytest.approx(float(reliability_exact(4.0, 5e-2, TAU, link)), abs=2e-3)


def test_delay_samples_follow_the_analytic_delay_distribution(link):
    rng = np.random.default_rng(3)
    samples = sample_delay_s(rng, 10_000, 4.0, 5e-2, link)
    res = stats.kstest(samples, lambda t: delay_cdf(t, 4.0, 5e-2, link))
    assert res.pvalue > 0.01
    assert np.mean(samples <= TAU) == pytest.approx(0.8967, abs=0.012)
    assert delay_cdf(TAU, 4.0, 5e-2, link) == pytest.approx(reliability_exact(4.0, 5e-2, TAU, link))
    assert delay_cdf(0.0, 4.0, 5e-2, link) == 0.0


def test_sinr_without_interference_is_pure_nakagami(link):
    rng = np.random.default_rng(4)
    sinr = sample_sinr(rng, 50_000, 50.0, 0.0, link)
    h = sinr * link.noise_w * 50.0 ** 3 / link.tx_power_w
    assert stats.kstest(h, stats.gamma(3, scale=1 / 3).cdf).pvalue > 0.01


def test_max_spacing_edge_cases(link):
    # a requirement below one packet's airtime at infinite SINR... is never met
    assert max_spacing_m(0.9, 5e-2, 1e-9, link) == 0.0
    assert max_spacing_m(0.9, 0.0, TAU, dataclasses.replace(link, noise_w_per_hz=0.0)) == math.inf
    with pytest.raises(ValueError):
        max_spacing_m(1.0, 5e-2, TAU, link)


def test_link_params_validation():
    with pytest.raises(ValueError, match="nakagami_m"):
        LinkParams(2.5, 3.0, 0.1, 1e-21, 2e7, 3200)
    with pytest.raises(ValueError, match="path_loss_exponent"):
        LinkParams(3, 2.0, 0.1, 1e-21, 2e7, 3200)
