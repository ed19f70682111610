"""The paper's formation control law and its error dynamics.

Notation follows Section II-A of the paper. UAV 1 is the leader; the
followers are indexed ``0 .. n-1`` here (UAVs 2 and 3 in the paper). On each
axis the error state is

.. math::  e = [\\delta_{1,2}, \\delta_{1,3}, z_2, z_3]^T

with spacing errors :math:`\\delta_{1,i} = x_1 - x_i - \\bar x_{1,i}` and velocity
errors :math:`z_i = v_i - \\bar v`. The follower law is

.. math::  u_i = a_i\\delta_{1,i} + b_i[v_1(t-\\tau_{1,i}) - v_i]
                + \\hat a_i\\delta_{j,i} + \\hat b_i[v_j(t-\\tau_{j,i}) - v_i]

and, with :math:`\\delta_{j,i} = \\delta_{1,i} - \\delta_{1,j}` (targets consistent
with the leader offsets), the errors obey
:math:`\\dot e = M_1 e(t) + M_2 e(t-\\Delta\\tau(t))`.

The paper prints :math:`M_1` with :math:`-a_3` in row 4, column 1; its own
eq. (9) gives :math:`-\\hat a_3`. :func:`error_matrices` follows eq. (9);
:func:`printed_error_matrices` keeps the printed matrix for comparison.

Everything here is pure: numbers and arrays in, numbers and arrays out.
For more than two followers the law generalises with a neighbour set per
follower (each neighbour term weighted by the follower's ``a_hat``/``b_hat``);
with two followers that are each other's neighbour it is exactly the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

__all__ = [
    "FollowerGains",
    "error_matrices",
    "printed_error_matrices",
    "control_accel",
    "FormationLaw",
    "simulate_error_dynamics",
    "simulate_formation",
    "FormationTrajectory",
    "ErrorTrajectory",
]


@dataclass(frozen=True)
class FollowerGains:
    """Gains of one follower on one axis (paper Section II-A).

    Parameters
    ----------
    a : float
        Gain on the spacing error to the leader, 1/s².
    b : float
        Gain on the velocity difference to the leader, 1/s.
    a_hat : float
        Gain on the spacing error to the other follower(s), 1/s².
    b_hat : float
        Gain on the velocity difference to the other follower(s), 1/s.
    """

    a: float
    b: float
    a_hat: float
    b_hat: float


def _neighbours(n: int, neighbours: Sequence[Sequence[int]] | None) -> list[list[int]]:
    if neighbours is None:
        return [[j for j in range(n) if j != i] for i in range(n)]
    nb = [list(x) for x in neighbours]
    if len(nb) != n:
        raise ValueError(f"neighbours has {len(nb)} entries for {n} followers")
    for i, row in enumerate(nb):
        for j in row:
            if not 0 <= j < n or j == i:
                raise ValueError(f"follower {i}: bad neighbour index {j}")
    return nb


def error_matrices(
    gains: Sequence[FollowerGains], neighbours: Sequence[Sequence[int]] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Build :math:`M_1` and :math:`M_2` of eq. (10) for one axis, from eq. (9).

    Parameters
    ----------
    gains : sequence of FollowerGains
        One entry per follower (paper: UAV 2, UAV 3).
    neighbours : sequence of sequences of int, optional
        Follower indices each follower listens to. Default: every other
        follower (the paper's triangle).

    Returns
    -------
    M1, M2 : ndarray, shape (2n, 2n)
        Undelayed and delayed parts of :math:`\\dot e = M_1 e + M_2 e(t-\\tau)`,
        with ``e = [delta_1,0 .. delta_1,n-1, z_0 .. z_n-1]``.
    """
    n = len(gains)
    nb = _neighbours(n, neighbours)
    m1 = np.zeros((2 * n, 2 * n))
    m2 = np.zeros((2 * n, 2 * n))
    for i, g in enumerate(gains):
        m1[i, n + i] = -1.0  # d/dt delta_1,i = -z_i
        row = n + i
        m1[row, i] += g.a
        m1[row, row] -= g.b
        for j in nb[i]:
            # a_hat * delta_j,i with delta_j,i = delta_1,i - delta_1,j
            m1[row, i] += g.a_hat
            m1[row, j] -= g.a_hat
            # b_hat * (z_j(t - tau) - z_i)
            m1[row, row] -= g.b_hat
            m2[row, n + j] += g.b_hat
    return m1, m2


def printed_error_matrices(gains: Sequence[FollowerGains]) -> tuple[np.ndarray, np.ndarray]:
    """:math:`M_1`, :math:`M_2` exactly as printed in the paper (two followers only).

    The printed :math:`M_1` has :math:`-a_3` at row 4, column 1 where eq. (9)
    gives :math:`-\\hat a_3`. Kept so that Corollary 1 can be evaluated on both.
    """
    if len(gains) != 2:
        raise ValueError("the printed matrices exist for the paper's two followers only")
    m1, m2 = error_matrices(gains)
    m1[3, 0] = -gains[1].a
    return m1, m2


def control_accel(
    gains: FollowerGains,
    spacing_error_leader_m: np.ndarray | float,
    spacing_errors_neighbours_m: np.ndarray | Sequence[float],
    leader_velocity_m_s: np.ndarray | float,
    neighbour_velocities_m_s: np.ndarray | Sequence[float],
    own_velocity_m_s: np.ndarray | float,
) -> np.ndarray:
    """The paper's control law :math:`u_i` on one axis (vectorised over any shape).

    Parameters
    ----------
    gains : FollowerGains
        This follower's gains on this axis.
    spacing_error_leader_m : float or ndarray
        :math:`\\delta_{1,i} = x_1 - x_i - \\bar x_{1,i}` (radar, undelayed).
    spacing_errors_neighbours_m : sequence
        :math:`\\delta_{j,i} = x_j - x_i - \\bar x_{j,i}` per neighbour j.
    leader_velocity_m_s : float or ndarray
        :math:`v_1(t - \\tau_{1,i})` as received over the link.
    neighbour_velocities_m_s : sequence
        :math:`v_j(t - \\tau_{j,i})` per neighbour, as received.
    own_velocity_m_s : float or ndarray
        :math:`v_i(t)`, measured on board.

    Returns
    -------
    ndarray
        Commanded acceleration, m/s².
    """
    v_i = np.asarray(own_velocity_m_s, dtype=float)
    u = gains.a * np.asarray(spacing_error_leader_m, dtype=float) + gains.b * (
        np.asarray(leader_velocity_m_s, dtype=float) - v_i
    )
    for d_ji, v_j in zip(spacing_errors_neighbours_m, neighbour_velocities_m_s):
        u = u + gains.a_hat * np.asarray(d_ji, dtype=float) + gains.b_hat * (
            np.asarray(v_j, dtype=float) - v_i
        )
    return u


@dataclass(frozen=True)
class FormationLaw:
    """The paper's law for all followers and both axes at once (what the bridge evaluates each tick).

    Parameters
    ----------
    gains_xy : sequence of (FollowerGains, FollowerGains)
        Per follower, gains on x and y.
    offsets_m : ndarray (n, 2)
        Target leader-minus-follower spacings.
    neighbours : sequence of sequences of int
        Per follower, the follower indices it listens to.
    """

    a: np.ndarray
    b: np.ndarray
    a_hat: np.ndarray
    b_hat: np.ndarray
    adjacency: np.ndarray  # (n, n): 1 where follower i listens to follower j
    offsets_m: np.ndarray

    @classmethod
    def build(cls, gains_xy, offsets_m, neighbours) -> "FormationLaw":
        """Arrays from per-follower gains."""
        n = len(gains_xy)
        nb = _neighbours(n, neighbours)
        adj = np.zeros((n, n))
        for i, row in enumerate(nb):
            adj[i, row] = 1.0
        arr = lambda name: np.array([[getattr(g[ax], name) for ax in (0, 1)] for g in gains_xy], float)  # noqa: E731
        return cls(arr("a"), arr("b"), arr("a_hat"), arr("b_hat"), adj, np.asarray(offsets_m, float).reshape(n, 2))

    def accel(
        self,
        leader_pos_m: np.ndarray,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        leader_vel_view_m_s: np.ndarray,
        neighbour_vel_view_m_s: np.ndarray,
    ) -> np.ndarray:
        """u for every follower on both axes, shape (n, 2).

        Parameters
        ----------
        leader_pos_m : (2,)
            The leader's position (sensed, undelayed).
        pos_m, vel_m_s : (n, 2)
            The followers' positions and own velocities.
        leader_vel_view_m_s : (n, 2)
            :math:`v_1(t - \\tau_{1,i})` as each follower received it.
        neighbour_vel_view_m_s : (n, n, 2)
            ``[i, j]``: :math:`v_j(t - \\tau_{j,i})` as follower i received it
            (ignored where follower i does not listen to j).
        """
        adj = self.adjacency
        deg = adj.sum(axis=1)[:, None]
        d1 = leader_pos_m[None, :] - pos_m - self.offsets_m
        # delta_j,i = x_j - x_i - (xbar_1,i - xbar_1,j) = (x_j + xbar_1,j) - (x_i + xbar_1,i)
        q = pos_m + self.offsets_m
        sum_dji = adj @ q - deg * q
        sum_dv = (adj[:, :, None] * neighbour_vel_view_m_s).sum(axis=1) - deg * vel_m_s
        return (self.a * d1 + self.b * (leader_vel_view_m_s - vel_m_s)
                + self.a_hat * sum_dji + self.b_hat * sum_dv)


# --------------------------------------------------------------------------- #
# Reference simulators
# --------------------------------------------------------------------------- #

DelayFn = Callable[[float], float]
"""A delay process: ``tau(t)`` in seconds, called once per integration step."""


@dataclass(frozen=True)
class ErrorTrajectory:
    """Result of :func:`simulate_error_dynamics`: ``t_s`` (K,), ``e`` (K, 2n), ``delay_s`` (K,)."""

    t_s: np.ndarray
    e: np.ndarray
    delay_s: np.ndarray


class _History:
    """Uniform-step history buffer with linear interpolation for delayed look-ups."""

    def __init__(self, dt: float, capacity: int, dim: int, x0: np.ndarray, t0: float):
        self.dt = dt
        self.t0 = t0
        self.buf = np.empty((capacity, dim))
        self.buf[0] = x0
        self.count = 1
        self.x0 = x0  # constant pre-history e(t) = e(0) for t < 0

    def push(self, x: np.ndarray) -> None:
        self.buf[self.count] = x
        self.count += 1

    def at(self, t: float) -> np.ndarray:
        s = (t - self.t0) / self.dt
        if s <= 0.0:
            return self.x0
        k = int(s)
        last = self.count - 1
        if k >= last:
            return self.buf[last]
        f = s - k
        return (1.0 - f) * self.buf[k] + f * self.buf[k + 1]


def simulate_error_dynamics(
    m1: np.ndarray,
    m2: np.ndarray,
    e0: np.ndarray,
    duration_s: float,
    dt_s: float = 1e-3,
    delay_fn: DelayFn | None = None,
) -> ErrorTrajectory:
    """Integrate :math:`\\dot e = M_1 e(t) + M_2 e(t - \\tau(t))` with a history buffer.

    Fixed-step classical Runge-Kutta (RK4); the delayed term is interpolated
    linearly from the stored trajectory (constant pre-history ``e(t<0) = e0``).
    The delay is sampled once per step (held over the step), which is how a
    sampled control loop sees a time-varying delay.

    Parameters
    ----------
    m1, m2 : ndarray
        The system matrices (:func:`error_matrices`).
    e0 : ndarray
        Initial error state.
    duration_s, dt_s : float
        Horizon and step.
    delay_fn : callable, optional
        ``tau(t)`` in seconds (``None``: no delay). It must return values
        ≥ 0; values above ``duration_s`` are clipped to the pre-history.

    Returns
    -------
    ErrorTrajectory
    """
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    x = np.asarray(e0, float).copy()
    steps = int(round(duration_s / dt_s))
    hist = _History(dt_s, steps + 1, x.size, x.copy(), 0.0)
    out = np.empty((steps + 1, x.size))
    taus = np.zeros(steps + 1)
    out[0] = x
    t = 0.0
    for k in range(steps):
        tau = 0.0 if delay_fn is None else float(delay_fn(t))
        if tau < 0:
            raise ValueError(f"negative delay {tau} at t={t}")
        taus[k] = tau

        def f(tt: float, xx: np.ndarray) -> np.ndarray:
            delayed = xx if tau == 0.0 else hist_or_state(tt - tau, tt, xx)
            return m1 @ xx + m2 @ delayed

        def hist_or_state(td: float, tt: float, xx: np.ndarray) -> np.ndarray:
            # Within the current step the delayed point may lie after the last
            # stored sample: interpolate between it and the stage state.
            t_last = (hist.count - 1) * dt_s
            if td <= t_last:
                return hist.at(td)
            span = tt - t_last
            w = (td - t_last) / span if span > 0 else 1.0
            return (1.0 - w) * hist.buf[hist.count - 1] + w * xx

        k1 = f(t, x)
        k2 = f(t + dt_s / 2, x + dt_s / 2 * k1)
        k3 = f(t + dt_s / 2, x + dt_s / 2 * k2)
        k4 = f(t + dt_s, x + dt_s * k3)
        x = x + dt_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t = (k + 1) * dt_s
        hist.push(x)
        out[k + 1] = x
    taus[-1] = taus[-2] if steps else 0.0
    return ErrorTrajectory(t_s=np.arange(steps + 1) * dt_s, e=out, delay_s=taus)


@dataclass(frozen=True)
class FormationTrajectory:
    """Result of :func:`simulate_formation`.

    Attributes
    ----------
    t_s : ndarray (K,)
    pos_m : ndarray (K, 1 + n, 2)
        Positions of leader (index 0) and followers, x and y.
    vel_m_s : ndarray (K, 1 + n, 2)
    accel_m_s2 : ndarray (K, n, 2)
        Commanded follower accelerations.
    spacing_error_m : ndarray (K, n, 2)
        :math:`\\delta_{1,i}` on x and y.
    velocity_error_m_s : ndarray (K, n, 2)
        :math:`z_i` on x and y.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    accel_m_s2: np.ndarray
    spacing_error_m: np.ndarray
    velocity_error_m_s: np.ndarray


LinkDelayFn = Callable[[float, int, int], float]
"""``tau(t, src, dst)`` in seconds for the link from vehicle ``src`` to ``dst``
(0 is the leader, followers are 1..n)."""


def simulate_formation(
    gains_xy: Sequence[tuple[FollowerGains, FollowerGains]],
    offsets_m: np.ndarray,
    leader_velocity_m_s: np.ndarray | Callable[[float], np.ndarray],
    follower_pos0_m: np.ndarray,
    follower_vel0_m_s: np.ndarray,
    duration_s: float,
    dt_s: float = 1e-3,
    delay_fn: LinkDelayFn | None = None,
    neighbours: Sequence[Sequence[int]] | None = None,
    leader_pos0_m: np.ndarray | None = None,
    accel_max_m_s2: float | None = None,
    vehicle_lag_s: float | None = None,
    setpoint_time_constant_s: float | None = None,
    vehicle_delay_s: float = 0.0,
) -> FormationTrajectory:
    """Simulate leader and followers at position level with per-link delays.

    The followers are double integrators driven by :func:`control_accel` on
    each axis; spacing is sensed without delay (the paper's radar), the
    velocities of the leader and of the neighbours arrive over links with
    delay ``tau(t, src, dst)``. Semi-implicit fixed step with linear
    interpolation in a velocity history: independent of :func:`error_matrices`,
    so it cross-checks the error model too.

    Parameters
    ----------
    gains_xy : sequence of (FollowerGains, FollowerGains)
        Per follower, gains on x and on y.
    offsets_m : ndarray (n, 2)
        Target leader-minus-follower spacings :math:`(\\bar x_{1,i}, \\bar y_{1,i})`.
    leader_velocity_m_s : ndarray (2,) or callable t -> ndarray (2,)
        The leader's velocity (it flies it exactly).
    follower_pos0_m, follower_vel0_m_s : ndarray (n, 2)
        Initial follower states.
    duration_s, dt_s : float
    delay_fn : callable, optional
        Per-link delay; ``None`` means no delay.
    neighbours : optional
        As in :func:`error_matrices`.
    leader_pos0_m : ndarray (2,), optional
        Default: the origin.
    accel_max_m_s2 : float, optional
        Horizontal acceleration limit of the followers (the autopilot's); the
        commanded acceleration is scaled down to this norm. ``None``: unlimited.
    vehicle_lag_s, setpoint_time_constant_s, vehicle_delay_s : float, optional
        With ``vehicle_lag_s``, each follower is not a double integrator but a
        velocity loop of that first-order lag that acts on the bridge's
        set-point ``v + T·u`` ``vehicle_delay_s`` late (telemetry and command
        latency; T: ``setpoint_time_constant_s``, default the lag): the
        vehicle's measured response in the loop, as the bridge flies it. With no
        delay and T equal to the lag it is the double integrator again.
        ``accel_max_m_s2`` then limits the vehicle's acceleration too.

    Returns
    -------
    FormationTrajectory
    """
    n = len(gains_xy)
    nb = _neighbours(n, neighbours)
    offsets = np.asarray(offsets_m, float).reshape(n, 2)
    vl = leader_velocity_m_s if callable(leader_velocity_m_s) else (
        lambda _t, _v=np.asarray(leader_velocity_m_s, float): _v
    )
    steps = int(round(duration_s / dt_s))
    pos = np.empty((steps + 1, n + 1, 2))
    vel = np.empty((steps + 1, n + 1, 2))
    acc = np.zeros((steps + 1, n, 2))
    pos[0, 0] = np.zeros(2) if leader_pos0_m is None else np.asarray(leader_pos0_m, float)
    vel[0, 0] = vl(0.0)
    pos[0, 1:] = np.asarray(follower_pos0_m, float)
    vel[0, 1:] = np.asarray(follower_vel0_m_s, float)
    T_sp = vehicle_lag_s if setpoint_time_constant_s is None else setpoint_time_constant_s
    d_steps = int(round(vehicle_delay_s / dt_s))
    cmd = np.empty((steps + 1, n, 2)) if vehicle_lag_s is not None else None
    ga = np.array([[g[ax].a for ax in (0, 1)] for g in gains_xy])  # (n, 2)
    gb = np.array([[g[ax].b for ax in (0, 1)] for g in gains_xy])
    gah = np.array([[g[ax].a_hat for ax in (0, 1)] for g in gains_xy])
    gbh = np.array([[g[ax].b_hat for ax in (0, 1)] for g in gains_xy])

    def delayed_vel(k: int, t: float, src: int, dst: int) -> np.ndarray:
        tau = 0.0 if delay_fn is None else float(delay_fn(t, src, dst))
        if tau <= 0.0:
            return vel[k, src]
        s = (t - tau) / dt_s
        if s <= 0.0:
            return vel[0, src]
        j = int(s)
        f = s - j
        if j >= k:
            return vel[k, src]
        return (1.0 - f) * vel[j, src] + f * vel[j + 1, src]

    for k in range(steps):
        t = k * dt_s
        for i in range(n):
            me = i + 1
            d1 = pos[k, 0] - pos[k, me] - offsets[i]
            u = ga[i] * d1 + gb[i] * (delayed_vel(k, t, 0, me) - vel[k, me])
            for j in nb[i]:
                # delta_j,i = x_j - x_i - xbar_j,i, xbar_j,i = xbar_1,i - xbar_1,j
                dji = pos[k, j + 1] - pos[k, me] - (offsets[i] - offsets[j])
                u = u + gah[i] * dji + gbh[i] * (delayed_vel(k, t, j + 1, me) - vel[k, me])
            if accel_max_m_s2 is not None:
                norm = float(np.hypot(u[0], u[1]))
                if norm > accel_max_m_s2:
                    u = u * (accel_max_m_s2 / norm)
            acc[k, i] = u
        # semi-implicit Euler on followers, exact on the leader
        if vehicle_lag_s is None:
            vel[k + 1, 1:] = vel[k, 1:] + dt_s * acc[k]
        else:  # the autopilot's velocity loop on the set-point v + T·u, vehicle_delay_s late
            cmd[k] = vel[k, 1:] + T_sp * acc[k]
            kd = max(k - d_steps, 0)
            a_veh = (cmd[kd] - vel[k, 1:]) / vehicle_lag_s
            if accel_max_m_s2 is not None:
                norm = np.hypot(a_veh[:, 0], a_veh[:, 1])[:, None]
                a_veh = np.where(norm > accel_max_m_s2, a_veh * (accel_max_m_s2 / np.maximum(norm, 1e-12)), a_veh)
            vel[k + 1, 1:] = vel[k, 1:] + dt_s * a_veh
        pos[k + 1, 1:] = pos[k, 1:] + dt_s * vel[k + 1, 1:]
        vel[k + 1, 0] = vl(t + dt_s)
        pos[k + 1, 0] = pos[k, 0] + dt_s * 0.5 * (vel[k, 0] + vel[k + 1, 0])
    acc[steps] = acc[steps - 1] if steps else 0.0
    t_s = np.arange(steps + 1) * dt_s
    spacing = pos[:, :1, :] - pos[:, 1:, :] - offsets[None, :, :]
    lv = np.array([vl(t) for t in t_s])
    verr = vel[:, 1:, :] - lv[:, None, :]
    return FormationTrajectory(t_s, pos, vel, acc, spacing, verr)
