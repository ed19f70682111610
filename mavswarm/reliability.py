"""Reliability of a follower-to-follower link (Lemma 1) and the delay it implies.

Model (paper Section II-B): the desired link has Nakagami-m fading (power
gain :math:`h \\sim \\Gamma(m, 1/m)`, unit mean) and path loss :math:`d^{-\\alpha}`;
interferers form a 2-D Poisson point process of density :math:`\\lambda` with
Rayleigh fading (:math:`g \\sim \\mathrm{Exp}(1)`), all transmitting at
:math:`P_t`; the noise power is :math:`\\sigma^2 = N_0 W`. The delay of an
S-bit packet is :math:`\\tau = S / (W\\log_2(1+\\mathrm{SINR}))`, so

.. math::  \\Pr[\\tau \\le \\tau_{\\max}] = \\Pr[\\mathrm{SINR} \\ge \\theta],
           \\qquad \\theta = 2^{S/(W\\tau_{\\max})} - 1 .

* :func:`reliability_approx` — Lemma 1 with Alzer's bound on the gamma CDF,
  :math:`\\eta = m(m!)^{-1/m}`, and the correct exponent :math:`d^{+\\alpha}`
  (the paper prints :math:`d^{-\\alpha}`; only :math:`d^{+\\alpha}` reproduces
  its Fig. 3).
* :func:`reliability_exact` — the exact Nakagami-m form for integer m, from
  the derivatives of the Laplace transform of noise plus interference.
* :func:`monte_carlo_reliability` — an independent vectorised simulation of
  the Poisson field that validates both.
* :func:`delay_cdf`, :func:`sample_delay_s` — the delay distribution.
* :func:`max_spacing_m` — the largest spacing that meets a reliability target.

The Laplace functional of the PPP interference with Rayleigh fading is, in
closed form for any :math:`\\alpha > 2`,
:math:`\\mathcal L_I(s) = \\exp(-\\lambda\\pi (sP_t)^{\\delta}\\,\\Gamma(1+\\delta)\\Gamma(1-\\delta))`,
:math:`\\delta = 2/\\alpha`, with :math:`\\Gamma(1+\\delta)\\Gamma(1-\\delta) = \\pi\\delta/\\sin(\\pi\\delta)`.

All functions are pure and broadcast over numpy arrays (spacing, density,
requirement ...). SI units: W, Hz, s, m, UAV/m².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "LinkParams",
    "dbm_to_w",
    "sinr_threshold",
    "laplace_interference",
    "reliability_approx",
    "reliability_exact",
    "monte_carlo_reliability",
    "MonteCarloResult",
    "sample_sinr",
    "sample_delay_s",
    "delay_from_sinr_s",
    "delay_cdf",
    "max_spacing_m",
]


def dbm_to_w(dbm: float | np.ndarray) -> float | np.ndarray:
    """Convert dBm to watts."""
    return 10.0 ** ((np.asarray(dbm, float) - 30.0) / 10.0)


@dataclass(frozen=True)
class LinkParams:
    """Physical parameters of a follower link (SI units).

    Parameters
    ----------
    nakagami_m : int
        Nakagami shape of the desired link (the paper's β; Table I: 3).
    path_loss_exponent : float
        α > 2 (Table I: 3).
    tx_power_w : float
        Transmit power of the desired and interfering UAVs.
    noise_w_per_hz : float
        Noise power spectral density (Table I: −174 dBm/Hz).
    bandwidth_hz : float
        ω (Table I: 20 MHz).
    packet_size_bits : float
        S (Table I: 3200 bits).
    """

    nakagami_m: int
    path_loss_exponent: float
    tx_power_w: float
    noise_w_per_hz: float
    bandwidth_hz: float
    packet_size_bits: float

    def __post_init__(self) -> None:
        if int(self.nakagami_m) != self.nakagami_m or self.nakagami_m < 1:
            raise ValueError(f"nakagami_m must be a positive integer, got {self.nakagami_m}")
        if not self.path_loss_exponent > 2.0:
            raise ValueError(f"path_loss_exponent must be > 2, got {self.path_loss_exponent}")
        for name in ("tx_power_w", "bandwidth_hz", "packet_size_bits"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not self.noise_w_per_hz >= 0:
            raise ValueError("noise_w_per_hz must be >= 0")

    @property
    def noise_w(self) -> float:
        """:math:`\\sigma^2 = N_0 W`."""
        return self.noise_w_per_hz * self.bandwidth_hz


def sinr_threshold(params: LinkParams, max_delay_s: float | np.ndarray) -> np.ndarray:
    """:math:`\\theta = 2^{S/(W\\tau_{\\max})} - 1`, the SINR a delay requirement needs."""
    tau = np.asarray(max_delay_s, float)
    with np.errstate(divide="ignore", over="ignore"):
        return np.expm1(np.log(2.0) * params.packet_size_bits / (params.bandwidth_hz * tau))


def _ppp_constant(alpha: float) -> float:
    d = 2.0 / alpha
    return math.pi * d / math.sin(math.pi * d)  # Gamma(1+d) Gamma(1-d)


def laplace_interference(
    s: np.ndarray | float, density_per_m2: np.ndarray | float, params: LinkParams
) -> np.ndarray:
    """:math:`\\mathcal L_I(s) = E[e^{-sI}]` for PPP interferers with Rayleigh fading, eq. (13).

    Closed form of :math:`\\exp(-2\\pi\\lambda\\int_0^\\infty (1 - 1/(1+sP_t r^{-\\alpha})) r\\,dr)`.
    """
    s = np.asarray(s, float)
    d = 2.0 / params.path_loss_exponent
    return np.exp(
        -np.asarray(density_per_m2, float) * math.pi * _ppp_constant(params.path_loss_exponent)
        * (s * params.tx_power_w) ** d
    )


def reliability_approx(
    spacing_m: np.ndarray | float,
    density_per_m2: np.ndarray | float,
    max_delay_s: np.ndarray | float,
    params: LinkParams,
) -> np.ndarray:
    """Lemma 1 (with :math:`d^{+\\alpha}`): :math:`\\Pr[\\tau \\le \\tau_{\\max}]`, Alzer approximation.

    .. math:: \\sum_{k=1}^{m} (-1)^{k+1}\\binom{m}{k}
              e^{-k\\eta\\theta d^{\\alpha}\\sigma^2/P_t}\\,
              \\mathcal L_I(k\\eta\\theta d^{\\alpha}/P_t)

    Broadcasts over its array arguments.
    """
    m = int(params.nakagami_m)
    eta = m * math.factorial(m) ** (-1.0 / m)
    theta = sinr_threshold(params, max_delay_s)
    d = np.asarray(spacing_m, float)
    lam = np.asarray(density_per_m2, float)
    base = eta * theta * d ** params.path_loss_exponent / params.tx_power_w  # s for k = 1
    total = 0.0
    for k in range(1, m + 1):
        s = k * base
        term = math.comb(m, k) * np.exp(-s * params.noise_w) * laplace_interference(s, lam, params)
        total = total + (term if k % 2 == 1 else -term)
    return np.clip(total, 0.0, 1.0)


def reliability_exact(
    spacing_m: np.ndarray | float,
    density_per_m2: np.ndarray | float,
    max_delay_s: np.ndarray | float,
    params: LinkParams,
) -> np.ndarray:
    """Exact :math:`\\Pr[\\mathrm{SINR} \\ge \\theta]` for integer Nakagami m.

    With :math:`X = \\sigma^2 + I` and :math:`s = m\\theta d^{\\alpha}/P_t`,
    :math:`\\Pr[h \\ge sX/m\\cdot m] = E[e^{-sX}\\sum_{n<m}(sX)^n/n!]
    = \\sum_{n<m} \\frac{(-s)^n}{n!} \\mathcal L_X^{(n)}(s)`, and the derivatives
    of :math:`\\mathcal L_X(s) = e^{g(s)}`, :math:`g(s) = -\\sigma^2 s - A s^{\\delta}`,
    follow from :math:`f^{(n)} = \\sum_{k<n}\\binom{n-1}{k} g^{(k+1)} f^{(n-1-k)}`.
    Broadcasts over its array arguments.
    """
    m = int(params.nakagami_m)
    theta = sinr_threshold(params, max_delay_s)
    d = np.asarray(spacing_m, float)
    lam = np.asarray(density_per_m2, float)
    s = m * theta * d ** params.path_loss_exponent / params.tx_power_w
    delta = 2.0 / params.path_loss_exponent
    a_coef = lam * math.pi * _ppp_constant(params.path_loss_exponent) * params.tx_power_w ** delta
    s, a_coef = np.broadcast_arrays(np.asarray(s, float), np.asarray(a_coef, float))
    # Work with the scaled quantities q_j = s^j g^(j)(s) and F_n = s^n f^(n)(s) / f(s),
    # which stay O(1) whatever the magnitude of s.
    sd = a_coef * s ** delta  # A s^delta
    q = [None] * (m + 1)
    for j in range(1, m + 1):
        # s^j d^j/ds^j (-A s^delta) = -A s^delta * delta (delta-1) ... (delta-j+1)
        falling = 1.0
        for r in range(j):
            falling *= delta - r
        q[j] = -sd * falling
    q[1] = q[1] - params.noise_w * s
    F = [np.ones_like(s)]
    for n in range(1, m):
        acc = np.zeros_like(s)
        for k in range(n):
            acc = acc + math.comb(n - 1, k) * q[k + 1] * F[n - 1 - k]
        F.append(acc)
    f0 = np.exp(-params.noise_w * s - sd)
    total = np.zeros_like(s)
    for n in range(m):
        total = total + ((-1.0) ** n / math.factorial(n)) * F[n]
    return np.clip(f0 * total, 0.0, 1.0)


# --------------------------------------------------------------------------- #
# Monte Carlo of the Poisson field
# --------------------------------------------------------------------------- #


def _sample_interference_w(
    rng: np.random.Generator,
    n: int,
    density_per_m2: float,
    params: LinkParams,
    n_nearest: int,
) -> np.ndarray:
    """Interference power at the receiver for ``n`` independent network draws.

    The ``n_nearest`` (K) closest interferers are drawn exactly: the squared
    distances of a 2-D PPP, ordered, are the arrival times of a 1-D Poisson
    process of rate :math:`\\lambda\\pi` (cumulative sums of Exp(1) divided by
    :math:`\\lambda\\pi`), and each gets its own Rayleigh fade. Beyond the K-th
    distance R the rest of the field is again a PPP (on :math:`|x| > R`);
    its contribution is replaced by its conditional mean
    :math:`2\\pi\\lambda P_t R^{2-\\alpha}/(\\alpha-2)`. For α = 3 that far
    field is about :math:`2/\\sqrt K` of the nearest interferer's power and
    fluctuates by about :math:`1/K` of it, so the bias on a success
    probability is of second order in that fluctuation (≈1e-5 for K = 48, far
    below the standard error of 10⁶ draws; the tests check it against K = 400).
    Arithmetic in float32: twice the throughput, and ~1e-7 relative error in
    an SINR is immaterial to a threshold test.
    """
    lam_pi = np.float32(density_per_m2 * math.pi)
    alpha = params.path_loss_exponent
    r2 = rng.standard_exponential((n, n_nearest), dtype=np.float32)
    np.cumsum(r2, axis=1, out=r2)
    r2 /= lam_pi
    # float32 exponentials can be exactly 0: keep the nearest interferer off the receiver
    np.maximum(r2, np.float32(1e-12), out=r2)
    r_far2 = r2[:, -1].astype(np.float64)
    if alpha == 3.0:
        path = np.sqrt(r2)
        path *= r2  # r^3
    elif alpha == 4.0:
        path = r2 * r2
    else:
        path = r2 ** np.float32(alpha / 2.0)
    fades = rng.standard_exponential((n, n_nearest), dtype=np.float32)
    np.divide(fades, path, out=path)
    near = path.sum(axis=1, dtype=np.float64)
    far = 2.0 * math.pi * density_per_m2 * r_far2 ** (1.0 - alpha / 2.0) / (alpha - 2.0)
    return params.tx_power_w * (near + far)


def sample_sinr(
    rng: np.random.Generator,
    n: int,
    spacing_m: float,
    density_per_m2: float,
    params: LinkParams,
    n_nearest: int = 48,
) -> np.ndarray:
    """``n`` independent SINR draws for a link of length ``spacing_m`` (Nakagami desired, PPP Rayleigh interferers)."""
    m = int(params.nakagami_m)
    h = rng.standard_gamma(m, n) / m
    signal = params.tx_power_w * h * float(spacing_m) ** (-params.path_loss_exponent)
    if density_per_m2 > 0:
        interference = _sample_interference_w(rng, n, density_per_m2, params, n_nearest)
    else:
        interference = np.zeros(n)
    return signal / (params.noise_w + interference)


def delay_from_sinr_s(sinr: np.ndarray | float, params: LinkParams) -> np.ndarray:
    """:math:`\\tau = S / (W\\log_2(1+\\mathrm{SINR}))`, eq. (6); ``inf`` for SINR = 0."""
    sinr = np.asarray(sinr, float)
    with np.errstate(divide="ignore"):
        return params.packet_size_bits / (params.bandwidth_hz * np.log1p(sinr) / math.log(2.0))


def sample_delay_s(
    rng: np.random.Generator,
    n: int,
    spacing_m: float,
    density_per_m2: float,
    params: LinkParams,
) -> np.ndarray:
    """``n`` independent transmission delays (s) drawn from the wireless model."""
    return delay_from_sinr_s(sample_sinr(rng, n, spacing_m, density_per_m2, params), params)


def delay_cdf(
    delay_s: np.ndarray | float,
    spacing_m: float,
    density_per_m2: float,
    params: LinkParams,
    exact: bool = True,
) -> np.ndarray:
    """CDF of the link delay, :math:`F_\\tau(t) = \\Pr[\\mathrm{SINR} \\ge 2^{S/(Wt)}-1]`.

    This is the reliability read as a function of the requirement; ``exact``
    selects the exact Nakagami form (default) or Lemma 1's approximation.
    """
    t = np.asarray(delay_s, float)
    fn = reliability_exact if exact else reliability_approx
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        out = np.where(t > 0, fn(spacing_m, density_per_m2, np.where(t > 0, t, 1.0), params), 0.0)
    return out


@dataclass(frozen=True)
class MonteCarloResult:
    """Monte Carlo estimate of a reliability: ``p`` ± ``stderr`` from ``n`` draws."""

    p: float
    stderr: float
    n: int


def monte_carlo_reliability(
    spacing_m: float,
    density_per_m2: float,
    max_delay_s: float,
    params: LinkParams,
    n: int = 100_000,
    seed: int | None = 0,
    batch: int = 65_536,
    rng: np.random.Generator | None = None,
) -> MonteCarloResult:
    """Estimate :math:`\\Pr[\\tau \\le \\tau_{\\max}]` by simulating the Poisson field.

    Independent of the closed forms: it draws the fading and the interferers
    and counts the packets whose SINR meets the threshold (see
    :func:`sample_sinr`). Returns the estimate with its binomial standard error.
    """
    rng = np.random.default_rng(seed) if rng is None else rng
    theta = float(sinr_threshold(params, max_delay_s))
    hits = 0
    done = 0
    while done < n:
        k = min(batch, n - done)
        sinr = sample_sinr(rng, k, spacing_m, density_per_m2, params)
        hits += int(np.count_nonzero(sinr >= theta))
        done += k
    p = hits / n
    return MonteCarloResult(p, math.sqrt(max(p * (1 - p), 1.0 / n) / n), n)


def max_spacing_m(
    target: float,
    density_per_m2: float,
    max_delay_s: float,
    params: LinkParams,
    exact: bool = False,
    upper_m: float = 1e4,
) -> float:
    """Largest follower spacing whose reliability is at least ``target``.

    Reliability decreases with spacing, so the answer is the root of
    ``reliability(d) - target`` (Brent's method on a bracket found by doubling).

    Returns
    -------
    float
        Spacing in metres; ``0.0`` when even a vanishing spacing misses the target
        (delay requirement below what the bandwidth can carry), ``inf`` when the
        target is met at every spacing up to ``upper_m``.
    """
    if not 0.0 < target < 1.0:
        raise ValueError(f"reliability target must be in (0, 1), got {target}")
    fn = reliability_exact if exact else reliability_approx

    def g(d: float) -> float:
        return float(fn(d, density_per_m2, max_delay_s, params)) - target

    lo = 1e-6
    if g(lo) < 0:
        return 0.0
    hi = 1.0
    while g(hi) >= 0:
        lo = hi
        hi *= 2.0
        if hi > upper_m:
            return math.inf
    from scipy.optimize import brentq  # imported where used: keeps the CLI's start-up light

    return float(brentq(g, lo, hi, xtol=1e-10, rtol=1e-12))

