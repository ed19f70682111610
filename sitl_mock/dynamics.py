"""The mock's velocity response: how the vehicle follows a commanded velocity.

Horizontal: a fast loop (first-order lag ``velocity_tau_s`` whose change is
limited to ``accel_max_m_s2``) that delivers ``xy_fast_gain`` of the command,
plus a slow integrator of the remaining error (time constant
``xy_creep_tau_s``; it runs only while the fast loop is not at its
acceleration limit, the usual anti-windup).  With ``xy_fast_gain = 1`` the integrator is off and the
response is the plain rate-limited lag (ArduCopter: its GUIDED velocity
shaping is an acceleration-limited ramp).  Below 1 the vehicle falls short of
the command at first and creeps towards it, and when the command drops to
zero the integrator's store keeps it moving for seconds: PX4 SIH's shape
(50 % in 0.8 s, 90 % only after 9 s, > 8 s to stop).

Vertical: the same rate-limited lag (``velocity_tau_z_s``, ``accel_max_z_m_s2``)
on the command clamped to the climb / descent limits.

Plain floats, one call per physics sub-step: the dry runs step it millions of
times.
"""

from __future__ import annotations

import math

__all__ = ["IDEAL", "VelocityResponse"]

#: The ideal vehicle (``MockConfig(ideal=True)``): the first-order lag and
#: limits the mock had before it was calibrated, no shortfall, no noise.
IDEAL = {
    "velocity_tau_s": 0.6, "velocity_tau_z_s": 0.6, "accel_max_m_s2": 1.6, "accel_max_z_m_s2": 2.5,
    "climb_speed_m_s": 2.5, "xy_fast_gain": 1.0, "xy_creep_tau_s": 5.0,
    "gps_noise_m": 0.0, "gps_noise_tau_s": 0.0, "velocity_noise_m_s": 0.0, "velocity_noise_tau_s": 0.0,
    "velocity_wobble": 0.0, "velocity_wobble_tau_s": 0.0, "velocity_delay_s": 0.0,
    "velocity_bias_m_s": 0.0, "velocity_bias_tau_s": 0.0,
}


class VelocityResponse:
    """State and step of the velocity response of one vehicle.

    Parameters
    ----------
    cfg : MockConfig
        A resolved config (no ``None`` response fields); read at every step,
        so a PARAM_SET takes effect at once.
    """

    __slots__ = ("cfg", "sn", "se", "_dt", "_tau", "_tau_z", "_alpha", "_alpha_z")

    def __init__(self, cfg: object) -> None:
        self.cfg = cfg
        self._dt = self._tau = self._tau_z = -1.0
        self._alpha = self._alpha_z = 0.0
        self.reset()

    def reset(self) -> None:
        """Empty the integrator (on the ground, after a boot)."""
        self.sn = self.se = 0.0

    def step(self, cn: float, ce: float, cd: float, vn: float, ve: float, vd: float,
             dt: float) -> tuple[float, float, float]:
        """Velocity changes (dvn, dve, dvd) over ``dt`` towards the command (cn, ce, cd).

        ``cd`` is already clamped to the climb / descent limits.
        """
        cfg = self.cfg
        tau, tau_z = cfg.velocity_tau_s, cfg.velocity_tau_z_s
        if dt != self._dt or tau != self._tau or tau_z != self._tau_z:
            self._dt, self._tau, self._tau_z = dt, tau, tau_z
            self._alpha = 1.0 - math.exp(-dt / tau)
            self._alpha_z = 1.0 - math.exp(-dt / tau_z)
        k = cfg.xy_fast_gain
        if k != 1.0:
            # fast partial loop (or, above 1, an overshooting one) plus a slow integrator of the remaining error
            tn = k * cn + self.sn
            te = k * ce + self.se
        else:
            tn, te = cn, ce
        a = self._alpha
        dvn = (tn - vn) * a
        dve = (te - ve) * a
        lim = cfg.accel_max_m_s2 * dt
        h = dvn * dvn + dve * dve
        if h > lim * lim:
            s = lim / math.sqrt(h)
            dvn *= s
            dve *= s
        elif k != 1.0:
            # conditional integration (anti-windup): the integrator runs only while the fast loop is
            # not at its acceleration limit
            g = dt / cfg.xy_creep_tau_s
            self.sn += (cn - vn) * g
            self.se += (ce - ve) * g
        dvd = (cd - vd) * self._alpha_z
        limz = cfg.accel_max_z_m_s2 * dt
        if dvd > limz:
            dvd = limz
        elif dvd < -limz:
            dvd = -limz
        return dvn, dve, dvd
