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
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .vehicle_model import VehicleModel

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
    "DelaySystem",
    "vehicle_loop_system",
    "system_rightmost_root",
    "system_delay_margin",
    "system_time_varying_bound",
    "simulate_vehicle_loop",
    "VehicleLoopReport",
    "lag_interval_s",
    "max_vehicle_delay_s",
    "analyze_axes_with_vehicles",
    "steady_spacing_error_m",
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
    from scipy.linalg import solve_continuous_lyapunov  # imported where used: keeps the CLI's start-up light

    c = solve_continuous_lyapunov(a.T, -np.eye(a.shape[0]))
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
    return _margin_from_crossings(omegas, _z_moduli(m1, m2, omegas),
                                  lambda w, col: _z_moduli(m1, m2, np.array([w]))[0, col],
                                  lambda w: _mu_eigs(m1, m2, np.array([w]))[0])


def _margin_from_crossings(omegas: np.ndarray, mods: np.ndarray, modulus: Callable[[float, int], float],
                           mu_at: Callable[[float], np.ndarray]) -> DelayMargin:
    """The smallest delay at which an eigenvalue branch crosses the unit circle.

    ``mods``: the branches' moduli |z| on the grid ``omegas`` (one column per branch); each sign change
    of |z| - 1 is refined by bisection on ``modulus(w, branch)``, and the crossing's phase, from the
    eigenvalue ``mu`` of ``mu_at(w)`` nearest the unit circle (z = 1/mu), gives the delay phase / w.
    """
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
                gm = modulus(mid, col) - 1.0
                if np.sign(gm) == np.sign(glo):
                    lo, glo = mid, gm
                else:
                    hi = mid
            w = 0.5 * (lo + hi)
            if w < 1e-12:
                continue  # s = 0 would be a root for every delay; a stable tau = 0 system excludes it
            mu = mu_at(w)
            z = 1.0 / mu[np.argmin(np.abs(np.abs(mu) - 1.0))]
            tau = ((-np.angle(z)) % (2 * np.pi)) / w
            if tau < best_tau:
                best_tau, best_w = tau, w
    return DelayMargin(best_tau, best_w, min_mod)


def _sigma_peak(sigma: Callable[[np.ndarray], np.ndarray], ws: np.ndarray, iters: int) -> tuple[float, float]:
    """The largest of ``sigma`` over the grid ``ws``, refined by a golden-section search between the grid
    points beside its largest value: (peak, frequency of the refined point)."""
    sv = sigma(ws)
    i = int(np.argmax(sv))
    lo = ws[max(i - 1, 0)]
    hi = ws[min(i + 1, ws.size - 1)]
    gr = (math.sqrt(5) - 1) / 2
    c, d = hi - gr * (hi - lo), lo + gr * (hi - lo)
    fc, fd = sigma(np.array([c]))[0], sigma(np.array([d]))[0]
    for _ in range(iters):
        if fc > fd:
            hi, d, fd = d, c, fc
            c = hi - gr * (hi - lo)
            fc = sigma(np.array([c]))[0]
        else:
            lo, c, fc = c, d, fd
            d = lo + gr * (hi - lo)
            fd = sigma(np.array([d]))[0]
    peak_w = 0.5 * (lo + hi)
    return max(float(sv[i]), float(sigma(np.array([peak_w]))[0])), peak_w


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

    peak, peak_w = _sigma_peak(sigma, np.concatenate([[0.0], np.logspace(-3, 4, n_omega)]), 80)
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


# --------------------------------------------------------------------------- #
# With the vehicle in the loop
# --------------------------------------------------------------------------- #
#
# Each follower's autopilot tracks the bridge's velocity set-point with its own
# response (mavswarm.vehicle_model): xi_i' = A_i xi_i + B_i c_i(t - d_i),
# z_i = C_i xi_i, and the bridge sends c_i = v_i + T u_i (in errors: z_i + T u_i).
# With the state X = [delta_1..delta_n, xi_1..xi_n] of one axis the closed loop
# is the multi-delay system
#
#   X' = A0 X + sum_i P_i X(t - d_i) + Q_i X(t - d_i - tau)
#
# whose characteristic matrix is sI - A0 - sum_i e^{-s d_i} (P_i + e^{-s tau} Q_i).
# For the vehicle the bridge assumes (lag T, no delay, unit gain) it is exactly
# dot e = M1 e + M2 e(t - tau): the paper's system.


@dataclass(frozen=True)
class DelaySystem:
    """One axis of the formation with the vehicles in the loop (see the section comment above).

    Attributes
    ----------
    a0 : ndarray (N, N)
    terms : tuple of (d_s, P, Q)
        Per distinct vehicle delay ``d_s``: the coefficient ``P`` of X(t - d) and
        ``Q`` of X(t - d - tau), tau being the inter-follower link delay.
    n_followers : int
    z_rows : ndarray (n, N)
        Maps X to the followers' velocity errors z.
    """

    a0: np.ndarray
    terms: tuple
    n_followers: int
    z_rows: np.ndarray

    @property
    def dim(self) -> int:
        return self.a0.shape[0]

    def split(self, s: complex | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M1(s), M2(s)): the characteristic matrix is sI - M1(s) - M2(s) e^{-s tau}; s may be an array."""
        s = np.asarray(s, complex)
        shp = s.shape
        m1 = np.broadcast_to(self.a0.astype(complex), shp + self.a0.shape).copy()
        m2 = np.zeros(shp + self.a0.shape, complex)
        for d, p, q in self.terms:
            e = np.exp(-s * d)[..., None, None]
            m1 += e * p
            m2 += e * q
        return m1, m2

    def char_matrix(self, s: complex, tau_s: float) -> np.ndarray:
        m1, m2 = self.split(s)
        return s * np.eye(self.dim) - m1 - m2 * np.exp(-s * tau_s)

    def delay_free(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(M1, M2) when no vehicle has a pure delay (then the system is an ordinary one-delay DDE)."""
        if any(d > 0 for d, _, _ in self.terms):
            return None
        m1, m2 = self.split(0.0)
        return m1.real, m2.real


def vehicle_loop_system(
    m1: np.ndarray,
    m2: np.ndarray,
    vehicles: "Sequence[VehicleModel]",
    velocity_time_constant_s: float,
    setpoint_rule: str = "feedback",
) -> DelaySystem:
    """Close the paper's law (one axis, :math:`M_1, M_2`) through the bridge's rule and each follower's vehicle.

    Parameters
    ----------
    m1, m2 : ndarray (2n, 2n)
        :func:`mavswarm.control.error_matrices` of one axis.
    vehicles : sequence of VehicleModel
        One per follower (heterogeneous allowed); only the linear part is used
        (the acceleration limit is a saturation, checked by simulation).
    velocity_time_constant_s : float
        The bridge's T in :math:`v_{cmd} = v + T u`. (T = 0 is the bridge's
        other rule, :math:`v_{cmd} = v + u\\,\\Delta t`; not modelled here.)
    setpoint_rule : {"feedback", "integral"}
        ``feedback`` is the bridge's :math:`v_{cmd} = v + T u` (the measured
        velocity fed back: a first-order lag only rescales the gains by
        :math:`T/\\tau`). ``integral`` is the naive alternative
        :math:`\\dot v_{cmd} = u` (the paper's velocity, integrated open-loop
        and handed to the autopilot), for comparison; T is unused there.
    """
    if setpoint_rule not in ("feedback", "integral"):
        raise ValueError(f"setpoint_rule must be feedback or integral, got {setpoint_rule!r}")
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    n = m1.shape[0] // 2
    if len(vehicles) != n:
        raise ValueError(f"{len(vehicles)} vehicle models for {n} followers")
    T = float(velocity_time_constant_s)
    if not T > 0:
        raise ValueError(f"velocity_time_constant_s must be > 0, got {T}")
    blocks = [v.state_space() for v in vehicles]
    sizes = [b[0].shape[0] for b in blocks]
    integral = setpoint_rule == "integral"
    N = n + sum(sizes) + (n if integral else 0)
    offs = np.cumsum([n] + sizes)[:-1]
    c0 = n + sum(sizes)  # first command state (integral rule)
    # E: X -> e = [delta; z]
    E = np.zeros((2 * n, N))
    E[:n, :n] = np.eye(n)
    for i, (a, b, c) in enumerate(blocks):
        E[n + i, offs[i]:offs[i] + sizes[i]] = c[0]
    a0 = np.zeros((N, N))
    a0[:n] = m1[:n] @ E  # delta' = -z (M1's top rows; M2's are zero)
    gx = m1[n:]  # u = gx e + gtau e(t - tau)
    gt = m2[n:]
    by_delay: dict[float, list] = {}
    q0 = np.zeros((N, N))
    for i, (a, b, c) in enumerate(blocks):
        sl = slice(offs[i], offs[i] + sizes[i])
        a0[sl, sl] = a
        ez = np.zeros(2 * n)
        ez[n + i] = 1.0
        p = np.zeros((N, N))
        q = np.zeros((N, N))
        if integral:
            # c_i' = u_i (undelayed by the vehicle); the vehicle follows c_i(t - d_i)
            a0[c0 + i] = gx[i] @ E
            q0[c0 + i] = gt[i] @ E
            p[sl, c0 + i] = b[:, 0]
        else:
            p[sl] = b @ ((ez + T * gx[i])[None, :] @ E)
            q[sl] = b @ ((T * gt[i])[None, :] @ E)
        d = float(vehicles[i].delay_s)
        acc = by_delay.setdefault(d, [np.zeros((N, N)), np.zeros((N, N))])
        acc[0] += p
        acc[1] += q
    if integral:
        acc = by_delay.setdefault(0.0, [np.zeros((N, N)), np.zeros((N, N))])
        acc[1] += q0
    terms = tuple((d, pq[0], pq[1]) for d, pq in sorted(by_delay.items()))
    return DelaySystem(a0, terms, n, E[n:])


def _lagrange_row(nodes: np.ndarray, x: float) -> np.ndarray:
    """Barycentric Lagrange weights that interpolate nodal values at x."""
    diff = x - nodes
    hit = np.isclose(diff, 0.0, atol=1e-14)
    if hit.any():
        w = np.zeros(nodes.size)
        w[np.argmax(hit)] = 1.0
        return w
    k = nodes.size
    bw = np.array([1.0 / np.prod([nodes[j] - nodes[m] for m in range(k) if m != j]) for j in range(k)])
    t = bw / diff
    return t / t.sum()


def system_rightmost_root(sys: DelaySystem, tau_s: float, n_cheb: int | None = None) -> complex:
    """Rightmost characteristic root of a :class:`DelaySystem` at link delay ``tau_s``.

    Spectral collocation of the generator on :math:`[-\\theta_{\\max}, 0]`
    (Breda, Maset & Vermiglio), every delay interpolated from the Chebyshev
    nodes, then Newton's method on :math:`\\det\\Delta(s)`. The default
    ``n_cheb`` keeps the discretised generator at most 64 wide: the collocation
    only has to *locate* the rightmost roots (Newton makes them exact), and
    larger dense eigenproblems are where a multithreaded BLAS starts costing
    more than it saves on a small, busy machine.
    """
    if not (tau_s >= 0.0 and math.isfinite(tau_s)):
        raise ValueError(f"tau_s must be finite and >= 0, got {tau_s}")
    d = sys.dim
    if n_cheb is None:
        n_cheb = max(8, 64 // d - 1)
    delays = [(dd, p) for dd, p, _ in sys.terms] + [(dd + tau_s, q) for dd, _, q in sys.terms]
    delays = [(dd, mat) for dd, mat in delays if np.any(mat)]
    theta = max([dd for dd, _ in delays] + [0.0])
    eye = np.eye(d)
    if theta <= 0.0:
        a = sys.a0 + sum(mat for _, mat in delays)
        ev = np.linalg.eigvals(a)
        return complex(ev[np.argmax(ev.real + 1e-12 * np.abs(ev.imag) * (ev.imag >= 0))])
    D, x = _cheb(n_cheb)
    D = D * (2.0 / theta)
    nodes = theta * (x - 1.0) / 2.0  # 0 ... -theta
    N1 = n_cheb + 1
    big = np.zeros((N1 * d, N1 * d))
    big[d:, :] = np.kron(D[1:, :], eye)
    big[:d, :d] = sys.a0
    for dd, mat in delays:
        big[:d, :] += np.kron(_lagrange_row(nodes, -dd)[None, :], mat)
    ev = np.linalg.eigvals(big)
    order = np.argsort(-ev.real)

    def refine(s: complex) -> tuple[complex, bool]:
        for _ in range(40):
            mat = sys.a0.astype(complex).copy()
            dmat = eye.astype(complex).copy()
            for dd, m in delays:
                e = np.exp(-s * dd)
                mat += m * e
                dmat += dd * m * e
            char = s * eye - mat
            try:
                step = 1.0 / np.trace(np.linalg.solve(char, dmat))
            except np.linalg.LinAlgError:
                return s, False
            s = s - step
            if abs(step) < 1e-12 * max(1.0, abs(s)):
                return s, True
        return s, False

    best = None
    for s0 in ev[order[:6]]:
        s, ok = refine(complex(s0))
        if ok and (best is None or s.real > best.real + 1e-9):
            best = s
    if best is None:
        best = complex(ev[order[0]])
    return complex(best.real, abs(best.imag))


def _system_z_moduli(sys: DelaySystem, omegas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted |z| and the z of (jw I - M1(jw), M2(jw)) per frequency (z = e^{-j w tau} at a crossing)."""
    w = np.asarray(omegas, float)
    m1, m2 = sys.split(1j * w)
    mats = 1j * w[:, None, None] * np.eye(sys.dim)[None] - m1
    sing = np.abs(np.linalg.det(mats)) < 1e-12
    if np.any(sing):
        w = np.where(sing, w + 1e-9, w)
        m1, m2 = sys.split(1j * w)
        mats = 1j * w[:, None, None] * np.eye(sys.dim)[None] - m1
    mu = np.linalg.eigvals(np.linalg.solve(mats, m2))
    am = np.abs(mu)
    with np.errstate(divide="ignore"):
        z = np.where(am > 1e-12, 1.0 / np.maximum(am, 1e-300), np.inf)
    order = np.argsort(z, axis=1)
    return np.take_along_axis(z, order, axis=1), np.take_along_axis(mu, order, axis=1)


def system_delay_margin(sys: DelaySystem, n_omega: int = 1500, root0: complex | None = None) -> DelayMargin:
    """Exact constant link-delay margin of a :class:`DelaySystem` (the vehicle delays held fixed).

    As :func:`constant_delay_margin`, with :math:`M_1(j\\omega)`, :math:`M_2(j\\omega)`
    carrying the vehicles' :math:`e^{-j\\omega d_i}`. The ``tau = 0`` system
    (which still has the vehicle delays) must be stable, else the margin is 0;
    ``root0`` is its rightmost root when already known.
    """
    if (system_rightmost_root(sys, 0.0) if root0 is None else root0).real >= 0.0:
        return DelayMargin(0.0, 0.0, float("nan"))
    norm = float(np.linalg.norm(sys.a0, 2)) + sum(float(np.linalg.norm(p, 2) + np.linalg.norm(q, 2))
                                                  for _, p, q in sys.terms)
    wmax = norm * 1.01 + 1e-9
    omegas = np.linspace(0.0, wmax, n_omega)

    def mu_at(w: float) -> np.ndarray:
        mu = _system_z_moduli(sys, np.array([w]))[1][0]
        return mu[np.abs(mu) > 1e-12]

    return _margin_from_crossings(omegas, _system_z_moduli(sys, omegas)[0],
                                  lambda w, col: _system_z_moduli(sys, np.array([w]))[0][0, col], mu_at)


def system_time_varying_bound(sys: DelaySystem, n_omega: int = 1500, root0: complex | None = None) -> float:
    """Certified bound h for any time-varying link delay in [0, h] (small gain), the vehicle delays fixed.

    :math:`h\\,\\|s(sI - M(s))^{-1}Q(s)\\|_\\infty < 1` with :math:`M(s) = M_1(s) + M_2(s)`
    the ``tau = 0`` loop and :math:`Q(s) = M_2(s)`; for the ideal vehicle this is
    :func:`time_varying_delay_bound` exactly. 0 when the ``tau = 0`` loop is unstable
    (``root0``: its rightmost root, when already known).
    """
    if (system_rightmost_root(sys, 0.0) if root0 is None else root0).real >= 0.0:
        return 0.0
    eye = np.eye(sys.dim)

    def sigma(ws: np.ndarray) -> np.ndarray:
        s = 1j * np.asarray(ws, float)
        m1, m2 = sys.split(s)
        mats = s[:, None, None] * eye[None] - m1 - m2
        g = s[:, None, None] * np.linalg.solve(mats, m2)
        return np.linalg.svd(g, compute_uv=False)[:, 0]

    peak, _ = _sigma_peak(sigma, np.concatenate([[0.0], np.logspace(-3, 3, n_omega)]), 60)
    # as w -> inf the delayed terms oscillate; sigma_max over the tail is covered by the sweep up to 1e3
    return 1.0 / peak if peak > 0 else math.inf


def simulate_vehicle_loop(
    m1: np.ndarray,
    m2: np.ndarray,
    vehicles: "Sequence[VehicleModel]",
    velocity_time_constant_s: float,
    e0: np.ndarray,
    duration_s: float,
    dt_s: float = 2e-3,
    delay_fn: "Callable[[float], float] | None" = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reference simulation of one axis: the paper's law, the bridge's rule and each vehicle (linear part).

    Built from the law (rows of :math:`M_1, M_2`) and each model's own
    :meth:`~mavswarm.vehicle_model.VehicleModel.state_space` step by step,
    independently of :func:`vehicle_loop_system`'s matrices, so it checks them.
    Vehicle states start at rest relative to ``e0``'s velocity errors (the fast
    part carries them). Returns ``(t_s, e)`` with ``e`` the [delta; z] history.
    """
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    n = m1.shape[0] // 2
    T = float(velocity_time_constant_s)
    steps = int(round(duration_s / dt_s))
    ss = [v.state_space() for v in vehicles]
    from scipy.linalg import expm  # imported where used: keeps the CLI's start-up light

    disc = []
    for a, b, _c in ss:
        ad = expm(a * dt_s)
        disc.append((ad, np.linalg.solve(a, (ad - np.eye(a.shape[0])) @ b[:, 0])))
    xi = []
    for i, (a, b, c) in enumerate(ss):
        x = np.zeros(a.shape[0])
        x[0] = e0[n + i]
        xi.append(x)
    delta = np.asarray(e0[:n], float).copy()
    hist_e = np.empty((steps + 1, 2 * n))
    hist_c = np.zeros((steps + 1, n))
    t = np.arange(steps + 1) * dt_s

    def z_of() -> np.ndarray:
        return np.array([ss[i][2][0] @ xi[i] for i in range(n)])

    def at(buf: np.ndarray, k: int, lag_s: float) -> np.ndarray:
        s = k - lag_s / dt_s
        if s <= 0:
            return buf[0]
        j = int(s)
        f = s - j
        return buf[j] if j >= k else (1 - f) * buf[j] + f * buf[j + 1]

    for k in range(steps + 1):
        z = z_of()
        e = np.concatenate([delta, z])
        hist_e[k] = e
        if k == steps:
            break
        tau = 0.0 if delay_fn is None else float(delay_fn(t[k]))
        ed = at(hist_e, k, tau) if tau > 0 else e
        u = m1[n:] @ e + m2[n:] @ ed
        hist_c[k] = z + T * u
        for i, (a, b, c) in enumerate(ss):
            ci = at(hist_c, k, vehicles[i].delay_s)[i] if vehicles[i].delay_s > 0 else hist_c[k, i]
            # exact step of the linear part with the command held over the step
            ad, bd = disc[i]
            xi[i] = ad @ xi[i] + bd * ci
        delta = delta - dt_s * 0.5 * (z + z_of())  # delta' = -z, trapezoidal
    return t, hist_e


@dataclass(frozen=True)
class VehicleLoopReport:
    """Stability with the vehicles in the loop, both axes (worst axis reported).

    Attributes
    ----------
    constant_delay_margin_s : float
        Exact margin for a constant link delay (``inf``: none), vehicle delays fixed.
    crossing_omega_rad_s : float
    time_varying_bound_s : float
        Certified bound for any time-varying link delay in [0, h].
    rightmost_root_at_requirement : complex
    rightmost_root_no_link_delay : complex
        The loop with the vehicles but no link delay.
    requirement_s : float
    lag_interval_s : (float, float)
        The range of the (fast) vehicle lag, every other parameter as identified,
        in which the formation stays stable at the requirement (constant delay);
        ``(nan, nan)`` when the identified vehicle itself is outside it.
    max_vehicle_delay_s : float
        The largest pure vehicle delay (lag as identified) stable at the requirement.
    """

    constant_delay_margin_s: float
    crossing_omega_rad_s: float
    time_varying_bound_s: float
    rightmost_root_at_requirement: complex
    rightmost_root_no_link_delay: complex
    requirement_s: float
    lag_interval_s: tuple[float, float]
    max_vehicle_delay_s: float

    @property
    def stable_at_requirement(self) -> bool:
        return self.rightmost_root_at_requirement.real < 0.0

    @property
    def delay_independent(self) -> bool:
        return math.isinf(self.constant_delay_margin_s)


def _stable_at(m1, m2, vehicles, T, tau_s, rule: str = "feedback") -> bool:
    return system_rightmost_root(vehicle_loop_system(m1, m2, vehicles, T, rule), tau_s).real < 0.0


def _edge(pred, inside: float, outside: float, iters: int = 40, rel: bool = True) -> float:
    """Bisection for the boundary of ``pred`` between a True point and a False point (geometric if ``rel``)."""
    a, b = inside, outside
    for _ in range(iters):
        mid = math.sqrt(a * b) if rel and a > 0 and b > 0 else 0.5 * (a + b)
        if pred(mid):
            a = mid
        else:
            b = mid
        if abs(b - a) <= 1e-4 * max(abs(a), 1e-6):
            break
    return a


def lag_interval_s(m1, m2, vehicles, velocity_time_constant_s: float, tau_s: float,
                   lag_range_s: tuple[float, float] = (1e-3, 100.0),
                   setpoint_rule: str = "feedback") -> tuple[float, float]:
    """Range of a common scale of every follower's lag in which the loop is stable at link delay ``tau_s``.

    Each follower's fast lag is multiplied by one factor (heterogeneous
    followers keep their ratios); the range is reported in units of the
    *first* follower's lag. The ends are found by bisection on the rightmost
    root; ``inf``/``lag_range_s[0]`` mean no limit within ``lag_range_s``.
    """
    from dataclasses import replace

    base = vehicles[0].lag_s
    T = velocity_time_constant_s

    def ok(lag: float) -> bool:
        k = lag / base
        return _stable_at(m1, m2, [replace(v, lag_s=v.lag_s * k) for v in vehicles], T, tau_s, setpoint_rule)

    if not ok(base):
        return (math.nan, math.nan)
    lo_end, hi_end = lag_range_s
    lo = lo_end if ok(lo_end) else _edge(ok, base, lo_end)
    hi = math.inf if ok(hi_end) else _edge(ok, base, hi_end)
    return (lo, hi)


def max_vehicle_delay_s(m1, m2, vehicles, velocity_time_constant_s: float, tau_s: float,
                        limit_s: float = 2.0, setpoint_rule: str = "feedback") -> float:
    """Largest extra pure delay, added to every follower's identified delay, stable at link delay ``tau_s``
    — reported as the first follower's total delay (``inf``: none up to ``limit_s``; nan: unstable as is)."""
    from dataclasses import replace

    base = vehicles[0].delay_s
    T = velocity_time_constant_s

    def ok(extra: float) -> bool:
        return _stable_at(m1, m2, [replace(v, delay_s=v.delay_s + extra) for v in vehicles], T, tau_s,
                          setpoint_rule)

    if not ok(0.0):
        return math.nan
    if ok(limit_s):
        return math.inf
    return base + _edge(ok, 0.0, limit_s, rel=False)


def analyze_axes_with_vehicles(
    axes: dict[str, tuple[np.ndarray, np.ndarray]],
    vehicles: Sequence["VehicleModel"],
    velocity_time_constant_s: float,
    requirement_s: float,
    limits: bool = True,
) -> VehicleLoopReport:
    """Every with-vehicle analysis on the x and y axes (worst axis).

    Parameters
    ----------
    axes : {"x": (M1, M2), "y": (M1, M2)}
    vehicles : one VehicleModel per follower
    velocity_time_constant_s : the bridge's T
    requirement_s : the delay requirement
    limits : also find the lag range and the largest vehicle delay (the costly part)
    """
    margins, tvs, roots, roots0 = [], [], [], []
    for a in ("x", "y"):
        sys = vehicle_loop_system(*axes[a], vehicles, velocity_time_constant_s)
        r0 = system_rightmost_root(sys, 0.0)
        margins.append(system_delay_margin(sys, root0=r0))
        tvs.append(system_time_varying_bound(sys, root0=r0))
        roots.append(system_rightmost_root(sys, requirement_s))
        roots0.append(r0)
    worst = min(margins, key=lambda m: m.margin_s)
    if limits:
        # the axis whose gains are the more fragile decides; both are checked
        lags = [lag_interval_s(*axes[a], vehicles, velocity_time_constant_s, requirement_s) for a in ("x", "y")]
        lag = (max(lg[0] for lg in lags), min(lg[1] for lg in lags))
        if any(math.isnan(x) for lg in lags for x in lg):
            lag = (math.nan, math.nan)
        dmax = min(max_vehicle_delay_s(*axes[a], vehicles, velocity_time_constant_s, requirement_s)
                   for a in ("x", "y"))
    else:
        lag, dmax = (math.nan, math.nan), math.nan
    return VehicleLoopReport(
        constant_delay_margin_s=worst.margin_s,
        crossing_omega_rad_s=worst.crossing_omega_rad_s,
        time_varying_bound_s=min(tvs),
        rightmost_root_at_requirement=max(roots, key=lambda r: r.real),
        rightmost_root_no_link_delay=max(roots0, key=lambda r: r.real),
        requirement_s=requirement_s,
        lag_interval_s=lag,
        max_vehicle_delay_s=dmax,
    )


def steady_spacing_error_m(m1: np.ndarray, vehicles: Sequence["VehicleModel"], velocity_time_constant_s: float,
                           leader_velocity_m_s: float) -> np.ndarray:
    """Steady spacing errors δ* (one axis) a gain shortfall leaves at constant leader velocity.

    A vehicle that holds only K of the commanded speed needs a standing
    :math:`u^* = (1-K)\\bar v/(K T)` from the law, i.e. standing spacing errors
    :math:`G_\\delta \\delta^* = u^*` (``G_delta``: the law's spacing gains, the
    lower-left block of :math:`M_1`). Zero for K = 1.
    """
    m1 = np.asarray(m1, float)
    n = m1.shape[0] // 2
    T = float(velocity_time_constant_s)
    u = np.array([(1.0 - v.gain) * leader_velocity_m_s / (v.gain * T) for v in vehicles])
    return np.linalg.solve(m1[n:, :n], u)
