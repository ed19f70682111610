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

Wind (:class:`WindResponse`): the air moving at ``w`` changes the airframe's drag from what it was in the calm
air the response above was fitted in, by ``a = -(f(v - w) - f(v))`` with ``f`` SIM_Frame's drag, per body
axis at the airframe's heading: ``(c1 + c2 |V_x|) V_x`` along it, the same across
(``wind_drag_linear_1_s``, ``wind_drag_quadratic_1_m``: ArduPilot SITL's quad frame, its momentum and its
area drag; ArduCopter faces its course, PX4 holds its yaw).  That acceleration is a disturbance the vehicle's
velocity loop rejects with its own P, I and D (``wind_reject_p_1_s``, ``wind_reject_i_1_s2``,
``wind_reject_d_s`` through a 5 Hz filter, all through the attitude loop's lag ``wind_reject_lag_s``): the
velocity error ``u`` it leaves is added to the response's velocity, and (ArduCopter) the position controller
sees the position it loses, which the catch-up's P and I then win back.  The thrust that holds the motion
against the drag cannot pass ``g tan(tilt_max_deg)`` (ANGLE_MAX, MPC_TILTMAX_AIR): into a strong enough
wind the vehicle falls short, an airspeed ceiling (ArduCopter SITL's 30 degrees: about 10.4 m/s along a body
axis), taken in the air as the lean follows it (through the velocity loop, not every gust).

Plain floats, one call per physics sub-step: the dry runs step it millions of
times.
"""

from __future__ import annotations

import math

__all__ = ["IDEAL", "VelocityResponse", "WindResponse"]

G_M_S2 = 9.80665
#: the velocity loop's D term's input filter (ArduCopter's PSC_VELXY_FLTD, PX4's MPC_VELD_LP: 5 Hz)
D_FILTER_HZ = 5.0

#: The ideal vehicle (``MockConfig(ideal=True)``): the first-order lag and
#: limits the mock had before it was calibrated, no shortfall, no noise.
IDEAL = {
    "velocity_tau_s": 0.6, "velocity_tau_z_s": 0.6, "accel_max_m_s2": 1.6, "accel_max_z_m_s2": 2.5,
    "climb_speed_m_s": 2.5, "xy_fast_gain": 1.0, "xy_creep_tau_s": 5.0,
    "gps_noise_m": 0.0, "gps_noise_tau_s": 0.0, "velocity_noise_m_s": 0.0, "velocity_noise_tau_s": 0.0,
    "velocity_wobble": 0.0, "velocity_wobble_tau_s": 0.0, "velocity_delay_s": 0.0,
    "velocity_bias_m_s": 0.0, "velocity_bias_tau_s": 0.0, "velocity_wobble_onset_m_s": 0.0,
    "xy_catchup_p_1_s": 0.0, "xy_catchup_i_1_s2": 0.0,
    # wind: ArduPilot SITL's quad frame's drag, its velocity loop (PSC_VELXY_P 2, _I 1), no attitude lag
    "wind_drag_linear_1_s": 0.25, "wind_drag_quadratic_1_m": 0.033, "wind_reject_p_1_s": 2.0,
    "wind_reject_i_1_s2": 1.0, "wind_reject_lag_s": 0.0, "tilt_max_deg": 45.0,
    "gps_glitch_reset_s": 10.0,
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
             dt: float, un: float = 0.0, ue: float = 0.0) -> tuple[float, float, float]:
        """Velocity changes (dvn, dve, dvd) over ``dt`` towards the command (cn, ce, cd).

        ``cd`` is already clamped to the climb / descent limits.  ``(un, ue)``: the velocity error the wind
        adds to the one returned (:class:`WindResponse`); the catch-up's position error includes it.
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
            self.en += (tn - wn - un) * dt
            self.ee += (te - we - ue) * dt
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


class WindResponse:
    """The velocity error the wind leaves on one vehicle (horizontal), and its velocity loop's rejection of it.

    Parameters
    ----------
    cfg : MockConfig
        A resolved config: ``wind_drag_*``, ``wind_reject_*`` (read at every step).
    """

    __slots__ = ("cfg", "un", "ue", "zn", "ze", "cn", "ce", "dn", "de", "fn", "fe", "heading_rad")

    def __init__(self, cfg: object) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        """No error, empty integrator (on the ground)."""
        self.un = self.ue = 0.0  # the velocity error the wind leaves
        self.zn = self.ze = 0.0  # the velocity loop's integrator (what it has learnt of the wind's force)
        self.cn = self.ce = 0.0  # its correction, through the attitude loop's lag
        self.dn = self.de = 0.0  # the error's rate, through the D term's filter
        self.fn = self.fe = math.nan  # the air as the lean follows it (the ceiling's), none yet
        self.heading_rad: float | None = None  # the airframe's heading the drag acts in (None: not set yet)

    def drag(self, n: float, e: float, heading_rad: float) -> tuple[float, float]:
        """The drag per mass (north, east) of the airspeed (n, e): SIM_Frame's, per body axis,
        ``-(c1 + c2 |V_x|) V_x`` along and ``-(c1 + c2 |V_y|) V_y`` across the heading."""
        cfg = self.cfg
        c1, c2 = cfg.wind_drag_linear_1_s, cfg.wind_drag_quadratic_1_m
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        x = c * n + s * e
        y = c * e - s * n
        fx = (c1 + c2 * abs(x)) * x
        fy = (c1 + c2 * abs(y)) * y
        return -(c * fx - s * fy), -(s * fx + c * fy)

    def step(self, wn: float, we: float, vn: float, ve: float, dt: float,
             heading_rad: float = 0.0) -> tuple[float, float]:
        """Advance ``dt`` with the air at (wn, we), the vehicle at (vn, ve) over ground and heading
        ``heading_rad``; the new error."""
        cfg = self.cfg
        # the drag now, minus the drag of the same motion in calm air (which the fitted response has)
        an, ae = self.drag(vn - wn, ve - we, heading_rad)
        gn, ge = self.drag(vn, ve, heading_rad)
        dn = an - gn
        de = ae - ge
        kp, ki, lag = cfg.wind_reject_p_1_s, cfg.wind_reject_i_1_s2, cfg.wind_reject_lag_s
        kd = cfg.wind_reject_d_s
        want_n = -kp * self.un - self.zn - kd * self.dn
        want_e = -kp * self.ue - self.ze - kd * self.de
        if lag > 0.0:
            f = 1.0 - math.exp(-dt / lag)
            self.cn += (want_n - self.cn) * f
            self.ce += (want_e - self.ce) * f
        else:
            self.cn, self.ce = want_n, want_e
        rn = dn + self.cn  # the error's rate
        re = de + self.ce
        self.un += rn * dt
        self.ue += re * dt
        self.zn += ki * self.un * dt
        self.ze += ki * self.ue * dt
        if kd > 0.0:
            # the D term's input filter (PSC_VELXY_FLTD, MPC_VELD_LP: 5 Hz)
            f = 1.0 - math.exp(-dt * 2.0 * math.pi * D_FILTER_HZ)
            self.dn += (rn - self.dn) * f
            self.de += (re - self.de) * f
        return self.un, self.ue

    def airspeed_max_m_s(self) -> float:
        """The airspeed at which the drag takes all the lean there is: f(V) = g tan(tilt_max_deg)."""
        cfg = self.cfg
        c1, c2 = cfg.wind_drag_linear_1_s, cfg.wind_drag_quadratic_1_m
        a = G_M_S2 * math.tan(math.radians(cfg.tilt_max_deg))
        if c2 <= 0.0:
            return a / c1 if c1 > 0.0 else math.inf
        return (-c1 + math.sqrt(c1 * c1 + 4.0 * c2 * a)) / (2.0 * c2)

    def ceiling(self, cn: float, ce: float, wn: float, we: float, dt: float = 0.0,
                heading_rad: float = 0.0) -> tuple[float, float]:
        """A velocity set-point (cn, ce) over ground held to the airspeed ceiling in the air at (wn, we): the
        vehicle flies what it can (into a strong wind it falls short of the set-point).

        The lean is the velocity loop's output: it follows the air through the loop (time constant
        1 / ``wind_reject_p_1_s``), not every gust (SITL's last 41 ms); ``dt`` advances that filter (0: the air
        as given).  The drag is taken per body axis at ``heading_rad`` (:meth:`drag`)."""
        if dt > 0.0:
            if self.fn != self.fn:  # first sample
                self.fn, self.fe = wn, we
            else:
                f = 1.0 - math.exp(-dt * max(self.cfg.wind_reject_p_1_s, 1e-3))
                self.fn += (wn - self.fn) * f
                self.fe += (we - self.fe) * f
            wn, we = self.fn, self.fe
        an, ae = cn - wn, ce - we
        s = math.hypot(an, ae)
        vmax = self.airspeed_max_m_s()
        if s <= vmax:  # within the ceiling along a body axis, and so in every direction
            return cn, ce
        amax = G_M_S2 * math.tan(math.radians(self.cfg.tilt_max_deg))
        dn, de = self.drag(an, ae, heading_rad)
        if dn * dn + de * de <= amax * amax:
            return cn, ce
        lo, hi = vmax / s, 1.0  # the drag at lo is within the lean, at hi beyond it
        for _ in range(30):
            k = 0.5 * (lo + hi)
            dn, de = self.drag(an * k, ae * k, heading_rad)
            if dn * dn + de * de <= amax * amax:
                lo = k
            else:
                hi = k
        return wn + an * lo, we + ae * lo
