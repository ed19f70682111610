"""Wind: a mean wind with a height profile, and turbulence (Dryden, or ArduPilot SITL's own gusts).

The mock takes the wind as ArduPilot's SITL does (``libraries/SITL/SIM_Aircraft.cpp``, ``update_wind``;
``AP_HAL_SITL/SITL_State.cpp``), with the same three parameters:

* ``wind_speed_m_s`` (``SIM_WIND_SPD``) and ``wind_direction_deg`` (``SIM_WIND_DIR``, the direction the wind
  comes *from*, degrees true: 180 is a south wind, the air moving north).  The air moves at
  ``-speed * (cos dir, sin dir)`` (north, east).  A change slews in as on SITL (``SIM_WIND_TC``,
  ``wind_change_tc_s``: a low-pass of cut-off 1/tc Hz, 0.8 s time constant for the default 5 s), from calm
  at boot.
* a height profile (``SIM_WIND_T``, ``SIM_WIND_T_ALT``): ``"sqrt"`` (SITL's default) scales the mean by
  ``sqrt(h / full_alt_m)`` below ``full_alt_m`` (60 m: 6 m/s at 60 m is 2.45 m/s at 10 m); ``"none"`` is the
  same wind at every height.
* ``wind_turbulence_m_s`` (``SIM_WIND_TURB``): the gusts' standard deviation, with one of two models:

  - ``"dryden"`` (default): the Dryden turbulence of MIL-F-8785C / MIL-HDBK-1797, low altitude (below
    1000 ft), frozen turbulence flown through at the airspeed ``V`` (the mean wind speed here, at least
    :data:`MIN_AIRSPEED_M_S`: a hovering vehicle sees the field blow past).  In feet, at height ``h``:
    ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``, ``sigma_w = sigma_u (0.177 + 0.000823 h)^0.4``
    with ``sigma_u = sigma_v`` the turbulence given.  The one-sided spectra (rad/s)::

        Phi_u(w) = sigma_u^2 2 L_u / (pi V) / (1 + (L_u w / V)^2)
        Phi_v(w) = sigma_v^2 L_v / (pi V) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2      (and w like v)

    realised by the shaping filters ``1 / (1 + T s)`` (u) and ``(1 + sqrt(3) T s) / (1 + T s)^2`` (v, w;
    ``T = L / V``) on white noise, each discretised exactly (the sampled process has the continuous one's
    covariance at every step, whatever the step).  u is along the mean wind, v across it, w vertical.
  - ``"sitl"``: ArduPilot SITL's: a speed ``x <- 0.98 x + 10 turb N(0, 1) 0.02`` per physics step (SITL
    copters step at 1200 Hz: a Gauss-Markov process of sd ``1.005 turb`` and 42 ms correlation) in a
    direction drawn afresh every step (``turbulence_azimuth += 2 rand()``), and the same for the vertical.
    Nearly white: a multicopter filters almost all of it out.

Seeded: each vehicle's wind draws from its own generator.  Plain floats (the dry runs sample it at every
physics step).  How the wind moves the vehicle is :mod:`sitl_mock.dynamics`' :class:`WindResponse`.
"""

from __future__ import annotations

import math
import random

__all__ = ["Wind", "DrydenTurbulence", "SitlTurbulence", "dryden_psd", "dryden_scales", "mean_wind_ned",
           "MIN_AIRSPEED_M_S", "PROFILES", "TURBULENCE_MODELS"]

FT_PER_M = 1.0 / 0.3048
MIN_AIRSPEED_M_S = 1.0  # Dryden: the frozen field blows past at least this fast
PROFILES = ("sqrt", "none")
TURBULENCE_MODELS = ("dryden", "sitl")
SITL_RATE_HZ = 1200.0  # ArduCopter SITL's physics rate (SIM_RATE_HZ)
SITL_IIR = 0.98


def dryden_scales(height_m: float, sigma_m_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Length scales (L_u, L_v, L_w) in m and intensities (sigma_u, sigma_v, sigma_w) in m/s at ``height_m``
    (MIL-F-8785C low altitude; the height is clamped to 10 ft ... 1000 ft)."""
    h = min(max(height_m * FT_PER_M, 10.0), 1000.0)
    base = 0.177 + 0.000823 * h
    l_uv = h / base ** 1.2 / FT_PER_M
    l_w = h / FT_PER_M
    sw = sigma_m_s * base ** 0.4
    return (l_uv, l_uv, l_w), (sigma_m_s, sigma_m_s, sw)


def dryden_psd(omega_rad_s: "float | object", axis: str, sigma_m_s: float, length_m: float,
               airspeed_m_s: float) -> "float | object":
    """The Dryden one-sided spectrum Phi(omega) in (m/s)^2 per rad/s of axis ``"u"``, ``"v"`` or ``"w"``
    (floats or numpy arrays)."""
    x = length_m * omega_rad_s / airspeed_m_s
    k = sigma_m_s * sigma_m_s * length_m / (math.pi * airspeed_m_s)
    if axis == "u":
        return 2.0 * k / (1.0 + x * x)
    return k * (1.0 + 3.0 * x * x) / ((1.0 + x * x) ** 2)


def _q_jordan(q2: float, T: float, dt: float) -> tuple[float, float, float]:
    """Covariance (P11, P12, P22) gathered over ``dt`` by x1' = (-x1 + q w)/T, x2' = (x1 - x2)/T
    (w unit white noise, ``q2 = q^2``); ``dt = inf``: the stationary covariance."""
    a = 2.0 * dt / T
    h = T / 2.0
    if math.isinf(a):
        i0, i1, i2 = h, h * h, 2.0 * h ** 3
    else:
        e = math.exp(-a)
        i0 = h * (1.0 - e)
        i1 = h * h * (1.0 - e * (1.0 + a))
        i2 = 2.0 * h ** 3 * (1.0 - e * (1.0 + a + a * a / 2.0))
    g = q2 / (T * T)
    return g * i0, g * i1 / T, g * i2 / (T * T)


class _Second:
    """One (1 + sqrt(3) T s)/(1 + T s)^2 channel with output sd ``sigma``, stepped exactly."""

    __slots__ = ("T", "x1", "x2", "dt", "r", "l11", "l21", "l22", "sigma")

    def __init__(self, sigma: float, T: float, rng: random.Random) -> None:
        self.sigma, self.T = sigma, T
        self.dt = -1.0
        q2 = sigma * sigma * T  # the output's variance is q^2 / T
        p11, p12, p22 = _q_jordan(q2, T, math.inf)
        self.x1, self.x2 = _draw2(rng, p11, p12, p22)

    def step(self, dt: float, rng: random.Random) -> float:
        T = self.T
        if dt != self.dt:
            self.dt = dt
            self.r = math.exp(-dt / T)
            p11, p12, p22 = _q_jordan(self.sigma * self.sigma * T, T, dt)
            self.l11 = math.sqrt(p11)
            self.l21 = p12 / self.l11 if self.l11 > 0 else 0.0
            self.l22 = math.sqrt(max(p22 - self.l21 * self.l21, 0.0))
        r = self.r
        x1, x2 = self.x1, self.x2
        n1, n2 = rng.gauss(0.0, 1.0), rng.gauss(0.0, 1.0)
        self.x1 = r * x1 + self.l11 * n1
        self.x2 = r * (x2 + dt / T * x1) + self.l21 * n1 + self.l22 * n2
        return _SQRT3 * self.x1 + (1.0 - _SQRT3) * self.x2


_SQRT3 = math.sqrt(3.0)


def _draw2(rng: random.Random, p11: float, p12: float, p22: float) -> tuple[float, float]:
    l11 = math.sqrt(p11)
    l21 = p12 / l11 if l11 > 0 else 0.0
    l22 = math.sqrt(max(p22 - l21 * l21, 0.0))
    n1, n2 = rng.gauss(0.0, 1.0), rng.gauss(0.0, 1.0)
    return l11 * n1, l21 * n1 + l22 * n2


class DrydenTurbulence:
    """Dryden gusts (u along the mean wind, v across, w vertical) at a fixed height and airspeed.

    Parameters
    ----------
    sigma_m_s : float
        sigma_u = sigma_v (m/s); sigma_w follows from the height.
    height_m, airspeed_m_s : float
        Where the scales are taken, and how fast the frozen field passes (at least :data:`MIN_AIRSPEED_M_S`).
    rng : random.Random
    """

    def __init__(self, sigma_m_s: float, height_m: float, airspeed_m_s: float, rng: random.Random) -> None:
        self.rng = rng
        self.airspeed_m_s = V = max(float(airspeed_m_s), MIN_AIRSPEED_M_S)
        (lu, lv, lw), (su, sv, sw) = dryden_scales(height_m, sigma_m_s)
        self.lengths_m, self.sigmas_m_s = (lu, lv, lw), (su, sv, sw)
        self.Tu = lu / V
        self.su = su
        self.u = rng.gauss(0.0, su)
        self.v = _Second(sv, lv / V, rng)
        self.w = _Second(sw, lw / V, rng)
        self._dt = -1.0

    def step(self, dt: float) -> tuple[float, float, float]:
        """Advance ``dt`` seconds; the gusts (u, v, w) in m/s."""
        rng = self.rng
        if dt != self._dt:
            self._dt = dt
            self._ru = math.exp(-dt / self.Tu)
            self._qu = self.su * math.sqrt(1.0 - self._ru * self._ru)
        self.u = self.u * self._ru + self._qu * rng.gauss(0.0, 1.0)
        return self.u, self.v.step(dt, rng), self.w.step(dt, rng)


class SitlTurbulence:
    """ArduPilot SITL's ``SIM_WIND_TURB`` gusts: a 42-ms Gauss-Markov speed in a random direction each step.

    Returns (north, east, down) directly (no wind axes).
    """

    def __init__(self, turbulence_m_s: float, rng: random.Random) -> None:
        self.rng = rng
        a = SITL_IIR
        # the stationary sd of x <- a x + 10 turb (1 - a) N: 10 turb (1 - a) / sqrt(1 - a^2)
        self.sd = 10.0 * turbulence_m_s * (1.0 - a) / math.sqrt(1.0 - a * a)
        self.tau_s = -1.0 / (SITL_RATE_HZ * math.log(a))
        self.h = rng.gauss(0.0, self.sd)
        self.z = rng.gauss(0.0, self.sd)
        self._dt = -1.0

    def step(self, dt: float) -> tuple[float, float, float]:
        rng = self.rng
        if dt != self._dt:
            self._dt = dt
            self._r = math.exp(-dt / self.tau_s)
            self._q = self.sd * math.sqrt(1.0 - self._r * self._r)
        self.h = self.h * self._r + self._q * rng.gauss(0.0, 1.0)
        self.z = self.z * self._r + self._q * rng.gauss(0.0, 1.0)
        az = rng.uniform(0.0, 2.0 * math.pi)
        return self.h * math.cos(az), self.h * math.sin(az), -self.z  # SITL's +z of the wind is up


def mean_wind_ned(speed_m_s: float, direction_deg: float, height_m: float, profile: str = "sqrt",
                  full_alt_m: float = 60.0) -> tuple[float, float]:
    """The mean air velocity (north, east) in m/s at ``height_m``: from ``direction_deg``, scaled by the profile."""
    s = speed_m_s
    if profile == "sqrt" and height_m < full_alt_m:
        s *= math.sqrt(max(height_m, 0.0) / full_alt_m)
    d = math.radians(direction_deg)
    return -s * math.cos(d), -s * math.sin(d)


class Wind:
    """One vehicle's wind, read from its config at every sample (a PARAM_SET of SIM_WIND_* acts at once).

    Parameters
    ----------
    cfg : MockConfig
        Its ``wind_*`` fields (see :class:`sitl_mock.config.MockConfig`).
    rng : random.Random
        The vehicle's wind generator.
    """

    def __init__(self, cfg: object, rng: random.Random) -> None:
        self.cfg = cfg
        self.rng = rng
        self._key: tuple | None = None
        self._turb: DrydenTurbulence | SitlTurbulence | None = None
        # the mean as it slews towards the set one (SIM_WIND_TC): from calm, as SITL starts
        self.speed_active_m_s = 0.0
        self.direction_active_deg = float(cfg.wind_direction_deg)

    def reseed(self, rng: random.Random) -> None:
        """Draw the gusts from ``rng`` from now on (afresh from their stationary distribution); the mean stays."""
        self.rng = rng
        self._key = None

    def _slew(self, dt: float) -> tuple[float, float]:
        """SITL_State's low-pass of the mean towards the set speed and direction: cut-off 1/tc Hz
        (time constant tc / 2 pi: 0.8 s for SIM_WIND_TC 5)."""
        c = self.cfg
        rc = max(c.wind_change_tc_s, 0.1) / (2.0 * math.pi)
        a = dt / (dt + rc)
        self.speed_active_m_s += (c.wind_speed_m_s - self.speed_active_m_s) * a
        d = (c.wind_direction_deg - self.direction_active_deg + 180.0) % 360.0 - 180.0
        self.direction_active_deg = (self.direction_active_deg + d * a) % 360.0
        return self.speed_active_m_s, self.direction_active_deg

    @property
    def active(self) -> bool:
        """Is there any wind at all?"""
        c = self.cfg
        return (c.wind_speed_m_s > 0.0 or self.speed_active_m_s > 1e-4 or c.wind_turbulence_m_s > 0.0
                or any(c.wind_ned_m_s[:2]))

    def _turbulence(self) -> DrydenTurbulence | SitlTurbulence | None:
        c = self.cfg
        key = (c.wind_turbulence_m_s, c.wind_turbulence_model, c.wind_speed_m_s, c.wind_turbulence_alt_m)
        if key != self._key:
            self._key = key
            if c.wind_turbulence_m_s <= 0.0:
                self._turb = None
            elif c.wind_turbulence_model == "sitl":
                self._turb = SitlTurbulence(c.wind_turbulence_m_s, self.rng)
            else:
                self._turb = DrydenTurbulence(c.wind_turbulence_m_s, c.wind_turbulence_alt_m, c.wind_speed_m_s,
                                              self.rng)
        return self._turb

    def step(self, dt: float, height_m: float) -> tuple[float, float]:
        """Advance ``dt``; the air's horizontal velocity (north, east) in m/s at ``height_m``."""
        c = self.cfg
        speed, direction = self._slew(dt)
        n, e = mean_wind_ned(speed, direction, height_m, c.wind_profile, c.wind_full_alt_m)
        n += c.wind_ned_m_s[0]
        e += c.wind_ned_m_s[1]
        turb = self._turbulence()
        if turb is None:
            return n, e
        if isinstance(turb, SitlTurbulence):
            gn, ge, _ = turb.step(dt)
            return n + gn, e + ge
        u, v, _ = turb.step(dt)
        d = math.radians(direction)
        an, ae = -math.cos(d), -math.sin(d)  # along the mean wind (downwind); v to its right
        return n + u * an - v * ae, e + u * ae + v * an
