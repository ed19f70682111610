"""What each vehicle is to fly this tick, by phase: the wanted horizontal velocities.

:mod:`.setpoint` turns each into the set-point sent.

* The leader: hover while the followers assemble (holding the spot the
  assembly was planned around), then its target velocity v̄ (the current
  leg's), in the formation held at v̄ against what its own loop lets through
  (``bridge.leader_velocity_gain``; not in the run-up, where the settle rule
  measures what a constant set-point leaves) — :func:`leader_wanted`.
* A follower in the assembly: hold its take-off spot while it climbs to its
  layer, then fly to its slot, never faster than it can brake at half its
  acceleration; in the run-up: its moving slot (:func:`.assembly.slot_shift`:
  the slot shifted so that the follower arrives at the configured initial
  errors at t = 0), fed forward by the slot's velocity one velocity time
  constant ahead (the autopilot's lag) — :func:`slot_wanted`.
* A follower in the formation: ``v_base + T·u``, the law's step clamped to
  ``T·a_max`` (:func:`formation_wanted`; the base velocity is
  :class:`.setpoint.VelocityBase`).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .assembly import slot_shift
from .setpoint import VelocityBase

__all__ = ["leader_wanted", "slot_wanted", "formation_wanted", "hold_velocity", "HOLD_SPEED_M_S"]

#: the fastest a vehicle is moved back to a spot it holds (take-off climb, the leader in the assembly), m/s
HOLD_SPEED_M_S = 1.0


def hold_velocity(pos_ned_m: Sequence[float], spot: tuple[float, float] | None, gain_1_s: float
                  ) -> tuple[float, float]:
    """Horizontal velocity that holds ``spot`` (NE; None: zero) from ``pos_ned_m``, at ``gain_1_s``, at most
    HOLD_SPEED_M_S."""
    if spot is None:
        return 0.0, 0.0
    hn, he = gain_1_s * (spot[0] - float(pos_ned_m[0])), gain_1_s * (spot[1] - float(pos_ned_m[1]))
    if not (math.isfinite(hn) and math.isfinite(he)):
        return 0.0, 0.0
    s = math.hypot(hn, he)
    if s > HOLD_SPEED_M_S:
        hn, he = hn * (HOLD_SPEED_M_S / s), he * (HOLD_SPEED_M_S / s)
    return hn, he


def leader_wanted(phase: str, vbar: np.ndarray, vel_m_s: np.ndarray, hold_m_s: tuple[float, float] | None,
                  velocity_gain: float) -> np.ndarray:
    """The leader's wanted velocity: v̄ (zero in the assembly), plus ``hold_m_s`` (the assembly's spot),
    plus, in the formation, ``velocity_gain·(v̄ - v)`` on its velocity as the law uses it."""
    lead = vbar.copy()
    if hold_m_s is not None:
        lead += hold_m_s
    if phase == "formation" and velocity_gain > 0.0:
        lead += velocity_gain * (vbar - vel_m_s)
    return lead


def formation_wanted(now: float, us: np.ndarray, fvel: np.ndarray, cfg, base: VelocityBase,
                     held_rows: Sequence[int] = ()) -> np.ndarray:
    """The followers' wanted velocities (n, 2) in the formation: the base velocity plus the law's step.

    With a velocity time constant T: ``base + T·u``, the step clamped to ``T·accel_max_m_s2`` (the
    nominal lag then accelerates at exactly u); without (T = 0): ``base + u·period``."""
    T = cfg.velocity_time_constant_s
    if T > 0:
        step = T * us
        norm = np.hypot(step[:, 0], step[:, 1])[:, None]
        lim = T * cfg.accel_max_m_s2
        step = np.where(norm > lim, step * (lim / np.maximum(norm, 1e-12)), step)
        return base.update(now, fvel, step / T, held_rows) + step
    return base.update(now, fvel, us, held_rows) + us * (1.0 / cfg.rate_hz)


def slot_wanted(phase: str, t_rel_s: float, ics: tuple[list, list], pos: list, vel: list, offsets: list, cfg,
                ic_lead_s: float, plan, slot_err_m: list) -> tuple[np.ndarray, list]:
    """The followers' wanted velocities (n, 2) in the assembly and the run-up, and the altitude each flies
    (None: its formation altitude).

    ``t_rel_s``: time to engagement (negative; -inf in the assembly); ``ics``: the initial spacing and
    velocity errors per follower; ``pos``, ``vel``: every vehicle's (leader first, plain lists);
    ``offsets``: the slots (leader minus follower); ``plan``: the :class:`.assembly.AssemblyPlan`.
    Writes each follower's distance to its slot into ``slot_err_m`` (the plan's next tick reads it).
    """
    n = len(offsets)
    d0, z0 = ics
    k = cfg.runup_gain_1_s
    tau, runup_s = cfg.velocity_time_constant_s, cfg.runup_s
    cmds = np.zeros((n, 2))
    alts: list = [None] * n
    (lx, ly), (lvx, lvy) = pos[0], vel[0]
    for i in range(n):
        me = i + 1
        (sx, sy), _ = slot_shift(d0[i], z0[i], t_rel_s, runup_s, ic_lead_s)
        # the slot's velocity one velocity time constant ahead: the autopilot's lag
        _, (wx, wy) = slot_shift(d0[i], z0[i], t_rel_s + tau, runup_s, ic_lead_s)
        ex = lx - offsets[i][0] + sx - pos[me][0]  # slot - position
        ey = ly - offsets[i][1] + sy - pos[me][1]
        err = math.hypot(ex, ey)
        slot_err_m[i] = err
        if phase == "assemble":
            if plan.holds_spot(i):  # climbing to its layer: hold the take-off spot
                hx, hy = plan.spots_m[i]
                cmds[i] = (k * (hx - pos[me][0]), k * (hy - pos[me][1]))
            else:  # to the slot, never faster than it can brake at half its acceleration
                sp = min(cfg.speed_max_m_s, k * err, math.sqrt(cfg.accel_max_m_s2 * err))
                f = sp / max(err, 1e-9)
                cmds[i] = (lvx + ex * f, lvy + ey * f)
            alts[i] = plan.altitude_for(i)
        else:
            cmds[i] = (lvx + wx + k * ex, lvy + wy + k * ey)
    return cmds, alts
