"""The set-point step: from what the bridge wants a vehicle to fly to the velocity set-point it sends.

:class:`SetpointWriter` is the step (``Bridge`` calls it once per vehicle and
tick, the wanted velocities from :mod:`.targets`): the speed limit, the
shortfall bias, the estimate's drift feed-forward, the fast loop's gain, the
altitude; then the MAVLink set-point. :class:`VelocityBase` is the velocity a
follower's formation set-point adds the law's step to.

Two parts, both from the vehicle's identified response (``mavswarm identify``):
the *gain* K (``bridge.velocity_gain``, :class:`FastLoopGain`): the fraction
of a set-point *change* the autopilot's fast velocity loop realises (ArduCopter
1.0; PX4 SIH about 0.64: a P gain of 1.8 against a drag of 1/s) before its own
slow integrator (``velocity_gain_tau_s``, ~7 s on PX4) realises the rest. The
bridge divides the change out and leaves the slow part to the autopilot:
``v_cmd = v_slow + (v_want - v_slow)/K``, with v_slow the wanted velocity
low-passed over that time; and the *bias* below, for what the gain leaves.

Autopilots track a velocity set-point with a lag, and some of them short of it:
PX4 SITL (SIH) holds 4.36 m/s for a 5 m/s set-point and creeps to 90 % only
after 9 s (its velocity integrator against the airframe's drag); ArduCopter
SITL holds 5.02 m/s. The paper's law needs the vehicle to realise the
acceleration it asks for, and the formation's target velocity needs the leader
to fly it: a steady shortfall leaves a steady spacing error (the follower's
``v + T·u`` rule then needs ``u ≠ 0`` to hold its speed) and a leader slower
than v̄.

:class:`ShortfallCompensator` is a slow outer integrator around the
autopilot's own velocity loop, one per vehicle and axis. It runs the nominal
response the bridge assumes — a first-order lag of time constant T
(``bridge.velocity_time_constant_s``) limited to ``bridge.accel_max_m_s2`` —
on the wanted velocity, and integrates the difference between that nominal
response and the measured velocity into a bias added to the set-point:

.. math:: \\dot b = k_b\\,(v_{nom} - v), \\qquad v_{cmd} = v_{want} + b,
          \\qquad \\dot v_{nom} = \\mathrm{sat}_{a_{max}}((v_{want} - v_{nom})/T).

On a vehicle that flies the nominal response, b stays at zero; on one that
falls short by a fraction, b converges to what closes the gap (with time
constant about 1/k_b). The bias is bounded (``bias_max_m_s``) and integrates
only while the set-point is not clamped (no wind-up against the speed limit).
In the formation the wanted velocity is the law's ``v + T·u``: the nominal
response then accelerates at exactly ``u``, so the integrator sees only what
the vehicle fails to realise of the law's acceleration (a disturbance
observer, not integral action on the law: on the nominal vehicle b stays 0).
With ``gain_1_s = 0`` the set-point is the wanted velocity, as before.
Plain floats: it runs for every vehicle on every tick.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .assembly import CLIMB_RATE_MAX_M_S  # the bridge's climb and descent rate limit (the plan assumes it)

__all__ = ["ShortfallCompensator", "FastLoopGain", "SetpointWriter", "VelocityBase", "climb_rate_m_s"]


def climb_rate_m_s(relative_alt_m: float, target_m: float, gain_1_s: float) -> float:
    """Down velocity that holds ``target_m`` (altitude above home): proportional, at most CLIMB_RATE_MAX_M_S."""
    err = relative_alt_m - target_m
    if math.isnan(err):
        return 0.0
    return min(max(gain_1_s * err, -CLIMB_RATE_MAX_M_S), CLIMB_RATE_MAX_M_S)


class FastLoopGain:
    """``v_cmd = v_slow + (v_want - v_slow) / K``: amplify set-point changes by 1/K, pass the slow part.

    For an autopilot whose velocity loop realises a fraction K of a change at once (a P loop
    against drag) and the rest over ``tau_s`` (its integrator). Plain floats, per vehicle.
    """

    __slots__ = ("gain", "tau_s", "slow", "t_s")

    def __init__(self, gain: float, tau_s: float):
        self.gain = float(gain)
        self.tau_s = float(tau_s)
        self.slow: tuple[float, float] | None = None
        self.t_s = -math.inf

    def command(self, now_s: float, want_x: float, want_y: float) -> tuple[float, float]:
        dt, self.t_s = now_s - self.t_s, now_s
        if self.slow is None or not math.isfinite(dt) or dt > 1.0:
            self.slow = (want_x, want_y)
        else:
            f = 1.0 - math.exp(-max(dt, 0.0) / self.tau_s)
            self.slow = (self.slow[0] + f * (want_x - self.slow[0]), self.slow[1] + f * (want_y - self.slow[1]))
        sx, sy = self.slow
        return sx + (want_x - sx) / self.gain, sy + (want_y - sy) / self.gain


class ShortfallCompensator:
    """Bias on one vehicle's horizontal velocity set-point that removes a steady tracking shortfall.

    Parameters
    ----------
    time_constant_s : float
        The nominal velocity lag T (0: the nominal vehicle follows at once, up to ``accel_max_m_s2``).
    accel_max_m_s2 : float
        The nominal acceleration limit.
    gain_1_s : float
        The integrator's gain k_b (1/s); 0 turns the compensation off.
    bias_max_m_s : float
        The largest bias (norm of the horizontal vector).
    """

    __slots__ = ("tau_s", "accel_max_m_s2", "gain_1_s", "bias_max_m_s", "nom", "bias", "t_s", "want")

    #: A gap between two set-points longer than this (the vehicle held, rejoined, was commanded
    #: directly) restarts the nominal response from the measured velocity; the bias is kept.
    GAP_S = 0.5

    def __init__(self, time_constant_s: float, accel_max_m_s2: float, gain_1_s: float, bias_max_m_s: float):
        self.tau_s = float(time_constant_s)
        self.accel_max_m_s2 = float(accel_max_m_s2)
        self.gain_1_s = float(gain_1_s)
        self.bias_max_m_s = float(bias_max_m_s)
        self.nom: tuple[float, float] | None = None  # the nominal vehicle's velocity
        self.bias = (0.0, 0.0)
        self.t_s = -math.inf
        self.want = (0.0, 0.0)

    def reset(self) -> None:
        """Forget the nominal state and the bias (the vehicle stopped following set-points: held, rebooted)."""
        self.nom = None
        self.bias = (0.0, 0.0)
        self.t_s = -math.inf

    def command(self, now_s: float, want_x: float, want_y: float, vel_x: float, vel_y: float,
                clamped: bool = False) -> tuple[float, float]:
        """The set-point at ``now_s`` for a wanted velocity, given the measured velocity.

        The nominal response to the previous call's wanted velocity is advanced to ``now_s`` and
        compared with the measurement; ``clamped``: the caller limits the result (the speed limit),
        and the bias then holds.
        """
        if self.gain_1_s <= 0.0:
            return want_x, want_y
        dt_s, self.t_s = now_s - self.t_s, now_s
        if not (math.isfinite(vel_x) and math.isfinite(vel_y)):
            self.nom = None  # no measurement: nothing to compare with; restart on the next one
        elif self.nom is None or dt_s > self.GAP_S:
            self.nom = (vel_x, vel_y)  # the nominal response starts from where the vehicle is
        else:
            nx, ny = self._advance(dt_s)
            self.nom = (nx, ny)
            if not clamped:
                k = self.gain_1_s * dt_s
                bx, by = self.bias[0] + k * (nx - vel_x), self.bias[1] + k * (ny - vel_y)
                norm = math.hypot(bx, by)
                if norm > self.bias_max_m_s:
                    bx, by = bx * (self.bias_max_m_s / norm), by * (self.bias_max_m_s / norm)
                self.bias = (bx, by)
        self.want = (want_x, want_y)
        return want_x + self.bias[0], want_y + self.bias[1]

    def _advance(self, dt_s: float) -> tuple[float, float]:
        """The nominal vehicle's velocity ``dt_s`` after the last call, driven by that call's wanted velocity."""
        nx, ny = self.nom
        ax, ay = self.want[0] - nx, self.want[1] - ny
        if dt_s <= 0.0:
            return nx, ny
        f = (1.0 - math.exp(-dt_s / self.tau_s)) / dt_s if self.tau_s > 0.0 else 1.0 / dt_s
        ax, ay = ax * f, ay * f
        a = math.hypot(ax, ay)
        if a > self.accel_max_m_s2:
            ax, ay = ax * (self.accel_max_m_s2 / a), ay * (self.accel_max_m_s2 / a)
        return nx + ax * dt_s, ny + ay * dt_s


class VelocityBase:
    """The velocity each follower's formation set-point adds the law's step to (docs/bridge.md).

    With ``tau_s = 0`` the measured velocity: ``v_cmd = v + T·u``. Otherwise a reference velocity that
    integrates the acceleration the law asked for and follows the measured velocity only over ``tau_s``
    (``bridge.velocity_base_s``): the autopilot's own velocity loop then rejects what disturbs the vehicle
    faster than that (on PX4 SIH ±0.2 m/s at 0.5-0.7 Hz, which ``v + T·u`` passes straight back into the
    set-point), while a vehicle that flies the nominal lag sees the same set-points. Restarts from the
    measurement after a gap (a hold, a rejoin) longer than ``GAP_S``.
    """

    GAP_S = 0.5

    def __init__(self, tau_s: float):
        self.tau_s = float(tau_s)
        self.base: np.ndarray | None = None
        self.t_s = -math.inf
        self.accel: np.ndarray | None = None  # the acceleration asked for at t_s

    def update(self, now: float, fvel: np.ndarray, accel: np.ndarray, held_rows: Sequence[int] = ()) -> np.ndarray:
        """The base velocities (n, 2) at ``now``; ``held_rows``: followers flown on their measured velocity."""
        tau = self.tau_s
        if tau <= 0.0:
            return fvel
        dt = now - self.t_s
        if self.base is None or not 0.0 <= dt <= self.GAP_S:
            base = fvel.copy()
        else:
            base = self.base + self.accel * dt
            base += (fvel - base) * (1.0 - math.exp(-dt / tau))
        if held_rows:
            base[list(held_rows)] = fvel[list(held_rows)]
        self.base, self.t_s, self.accel = base, now, np.array(accel, dtype=float)
        return base


class SetpointWriter:
    """The set-point step for every vehicle (leader first): from a wanted velocity to the MAVLink set-point.

    Parameters
    ----------
    cfg : BridgeConfig
    count : int
        Vehicles (the leader included): one compensator and one gain filter each.
    altitudes_m : sequence of float
        Each vehicle's formation altitude (leader first; ``bridge.formation_layer_m``).
    """

    def __init__(self, cfg, count: int, altitudes_m: Sequence[float]):
        self.cfg = cfg
        self.altitudes_m = list(altitudes_m)
        self.compensators = [ShortfallCompensator(cfg.velocity_time_constant_s, cfg.accel_max_m_s2,
                                                  cfg.shortfall_gain_1_s, cfg.shortfall_max_m_s)
                             for _ in range(count)]
        self.gain_filters = [FastLoopGain(cfg.velocity_gain, cfg.velocity_gain_tau_s) for _ in range(count)]

    def climb(self, v, k: int, altitude_m: float | None = None) -> float:
        """Down velocity that holds vehicle ``k`` at ``altitude_m`` (default: its formation altitude)."""
        target = self.altitudes_m[k] if altitude_m is None else altitude_m
        return climb_rate_m_s(v.state.relative_alt_m, target, self.cfg.altitude_gain_1_s)

    def send(self, now: float, v, k: int, vel_xy: Sequence[float], altitude_m: float | None = None,
             measured: Sequence[float] | None = None, drift: bool = True, held: set[int] | frozenset = frozenset()
             ) -> None:
        """Send ``vel_xy`` as the set-point that makes vehicle ``k`` (``v``) fly it.

        ``measured``: its velocity as this tick's law uses it (position-consistent with
        ``velocity_fusion_s``), else as reported (outside the tick); ``drift``: subtract the estimate's
        drift that ``measured`` reveals (``drift_feedforward``); ``held``: vehicle indices acting on a
        jumped position (they keep their velocity, no climb or descent).
        """
        cfg = self.cfg
        if held and k in held:
            vn, ve = v.state.vel_ned_m_s[:2]
            v.send_velocity_ned(float(vn), float(ve), 0.0)
            return
        vn, ve = float(vel_xy[0]), float(vel_xy[1])
        # (a per-vehicle velocity feed-forward — e.g. a wind-disturbance estimate — is added to (vn, ve)
        # here, before the speed limit: the wanted velocity is then what the vehicle should fly over ground)
        # what the vehicle may fly: within the speed limit
        sp, top = math.hypot(vn, ve), cfg.speed_max_m_s
        if sp > top:
            vn, ve = vn * (top / sp), ve * (top / sp)
        # the set-point that makes it fly that: plus the shortfall bias, over the loop's gain
        comp = self.compensators[k]
        if comp.gain_1_s > 0.0:
            vel = v.state.vel_ned_m_s if measured is None else measured
            vn, ve = comp.command(now, vn, ve, float(vel[0]), float(vel[1]), clamped=sp > top)
        g = cfg.drift_feedforward
        if g > 0.0 and drift and measured is not None:
            # the autopilot holds its *estimate* on the set-point; what the position track says it truly
            # flies differs by the estimate's drift (fused - reported): ask for that much less
            rep = v.state.vel_ned_m_s
            vn -= g * (float(measured[0]) - float(rep[0]))
            ve -= g * (float(measured[1]) - float(rep[1]))
        if cfg.velocity_gain != 1.0:
            vn, ve = self.gain_filters[k].command(now, vn, ve)
        target = self.altitudes_m[k] if altitude_m is None else altitude_m
        if cfg.altitude_hold == "autopilot" and v.dialect == "px4":
            # PX4 holds the altitude itself: z in its local frame, whose origin is (about) its home
            v.send_velocity_xy_z(vn, ve, -target)
        else:
            v.send_velocity_ned(vn, ve, climb_rate_m_s(v.state.relative_alt_m, target, cfg.altitude_gain_1_s))
