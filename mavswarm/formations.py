"""Formations by shape: a named shape becomes slot offsets and a derived neighbour graph.

Pure geometry: numbers in, arrays and tuples out (no files, no config).
:mod:`mavswarm.config` calls it for ``formation: {shape: ..., count: ..., spacing_m: ...}``.

Frames
------
The slots are in the scenario's common horizontal frame, ``x`` = north, ``y`` =
east (the frame of ``offset_m`` and ``leader_velocity_m_s``), fixed in that
frame: like explicit slots they do not turn when ``leader_legs`` change the
leader's velocity. Each shape is laid out in a body frame (``forward``,
``right``) whose forward axis points along ``forward_deg``, a compass direction
(degrees clockwise from north, i.e. from +x towards +y)::

    north = forward * cos(psi) - right * sin(psi)
    east  = forward * sin(psi) + right * cos(psi)

The config's ``heading_deg`` is relative to the leader's velocity:
``forward_deg = heading(leader_velocity_m_s) + heading_deg`` (north when the
leader hovers), see :func:`forward_deg`.

:func:`slot_positions_m` gives follower minus leader; the config's
``offset_m`` (the paper's :math:`\\bar x_{1,i}, \\bar y_{1,i}`) is leader minus
follower, :func:`slot_offsets_m`. Follower ``k`` (0-based, in the order the
shape lists its slots) is the paper's UAV ``k + 2``; the leader is UAV 1 at
the origin.

Shapes (``s`` = ``spacing_m``, ``n`` = ``count`` vehicles including the leader)
-------------------------------------------------------------------------------
``triangle``
    A triangular lattice behind the leader at its apex: row ``r`` (1, 2, ...)
    holds ``r + 1`` slots, ``r·s·√3/2`` behind, ``s`` apart across; each row is
    filled centre-out (right before left at equal distance from the centre).
    Every vehicle is ``s`` from its lattice neighbours.
``line``
    Single file behind the leader: follower ``k`` is ``(k + 1)·s`` behind.
``v``
    The leader at the apex of a V with 30° half-angle (60° between the arms):
    followers alternate right arm, left arm, ``s`` apart along each arm, so the
    leader and the first two form an equilateral triangle of side ``s``.
``grid``
    ``c = ceil(sqrt(n))`` columns ``s`` apart, rows ``s`` apart behind; the
    leader is in the front row's middle column (left of middle for even ``c``),
    the followers fill the front row left to right, then each row behind.
``ring``
    The followers evenly on a circle around the leader, the first straight
    behind it, then clockwise; radius ``max(s, s / (2 sin(pi / m)))`` for ``m``
    followers, so that no two vehicles are closer than ``s``.

In every shape the smallest distance between two vehicles is exactly ``s``.

The neighbour rule (:func:`nearest_neighbours`)
-----------------------------------------------
Every follower listens to the leader (the paper's law always has the leader
term) and to its ``k`` nearest other followers (``k = 1`` by default, the
paper's structure: each follower uses the leader and one neighbour), by
target slot-to-slot distance, ties broken by the lower follower id. Distances
are compared after rounding to 1e-9 m, so that slots equal up to floating
point count as ties. With ``k = 1`` the follower-to-follower graph has only
mutual pairs as cycles, so the error dynamics' M1 + M2 is stable for any
positive gains of the paper's form (its spectrum is that of 1- and 2-follower
blocks); every follower is reached from the leader directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = [
    "SHAPES",
    "FIRST_FOLLOWER_ID",
    "Shape",
    "Link",
    "forward_deg",
    "slot_positions_m",
    "slot_offsets_m",
    "nearest_neighbours",
    "directed_links",
]

#: The shapes :func:`slot_positions_m` knows.
SHAPES = ("triangle", "line", "v", "grid", "ring")
#: The paper's numbering: the leader is UAV 1, the followers 2, 3, ...
FIRST_FOLLOWER_ID = 2

_V_HALF_ANGLE_RAD = math.radians(30.0)
_TIE_DECIMALS = 9  # distances compared at 1e-9 m


@dataclass(frozen=True)
class Shape:
    """A formation given by shape (what the config's ``formation:`` said, for reports).

    Attributes
    ----------
    name : str
        One of :data:`SHAPES`.
    count : int
        Vehicles, the leader included.
    spacing_m : float
        The smallest distance between two slots.
    heading_deg : float
        The formation's forward axis relative to the leader's velocity (clockwise, degrees).
    forward_deg : float
        The resulting compass direction of the forward axis (clockwise from north = +x).
    nearest : int
        Neighbours per follower under the nearest-neighbour rule.
    """

    name: str
    count: int
    spacing_m: float
    heading_deg: float
    forward_deg: float
    nearest: int = 1


@dataclass(frozen=True)
class Link:
    """One directed link: ``target_id`` listens to ``source_id`` (1 = the leader) at its slot distance."""

    source_id: int
    target_id: int
    distance_m: float

    @property
    def name(self) -> str:
        """``"j->i"``, as ``mavswarm plan`` names links."""
        return f"{self.source_id}->{self.target_id}"


def forward_deg(leader_velocity_m_s: Sequence[float], heading_deg: float = 0.0) -> float:
    """Compass direction (degrees clockwise from north = +x) of the formation's forward axis.

    ``heading_deg`` is relative to the direction of ``leader_velocity_m_s`` (vx north, vy east);
    a hovering leader (zero velocity) counts as heading north. Result in [0, 360).
    """
    vx, vy = float(leader_velocity_m_s[0]), float(leader_velocity_m_s[1])
    base = math.degrees(math.atan2(vy, vx)) if math.hypot(vx, vy) > 0.0 else 0.0
    return (base + float(heading_deg)) % 360.0


def _body_slots(shape: str, count: int) -> np.ndarray:
    """Follower slots for spacing 1 in the body frame, (count - 1, 2) as (forward, right)."""
    m = count - 1
    if shape == "line":
        return np.column_stack([-np.arange(1, m + 1, dtype=float), np.zeros(m)])
    if shape == "v":
        k = np.arange(1, m + 1)
        rank = (k + 1) // 2
        side = np.where(k % 2 == 1, 1.0, -1.0)  # right arm first
        return np.column_stack([-rank * math.cos(_V_HALF_ANGLE_RAD), side * rank * math.sin(_V_HALF_ANGLE_RAD)])
    if shape == "triangle":
        out: list[tuple[float, float]] = []
        r = 0
        while len(out) < m:
            r += 1
            row = [(-r * math.sqrt(3.0) / 2.0, j - r / 2.0) for j in range(r + 1)]
            row.sort(key=lambda p: (round(abs(p[1]), 12), -p[1]))  # centre-out, right first
            out.extend(row)
        return np.array(out[:m], float)
    if shape == "grid":
        cols = math.isqrt(count - 1) + 1  # ceil(sqrt(count))
        lead_col = (cols - 1) // 2
        cells = [(row, col) for row in range(-(-count // cols)) for col in range(cols)]
        cells.remove((0, lead_col))
        return np.array([(-row, col - lead_col) for row, col in cells[:m]], float)
    if shape == "ring":
        radius = max(1.0, 1.0 / (2.0 * math.sin(math.pi / m))) if m > 1 else 1.0
        ang = math.pi + 2.0 * math.pi * np.arange(m) / m  # from straight behind, clockwise (towards right)
        return np.column_stack([radius * np.cos(ang), radius * np.sin(ang)])
    raise ValueError(f"unknown shape {shape!r}: expected one of {', '.join(SHAPES)}")


def slot_positions_m(shape: str, count: int, spacing_m: float, forward_deg: float = 0.0) -> np.ndarray:
    """Follower slots relative to the leader (follower minus leader), north/east metres.

    Parameters
    ----------
    shape : str
        One of :data:`SHAPES` (see the module docstring for each layout).
    count : int
        Vehicles including the leader, >= 2.
    spacing_m : float
        The smallest distance between two vehicles, > 0.
    forward_deg : float
        Compass direction of the formation's forward axis (0: north, 90: east).

    Returns
    -------
    ndarray, shape (count - 1, 2)
        Row ``k`` is follower ``k``'s (north, east) position relative to the leader.

    Raises
    ------
    ValueError
        For an unknown shape, ``count < 2`` or ``spacing_m <= 0`` (or not finite).
    """
    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}: expected one of {', '.join(SHAPES)}")
    if isinstance(count, bool) or int(count) != count or count < 2:
        raise ValueError(f"count must be an integer >= 2 (the leader and a follower), got {count!r}")
    if not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise ValueError(f"spacing_m must be a finite number > 0, got {spacing_m!r}")
    body = _body_slots(shape, int(count)) * float(spacing_m)
    psi = math.radians(float(forward_deg))
    c, s = math.cos(psi), math.sin(psi)
    north = body[:, 0] * c - body[:, 1] * s
    east = body[:, 0] * s + body[:, 1] * c
    out = np.column_stack([north, east])
    out[np.abs(out) < 1e-12 * float(spacing_m)] = 0.0  # exact zeros for the axis-aligned cases
    return out


def slot_offsets_m(shape: str, count: int, spacing_m: float, forward_deg: float = 0.0) -> np.ndarray:
    """The config's ``offset_m`` per follower: leader minus follower (:math:`\\bar x_{1,i}, \\bar y_{1,i}`)."""
    return -slot_positions_m(shape, count, spacing_m, forward_deg)


def nearest_neighbours(positions_m: np.ndarray, k: int = 1) -> tuple[tuple[int, ...], ...]:
    """The derived neighbour graph: per follower, the indices of its ``k`` nearest other followers.

    Nearest by slot-to-slot distance (rounded to 1e-9 m), ties broken by the lower index (= the lower
    follower id, ids being ``index + 2``); each row is sorted by that order. The leader is not listed:
    every follower listens to it anyway.

    Parameters
    ----------
    positions_m : ndarray (n, 2)
        Follower slots (any common frame; offsets work the same).
    k : int
        Neighbours per follower, 1 <= k <= n - 1 (n = 1: no neighbours, k is ignored).

    Returns
    -------
    tuple of tuple of int
        Row ``i``: the neighbours of follower ``i``, nearest first.
    """
    p = np.asarray(positions_m, float).reshape(-1, 2)
    n = p.shape[0]
    if n <= 1:
        return tuple(() for _ in range(n))
    if isinstance(k, bool) or int(k) != k or not 1 <= k <= n - 1:
        raise ValueError(f"k must be an integer in 1..{n - 1} for {n} followers, got {k!r}")
    d = np.round(np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1]), _TIE_DECIMALS)
    d[np.arange(n), np.arange(n)] = np.inf
    idx = np.broadcast_to(np.arange(n), (n, n))
    order = np.lexsort((idx, d), axis=1)  # by distance, then by index
    return tuple(tuple(int(j) for j in order[i, : int(k)]) for i in range(n))


def directed_links(
    offsets_m: np.ndarray, neighbours: Sequence[Sequence[int]], ids: Sequence[int] | None = None
) -> tuple[Link, ...]:
    """Every directed link a follower listens to, at its target slot-to-slot distance.

    For each follower in order: the leader's link (``1 -> id``, at ``|offset|``), then one per
    neighbour ``j`` in its order (``j -> id``, at ``|offset_j - offset_i|``).

    Parameters
    ----------
    offsets_m : ndarray (n, 2)
        Leader minus follower (or follower minus leader: only distances are used).
    neighbours : sequence of sequences of int
        Per follower, the follower *indices* it listens to.
    ids : sequence of int, optional
        The followers' ids (default ``2 .. n + 1``).
    """
    o = np.asarray(offsets_m, float).reshape(-1, 2)
    ids = list(range(FIRST_FOLLOWER_ID, FIRST_FOLLOWER_ID + o.shape[0])) if ids is None else list(ids)
    out = []
    for i, nb in enumerate(neighbours):
        out.append(Link(1, ids[i], float(math.hypot(o[i, 0], o[i, 1]))))
        for j in nb:
            out.append(Link(ids[j], ids[i], float(math.hypot(o[j, 0] - o[i, 0], o[j, 1] - o[i, 1]))))
    return tuple(out)
