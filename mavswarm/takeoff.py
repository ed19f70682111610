"""Take-off spots drawn as a field campaign draws them.

A real campaign (``bench/sitl.py``) does not take off from a fixed grid: each
draw puts the leader and the followers at random spots, uniform in a square
(16 m x 16 m), pairwise at least 2.5 m apart (redrawn until they are), and
gives them relative to the leader's. :func:`draw_spots` is that draw (the same
generator calls as ``bench/sitl.py``'s ``draw_spots``: the same spots from the
same generator state). :class:`TakeoffDraw` is a plan's ``plan.takeoff``
section, which makes every Monte Carlo run take off from spots of its own.

Why it matters: the take-off spots decide the assembly (which follower plays
which slot, the transit layers, the planned separation of every stage), so a
plan whose runs all take off from one place says nothing about the assembly's
safety from the spots a field will have.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .config import Node

__all__ = ["TakeoffDraw", "draw_spots", "closest_pair_m", "homes_ned_m", "parse_takeoff_section",
           "SpotsImpossible", "MAX_SPOT_SETS", "MAX_TRIES"]

MAX_SPOT_SETS = 64  # spot sets whose shared prefixes a worker keeps (each a whole in-process world)
MAX_TRIES = 10_000  # draws of a whole set before the square is declared too small for the count


class SpotsImpossible(ValueError):
    """``count`` spots pairwise ``min_apart_m`` apart do not (practically) fit in the square."""


@dataclass(frozen=True)
class TakeoffDraw:
    """How a plan's Monte Carlo draws its take-off spots (``plan.takeoff``).

    ``square_m``: side of the square the spots are uniform in; ``min_apart_m``: every pair of spots at
    least this far apart (the set is redrawn until it is); ``spot_sets``: 0 (default) every run draws its
    own spots and flies its own take-off, assembly and run-up; ``S`` > 0: ``S`` sets are drawn, run ``k``
    takes set ``k % S``, and the runs of one set share their prefix (faster, fewer distinct assemblies).
    """

    square_m: float = 16.0
    min_apart_m: float = 2.5
    spot_sets: int = 0

    def set_index(self, k: int) -> int:
        """Which spot set run ``k`` takes off from."""
        return k if self.spot_sets == 0 else k % self.spot_sets

    def describe(self) -> str:
        how = ("every run its own spots (and its own take-off, assembly and run-up)" if self.spot_sets == 0 else
               f"{self.spot_sets} spot sets, run K from set K mod {self.spot_sets} (the runs of a set share "
               "their take-off, assembly and run-up)")
        return (f"take-off spots uniform in a {self.square_m:g} m x {self.square_m:g} m square, pairwise "
                f"≥ {self.min_apart_m:g} m, relative to the leader's: {how}")


def draw_spots(rng: np.random.Generator, count: int, square_m: float = 16.0, min_apart_m: float = 2.5,
               max_tries: int = MAX_TRIES) -> list[tuple[float, float]]:
    """``count`` take-off spots (north, east; m) uniform in the square, pairwise >= ``min_apart_m``,
    relative to the first (the leader's, at (0, 0)).

    The campaign's draw (``bench/sitl.py``): whole sets are drawn until one is far enough apart; after
    ``max_tries`` sets :class:`SpotsImpossible`.
    """
    iu = np.triu_indices(count, 1)
    for _ in range(max_tries):
        p = rng.uniform(0.0, square_m, size=(count, 2))
        if count < 2:
            return [(0.0, 0.0)]
        d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))[iu]
        if d.min() >= min_apart_m:
            return [(float(a - p[0, 0]), float(b - p[0, 1])) for a, b in p]
    raise SpotsImpossible(f"{count} take-off spots at least {min_apart_m:g} m apart in a {square_m:g} m square: "
                          f"no set of {max_tries} drawn fits (a larger square or a smaller min_apart_m)")


def closest_pair_m(spots: Sequence[Sequence[float]]) -> float:
    """The smallest distance between two of the spots (inf for fewer than two)."""
    p = np.asarray(spots, float).reshape(-1, 2)
    if len(p) < 2:
        return math.inf
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))[np.triu_indices(len(p), 1)]
    return float(d.min())


def homes_ned_m(spots: Sequence[Sequence[float]]) -> tuple[tuple[float, float, float], ...]:
    """The mock fleet's homes (north, east, down) for take-off spots (north, east), leader first."""
    return tuple((float(n), float(e), 0.0) for n, e in spots)


def parse_takeoff_section(node: Node) -> TakeoffDraw | None:
    """``plan.takeoff``: absent or null -> None (the runs take off where the mock puts its instances)."""
    if node.value is None:
        return None
    d = TakeoffDraw()
    out = TakeoffDraw(square_m=node.get_float("square_m", d.square_m, gt=0.0, le=10_000.0),
                      min_apart_m=node.get_float("min_apart_m", d.min_apart_m, ge=0.0, le=1_000.0),
                      spot_sets=node.get_int("spot_sets", d.spot_sets, ge=0, le=MAX_SPOT_SETS))
    node.done()
    if out.min_apart_m >= out.square_m * math.sqrt(2.0):
        raise node.error(f"min_apart_m {out.min_apart_m:g} m cannot fit two spots in a {out.square_m:g} m square",
                         "min_apart_m")
    return out
