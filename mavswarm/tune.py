"""``mavswarm tune``: gains of the paper's law for the vehicle you have.

For a scenario with a ``vehicle_model:`` (what ``mavswarm identify`` writes),
its acceleration limit and its delay requirement, search the four gains
(a, b, â, b̂; one set for every follower and both axes) that

* ``settling``: minimise the settling time in the reference simulator, subject
  to a certified with-vehicle delay bound of at least twice the requirement;
* ``margin``: maximise the certified with-vehicle delay bound, subject to a
  settling time no longer than the configured gains'.

The reference simulator (:func:`simulate_bridge_loop`) is the bridge's loop as
it flies: the law evaluated at the bridge's rate and held, the link delay on
the neighbours' velocities, the set-point rule :math:`v + T\\,\\mathrm{clamp}(u)`,
and each follower's identified response with its acceleration limit. The
settling time is measured to the loop's own equilibrium (a vehicle with gain
K < 1 leaves a standing spacing error, reported apart). The search is
Nelder–Mead in log-gains from the configured gains (scipy), with penalties for
the constraints.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from .config import Scenario
from .control import FollowerGains
from .stability import analyze_axes_with_vehicles, steady_spacing_error_m
from .vehicle_model import VehicleModel

__all__ = ["SimResult", "simulate_bridge_loop", "GainsEval", "evaluate_gains", "tune_gains", "TuneReport",
           "run_command"]

SPACING_TOL_M = 0.2  # the bridge's convergence tolerances
VELOCITY_TOL_M_S = 0.1


@dataclass(frozen=True)
class SimResult:
    """What :func:`simulate_bridge_loop` returns: settling time (to the loop's equilibrium; ``inf``: never),
    the peak acceleration the law asked for, the final spacing error, and the error histories."""

    settling_time_s: float
    peak_accel_m_s2: float
    final_spacing_error_m: float
    t_s: np.ndarray
    spacing_error_m: np.ndarray  # (K, n, 2)
    velocity_error_m_s: np.ndarray


def simulate_bridge_loop(
    gains: Sequence[FollowerGains],
    neighbours: Sequence[Sequence[int]],
    vehicles: Sequence[VehicleModel],
    velocity_time_constant_s: float,
    bridge_accel_max_m_s2: float,
    leader_velocity_m_s: Sequence[float],
    delta0_m: np.ndarray,
    z0_m_s: np.ndarray,
    link_delay_s: float,
    rate_hz: float = 20.0,
    duration_s: float = 40.0,
    dt_s: float = 0.005,
) -> SimResult:
    """The bridge's loop with the vehicles in it, both axes (one gain set per follower, same on x and y).

    Parameters
    ----------
    gains, neighbours : the law (per follower) and who listens to whom
    vehicles : one identified response per follower
    velocity_time_constant_s, bridge_accel_max_m_s2 : the bridge's T and its clamp of T u
    leader_velocity_m_s : (2,) the leader's constant velocity
    delta0_m, z0_m_s : (n, 2) initial spacing and velocity errors
    link_delay_s : constant delay of the neighbours' velocities
    rate_hz : the bridge's tick rate (the law is evaluated and held at it)
    """
    n = len(gains)
    ga = np.array([g.a for g in gains])[:, None]
    gb = np.array([g.b for g in gains])[:, None]
    gah = np.array([g.a_hat for g in gains])[:, None]
    gbh = np.array([g.b_hat for g in gains])[:, None]
    adj = np.zeros((n, n))
    for i, row in enumerate(neighbours):
        adj[i, list(row)] = 1.0
    deg = adj.sum(axis=1)[:, None]
    vbar = np.asarray(leader_velocity_m_s, float)[None, :]
    T = float(velocity_time_constant_s)
    steps = int(round(duration_s / dt_s))
    every = max(int(round(1.0 / (rate_hz * dt_s))), 1)
    K = np.array([v.gain for v in vehicles])[:, None]
    f = np.array([v.slow_fraction for v in vehicles])[:, None]
    a1 = np.array([1.0 - math.exp(-dt_s / v.lag_s) for v in vehicles])[:, None]
    a2 = np.array([1.0 - math.exp(-dt_s / v.slow_lag_s) for v in vehicles])[:, None]
    lim = np.array([v.accel_max_m_s2 for v in vehicles]) * dt_s
    dsteps = np.array([v.delay_s / dt_s for v in vehicles])
    delta = np.asarray(delta0_m, float).copy()
    vel = vbar + np.asarray(z0_m_s, float)
    xi1, xi2 = (1.0 - f) * vel, f * vel
    hist_z = np.empty((steps + 1, n, 2))
    hist_c = np.empty((steps + 1, n, 2))
    out_d = np.empty((steps + 1, n, 2))
    out_z = np.empty((steps + 1, n, 2))
    lag_link = link_delay_s / dt_s
    c = vel.copy()
    peak = 0.0
    tlim = T * bridge_accel_max_m_s2

    def past(buf: np.ndarray, k: int, lag: float, i: int | None = None) -> np.ndarray:
        s = k - lag
        if s <= 0:
            return buf[0] if i is None else buf[0, i]
        j = int(s)
        w = s - j
        a = buf[j] if i is None else buf[j, i]
        if j >= k:
            return a
        b = buf[j + 1] if i is None else buf[j + 1, i]
        return (1 - w) * a + w * b

    for k in range(steps + 1):
        z = vel - vbar
        hist_z[k] = z
        out_d[k] = delta
        out_z[k] = z
        if k % every == 0:
            zd = past(hist_z, k, lag_link) if lag_link > 0 else z
            # delta_j,i = delta_1,i - delta_1,j, so sum_j (delta_j,i) = deg delta_i - sum_j delta_j
            sum_d = deg * delta - adj @ delta
            sum_dv = adj @ zd - deg * z
            u = ga * delta + gb * (-z) + gah * sum_d + gbh * sum_dv
            peak = max(peak, float(np.hypot(u[:, 0], u[:, 1]).max()))
            step = T * u
            nrm = np.hypot(step[:, 0], step[:, 1])[:, None]
            step = np.where(nrm > tlim, step * (tlim / np.maximum(nrm, 1e-12)), step)
            c = vel + step
        hist_c[k] = c
        if k == steps:
            break
        cd = np.stack([past(hist_c, k, dsteps[i], i) if dsteps[i] > 0 else c[i] for i in range(n)])
        d1 = ((1.0 - f) * K * cd - xi1) * a1
        d2 = (f * K * cd - xi2) * a2
        dv = d1 + d2
        h = np.hypot(dv[:, 0], dv[:, 1])
        sc = np.where(h > lim, lim / np.maximum(h, 1e-12), 1.0)[:, None]
        xi1 = xi1 + d1 * sc
        xi2 = xi2 + d2 * sc
        vel_new = xi1 + xi2
        delta = delta - dt_s * 0.5 * ((vel - vbar) + (vel_new - vbar))
        vel = vel_new
    t = np.arange(steps + 1) * dt_s
    # settle to the loop's own equilibrium (a gain shortfall leaves standing spacing errors)
    d_end = out_d[-1]
    bad = (np.abs(out_d - d_end[None]).max(axis=(1, 2)) >= SPACING_TOL_M) | (
        np.abs(out_z).max(axis=(1, 2)) >= VELOCITY_TOL_M_S)
    idx = np.nonzero(bad)[0]
    if idx.size and idx[-1] >= steps - int(2.0 / dt_s):
        settle = math.inf  # still moving in the last 2 s
    else:
        settle = float(t[idx[-1] + 1]) if idx.size else 0.0
    if not np.all(np.isfinite(out_d)) or np.abs(out_d).max() > 1e6:
        settle = math.inf
    return SimResult(settle, peak, float(np.abs(d_end).max()), t, out_d, out_z)


@dataclass(frozen=True)
class GainsEval:
    """One gain set, judged with the vehicles in the loop."""

    gains: FollowerGains
    time_varying_bound_s: float
    constant_delay_margin_s: float
    rightmost_root_real: float
    settling_time_s: float
    peak_accel_m_s2: float
    standing_spacing_error_m: float

    def to_dict(self) -> dict:
        def num(x: float):
            return "inf" if isinstance(x, float) and math.isinf(x) else x

        g = self.gains
        return {"gains": {"a": g.a, "b": g.b, "a_hat": g.a_hat, "b_hat": g.b_hat},
                "time_varying_bound_s": num(self.time_varying_bound_s),
                "constant_delay_margin_s": num(self.constant_delay_margin_s),
                "rightmost_root_real": self.rightmost_root_real,
                "settling_time_s": num(self.settling_time_s), "peak_accel_m_s2": self.peak_accel_m_s2,
                "standing_spacing_error_m": self.standing_spacing_error_m}


def _with_gains(sc: Scenario, g: FollowerGains) -> Scenario:
    fs = tuple(replace(f, gains_x=g, gains_y=g) for f in sc.formation.followers)
    return replace(sc, formation=replace(sc.formation, followers=fs))


def evaluate_gains(sc: Scenario, g: FollowerGains, duration_s: float = 40.0) -> GainsEval:
    """Certified bound, margin, rightmost root, settling time and peak acceleration of ``g`` on ``sc``."""
    models = sc.vehicle_model
    if models is None:
        raise ValueError(f"{sc.source}: no vehicle_model: section to tune for")
    s2 = _with_gains(sc, g)
    req = sc.stability.delay_requirement_s
    T = sc.bridge.velocity_time_constant_s
    axes = s2.axis_matrices()
    m1x, m2x = axes["x"]
    if np.max(np.linalg.eigvals(m1x + m2x).real) >= 0:
        return GainsEval(g, 0.0, 0.0, math.inf, math.inf, math.inf, math.inf)
    lp = analyze_axes_with_vehicles(axes, models, T, req, limits=False)
    n = len(sc.formation.followers)
    d0 = np.stack([sc.initial_error_state(a)[:n] for a in ("x", "y")], axis=1)
    z0 = np.stack([sc.initial_error_state(a)[n:] for a in ("x", "y")], axis=1)
    if lp.rightmost_root_at_requirement.real >= 0:
        settle, peak = math.inf, math.inf
    else:
        r = simulate_bridge_loop([g] * n, sc.formation.neighbour_indices(), models, T, sc.bridge.accel_max_m_s2,
                                 sc.formation.leader_velocity_m_s, d0, z0, req, sc.bridge.rate_hz, duration_s)
        settle, peak = r.settling_time_s, r.peak_accel_m_s2
    vb = sc.formation.leader_velocity_m_s
    standing = max(float(np.abs(steady_spacing_error_m(axes[a][0], models, T, vb[k])).max())
                   for k, a in enumerate(("x", "y")))
    return GainsEval(g, lp.time_varying_bound_s, lp.constant_delay_margin_s,
                     lp.rightmost_root_at_requirement.real, settle, peak, standing)


@dataclass(frozen=True)
class TuneReport:
    """The configured and the tuned gain sets, judged alike (:class:`GainsEval`)."""

    objective: str
    configured: GainsEval
    tuned: GainsEval
    evaluations: int
    requirement_s: float

    def to_dict(self) -> dict:
        return {"objective": self.objective, "delay_requirement_s": self.requirement_s,
                "configured": self.configured.to_dict(), "tuned": self.tuned.to_dict(),
                "evaluations": self.evaluations}


def tune_gains(sc: Scenario, objective: str = "settling", max_evals: int = 150,
               progress: Callable[[str], None] | None = None) -> TuneReport:
    """Search the gains (see the module docstring); start from the first follower's configured x gains."""
    if objective not in ("settling", "margin"):
        raise ValueError(f"objective must be settling or margin, got {objective!r}")
    req = sc.stability.delay_requirement_s
    g0 = sc.formation.followers[0].gains_x
    base = evaluate_gains(sc, g0)
    cache: dict[tuple, GainsEval] = {}

    def ev(x: np.ndarray) -> GainsEval:
        key = tuple(np.round(x, 6))
        if key not in cache:
            a, b, ah, bh = np.exp(np.clip(x, math.log(0.05), math.log(20.0)))
            cache[key] = evaluate_gains(sc, FollowerGains(float(a), float(b), float(ah), float(bh)))
        return cache[key]

    def cost_of(e: GainsEval) -> float:
        if not math.isfinite(e.settling_time_s) or e.rightmost_root_real >= 0:
            return 1e6
        if objective == "settling":
            short = max(0.0, 2.0 * req - e.time_varying_bound_s)
            return e.settling_time_s + 1e4 * short
        over = max(0.0, e.settling_time_s - base.settling_time_s)
        return -e.time_varying_bound_s * 100.0 + 10.0 * over

    from scipy.optimize import minimize  # imported where used: keeps the CLI's start-up light

    x0 = np.log([g0.a, g0.b, g0.a_hat, g0.b_hat])
    minimize(lambda x: cost_of(ev(x)), x0, method="Nelder-Mead",
             options={"maxfev": max_evals, "xatol": 1e-3, "fatol": 1e-3, "initial_simplex":
                      np.vstack([x0] + [x0 + 0.4 * np.eye(4)[i] for i in range(4)])})
    best = min(list(cache.values()) + [base], key=cost_of)
    if cost_of(base) <= cost_of(best):
        best = base
    return TuneReport(objective, base, best, len(cache), req)


def format_report(rep: TuneReport) -> str:
    """The side-by-side table ``mavswarm tune`` prints."""
    def ms(x: float) -> str:
        return "inf" if math.isinf(x) else f"{x * 1e3:.1f} ms"

    def s(x: float) -> str:
        return "never" if math.isinf(x) else f"{x:.2f} s"

    rows = [("", "configured", "tuned")]
    c, t = rep.configured, rep.tuned
    for label, fn in (("a, b", lambda e: f"{e.gains.a:.3f}, {e.gains.b:.3f}"),
                      ("a_hat, b_hat", lambda e: f"{e.gains.a_hat:.3f}, {e.gains.b_hat:.3f}"),
                      ("certified bound (vehicle)", lambda e: ms(e.time_varying_bound_s)),
                      ("constant-delay margin", lambda e: ms(e.constant_delay_margin_s)),
                      ("rightmost root (real)", lambda e: f"{e.rightmost_root_real:.4f}"),
                      ("settling (reference sim)", lambda e: s(e.settling_time_s)),
                      ("peak acceleration asked", lambda e: f"{e.peak_accel_m_s2:.2f} m/s^2"),
                      ("standing spacing error", lambda e: f"{e.standing_spacing_error_m:.3f} m")):
        rows.append((label, fn(c), fn(t)))
    w = max(len(r[0]) for r in rows)
    lines = [f"Gains for the vehicle in the loop (objective: {rep.objective}; requirement {ms(rep.requirement_s)};"
             f" {rep.evaluations} gain sets evaluated)"]
    lines += [f"  {a:<{w}}  {b:>22}  {cc:>22}" for a, b, cc in rows]
    return "\n".join(lines)


def run_command(config: str, as_json: bool = False, objective: str = "settling", max_evals: int = 150,
                print_fn: Callable[[str], None] = print) -> int:
    """``mavswarm tune``: load, tune, print (exit status 0; bad input raises ValueError or ConfigError)."""
    from .config import load_scenario

    sc = load_scenario(config)
    if sc.vehicle_model is None:
        raise ValueError(f"{config}: no vehicle_model: section (write one with mavswarm identify)")
    rep = tune_gains(sc, objective, max_evals=max_evals)
    print_fn(json.dumps(rep.to_dict(), indent=2) if as_json else format_report(rep))
    return 0

