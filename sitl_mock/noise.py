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

__all__ = ["GaussMarkov3", "AltitudeNoise"]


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


class AltitudeNoise:
    """The error of a reported altitude: excursions of about ``step_m`` up or down, as PX4 SIH's show.

    PX4 SIH's GLOBAL_POSITION_INT.relative_alt steps off the truth by 1.0-2.5 m
    (never less than 1.0 m; 1.33 m mean) for 0.1-0.5 s at a time, up or down,
    about once a second, while its LOCAL_POSITION_NED z and vz stay smooth
    (tests/data/step-px4.csv, formation-px4-*.csv; docs/sitl-mock.md).  A
    two-state process: off the truth by ``±step_m·(1 + X)``, X exponential of
    mean ``STEP_EXCESS`` (random sign), for an exponential time of mean
    ``tau_s``, then back on it for an exponential time whose mean makes the
    stationary sd ``sd``.  Its autocorrelation is ``exp(-lag/tau_s)`` (an
    excursion's sign is drawn afresh), so ``sd`` and ``tau_s`` mean what they
    mean for a Gauss-Markov process; ``step_m = 0`` gives one (smooth).  The
    switching times are drawn ahead from the process's own generator: the same
    draws however often it is sampled.

    Parameters
    ----------
    rng : random.Random
        Its own seeded generator.
    sd : float
        Stationary standard deviation (m); 0: none.
    tau_s : float
        Correlation time: an excursion's mean duration (s).
    step_m : float
        An excursion's smallest size (m), more than ``sd / 1.37``; 0: Gauss-Markov.
    """

    #: an excursion's mean size beyond step_m, as a fraction of it (PX4 SIH's steps: 1.33 ± 0.29 m, from 1.0 m)
    STEP_EXCESS = 0.33

    __slots__ = ("rng", "sd", "tau_s", "step_m", "rest_s", "t_s", "t_next_s", "x", "off", "smooth")

    def __init__(self, rng: random.Random, sd: float, tau_s: float, step_m: float = 0.0) -> None:
        self.rng = rng
        self.sd, self.tau_s, self.step_m = float(sd), float(tau_s), float(step_m)
        self.rest_s = math.inf  # mean time on the truth between excursions
        if self.sd > 0.0 and self.step_m > 0.0:
            if not self.tau_s > 0.0:
                raise ValueError(f"tau_s: an excursion's mean duration must be > 0, got {tau_s!r}")
            x = self.STEP_EXCESS  # E[(1 + X)^2] = 1 + 2x + 2x^2
            p = self.sd ** 2 / (self.step_m ** 2 * (1.0 + 2.0 * x + 2.0 * x * x))  # fraction of the time off
            if not p < 1.0:
                raise ValueError(f"step_m: excursions of {step_m!r} m cannot make an sd of {sd!r} m")
            self.rest_s = self.tau_s * (1.0 - p) / p
        self.t_s: float | None = None
        self.t_next_s = math.inf
        self.x = 0.0
        self.off = False  # in an excursion
        # step 0: a Gauss-Markov error (one axis of GaussMarkov3's)
        self.smooth = GaussMarkov3(rng, self.sd, self.tau_s) if self.step_m <= 0.0 else None

    def _switch(self) -> None:
        self.off = not self.off
        if self.off:
            size = (1.0 + self.rng.expovariate(1.0 / self.STEP_EXCESS)) * self.step_m
            self.x = size if self.rng.random() < 0.5 else -size
        else:
            self.x = 0.0
        self.t_next_s += self.rng.expovariate(1.0 / (self.tau_s if self.off else self.rest_s))

    def sample(self, t_s: float) -> float:
        """The altitude's error (m, up) at time ``t_s`` (non-decreasing between calls)."""
        if self.sd <= 0.0:
            return 0.0
        if self.smooth is not None:
            return self.smooth.sample(t_s)[2]
        last = self.t_s
        if last is not None and t_s <= last:
            return self.x
        self.t_s = t_s
        if last is None:  # from the stationary distribution: off with probability tau / (tau + rest)
            self.off = self.rng.random() >= self.tau_s / (self.tau_s + self.rest_s)  # (then switched)
            self.t_next_s = t_s
            self._switch()
        while self.t_next_s <= t_s:
            self._switch()
        return self.x
