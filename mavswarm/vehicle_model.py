"""The identified velocity response of one vehicle: lag, pure delay, acceleration limit, gain, noise.

The paper treats each follower as a double integrator that obeys its
:math:`u_i` at once. A real autopilot tracks a horizontal velocity set-point
:math:`c(t)` with a lag. The model here, per horizontal axis, is

.. math::

    v = \\xi_1 + \\xi_2, \\qquad
    \\tau_1\\dot\\xi_1 = (1-f)K\\,c(t-d) - \\xi_1, \\qquad
    \\tau_2\\dot\\xi_2 = fK\\,c(t-d) - \\xi_2,

with the horizontal acceleration :math:`\\|\\dot v\\|` clamped to
:math:`a_{\\max}` (both parts scaled together), i.e. the transfer function
:math:`K e^{-sd}[(1-f)/(\\tau_1 s+1) + f/(\\tau_2 s+1)]` in the linear range.
``f = 0`` is the plain first-order lag with pure delay (ArduCopter's shape);
a slow part ``f > 0`` is PX4's "fast, then creeping" response. The
telemetry's own velocity noise (white, per axis) is carried too.

Fitting (:func:`fit_response`, :func:`select_model`) is nonlinear least squares
(:func:`scipy.optimize.least_squares`) of the simulated response to the
recorded one, both axes at once, for each candidate structure; the structure
is chosen by BIC. Confidence intervals come from the Jacobian at the optimum,
widened for the residuals' autocorrelation (AR(1) effective sample size).

Everything here is pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = [
    "VehicleModel",
    "STRUCTURES",
    "simulate_velocity",
    "FitResult",
    "fit_response",
    "select_model",
    "telemetry_noise_m_s",
    "normalized_rms_error",
]


@dataclass(frozen=True)
class VehicleModel:
    """One vehicle's identified horizontal velocity response.

    Parameters
    ----------
    lag_s : float
        Time constant of the (fast) first-order part, :math:`\\tau_1`.
    delay_s : float
        Pure delay from set-point sent to velocity reported, :math:`d`.
    gain : float
        Steady-state gain :math:`K` (1: the commanded speed is held).
    accel_max_m_s2 : float
        Horizontal acceleration limit (``inf``: none).
    slow_fraction : float
        Share :math:`f` of the response that follows the slow pole (0: none).
    slow_lag_s : float
        Time constant of the slow part, :math:`\\tau_2` (unused when ``f = 0``).
    noise_m_s : float
        Standard deviation of the telemetry's velocity noise, per axis.
    """

    lag_s: float
    delay_s: float = 0.0
    gain: float = 1.0
    accel_max_m_s2: float = math.inf
    slow_fraction: float = 0.0
    slow_lag_s: float = 1.0
    noise_m_s: float = 0.0

    def __post_init__(self) -> None:
        if not (self.lag_s > 0 and math.isfinite(self.lag_s)):
            raise ValueError(f"lag_s must be > 0, got {self.lag_s!r}")
        if not (self.delay_s >= 0 and math.isfinite(self.delay_s)):
            raise ValueError(f"delay_s must be >= 0, got {self.delay_s!r}")
        if not (self.gain > 0 and math.isfinite(self.gain)):
            raise ValueError(f"gain must be > 0, got {self.gain!r}")
        if not self.accel_max_m_s2 > 0:
            raise ValueError(f"accel_max_m_s2 must be > 0, got {self.accel_max_m_s2!r}")
        if not 0.0 <= self.slow_fraction < 1.0:
            raise ValueError(f"slow_fraction must be in [0, 1), got {self.slow_fraction!r}")
        if not (self.slow_lag_s > 0 and math.isfinite(self.slow_lag_s)):
            raise ValueError(f"slow_lag_s must be > 0, got {self.slow_lag_s!r}")
        if not self.noise_m_s >= 0:
            raise ValueError(f"noise_m_s must be >= 0, got {self.noise_m_s!r}")

    @classmethod
    def ideal(cls, velocity_time_constant_s: float) -> "VehicleModel":
        """The vehicle the bridge's set-point rule assumes: a first-order lag of exactly T, no delay,
        unit gain, no acceleration limit. With it the loop is the paper's double integrator."""
        return cls(lag_s=velocity_time_constant_s)

    @property
    def has_slow_part(self) -> bool:
        return self.slow_fraction > 0.0

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) of the linear part without the delay: :math:`\\dot\\xi = A\\xi + B c(t-d)`, :math:`v = C\\xi`."""
        k = self.gain
        if not self.has_slow_part:
            return np.array([[-1.0 / self.lag_s]]), np.array([[k / self.lag_s]]), np.array([[1.0]])
        f = self.slow_fraction
        a = np.diag([-1.0 / self.lag_s, -1.0 / self.slow_lag_s])
        b = np.array([[(1.0 - f) * k / self.lag_s], [f * k / self.slow_lag_s]])
        return a, b, np.array([[1.0, 1.0]])

    def frequency_response(self, omega_rad_s: np.ndarray) -> np.ndarray:
        """:math:`G(j\\omega)` of the linear part, delay included."""
        s = 1j * np.asarray(omega_rad_s, float)
        f = self.slow_fraction
        g = (1.0 - f) / (self.lag_s * s + 1.0) + f / (self.slow_lag_s * s + 1.0)
        return self.gain * np.exp(-s * self.delay_s) * g

    def step_times_s(self) -> tuple[float, float]:
        """Times to 50 % and 90 % of a small (linear-range) unit step's final value."""
        t = np.arange(0.0, 20.0 * max(self.lag_s, self.slow_lag_s if self.has_slow_part else 0.0) + self.delay_s
                      + 1.0, 0.002)
        c = (t > 0.0).astype(float)[:, None]  # at rest before t = 0 (the delay applies from there)
        v = simulate_velocity(replace(self, accel_max_m_s2=math.inf), t, c, np.zeros(1))[:, 0] / self.gain
        return float(np.interp(0.5, v, t)), float(np.interp(0.9, v, t))

    def to_dict(self) -> dict:
        """The ``vehicle_model:`` section of a scenario (the keys :mod:`mavswarm.config` reads)."""
        d = {"lag_s": self.lag_s, "delay_s": self.delay_s, "gain": self.gain,
             "accel_max_m_s2": None if math.isinf(self.accel_max_m_s2) else self.accel_max_m_s2}
        if self.has_slow_part:
            d["slow_fraction"] = self.slow_fraction
            d["slow_lag_s"] = self.slow_lag_s
        d["noise_m_s"] = self.noise_m_s
        return d


# --------------------------------------------------------------------------- #
# Simulation
# --------------------------------------------------------------------------- #


#: GLOBAL_POSITION_INT's velocity resolution (cm/s): the quantisation floor of any fit's residual
TELEMETRY_RESOLUTION_M_S = 0.01


def _delayed(c: np.ndarray, delay_steps: float) -> np.ndarray:
    """``c`` (K, m) on a uniform grid shifted right by a fractional number of steps (first value held)."""
    if delay_steps <= 0.0:
        return c
    m = int(math.floor(delay_steps))
    frac = delay_steps - m
    pad = np.concatenate([np.repeat(c[:1], m + 1, axis=0), c], axis=0)
    k = c.shape[0]
    a = pad[1: 1 + k]  # c[k - m]
    b = pad[0:k]  # c[k - m - 1]
    return (1.0 - frac) * a + frac * b


def simulate_velocity(model: VehicleModel, t_s: np.ndarray, cmd_m_s: np.ndarray,
                      v0_m_s: np.ndarray | None = None) -> np.ndarray:
    """Velocity response to a commanded velocity on a uniform time grid.

    Parameters
    ----------
    model : VehicleModel
    t_s : ndarray (K,)
        Uniform grid.
    cmd_m_s : ndarray (K, m)
        Set-point held over each step (m = 1 or 2 horizontal axes; the
        acceleration limit applies to the norm across them).
    v0_m_s : ndarray (m,), optional
        Initial velocity (default: the first command times the gain, at rest if 0).

    Returns
    -------
    ndarray (K, m)
        The velocity at each grid time. Each step is the exact discretisation
        of the first-order parts (``1 - exp(-dt/tau)``), then the change is
        scaled to ``accel_max * dt`` if larger — what ``sitl_mock`` does.
    """
    t = np.asarray(t_s, float)
    c = np.asarray(cmd_m_s, float)
    if c.ndim == 1:
        c = c[:, None]
    k, m = c.shape
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    cd = _delayed(c, model.delay_s / dt) * model.gain
    f = model.slow_fraction
    a1 = 1.0 - math.exp(-dt / model.lag_s)
    a2 = 1.0 - math.exp(-dt / model.slow_lag_s)
    out = np.empty((k, m))
    v0 = (c[0] * model.gain) if v0_m_s is None else np.asarray(v0_m_s, float)
    if math.isinf(model.accel_max_m_s2):
        # linear: a first-order recursion per part
        from scipy.signal import lfilter

        x1 = lfilter([a1], [1.0, a1 - 1.0], (1.0 - f) * cd, axis=0,
                     zi=((1.0 - a1) * (1.0 - f) * v0)[None, :])[0]
        if f > 0.0:
            x2 = lfilter([a2], [1.0, a2 - 1.0], f * cd, axis=0, zi=((1.0 - a2) * f * v0)[None, :])[0]
            x1 = x1 + x2
        # lfilter's y[k] already includes input k: shift one step (the set-point acts over the step)
        out[0] = v0
        out[1:] = x1[:-1]
        return out
    return _limited(cd, f, a1, a2, model.accel_max_m_s2 * dt, (1.0 - f) * v0, f * v0, out)


#: The first window of a linear stretch in :func:`_limited` (steps; doubled while the limit stays slack).
_LINEAR_WINDOW = 64


def _limited(cd: np.ndarray, f: float, a1: float, a2: float, lim: float, x1: np.ndarray, x2: np.ndarray,
             out: np.ndarray) -> np.ndarray:
    """The acceleration-limited recursion of :func:`simulate_velocity`, in linear stretches.

    Each step moves the fast part by ``a1 ((1 - f) c - x1)`` and the slow part by ``a2 (f c - x2)``,
    scaled together to ``lim`` when their sum is larger. Where no step is limited the recursion is
    linear: it runs as a first-order filter (scipy's lfilter, in C) up to the first step that the
    limit binds; the limited steps go one by one until one is within it again, then linear again.
    An excitation is mostly linear (the limit binds in the second after a large step), so this is
    several times faster than stepping throughout, and the same numbers (to rounding).
    """
    from scipy.signal import lfilter

    k = cd.shape[0]
    slow = f > 0.0
    i = 0
    w = _LINEAR_WINDOW
    while i < k:
        # a linear stretch is filtered in windows that double while the limit stays slack, so a limited step
        # soon after costs a short window, not a pass over the rest of the recording
        c = cd[i:i + w]
        y1 = lfilter([a1], [1.0, a1 - 1.0], (1.0 - f) * c, axis=0, zi=((1.0 - a1) * x1)[None, :])[0]
        s1 = np.concatenate([x1[None, :], y1[:-1]])  # the state before each step
        d = a1 * ((1.0 - f) * c - s1)
        if slow:
            y2 = lfilter([a2], [1.0, a2 - 1.0], f * c, axis=0, zi=((1.0 - a2) * x2)[None, :])[0]
            s2 = np.concatenate([x2[None, :], y2[:-1]])
            d = d + a2 * (f * c - s2)
        over = np.flatnonzero(np.einsum("ij,ij->i", d, d) > lim * lim)
        n = over[0] if over.size else c.shape[0]
        out[i:i + n] = s1[:n] + s2[:n] if slow else s1[:n]
        if n == c.shape[0]:
            i += n
            if i >= k:
                return out
            x1 = y1[-1]
            if slow:
                x2 = y2[-1]
            w *= 2
            continue
        w = _LINEAR_WINDOW
        p1 = s1[n].tolist()
        p2 = s2[n].tolist() if slow else [0.0] * len(p1)
        i += n
        if len(p1) == 2:  # two axes (an excitation's north and east): the same steps on plain floats
            i0 = i
            i, p1, p2, rows = _limited_2(cd, i, k, f, a1, a2, lim, p1, p2, slow)
            out[i0:i] = rows
            x1, x2 = np.array(p1), np.array(p2)
            continue
        rows = []
        while i < k:  # limited steps, one at a time (Python floats: a small array's numpy call costs more)
            rows.append([u + v for u, v in zip(p1, p2)])
            cc = cd[i].tolist()
            d1 = [a1 * ((1.0 - f) * cj - u) for cj, u in zip(cc, p1)]
            d2 = [a2 * (f * cj - v) for cj, v in zip(cc, p2)]
            h = math.sqrt(sum((u + v) * (u + v) for u, v in zip(d1, d2)))
            i += 1
            sc = lim / h if h > lim else 1.0
            p1 = [u + sc * du for u, du in zip(p1, d1)]
            p2 = [v + sc * dv for v, dv in zip(p2, d2)]
            if h <= lim:
                break
        out[i - len(rows):i] = rows
        x1, x2 = np.array(p1), np.array(p2)
    return out


def _limited_2(cd: np.ndarray, i: int, k: int, f: float, a1: float, a2: float, lim: float, p1: list, p2: list,
               slow: bool) -> tuple[int, list, list, list]:
    """:func:`_limited`'s one-at-a-time stretch for two axes, unrolled: the same float operations in the same
    order (so the same numbers), without a list built per operation. Returns the index after the stretch, the
    two parts' states there and the rows (the velocity before each step)."""
    g1 = 1.0 - f
    un, ue = p1
    vn, ve = p2
    rows = []
    append = rows.append
    sqrt = math.sqrt
    while i < k:
        append((un + vn, ue + ve))
        cn, ce = cd[i].tolist()
        dn, de = a1 * (g1 * cn - un), a1 * (g1 * ce - ue)
        if slow:
            en, ee = a2 * (f * cn - vn), a2 * (f * ce - ve)
            sn, se = dn + en, de + ee
        else:
            en = ee = 0.0
            sn, se = dn, de
        h = sqrt(sn * sn + se * se)
        i += 1
        sc = lim / h if h > lim else 1.0
        un, ue = un + sc * dn, ue + sc * de
        if slow:
            vn, ve = vn + sc * en, ve + sc * ee
        if h <= lim:
            break
    return i, [un, ue], [vn, ve], rows


# --------------------------------------------------------------------------- #
# Fitting
# --------------------------------------------------------------------------- #

#: Candidate model structures and their free parameters (in this order).
STRUCTURES: dict[str, tuple[str, ...]] = {
    "lag": ("gain", "lag_s", "delay_s"),
    "lag+accel": ("gain", "lag_s", "delay_s", "accel_max_m_s2"),
    "lag+slow": ("gain", "lag_s", "delay_s", "slow_fraction", "slow_lag_s"),
    "lag+accel+slow": ("gain", "lag_s", "delay_s", "accel_max_m_s2", "slow_fraction", "slow_lag_s"),
}

_BOUNDS = {
    "gain": (0.2, 2.0),
    "lag_s": (0.02, 5.0),
    "delay_s": (0.0, 1.0),
    "accel_max_m_s2": (0.1, 30.0),
    "slow_fraction": (0.0, 0.95),
    "slow_lag_s": (0.5, 60.0),
}


@dataclass(frozen=True)
class FitResult:
    """A fitted model and how well it fits.

    Attributes
    ----------
    model : VehicleModel
    structure : str
        Key of :data:`STRUCTURES`.
    params : dict
        Fitted value per free parameter.
    ci95 : dict
        Half-width of the 95 % confidence interval per free parameter.
    rms_residual_m_s : float
        RMS of measured minus fitted velocity over the fitted samples.
    n_samples : int
        Residuals (both axes).
    bic, aic : float
        Information criteria (Gaussian likelihood).
    """

    model: VehicleModel
    structure: str
    params: dict
    ci95: dict
    rms_residual_m_s: float
    n_samples: int
    bic: float
    aic: float
    effective_samples: float = math.nan
    candidates: dict = field(default_factory=dict)  # structure -> (bic, rms) of the ones compared


def _grid(t_cmd_s: np.ndarray, cmd_m_s: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Commands (held between their time stamps) on a uniform grid."""
    t0, t1 = float(t_cmd_s[0]), float(t_cmd_s[-1])
    tg = np.arange(t0, t1 + dt_s / 2, dt_s)
    idx = np.clip(np.searchsorted(t_cmd_s, tg + 1e-9, side="right") - 1, 0, len(t_cmd_s) - 1)
    return tg, np.asarray(cmd_m_s, float)[idx]


def _accel_seen(t_meas: np.ndarray, vel: np.ndarray) -> float:
    if t_meas.size < 10:
        return 2.0
    dt = float(np.median(np.diff(t_meas)))
    w = max(int(round(0.3 / max(dt, 1e-3))), 1)
    ker = np.ones(w) / w
    sm = np.stack([np.convolve(vel[:, j], ker, mode="valid") for j in range(vel.shape[1])], axis=1)
    acc = np.diff(sm, axis=0) / dt
    return float(np.percentile(np.sqrt((acc ** 2).sum(axis=1)), 99))


def _make_model(structure: str, x: np.ndarray, base: VehicleModel) -> VehicleModel:
    kw = dict(zip(STRUCTURES[structure], (float(v) for v in x)))
    if "accel_max_m_s2" not in kw:
        kw["accel_max_m_s2"] = math.inf
    if "slow_fraction" not in kw:
        kw["slow_fraction"] = 0.0
    return replace(base, **kw)


def _predict(model: VehicleModel, tg: np.ndarray, cg: np.ndarray, t_meas: np.ndarray, v0: np.ndarray) -> np.ndarray:
    v = simulate_velocity(model, tg, cg, v0)
    return np.stack([np.interp(t_meas, tg, v[:, j]) for j in range(v.shape[1])], axis=1)


def fit_response(
    t_cmd_s: np.ndarray,
    cmd_m_s: np.ndarray,
    t_meas_s: np.ndarray,
    vel_m_s: np.ndarray,
    structure: str = "lag+accel",
    mask: np.ndarray | None = None,
    dt_s: float = 0.01,
    noise_m_s: float = 0.0,
    start: dict | None = None,
) -> FitResult:
    """Fit one model structure to a recorded excitation.

    Parameters
    ----------
    t_cmd_s : ndarray (K,)
        Times the set-points were sent (each held until the next).
    cmd_m_s : ndarray (K, m)
        The set-points, north and east.
    t_meas_s, vel_m_s : ndarray (N,), (N, m)
        Velocity telemetry and its receive times.
    structure : str
        A key of :data:`STRUCTURES`.
    mask : ndarray of bool (N,), optional
        Samples used in the fit (default all); the others (a held-out step) are
        still simulated through, so the state at their end is right.
    dt_s : float
        Simulation grid.
    noise_m_s : float
        Telemetry noise to store in the model (see :func:`telemetry_noise_m_s`).
    start : dict, optional
        Starting values (e.g. a simpler structure's fit); without it a few
        starting delays are tried (the cost is multimodal in the delay).
    """
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {', '.join(STRUCTURES)}, got {structure!r}")
    t_cmd = np.asarray(t_cmd_s, float)
    cmd = np.asarray(cmd_m_s, float).reshape(t_cmd.size, -1)
    t_meas = np.asarray(t_meas_s, float)
    vel = np.asarray(vel_m_s, float).reshape(t_meas.size, -1)
    use = np.ones(t_meas.size, bool) if mask is None else np.asarray(mask, bool)
    tg, cg = _grid(t_cmd, cmd, dt_s)
    inside = (t_meas >= tg[0]) & (t_meas <= tg[-1])
    use = use & inside
    v0 = vel[np.argmin(np.abs(t_meas - tg[0]))]
    names = STRUCTURES[structure]
    # starting point: a plain lag, the largest acceleration seen (on velocity smoothed over ~0.3 s,
    # so that telemetry noise does not pose as acceleration), a 20 % slow part
    a_seen = _accel_seen(t_meas, vel)
    init = {"gain": 1.0, "lag_s": 0.5, "delay_s": 0.1, "accel_max_m_s2": float(np.clip(a_seen, 0.3, 20.0)),
            "slow_fraction": 0.2, "slow_lag_s": 5.0}
    base = VehicleModel(lag_s=0.5, noise_m_s=noise_m_s)
    lo = np.array([_BOUNDS[p][0] for p in names])
    hi = np.array([_BOUNDS[p][1] for p in names])

    def resid(x: np.ndarray) -> np.ndarray:
        pred = _predict(_make_model(structure, x, base), tg, cg, t_meas[use], v0)
        return (pred - vel[use]).ravel()

    from scipy.optimize import least_squares  # imported where used: keeps the CLI's start-up light
    from threadpoolctl import threadpool_limits

    best = None
    if start is not None:
        init.update(start)
    # the delay makes the cost multimodal: start from a few delays, keep the best.
    # One BLAS thread: the Jacobian is a few thousand rows by at most six columns, and OpenBLAS's threads on it
    # spin more than they compute (a PX4 excitation's fit on 2 cores: 8.2 s of CPU in 4.7 s with them, 4.2 s
    # in 4.2 s without), taking the CPU a plan's other workers or a parallel test run would use.
    with threadpool_limits(limits=1, user_api="blas"):
        for d0 in ((init["delay_s"],) if start is not None else (0.05, 0.2, 0.4)):
            x0 = np.array([init[p] if p != "delay_s" else d0 for p in names])
            x0 = np.clip(x0, lo + 1e-6, hi - 1e-6)
            r = least_squares(resid, x0, bounds=(lo, hi), x_scale="jac", diff_step=1e-3, max_nfev=200)
            if best is None or r.cost < best.cost:
                best = r
    x = best.x
    res = best.fun
    n = res.size
    p = len(names)
    ssr = float(res @ res)
    sigma2 = ssr / max(n - p, 1)
    # residuals are coloured: widen the intervals by the AR(1) effective sample size, per axis series
    rr = res.reshape(-1, vel.shape[1])
    rho = np.mean([np.corrcoef(rr[:-1, j], rr[1:, j])[0, 1] for j in range(rr.shape[1]) if rr[:, j].std() > 0]
                  or [0.0])
    rho = float(np.clip(rho, 0.0, 0.999))
    n_eff = n * (1.0 - rho) / (1.0 + rho)
    inflate = n / max(n_eff, p + 1.0)
    jac = best.jac
    try:
        cov = np.linalg.pinv(jac.T @ jac) * sigma2 * inflate
        half = 1.96 * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:  # pragma: no cover - degenerate
        half = np.full(p, math.inf)
    # residuals below the telemetry's own resolution (GLOBAL_POSITION_INT carries cm/s) are no information:
    # on a noise-free mock, a richer structure's fit to the simulator's discretisation would otherwise win
    # the BIC by orders of magnitude (a 0.5-s lag fitted as 5 % at 0.28 s plus a 95 % "slow part" at 0.5 s)
    loglik_term = n * math.log(max(ssr / n, TELEMETRY_RESOLUTION_M_S ** 2 / 12.0))
    bic = loglik_term + p * math.log(n)
    aic = loglik_term + 2 * p
    model = _make_model(structure, x, base)
    return FitResult(model, structure, dict(zip(names, map(float, x))), dict(zip(names, map(float, half))),
                     math.sqrt(ssr / n), n, bic, aic, n_eff)


def select_model(
    t_cmd_s: np.ndarray,
    cmd_m_s: np.ndarray,
    t_meas_s: np.ndarray,
    vel_m_s: np.ndarray,
    mask: np.ndarray | None = None,
    structures: tuple[str, ...] = tuple(STRUCTURES),
    noise_m_s: float = 0.0,
    dt_s: float = 0.01,
) -> FitResult:
    """Fit every candidate structure and keep the one with the lowest BIC.

    BIC (:math:`n\\ln(\\mathrm{SSR}/n) + p\\ln n`) penalises each extra
    parameter by :math:`\\ln n` (about 9 for a minute of 20 Hz telemetry on two
    axes): a slow pole or an acceleration limit is kept only when it explains
    the data markedly better. A structure whose extra parameter sits on its
    bound (an acceleration limit never reached, a vanishing slow part) is no
    better than the simpler one and is not preferred over it.
    """
    fits: dict[str, FitResult] = {}
    for s in sorted(structures, key=lambda k: len(STRUCTURES[k])):
        # each richer structure starts from the best simpler fit it contains
        sub = [f for k, f in fits.items() if set(STRUCTURES[k]) <= set(STRUCTURES[s])]
        hint = min(sub, key=lambda f: f.bic) if sub else None
        f = fit_response(t_cmd_s, cmd_m_s, t_meas_s, vel_m_s, s, mask, dt_s, noise_m_s,
                         start=hint.params if hint else None)
        if hint is not None and f.rms_residual_m_s > 0.99 * hint.rms_residual_m_s:
            # stuck where the simpler fit left it (e.g. an acceleration limit started above every step): the
            # richer structure from its own starting points, the better of the two kept
            g = fit_response(t_cmd_s, cmd_m_s, t_meas_s, vel_m_s, s, mask, dt_s, noise_m_s)
            f = g if g.rms_residual_m_s < f.rms_residual_m_s else f
        fits[s] = f
    def degenerate(f: FitResult) -> bool:
        # an extra part that the data did not use: an acceleration limit never reached, a vanishing slow part
        p = f.params
        return (p.get("slow_fraction", 1.0) < 0.01 or p.get("slow_lag_s", 0.0) > 0.99 * _BOUNDS["slow_lag_s"][1]
                or p.get("accel_max_m_s2", 0.0) > 0.99 * _BOUNDS["accel_max_m_s2"][1])

    # the residuals are coloured (timing jitter, unmodelled dynamics): n samples carry the information of
    # n_eff, so the likelihood counts n_eff and each parameter costs ln(n_eff). One n_eff for all, that of
    # the closest fit (the whitest residuals); counted at n, a richer structure won on a 4 % smaller RMS
    # that was the mock's own stepping over UDP (lag 0.46 s plus a 5 % "slow part" for a true 0.5 s)
    n_eff = max(min(fits.values(), key=lambda f: f.rms_residual_m_s).effective_samples, 2.0)

    def bic(f: FitResult) -> float:
        floor = TELEMETRY_RESOLUTION_M_S ** 2 / 12.0
        return n_eff * math.log(max(f.rms_residual_m_s ** 2, floor)) + len(f.params) * math.log(n_eff)

    usable = [f for f in fits.values() if not degenerate(f)] or list(fits.values())
    best = min(usable, key=bic)
    cands = {s: (bic(f), f.rms_residual_m_s) for s, f in fits.items()}
    return replace(best, bic=bic(best), candidates=cands)


def telemetry_noise_m_s(vel_m_s: np.ndarray) -> float:
    """Velocity noise of telemetry, per axis, from second differences (white-noise estimate).

    For white noise :math:`\\sigma` on a smooth signal the second difference has
    variance :math:`6\\sigma^2`; a robust scale (MAD) keeps steps out of it.
    """
    v = np.asarray(vel_m_s, float)
    if v.ndim == 1:
        v = v[:, None]
    if v.shape[0] < 5:
        return 0.0
    d2 = v[2:] - 2.0 * v[1:-1] + v[:-2]
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) * 1.4826
    return float(np.sqrt(np.mean(mad ** 2)) / math.sqrt(6.0))


def normalized_rms_error(measured: np.ndarray, predicted: np.ndarray, step_m_s: float) -> float:
    """RMS of (predicted − measured) over a segment, as a fraction of the step's size."""
    e = np.asarray(predicted, float) - np.asarray(measured, float)
    return float(np.sqrt(np.mean(e ** 2)) / abs(step_m_s))
