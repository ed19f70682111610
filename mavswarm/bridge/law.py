"""The law's step: each follower's acceleration u_i from what it knows of the leader and its neighbours.

What a follower knows comes through the neighbour links (:mod:`.links`): with
pass-through links every follower sees the current states; through the delay
shim each acts on the freshest state delivered so far, and the delays are the
tick's record. The paper's law itself is :class:`mavswarm.control.FormationLaw`
(any neighbour graph). Then the stale-information guard: a follower acting on
information older than ``bridge.stale_info_s`` (a delay spike, a link outage),
on telemetry too old to extrapolate (a burst of lost packets), or on a position
under a jump's confirmation, holds its velocity (u = 0) instead
(:class:`~.guards.StaleMonitor` says so in the events).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .guards import MAX_EXTRAPOLATION_S, StaleMonitor
from .links import NeighbourLinks, PassThroughLinks
from .loop_state import Tick

__all__ = ["LawStep", "users_of"]


def users_of(adjacency: np.ndarray) -> np.ndarray:
    """Who acts on whose state, (n, n + 1) bool: ``[i, k]`` follower i (0-based) uses vehicle k's (0 the
    leader): the leader's is every follower's, a follower's its own and its listeners'."""
    n = len(adjacency)
    uses = np.zeros((n, n + 1), bool)
    uses[:, 0] = True
    uses[:, 1:] = (np.asarray(adjacency) > 0) | np.eye(n, dtype=bool)
    return uses


class LawStep:
    """The followers' accelerations of one formation tick.

    Parameters
    ----------
    law : FormationLaw
    neighbours : sequence of sequences of int
        Per follower (0-based), its neighbours (0-based followers).
    uses : (n, n + 1) bool array
        ``[i, k]``: follower i acts on vehicle k's state (the leader's, its own, its neighbours').
    stale_info_s : float
    """

    def __init__(self, law, neighbours: Sequence[Sequence[int]], uses: np.ndarray, stale_info_s: float):
        self.law = law
        self.nb = [list(js) for js in neighbours]
        self.uses = uses
        self.stale_info_s = float(stale_info_s)

    def accels(self, tick: Tick, links: NeighbourLinks, vbar: np.ndarray, stale: StaleMonitor,
               held: set[int]) -> tuple[np.ndarray, np.ndarray]:
        """(u (n, 2), delays (n, 2): the age of the leader's and the neighbours' states as known).

        ``vbar``: the leader's target velocity (what a follower assumes before it has heard from the
        leader); ``held``: vehicle indices holding on a jumped position (:class:`~.guards.PositionJumpGuard`).
        """
        now, pos, vel = tick.now_s, tick.pos, tick.vel
        n = len(self.nb)
        fpos, fvel = pos[1:], vel[1:]
        delays = np.full((n, 2), np.nan)
        if isinstance(links, PassThroughLinks):  # fast path: everyone sees the current states
            v1v = np.broadcast_to(vel[0], (n, 2))
            vjv = np.broadcast_to(fvel[None, :, :], (n, n, 2))
            delays[:] = 0.0
        else:
            v1v, vjv = self._views(links, now, vbar, fvel, delays)
        us = self.law.accel(pos[0], fpos, fvel, v1v, vjv)
        # stale-information guard: a follower acting on information older than stale_info_s holds
        stale_rows = ~(delays <= self.stale_info_s).all(axis=1)  # NaN: nothing received yet
        # ... and so does one acting on telemetry too old to extrapolate (a burst of lost packets)
        t_rx = np.array([st.t_rx_s for st in tick.states], float)
        tele_age = np.where(self.uses, (now - t_rx)[None, :], 0.0)
        stale.report(stale_rows, delays, tele_age)
        stale_rows |= tele_age.max(axis=1) > MAX_EXTRAPOLATION_S
        if held:
            stale_rows[[k - 1 for k in held]] = True
        us[stale_rows] = 0.0
        return us, delays

    def _views(self, links: NeighbourLinks, now: float, vbar: np.ndarray, fvel: np.ndarray,
               delays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What each follower knows of the leader's and its neighbours' velocities, and how old it is."""
        n = len(self.nb)
        v1v = np.empty((n, 2))
        vjv = np.zeros((n, n, 2))
        for i in range(n):
            view = links.view(i + 1, 0, now)
            v1v[i] = vbar if view is None else view[0]
            delays[i, 0] = math.nan if view is None else view[1]
            for j in self.nb[i]:
                view = links.view(i + 1, j + 1, now)
                vjv[i, j] = fvel[i] if view is None else view[0]
                delays[i, 1] = math.nan if view is None else view[1]
        return v1v, vjv
