"""The estimate step (:func:`estimate_tick`): each vehicle's state at the tick, its velocity made
consistent with its own position track.

The law sums spacing terms (from positions) and velocity terms (from velocities). When a
vehicle's velocity estimate drifts from its position track, the two disagree and the law
balances them: the velocity terms ask for a standing spacing error of (b/a)·bias. PX4 SIH's
EKF2 does this: over 5-s windows its reported velocity differs from its position's rate of
change by 0.1 (north) to 0.3 m/s (east) sd, slowly (about 3 s), in cruise and in hover, while
its position agrees with the raw GPS fixes (GPS_RAW_INT) to the GPS's own noise (0.06-0.09 m/s
over the same windows; docs/bridge.md, "The velocity the law uses"). ArduCopter SITL's
estimates agree to 0.01 m/s.

:class:`VelocityFusion` is a second-order complementary filter per vehicle and axis, on the
reported position p and velocity v at every tick:

.. math:: \\dot{\\hat p} = v + \\beta + 2\\omega (p - \\hat p), \\qquad
          \\dot\\beta = \\omega^2 (p - \\hat p), \\qquad \\hat v = v + \\beta

with ω = 1/``bridge.velocity_fusion_s``. Below ω the fused velocity is the position's rate of
change, above it the reported velocity (critically damped: no overshoot of a bias step). A
track whose velocity is consistent with its positions comes out unchanged (β → 0). A gap in the
ticks longer than ``GAP_S``, or a non-finite sample, restarts the vehicle's filter at its
reported state. Numpy, vectorised over the vehicles.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .guards import MAX_EXTRAPOLATION_S
from .loop_state import Tick

__all__ = ["VelocityFusion", "estimate_tick"]


class VelocityFusion:
    """Position-consistent horizontal velocities for ``count`` vehicles.

    Parameters
    ----------
    count : int
        Vehicles (rows of the arrays given to :meth:`update`).
    time_constant_s : float
        1/ω: slower than this, the velocity follows the position track (> 0).
    """

    #: A tick gap longer than this restarts every vehicle's filter (a hold, a reboot, a lost link).
    GAP_S = 0.5

    def __init__(self, count: int, time_constant_s: float):
        if not time_constant_s > 0.0:
            raise ValueError(f"time_constant_s: expected > 0, got {time_constant_s!r}")
        self.omega = 1.0 / float(time_constant_s)
        self.pos_hat = np.full((count, 2), np.nan)
        self.bias = np.zeros((count, 2))
        self.vel_prev = np.zeros((count, 2))
        self.t_s = -math.inf

    def reset(self, rows=None) -> None:
        """Restart the filter of these vehicles (all: None) at their next sample."""
        sel = slice(None) if rows is None else list(rows)
        self.pos_hat[sel] = np.nan
        self.bias[sel] = 0.0

    def update(self, now_s: float, pos_m: np.ndarray, vel_m_s: np.ndarray) -> np.ndarray:
        """The fused velocities (count, 2) at ``now_s`` from the reported positions and velocities."""
        pos = np.asarray(pos_m, float)
        vel = np.asarray(vel_m_s, float)
        dt, self.t_s = now_s - self.t_s, now_s
        if not 0.0 <= dt <= self.GAP_S:
            self.reset()
            dt = 0.0
        bad = ~(np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1))
        if bad.any():
            self.reset(np.flatnonzero(bad))
        new = np.isnan(self.pos_hat).any(axis=1) & ~bad
        self.pos_hat[new] = pos[new]  # (a reset left their bias at 0)
        self.vel_prev[new] = vel[new]
        w = self.omega
        # predict with the reported velocity (trapezoidal: exact for a constant acceleration) and the bias,
        # then correct towards the position
        ph = self.pos_hat + (0.5 * (vel + self.vel_prev) + self.bias) * dt
        self.vel_prev = np.where(bad[:, None], self.vel_prev, vel)
        e = pos - ph
        # the correction's gains place both poles of the discrete error dynamics at exp(-ω·dt) (an
        # alpha-beta filter): 2ω·dt and ω²·dt for small steps, stable for any step (those are not, past ω·dt = 1)
        r = math.exp(-w * dt)
        alpha, beta_dt = 1.0 - r * r, ((1.0 - r) ** 2 / dt if dt > 0.0 else 0.0)
        ph = ph + alpha * e
        self.bias = np.where(bad[:, None], 0.0, self.bias + beta_dt * e)
        self.pos_hat = np.where(bad[:, None], np.nan, ph)
        return np.where(bad[:, None], vel, vel + self.bias)


def estimate_tick(vehicles: Sequence, now_s: float, fusion: VelocityFusion | None,
                  jumping: Sequence[int] = ()) -> Tick:
    """The estimate step: each vehicle's state at ``now_s`` (a :class:`~.loop_state.Tick`).

    Positions are extrapolated to the tick time with the reported velocity: telemetry from different
    vehicles arrives at different instants, and at 7 m/s a 25 ms difference is 0.18 m of apparent
    spacing error. Bounded by ``MAX_EXTRAPOLATION_S`` (older data is a lost link anyway). The age is
    from the message's receive time, which is only true if the message is read when it arrives:
    between ticks the loop waits on the sockets (``vehicle.wait_reading``), not in a sleep. With
    ``fusion``, the velocity the law uses is the one the position track confirms (:class:`VelocityFusion`);
    a vehicle whose position is ``jumping`` restarts its filter on the new track.
    """
    states = [v.state for v in vehicles]
    p3 = [st.pos_ned_m for st in states]
    p3a = np.array(p3, float)  # (n+1, 3)
    v3 = np.array([st.vel_ned_m_s for st in states], float)
    age = np.array([st.t_rx_s for st in states], float)
    age = np.minimum(np.maximum(now_s - age, 0.0), MAX_EXTRAPOLATION_S)
    vel = v3[:, :2]
    pos = p3a[:, :2] + age[:, None] * vel  # (n+1, 2)
    if fusion is not None:
        if jumping:  # a jumped position is no track: restart on the new one
            fusion.reset(jumping)
        vel = fusion.update(now_s, pos, vel)
    return Tick(now_s, states, p3, v3, pos, vel)
