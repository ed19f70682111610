"""The formation loop's state: :class:`LoopState` (what it carries from tick to tick) and :class:`Tick` (one tick's data).

The :class:`~mavswarm.bridge.Bridge` sequences the steps (:mod:`.guards`, :mod:`.estimate`, :mod:`.law`,
:mod:`.targets` and :mod:`.setpoint`, :mod:`.settle`, :mod:`.records`); they hand each other one
:class:`Tick`. What the loop itself carries from one tick to the next is one :class:`LoopState`, kept
on the bridge (``Bridge.loop_state``): a ``copy.deepcopy`` of the bridge taken at its branch point (the
plan's Monte Carlo, :meth:`mavswarm.dryrun._World.copy`) carries it with everything else and
:meth:`~mavswarm.bridge.Bridge.resume` goes on from it. The steps' own memories (the settle rule's
window, the velocity fusion's filter, the set-point compensators, the guards' counters) live in their
collaborators on the bridge, copied the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
import numpy as np

__all__ = ["LoopState", "Tick"]


@dataclass
class LoopState:
    """Everything the formation loop carries from one tick to the next.

    Attributes
    ----------
    formation_s : float
        How long the formation flies once engaged (``run``'s ``duration_s``).
    t_end_s : float
        When the loop ends (inf until the assembly is done, then engagement + ``formation_s``).
    assemble_deadline_s : float
        The assembly's start plus ``ASSEMBLE_TIMEOUT_S`` (moved on by a reboot's pause).
    next_tick_s : float
        When the next tick is due (the clock's time, fixed rate).
    last_second : int
        The formation second ``on_second`` last reported.
    lost_since_s : dict
        Vehicle index -> when its telemetry went missing (the lost-link guard).
    e_spacing_m, e_vel_m_s : (n, 2) arrays
        The followers' spacing and velocity errors of the last tick.
    slot_err_m : list of float
        Each follower's distance to its (moving) slot at the last assembly or run-up tick: the assembly's
        plan advances on it at the next tick.
    """

    formation_s: float
    t_end_s: float
    assemble_deadline_s: float
    next_tick_s: float
    e_spacing_m: np.ndarray
    e_vel_m_s: np.ndarray
    slot_err_m: list[float]
    last_second: int = -1
    lost_since_s: dict[int, float] = field(default_factory=dict)

    @classmethod
    def start(cls, now_s: float, followers: int, formation_s: float, assemble_timeout_s: float) -> "LoopState":
        """A loop that starts at ``now_s`` with the assembly (the formation not engaged yet)."""
        return cls(formation_s=formation_s, t_end_s=math.inf, assemble_deadline_s=now_s + assemble_timeout_s,
                   next_tick_s=now_s, e_spacing_m=np.full((followers, 2), np.nan),
                   e_vel_m_s=np.full((followers, 2), np.nan), slot_err_m=[math.inf] * followers)


@dataclass
class Tick:
    """One tick's data as the steps fill it in (vehicle index 0 the leader, 1..n the followers).

    :mod:`.estimate` fills ``states`` to ``v3``; the guards ``dmin_m``; the phase rule ``phase``;
    :mod:`.law` ``us`` and ``delays``; :mod:`.targets` ``cmds`` (what each follower is to fly).
    """

    now_s: float
    states: list  # each vehicle's telemetry (VehicleState)
    p3: list  # each vehicle's NED position as reported (3-D: the separation guard)
    v3: np.ndarray  # (n+1, 3) velocities as reported
    pos: np.ndarray  # (n+1, 2) positions extrapolated to now_s
    vel: np.ndarray  # (n+1, 2) velocities the law uses (position-consistent with velocity fusion)
    phase: str = "assemble"  # assemble | runup | formation
    dmin_m: float = math.inf
    us: np.ndarray | None = None  # (n, 2) the law's accelerations (zero outside the formation)
    cmds: np.ndarray | None = None  # (n, 2) what each follower is to fly (before setpoint.py)
    delays: np.ndarray | None = None  # (n, 2) age of the leader's and the neighbours' states as known
