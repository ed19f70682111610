"""Delay bounds for :math:`\\dot e = M_1 e(t) + M_2 e(t - \\tau(t))`.

Three answers to "how much delay can the formation take?":

* :func:`corollary1_bound` — the paper's Corollary 1, evaluated exactly as
  printed (a sufficient condition; conservative).
* :func:`constant_delay_margin` — the exact margin for a *constant* delay:
  the smallest :math:`\\tau > 0` at which a root of
  :math:`\\det(sI - M_1 - M_2 e^{-s\\tau})` reaches the imaginary axis, or
  ``inf`` when no root ever does ("stable for every constant delay").
* :func:`time_varying_delay_bound` — a certified bound for *arbitrary*
  time-varying delays in :math:`[0, h]`, from the small-gain theorem applied to
  the integral delay operator (gain ≤ h):
  :math:`h\\,\\|s(sI-M_1-M_2)^{-1}M_2\\|_\\infty < 1`.

:func:`rightmost_root` returns the rightmost characteristic root for a given
constant delay by Chebyshev spectral collocation of the solution operator's
generator, refined by Newton's method on the characteristic function.

All functions are pure and work on any dimension.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

__all__ = [
    "is_hurwitz",
    "lyapunov_c",
    "corollary1_bound",
    "constant_delay_margin",
    "DelayMargin",
    "hinf_norm_delay_loop",
    "time_varying_delay_bound",
    "rightmost_root",
    "characteristic_det",
    "StabilityReport",
    "analyze_axes",
]


def is_hurwitz(a: np.ndarray, margin: float = 0.0) -> bool:
    """True when every eigenvalue of ``a`` has real part < ``-margin``."""
    return bool(np.max(np.linalg.eigvals(np.asarray(a, float)).real) < -margin)


def lyapunov_c(m1: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """The matrix C of Corollary 1: :math:`C(M_1+M_2) + (M_1+M_2)^T C = -I`.

    Raises
    ------
    ValueError
        When :math:`M_1 + M_2` is not Hurwitz (no positive definite C exists).
    """
    a = np.asarray(m1, float) + np.asarray(m2, float)
    if not is_hurwitz(a):
        raise ValueError("M1 + M2 is not Hurwitz: the formation is unstable even without delay")
    c = sla.solve_continuous_lyapunov(a.T, -np.eye(a.shape[0]))
    return 0.5 * (c + c.T)


def corollary1_bound(m1: np.ndarray, m2: np.ndarray, k: float) -> float:
    """Corollary 1 of the paper, exactly as printed.

    .. math:: \\tau = 1 / \\lambda_{\\max}(C M_2 M_1 M_1^T M_2^T C^T
                      + C M_2 M_2 M_2^T M_2^T C^T + 2kI)

    Parameters
    ----------
    m1, m2 : ndarray
        System matrices of one axis.
    k : float
        The paper's coefficient, ``k > 1``.

    Returns
    -------
    float
        The delay bound in seconds. For Table I this is 34.80 ms with eq. (9)'s
        :math:`M_1` and 40.17 ms with the printed one, not the 18.2 ms the paper
        states (see ``docs/paper-reproduction.md``).
    """
    if not k > 1.0:
        raise ValueError(f"Corollary 1 needs k > 1, got {k}")
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    c = lyapunov_c(m1, m2)
    cm2 = c @ m2
    x = cm2 @ m1 @ m1.T @ cm2.T + cm2 @ m2 @ m2.T @ cm2.T + 2.0 * k * np.eye(m1.shape[0])
    return float(1.0 / np.linalg.eigvalsh(0.5 * (x + x.T)).max())


def characteristic_det(m1: np.ndarray, m2: np.ndarray, s: complex, tau_s: float) -> complex:
    """:math:`\\det(sI - M_1 - M_2 e^{-s\\tau})`."""
    n = np.asarray(m1).shape[0]
    return complex(np.linalg.det(s * np.eye(n) - m1 - m2 * np.exp(-s * tau_s)))


def _omega_max(m1: np.ndarray, m2: np.ndarray) -> float:
    # A root on the imaginary axis needs |omega| <= ||M1|| + ||M2|| (2-norm).
    return float(np.linalg.norm(m1, 2) + np.linalg.norm(m2, 2)) * 1.01 + 1e-9


def _mu_eigs(m1: np.ndarray, m2: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """Eigenvalues mu of (jwI - M1)^{-1} M2 for every w (stacked), shape (len(w), n).

    A constant-delay root s = jw exists exactly when z = 1/mu = e^{-jw tau} for
    one of them, i.e. when |mu| = 1; mu = 0 is an infinite z (M2 is singular).
    Frequencies at which jw is an eigenvalue of M1 are nudged by 1e-9.
    """
    n = m1.shape[0]
    w = np.asarray(omegas, float)
    mats = 1j * w[:, None, None] * np.eye(n)[None] - m1[None]
    sing = np.abs(np.linalg.det(mats)) < 1e-12
    if np.any(sing):
        w = np.where(sing, w + 1e-9, w)
        mats = 1j * w[:, None, None] * np.eye(n)[None] - m1[None]
    return np.linalg.eigvals(np.linalg.solve(mats, np.broadcast_to(m2.astype(complex), mats.shape)))


def _z_moduli(m1: np.ndarray, m2: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """Sorted |z| of the generalized eigenvalues of (jwI - M1, M2) (+inf where infinite)."""
    mu = np.abs(_mu_eigs(m1, m2, omegas))
    with np.errstate(divide="ignore"):
        z = np.where(mu > 1e-12, 1.0 / np.maximum(mu, 1e-300), np.inf)
    return np.sort(z, axis=1)


@dataclass(frozen=True)
class DelayMargin:
    """Exact constant-delay margin.

    Attributes
    ----------
    margin_s : float
        Smallest constant delay at which the system loses stability; ``inf``
        when it is stable for every constant delay.
    crossing_omega_rad_s : float
        Frequency of the first crossing (``nan`` if none).
    min_z_modulus : float
        Smallest :math:`|z|` over the sweep: values above 1 certify that no
        imaginary-axis root exists for any delay.
    """

    margin_s: float
    crossing_omega_rad_s: float
    min_z_modulus: float

    @property
    def delay_independent(self) -> bool:
        """Stable for every constant delay."""
        return math.isinf(self.margin_s)


def constant_delay_margin(m1: np.ndarray, m2: np.ndarray, n_omega: int = 1500) -> DelayMargin:
    """Exact stability margin for a constant delay, by a frequency sweep.

    For each :math:`\\omega \\ge 0` the generalized eigenvalues z of
    :math:`(j\\omega I - M_1, M_2)` are computed; :math:`s=j\\omega` is a
    characteristic root for delay :math:`\\tau` iff :math:`z = e^{-j\\omega\\tau}`
    is one of them, i.e. iff :math:`|z| = 1`. Sign changes of the sorted
    :math:`|z|-1` are refined by bisection; the smallest positive delay among
    all crossings is the margin (:math:`M_1+M_2` must be Hurwitz: it is the
    :math:`\\tau = 0` system).

    Parameters
    ----------
    m1, m2 : ndarray
    n_omega : int
        Grid points on :math:`[0, \\omega_{\\max}]`; beyond
        :math:`\\omega_{\\max} = \\|M_1\\| + \\|M_2\\|` no crossing can exist.

    Returns
    -------
    DelayMargin
    """
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    if not is_hurwitz(m1 + m2):
        return DelayMargin(0.0, 0.0, float("nan"))
    wmax = _omega_max(m1, m2)
    omegas = np.linspace(0.0, wmax, n_omega)
    mods = _z_moduli(m1, m2, omegas)
    finite = mods[np.isfinite(mods)]
    min_mod = float(finite.min()) if finite.size else float("inf")
    g = mods - 1.0
    best_tau, best_w = math.inf, math.nan
    for col in range(mods.shape[1]):
        gc = g[:, col]
        for i in np.nonzero(np.isfinite(gc[:-1]) & np.isfinite(gc[1:]) & (np.sign(gc[:-1]) != np.sign(gc[1:])))[0]:
            lo, hi = omegas[i], omegas[i + 1]
            glo = gc[i]
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                gm = _z_moduli(m1, m2, np.array([mid]))[0, col] - 1.0
                if np.sign(gm) == np.sign(glo):
                    lo, glo = mid, gm
                else:
                    hi = mid
            w = 0.5 * (lo + hi)
            # the eigenvalue z = 1/mu with |z| ~ 1 gives the phase
            mu = _mu_eigs(m1, m2, np.array([w]))[0]
            z = 1.0 / mu[np.argmin(np.abs(np.abs(mu) - 1.0))]
            if w < 1e-12:
                continue  # s = 0 would be a root for every delay; M1+M2 Hurwitz excludes it
            phase = (-np.angle(z)) % (2 * np.pi)
            tau = phase / w
            if tau < best_tau:
                best_tau, best_w = tau, w
    return DelayMargin(best_tau, best_w, min_mod)


def hinf_norm_delay_loop(m1: np.ndarray, m2: np.ndarray, n_omega: int = 2000) -> tuple[float, float]:
    """:math:`\\|s(sI - A)^{-1} M_2\\|_\\infty` with :math:`A = M_1 + M_2`, and the peak frequency.

    A log-spaced sweep with vectorised SVDs, the peak refined by golden-section
    search; the value at :math:`\\omega\\to\\infty` (which is
    :math:`\\sigma_{\\max}(M_2)`) is included.
    """
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    a = m1 + m2
    n = a.shape[0]
    if not is_hurwitz(a):
        return float("inf"), float("nan")
    eye = np.eye(n)

    def sigma(ws: np.ndarray) -> np.ndarray:
        s = 1j * np.asarray(ws, float)
        mats = s[:, None, None] * eye[None] - a[None]
        g = s[:, None, None] * np.linalg.solve(mats, np.broadcast_to(m2, mats.shape).astype(complex))
        return np.linalg.svd(g, compute_uv=False)[:, 0]

    ws = np.concatenate([[0.0], np.logspace(-3, 4, n_omega)])
    sv = sigma(ws)
    i = int(np.argmax(sv))
    lo = ws[max(i - 1, 0)]
    hi = ws[min(i + 1, ws.size - 1)]
    gr = (math.sqrt(5) - 1) / 2
    c, d = hi - gr * (hi - lo), lo + gr * (hi - lo)
    fc, fd = sigma(np.array([c]))[0], sigma(np.array([d]))[0]
    for _ in range(80):
        if fc > fd:
            hi, d, fd = d, c, fc
            c = hi - gr * (hi - lo)
            fc = sigma(np.array([c]))[0]
        else:
            lo, c, fc = c, d, fd
            d = lo + gr * (hi - lo)
            fd = sigma(np.array([d]))[0]
    peak_w = 0.5 * (lo + hi)
    peak = max(float(sv[i]), float(sigma(np.array([peak_w]))[0]))
    inf_val = float(np.linalg.norm(m2, 2))
    if inf_val >= peak:
        return inf_val, float("inf")
    return peak, peak_w


def time_varying_delay_bound(m1: np.ndarray, m2: np.ndarray) -> float:
    """Certified bound h for arbitrary time-varying delays :math:`\\tau(t) \\in [0, h]`.

    Writing :math:`\\dot e = A e - M_2\\int_{t-\\tau}^{t}\\dot e`, with
    :math:`A = M_1+M_2`, and using that the integral operator has L2 gain at
    most h for any delay in :math:`[0, h]` (no rate limit needed), the small-gain
    theorem gives asymptotic stability when
    :math:`h\\,\\|s(sI-A)^{-1}M_2\\|_\\infty < 1`. Returns that supremum of h
    (0 when A is not Hurwitz).
    """
    norm, _ = hinf_norm_delay_loop(m1, m2)
    if not math.isfinite(norm):
        return 0.0
    return 1.0 / norm


def _cheb(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev differentiation matrix and nodes on [-1, 1] (Trefethen, Spectral Methods in MATLAB)."""
    if n == 0:
        return np.zeros((1, 1)), np.array([1.0])
    x = np.cos(np.pi * np.arange(n + 1) / n)
    c = np.hstack([2.0, np.ones(n - 1), 2.0]) * (-1.0) ** np.arange(n + 1)
    X = np.tile(x, (n + 1, 1)).T
    dX = X - X.T
    D = np.outer(c, 1.0 / c) / (dX + np.eye(n + 1))
    D = D - np.diag(D.sum(axis=1))
    return D, x


def rightmost_root(m1: np.ndarray, m2: np.ndarray, tau_s: float, n_cheb: int = 24) -> complex:
    """Rightmost root of :math:`\\det(sI - M_1 - M_2 e^{-s\\tau}) = 0` for a constant delay.

    Spectral (pseudospectral) discretisation of the infinitesimal generator on
    :math:`[-\\tau, 0]` with ``n_cheb`` Chebyshev intervals (Breda, Maset &
    Vermiglio), then Newton refinement on the characteristic function.

    Returns
    -------
    complex
        The root with the largest real part (the one with non-negative imaginary part).
    """
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    d = m1.shape[0]
    if tau_s <= 0.0:
        ev = np.linalg.eigvals(m1 + m2)
        return complex(ev[np.argmax(ev.real + 1e-12 * np.abs(ev.imag) * (ev.imag >= 0))])
    D, x = _cheb(n_cheb)  # nodes x_0 = 1 (theta = 0) ... x_N = -1 (theta = -tau)
    D = D * (2.0 / tau_s)  # theta = tau (x - 1) / 2
    N1 = n_cheb + 1
    big = np.zeros((N1 * d, N1 * d))
    # rows 1..N: derivative of the state on the grid
    big[d:, :] = np.kron(D[1:, :], np.eye(d))
    # row 0: the DDE  x'(0) = M1 x(0) + M2 x(-tau)
    big[:d, :d] = m1
    big[:d, n_cheb * d:] += m2
    ev = np.linalg.eigvals(big)
    # discard spurious far-left roots; take rightmost then Newton-refine
    order = np.argsort(-ev.real)
    eye = np.eye(d)
    for s in ev[order[:4]]:
        s = complex(s)
        for _ in range(30):
            e = np.exp(-s * tau_s)
            mat = s * eye - m1 - m2 * e
            dmat = eye + tau_s * m2 * e
            try:
                # d/ds det = det * tr(mat^{-1} dmat)
                step = 1.0 / np.trace(np.linalg.solve(mat, dmat))
            except np.linalg.LinAlgError:
                break
            s = s - step
            if abs(step) < 1e-13 * max(1.0, abs(s)):
                break
        if abs(characteristic_det(m1, m2, s, tau_s)) < 1e-6 * max(1.0, abs(s)) ** d:
            return complex(s.real, abs(s.imag))
    s = complex(ev[order[0]])
    return complex(s.real, abs(s.imag))


@dataclass(frozen=True)
class StabilityReport:
    """Stability analysis of both axes of a scenario.

    All delays in seconds. ``corollary1_s`` uses eq. (9)'s M1, ``corollary1_printed_s``
    the printed one (``nan`` when the printed matrix does not exist, i.e. not
    two followers).
    """

    corollary1_x_s: float
    corollary1_y_s: float
    corollary1_printed_x_s: float
    corollary1_printed_y_s: float
    constant_delay_margin_s: float
    crossing_omega_rad_s: float
    min_z_modulus: float
    time_varying_bound_s: float
    time_varying_bound_printed_s: float
    rightmost_root_at_requirement: complex
    requirement_s: float

    @property
    def corollary1_s(self) -> float:
        """The paper's :math:`\\min(\\tau_x, \\tau_y)` (eq. 9 M1)."""
        return min(self.corollary1_x_s, self.corollary1_y_s)

    @property
    def corollary1_printed_s(self) -> float:
        return min(self.corollary1_printed_x_s, self.corollary1_printed_y_s)

    @property
    def delay_independent(self) -> bool:
        return math.isinf(self.constant_delay_margin_s)


def analyze_axes(
    axes: dict[str, tuple[np.ndarray, np.ndarray]],
    printed: dict[str, tuple[np.ndarray, np.ndarray]] | None,
    k: float,
    requirement_s: float,
) -> StabilityReport:
    """Run every analysis on the x and y axes and combine them (worst axis).

    Parameters
    ----------
    axes : {"x": (M1, M2), "y": (M1, M2)}
    printed : same, with the printed M1, or None
    k : float
        Corollary 1 coefficient.
    requirement_s : float
        The configured delay requirement; the rightmost root is reported there.
    """
    cx = corollary1_bound(*axes["x"], k)
    cy = corollary1_bound(*axes["y"], k)
    if printed is not None:
        px = corollary1_bound(*printed["x"], k)
        py = corollary1_bound(*printed["y"], k)
        tvp = min(time_varying_delay_bound(*printed[a]) for a in ("x", "y"))
    else:
        px = py = tvp = float("nan")
    margins = [constant_delay_margin(*axes[a]) for a in ("x", "y")]
    worst = min(margins, key=lambda m: m.margin_s)
    tv = min(time_varying_delay_bound(*axes[a]) for a in ("x", "y"))
    roots = [rightmost_root(*axes[a], requirement_s) for a in ("x", "y")]
    root = max(roots, key=lambda r: r.real)
    return StabilityReport(
        corollary1_x_s=cx,
        corollary1_y_s=cy,
        corollary1_printed_x_s=px,
        corollary1_printed_y_s=py,
        constant_delay_margin_s=worst.margin_s,
        crossing_omega_rad_s=worst.crossing_omega_rad_s,
        min_z_modulus=min(m.min_z_modulus for m in margins),
        time_varying_bound_s=tv,
        time_varying_bound_printed_s=tvp,
        rightmost_root_at_requirement=root,
        requirement_s=requirement_s,
    )
