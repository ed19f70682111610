"""What each follower knows of the others: the neighbour-state links (pass-through or the delay shim)."""

from __future__ import annotations

import math
from typing import Any, Protocol, Sequence

import numpy as np

from ..clock import Clock
from ..config import Scenario

__all__ = ["NeighbourLinks", "PassThroughLinks", "DelayedLinks", "make_links", "link_lines"]


class NeighbourLinks(Protocol):
    """What a follower knows of another vehicle's state, through a (possibly delayed) link.

    Vehicle indices: 0 the leader, 1..n the followers in formation order.
    """

    def publish(self, t_s: float, vel_m_s: np.ndarray, pos_m: np.ndarray) -> None:
        """Every vehicle broadcasts its state at ``t_s`` (arrays of shape (n + 1, 2))."""

    def view(self, dst: int, src: int, t_s: float) -> tuple[np.ndarray, float] | None:
        """(velocity of ``src`` as ``dst`` currently knows it, its age in s), or None."""

    def stats(self, model: bool = True) -> dict:
        """Per-link statistics for the summary (with ``model``: Lemma 1 at each link's mean distance)."""


class PassThroughLinks:
    """Zero-delay links: every follower sees every vehicle's latest published state."""

    def __init__(self) -> None:
        self._t = math.nan
        self._vel: np.ndarray | None = None

    def publish(self, t_s: float, vel_m_s: np.ndarray, pos_m: np.ndarray) -> None:
        self._t = t_s
        self._vel = np.array(vel_m_s, float)

    def view(self, dst: int, src: int, t_s: float) -> tuple[np.ndarray, float] | None:
        return None if self._vel is None else (self._vel[src], t_s - self._t)

    def stats(self, model: bool = True) -> dict:
        return {"mode": "pass-through"}


class DelayedLinks:
    """One delay line per directed link src -> dst that a follower listens to.

    Each published state is pushed into the lines with the live distance
    between the two vehicles (the wireless model draws the delay from it);
    a follower acts on the freshest state delivered so far.

    Parameters
    ----------
    lines : dict
        ``{(src, dst): DelayLine}`` with vehicle *indices* (0 the leader,
        1..n the followers in formation order).
    names : sequence of int or str
        Per index, the name used in statistics (the vehicle id).
    """

    def __init__(self, lines: dict[tuple[int, int], Any], names: Sequence[Any]):
        self.lines = dict(lines)
        self.ids = list(names)

    def publish(self, t_s: float, vel_m_s: np.ndarray, pos_m: np.ndarray) -> None:
        pos, vel = pos_m.tolist(), vel_m_s.tolist()  # plain floats: a handful of scalars per line
        for (src, dst), line in self.lines.items():
            a, b = pos[src], pos[dst]
            line.push((t_s, vel[src]), t_s, math.hypot(a[0] - b[0], a[1] - b[1]))

    def view(self, dst: int, src: int, t_s: float) -> tuple[np.ndarray, float] | None:
        got = self.lines[(src, dst)].latest(t_s)
        return None if got is None else (got[1], t_s - got[0])

    def stats(self, model: bool = True) -> dict:
        return {f"{self.ids[s]}->{self.ids[d]}": line.stats.summary(model) for (s, d), line in self.lines.items()}


def make_links(scenario: Scenario, clock: Clock | None = None) -> NeighbourLinks:
    """The neighbour links a scenario asks for: its ``shim:`` section, else pass-through."""
    if scenario.shim is None:
        return PassThroughLinks()
    from ..shim import formation_delay_lines

    ids = [1] + [f.id for f in scenario.formation.followers]
    index = {vid: k for k, vid in enumerate(ids)}
    lines = formation_delay_lines(scenario.shim, scenario, clock)
    return DelayedLinks({(index[s], index[d]): line for (s, d), line in lines.items()}, ids)


def link_lines(links: dict) -> list[str]:
    """One line per delayed link of a run summary: median and p95 delay, the fraction within τ beside
    Lemma 1, drops and late arrivals, the worst delay (:func:`mavswarm.linkstats.headline_line`)."""
    from ..linkstats import headline_line  # lead with what a reader can trust (issue 16)

    return [headline_line(name, s) for name, s in links.items() if isinstance(s, dict) and s.get("count")]
