"""Assembly and run-up: from where the vehicles took off to the formation's initial conditions.

**Assembly** (:class:`AssemblyPlan`): the leader hovers at the formation
altitude; every follower must reach its slot (the leader's position minus its
offset) from wherever it took off. Straight joins at one altitude can cross,
and a join that translates while it climbs can cross before the vehicles are
apart in height (seen on ArduCopter and PX4 SITL: two followers 0.95 m apart
at 11.8 and 11.9 m, climbing to layers 13 and 16 m). The plan is therefore
conflict-free by construction, whatever the take-off spots:

1. **climb** — every follower climbs straight up over its take-off spot (its
   horizontal position held) to its own layer, ``layer_step_m`` per follower
   above the formation altitude;
2. **transit** — only when *every* follower is within ``LAYER_TOL_M`` of its
   layer (nobody is still climbing through another's layer) do they fly
   horizontally, each in its own layer, to above its slot;
3. **descend** — a follower descends over its slot once every follower below
   it (a lower layer) has joined: nobody descends through a layer in use.

Vehicles climbing over distinct spots are as far apart as the spots; in
transit they are a layer step apart in height (less the tolerance on each);
descending and joined they are as far apart as their slots (the formation's own
spacing), each converging on its own. :meth:`AssemblyPlan.start` computes that planned separation
before anything moves and refuses a plan below the separation guard; the
bridge logs it beside the separation each stage actually kept. A follower that
takes off within ``JOIN_RADIUS_M`` of its slot joins at once.

**Run-up** (:func:`slot_shift`, :func:`ic_lead_s`): the leader accelerates to
its target velocity while the followers track moving slots that put them at
the configured initial spacing and velocity errors at engagement.
"""

from __future__ import annotations

import math
from typing import Sequence

from ..config import BridgeConfig

__all__ = ["AssemblyPlan", "AssemblyUnsafe", "ic_lead_s", "slot_shift",
           "STAGGER_M", "JOIN_RADIUS_M", "LAYER_TOL_M", "IC_LEAD_S", "IC_LEAD_MIN_S"]

STAGGER_M = 3.0  # layer step per follower above the formation altitude (at least; see AssemblyPlan)
JOIN_RADIUS_M = 1.0  # a follower this close to its slot has reached it
LAYER_TOL_M = 0.5  # a follower this close to its layer's altitude is in it
JOIN_ALT_TOL_M = 0.3  # ... and this close to the formation altitude has descended
IC_LEAD_S = 6.0  # the initial conditions enter the run-up at most this long before engagement (ic_lead_s)
IC_LEAD_MIN_S = 3.0  # ... and at least this long


class AssemblyUnsafe(Exception):
    """The take-off spots or the formation leave no conflict-free assembly above the separation guard."""


class AssemblyPlan:
    """Per-follower stage of the conflict-free assembly: climb, transit, descend, joined.

    Parameters
    ----------
    n : int
        Followers (indices 0..n-1, in formation order; the leader is not in the plan).
    altitude_m : float
        The formation altitude (relative to home).
    min_separation_m : float
        The separation guard; the layer step is at least the guard plus both layers' tolerance.
    """

    STAGES = ("climb", "transit", "descend", "joined")

    def __init__(self, n: int, altitude_m: float, min_separation_m: float,
                 formation_altitudes_m: Sequence[float] | None = None):
        self.n = n
        self.altitude_m = float(altitude_m)  # the leader's
        #: where each follower flies in the formation (``bridge.formation_layer_m`` staggers them)
        self.formation_altitudes_m = ([self.altitude_m] * n if formation_altitudes_m is None
                                      else [float(a) for a in formation_altitudes_m])
        self.min_separation_m = float(min_separation_m)
        self.layer_step_m = max(STAGGER_M, self.min_separation_m + 2.0 * LAYER_TOL_M + 0.5)
        top = max([self.altitude_m, *self.formation_altitudes_m])
        self.layers_m = [top + self.layer_step_m * (i + 1) for i in range(n)]
        self.stage = ["climb"] * n
        self._in_layer: set[int] = set()
        self.spots_m: list[tuple[float, float]] = []  # where each follower took off (NE)
        self.planned_m: dict[str, float] = {}
        self.kept_m: dict[str, float] = {s: math.inf for s in self.STAGES}

    # ---------------------------------------------------------------- planning
    def start(self, positions_m: Sequence[Sequence[float]], slots_m: Sequence[Sequence[float]]) -> dict[str, float]:
        """Fix the plan from every vehicle's NE position now (leader first) and the followers' slots.

        Returns the planned separation per stage (m); raises :class:`AssemblyUnsafe` when the
        smallest is below the separation guard.
        """
        pos = [(float(p[0]), float(p[1])) for p in positions_m]
        slots = [(float(p[0]), float(p[1])) for p in slots_m]
        self.spots_m = pos[1:]
        for i in range(self.n):
            if math.dist(pos[i + 1], slots[i]) < JOIN_RADIUS_M:
                self.stage[i] = "joined"  # took off at its slot
        movers = [i for i in range(self.n) if self.stage[i] != "joined"]
        # climbing: straight up over the take-off spots (every vehicle, the leader too, is in a column)
        climb = _min_pairwise(pos) if movers else math.inf
        # in transit: one follower per layer, the leader and joined followers at the formation altitude
        transit = (self.layer_step_m - 2.0 * LAYER_TOL_M) if movers else math.inf
        # descending and joined: over the slots (converging on them), each at its formation altitude, the
        # leader at its place: what the formation itself keeps
        at_slots = _min_pairwise([(*pos[0], self.altitude_m)]
                                 + [(*sl, a) for sl, a in zip(slots, self.formation_altitudes_m)])
        self.planned_m = {"climb": climb, "transit": transit, "descend": at_slots}
        worst = min(self.planned_m, key=self.planned_m.get)
        if self.planned_m[worst] < self.min_separation_m:
            why = {"climb": "two take-off spots are closer than the guard",
                   "transit": "the layer step leaves less than the guard",
                   "descend": "the formation's own slots are closer than the guard"}
            raise AssemblyUnsafe(f"no conflict-free assembly: planned separation {self.planned_m[worst]:.2f} m in "
                                 f"the {worst} stage < {self.min_separation_m:g} m guard ({why[worst]})")
        return dict(self.planned_m)

    # ---------------------------------------------------------------- flying it
    def update(self, altitudes_m: Sequence[float], slot_errors_m: Sequence[float], separation_m: float) -> list[str]:
        """Advance the stages from the followers' altitudes and slot errors; return what changed (events).

        ``separation_m``: the smallest 3-D distance between two vehicles this tick (kept per stage).
        """
        for i in range(self.n):
            st = self.stage[i]
            if separation_m < self.kept_m[st]:
                self.kept_m[st] = separation_m
        out = []
        climbing = [i for i in range(self.n) if self.stage[i] == "climb"]
        # each counts once it has been in its layer (noisy altitude estimates: all at one instant is luck)
        self._in_layer |= {i for i in climbing if abs(altitudes_m[i] - self.layers_m[i]) < LAYER_TOL_M}
        if climbing and all(i in self._in_layer for i in climbing):
            for i in climbing:
                self.stage[i] = "transit"
            out.append("every follower in its layer (" + ", ".join(
                f"{self.layers_m[i]:g} m" for i in climbing) + "): flying to the slots")
        for i in range(self.n):
            if (self.stage[i] == "transit" and slot_errors_m[i] < JOIN_RADIUS_M
                    and all(self.stage[j] == "joined" for j in range(i))):
                self.stage[i] = "descend"
            elif (self.stage[i] == "descend" and slot_errors_m[i] < JOIN_RADIUS_M
                  and abs(altitudes_m[i] - self.formation_altitudes_m[i]) < JOIN_ALT_TOL_M):
                self.stage[i] = "joined"
        return out

    def holds_spot(self, i: int) -> bool:
        """Follower ``i`` keeps its take-off spot (still climbing to its layer)."""
        return self.stage[i] == "climb"

    def altitude_for(self, i: int) -> float:
        """The altitude follower ``i`` flies at in its stage."""
        return self.layers_m[i] if self.stage[i] in ("climb", "transit") else self.formation_altitudes_m[i]

    @property
    def done(self) -> bool:
        return all(s == "joined" for s in self.stage)

    def kept_summary(self) -> str:
        """'climb 4.1 m, transit 2.6 m, descend 3.0 m' of the separation kept so far (stages flown)."""
        return ", ".join(f"{s} {d:.2f} m" for s, d in self.kept_m.items() if math.isfinite(d))


def _min_pairwise(points: Sequence[tuple[float, ...]]) -> float:
    return min((math.dist(a, b) for k, a in enumerate(points) for b in points[k + 1:]), default=math.inf)


def ic_lead_s(cfg: BridgeConfig, delta_max_m: float, z_max_m_s: float) -> float:
    """How long before engagement the run-up starts bringing in initial errors of norm up to
    ``delta_max_m`` (spacing) and ``z_max_m_s`` (velocity): ``cfg.runup_ic_s`` when set, else
    long enough that the slot's acceleration relative to the leader stays below half
    ``cfg.accel_max_m_s2`` (c1·delta/t² + c2·z/t, the quintic's peaks), between
    ``IC_LEAD_MIN_S`` and ``IC_LEAD_S``, and never longer than the run-up."""
    if cfg.runup_ic_s is not None:
        return cfg.runup_ic_s
    a = 0.5 * cfg.accel_max_m_s2
    c1, c2 = 5.7735, 3.9402  # max |hp''| = 10/sqrt(3), max |hv''| of the two quintics below
    d, z = abs(float(delta_max_m)), abs(float(z_max_m_s))
    t = (c2 * z + math.sqrt((c2 * z) ** 2 + 4.0 * a * c1 * d)) / (2.0 * a)
    return min(max(t, IC_LEAD_MIN_S), IC_LEAD_S, cfg.runup_s)


def slot_shift(delta0_m: Sequence[float], z0_m_s: Sequence[float], t_rel_s: float, runup_s: float,
               lead_s: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Shift of a follower's run-up slot from its nominal place, and the shift's rate, at ``t_rel_s``
    from engagement, so that it starts the formation at spacing error ``delta0_m`` and velocity
    error ``z0_m_s`` (spacing error = leader - follower - offset, velocity error = follower -
    leader, as in the paper; so the slot sits at -delta0 and moves at +z0).

    Until ``lead_s`` (at most the run-up; see :func:`ic_lead_s`) before engagement the slot is the
    nominal one: take-off, assembly and most of the run-up do not depend on the
    initial conditions, which lets a Monte Carlo share them
    (:func:`mavswarm.plan.run_plan`). Then one quintic carries the slot from
    rest to (-delta0, +z0) at t = 0 with zero relative acceleration at both ends,
    which the autopilot's velocity loop can follow. With no run-up the slot
    carries delta0 from the start (and no velocity error).
    """
    dx, dy = float(delta0_m[0]), float(delta0_m[1])
    zx, zy = float(z0_m_s[0]), float(z0_m_s[1])
    if runup_s <= 0.0:
        return (-dx, -dy), (0.0, 0.0)
    tl = min(lead_s, runup_s)
    if t_rel_s <= -tl:
        return (0.0, 0.0), (0.0, 0.0)
    if t_rel_s >= 0.0:
        return (-dx + zx * t_rel_s, -dy + zy * t_rel_s), (zx, zy)
    x = (t_rel_s + tl) / tl
    hp = x ** 3 * (10.0 - 15.0 * x + 6.0 * x * x)  # 0 -> 1, flat at both ends
    dhp = 30.0 * x * x * (1.0 - x) ** 2 / tl
    hv = tl * x ** 3 * (-4.0 + 7.0 * x - 3.0 * x * x)  # 0 -> 0, slope 0 -> 1, flat curvature at both ends
    dhv = x * x * (-12.0 + 28.0 * x - 15.0 * x * x)
    return (-dx * hp + zx * hv, -dy * hp + zy * hv), (-dx * dhp + zx * dhv, -dy * dhp + zy * dhv)


