"""The mock's velocity response: how the vehicle follows a commanded velocity.

Horizontal, two shapes:

* **Creep** (PX4 SIH): a fast loop (first-order lag ``velocity_tau_s`` whose change is limited to
  ``accel_max_m_s2``) that delivers ``xy_fast_gain`` of the command, plus a slow integrator of the remaining
  error (time constant ``xy_creep_tau_s``; it runs only while the fast loop is not at its acceleration limit,
  the usual anti-windup).  With ``xy_fast_gain = 1`` the integrator is off and the response is the plain
  rate-limited lag.  Below 1 the vehicle falls short of the command at first and creeps towards it, and when
  the command drops to zero the integrator's store keeps it moving for seconds: PX4 SIH's shape (50 % in
  0.8 s, 90 % only after 9 s, > 8 s to stop).
* **Catch-up** (ArduCopter; on when ``xy_catchup_p_1_s`` or ``xy_catchup_i_1_s2`` is > 0): the same
  rate-limited lag shapes a *target* velocity (AC_PosControl's kinematic shaping, WPNAV_ACCEL), whose
  track the position controller follows: the vehicle flies ``xy_fast_gain`` of the target velocity at once,
  plus ``xy_catchup_p_1_s`` times its position error against the target's track and ``xy_catchup_i_1_s2``
  times that error's integral.  Below 1 it falls behind the target in a step, and catching the track up makes
  it overshoot later (ArduCopter SITL: 5.14 m/s at 5 s of a 5 m/s step, back to 5.03 by 8 s) and undershoot
  after a stop; ``xy_creep_tau_s`` is not used.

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
    "velocity_bias_m_s": 0.0, "velocity_bias_tau_s": 0.0, "velocity_wobble_onset_m_s": 0.0,
    "xy_catchup_p_1_s": 0.0, "xy_catchup_i_1_s2": 0.0,
}


class VelocityResponse:
    """State and step of the velocity response of one vehicle.

    Parameters
    ----------
    cfg : MockConfig
        A resolved config (no ``None`` response fields); read at every step,
        so a PARAM_SET takes effect at once.
    """

    __slots__ = ("cfg", "sn", "se", "tn", "te", "en", "ee", "_dt", "_tau", "_tau_z", "_alpha", "_alpha_z")

    def __init__(self, cfg: object) -> None:
        self.cfg = cfg
        self._dt = self._tau = self._tau_z = -1.0
        self._alpha = self._alpha_z = 0.0
        self.reset()

    def reset(self) -> None:
        """Empty the integrators (on the ground, after a boot)."""
        self.sn = self.se = 0.0  # creep: the integrator's store; catch-up: the integral of the position error
        self.tn = self.te = 0.0  # catch-up: the shaped target velocity
        self.en = self.ee = 0.0  # catch-up: the position error against the target's track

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
        a = self._alpha
        lim = cfg.accel_max_m_s2 * dt
        kp, ki = cfg.xy_catchup_p_1_s, cfg.xy_catchup_i_1_s2
        if kp > 0.0 or ki > 0.0:
            # catch-up: shape the target velocity, then fly a fraction of it plus P and I of the position error
            dtn = (cn - self.tn) * a
            dte = (ce - self.te) * a
            h = dtn * dtn + dte * dte
            if h > lim * lim:
                s = lim / math.sqrt(h)
                dtn *= s
                dte *= s
            tn = self.tn + dtn
            te = self.te + dte
            self.tn, self.te = tn, te
            wn = k * tn + kp * self.en + self.sn
            we = k * te + kp * self.ee + self.se
            self.en += (tn - wn) * dt
            self.ee += (te - we) * dt
            self.sn += ki * self.en * dt
            self.se += ki * self.ee * dt
            dvn = wn - vn
            dve = we - ve
        else:
            if k != 1.0:
                # fast partial loop (or, above 1, an overshooting one) plus a slow integrator of the remaining error
                tn = k * cn + self.sn
                te = k * ce + self.se
            else:
                tn, te = cn, ce
            dvn = (tn - vn) * a
            dve = (te - ve) * a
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
