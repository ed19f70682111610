"""Telemetry noise: a seeded first-order Gauss-Markov process per axis, sampled when a message is built.

The reported position and velocity of a real autopilot wander around the
truth with a correlation time (the EKF's smoothing), not as white noise.  Each
axis is an Ornstein-Uhlenbeck process ``x``, advanced exactly over the time
since its last sample::

    x <- x·exp(-dt/tau) + sd·sqrt(1 - exp(-2·dt/tau))·N(0, 1)

so it costs nothing between messages, and every message built at the same
instant (LOCAL_POSITION_NED and GLOBAL_POSITION_INT) reports the same
estimate.  ``tau = 0`` gives white noise.
"""

from __future__ import annotations

import math
import random

__all__ = ["GaussMarkov3"]


class GaussMarkov3:
    """Three independent Gauss-Markov axes (n, e, d) with one time constant.

    Parameters
    ----------
    rng : random.Random
        The vehicle's seeded generator.
    sd : float
        Stationary standard deviation of n and e.
    tau_s : float
        Correlation time (0: white).
    sd_d_factor : float
        The down axis's sd relative to ``sd``.
    """

    __slots__ = ("rng", "sd", "tau_s", "sd_d_factor", "t_s", "x")

    def __init__(self, rng: random.Random, sd: float, tau_s: float, sd_d_factor: float = 1.0) -> None:
        self.rng = rng
        self.sd = float(sd)
        self.tau_s = float(tau_s)
        self.sd_d_factor = float(sd_d_factor)
        self.t_s: float | None = None
        self.x = (0.0, 0.0, 0.0)

    def sample(self, t_s: float) -> tuple[float, float, float]:
        """The noise (n, e, d) at time ``t_s`` (non-decreasing between calls)."""
        sd = self.sd
        if sd <= 0.0:
            return (0.0, 0.0, 0.0)
        g = self.rng.gauss
        last = self.t_s
        if last is not None and t_s <= last:
            return self.x
        self.t_s = t_s
        sdd = sd * self.sd_d_factor
        if self.tau_s <= 0.0 or last is None:
            # white, or the first sample: draw from the stationary distribution
            self.x = (g(0.0, sd), g(0.0, sd), g(0.0, sdd))
            return self.x
        r = math.exp(-(t_s - last) / self.tau_s)
        q = math.sqrt(1.0 - r * r)
        xn, xe, xd = self.x
        self.x = (xn * r + q * g(0.0, sd), xe * r + q * g(0.0, sd), xd * r + q * g(0.0, sdd))
        return self.x
