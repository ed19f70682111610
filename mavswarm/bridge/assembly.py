"""Assembly and run-up: from where the vehicles took off to the formation's initial conditions.

**Assembly.** The leader hovers at the formation altitude over its take-off
spot; every follower must reach its slot (the leader's position minus its
offset) from wherever it took off, for any number of followers, in bounded
time and height, without two vehicles ever coming within the separation
guard. Straight joins at one altitude cross, and a join that translates while
it climbs can cross before the vehicles are apart in height (seen on
ArduCopter and PX4 SITL: two followers 0.95 m apart at 11.8 and 11.9 m). One
layer per follower, joined one by one (this module until issue 21) does not
scale: ten ArduCopter SITL vehicles climbed to nine layers from 25 to 49 m and
did not reach their slots within 120 s. The plan now has four parts:

1. **Assignment** (:func:`optimal_assignment`, done by the bridge at setup,
   before anything moves): which vehicle plays which slot, the assignment of
   least *total path length* (:func:`scipy.optimize.linear_sum_assignment` on
   the horizontal distances from take-off spots to slots). Its straight paths
   never cross: if two did, at X, swapping their slots would give paths no
   longer than the broken lines through X (the triangle inequality), strictly
   shorter unless all four points are on one line. (Squared distances, the
   other usual cost, do not have that property: spots (0, 0) and (-8, -0.9)
   to slots (10, 0) and (2, 0.1) cost 201 m² as they are and 329 m² swapped,
   and their paths cross at (1, 0). What the squared cost gives instead is
   separation for vehicles moving in lock-step along their paths, which
   speed-limited joins are not.) The vehicle then *is* that follower: its id,
   neighbours, gains, records and name.
2. **Layers and waves** (:meth:`AssemblyPlan.start`): every follower climbs
   over its take-off spot to one of at most :data:`MAX_LAYERS` transit layers
   (``layer_step_m`` apart above the highest formation altitude), flies
   straight to above its slot in that layer and, once every follower is over
   its slot, descends. Only followers in one layer can meet (the layers are
   a step apart in height, climbs and descents are over spots and slots, which
   are apart), so the layers are a colouring of the *conflict graph*: two
   followers conflict when, flying in one layer, they would come within the
   guard plus :data:`CONFLICT_MARGIN_M` at some instant of the timed plan
   (moving together, simulated; or one waiting over its spot or hovering over
   its slot while the other flies past). The colouring is greedy (most
   conflicts first). When three layers are not enough, the conflicting
   followers fly in **waves**, one after the other in time, still in at most
   three layers; a wave starts when every follower of the one before is over
   its slot. Only if no plan keeps the margin is one *relaxed* tried: two
   followers in a layer may then come as close as their take-off spots (or
   slots) already are, never below the guard. Followers that descend to
   different formation altitudes (``bridge.formation_layer_m``) descend lowest
   first, and one whose slot is near another's never descends from a higher
   layer through the other's.
3. **The check**, before anything moves: the whole plan is flown in a model of
   the bridge's own commands and the vehicles' response (velocity lag
   ``velocity_time_constant_s``, ``accel_max_m_s2``, ``speed_max_m_s``, the
   joins' ``runup_gain_1_s``, climb rate ``altitude_gain_1_s`` times the height
   error up to :data:`CLIMB_RATE_MAX_M_S`) on the bridge's tick, every
   vehicle's 3-D track at once (numpy), and the closest approach of every
   pair between ticks is computed. A plan below the guard is refused
   (:class:`AssemblyUnsafe`, naming the stage, the pair and why); so is one
   with take-off spots or slots closer than the guard. The bridge plans at
   setup, from the take-off spots, before arming (a refused plan takes nobody
   off); it logs the separation each phase keeps in the plan (``planned``)
   beside what it kept in flight (``kept``), and gives the assembly twice the
   planned time plus 30 s (at least 120 s).
4. **Flying it** (:meth:`AssemblyPlan.update`): the stages advance on what
   the telemetry says, in the plan's order (the plan's model runs the same
   sequencer): all climb; when every follower has been in its layer the first
   wave flies; when every follower of a wave has been over its slot the next
   wave flies; when all are over their slots they descend. Climbing and
   waiting, a follower holds its take-off spot. A follower that takes off
   within ``JOIN_RADIUS_M`` of its slot joins at once.

**Run-up** (:func:`slot_shift`, :func:`ic_lead_s`): the leader accelerates to
its target velocity while the followers track moving slots that put them at
the configured initial spacing and velocity errors at engagement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..config import BridgeConfig

__all__ = ["AssemblyPlan", "AssemblyUnsafe", "PlanDynamics", "optimal_assignment", "ic_lead_s", "slot_shift",
           "STAGGER_M", "MAX_LAYERS", "CONFLICT_MARGIN_M", "CLIMB_RATE_MAX_M_S", "JOIN_RADIUS_M", "LAYER_TOL_M",
           "IC_LEAD_S", "IC_LEAD_MIN_S"]

STAGGER_M = 3.0  # the step between transit layers (at least; see AssemblyPlan)
MAX_LAYERS = 3  # transit layers, whatever the number of followers
CONFLICT_MARGIN_M = 1.0  # two followers in one layer keep the guard plus this in the plan (tracking errors)
CLIMB_RATE_MAX_M_S = 2.0  # the bridge's climb and descent rate limit (Bridge._vd)
JOIN_RADIUS_M = 1.0  # a follower this close to its slot has reached it
LAYER_TOL_M = 0.5  # a follower this close to its layer's altitude is in it
JOIN_ALT_TOL_M = 0.3  # ... and this close to the formation altitude has descended
PLAN_MAX_S = 900.0  # a plan that does not complete in this long (in its model) is refused
_END_TOL_M = 0.05  # relaxed plans: "as close as at the spots or slots" allows this much less
IC_LEAD_S = 6.0  # the initial conditions enter the run-up at most this long before engagement (ic_lead_s)
IC_LEAD_MIN_S = 3.0  # ... and at least this long

# a follower's stage in the plan
CLIMB, WAIT, TRANSIT, ARRIVED, DESCEND, JOINED = range(6)
STAGE_NAMES = ("climb", "wait", "transit", "arrived", "descend", "joined")
PHASES = ("climb", "transit", "descend")  # the swarm's phases (planned and kept separation per phase)


class AssemblyUnsafe(Exception):
    """The take-off spots or the formation leave no conflict-free assembly above the separation guard."""


# --------------------------------------------------------------------------- assignment
def optimal_assignment(spots_m: Sequence[Sequence[float]], slots_m: Sequence[Sequence[float]]) -> list[int]:
    """Which follower plays which slot: ``result[j]`` is the index (into ``spots_m``) of the vehicle
    that flies to slot ``j``.

    The assignment of least total horizontal path length (the Hungarian method,
    :func:`scipy.optimize.linear_sum_assignment`): no two of its straight paths cross (see the module
    docstring), except in degenerate configurations with all four points on one line.
    """
    p = np.asarray(spots_m, float).reshape(-1, 2)
    s = np.asarray(slots_m, float).reshape(-1, 2)
    if len(p) != len(s):
        raise ValueError(f"optimal_assignment: {len(p)} take-off spots for {len(s)} slots")
    if not len(p):
        return []
    from scipy.optimize import linear_sum_assignment  # imported where used: keeps the CLI's start-up light

    cost = np.hypot(*(p[:, None, :] - s[None, :, :]).transpose(2, 0, 1))
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(p), int)
    out[cols] = rows
    return out.tolist()


# --------------------------------------------------------------------------- geometry
def _point_segment_m(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` to segments ``a``-``b`` (arrays (..., 2), broadcast)."""
    ab = b - a
    l2 = (ab * ab).sum(-1)
    t = np.clip(((p - a) * ab).sum(-1) / np.where(l2 > 0.0, l2, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _segment_segment_m(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Distance between segments ``a0``-``a1`` and ``b0``-``b1`` (arrays (..., 2), broadcast): 0 where they cross."""
    d = np.minimum(np.minimum(_point_segment_m(a0, b0, b1), _point_segment_m(a1, b0, b1)),
                   np.minimum(_point_segment_m(b0, a0, a1), _point_segment_m(b1, a0, a1)))
    ua, ub = a1 - a0, b1 - b0
    cross = ((_cross(ua, b0 - a0) * _cross(ua, b1 - a0) < 0.0) & (_cross(ub, a0 - b0) * _cross(ub, a1 - b0) < 0.0))
    return np.where(cross, 0.0, d)


def _closest_pair(points: np.ndarray) -> tuple[float, int, int]:
    """The smallest distance between two of ``points`` (N, D) and their indices."""
    if len(points) < 2:
        return math.inf, 0, 0
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    d[np.diag_indices(len(points))] = np.inf
    a, b = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(d[a, b]), int(min(a, b)), int(max(a, b))


def _track_minima(x: np.ndarray, elements: int = 1_500_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest approach of every pair of tracks ``x`` (T, N, D), the tracks straight between samples.

    Returns ``(per_step, pair, per_pair)``: for each interval k -> k + 1 the smallest distance between two
    tracks and the index of that pair (into ``np.triu_indices(N, 1)``), and for each pair (N, N) the
    smallest distance over the whole track (inf on the diagonal). Chunked in time (bounded memory).
    """
    t_n, n = x.shape[0], x.shape[1]
    iu, ju = np.triu_indices(n, 1)
    per_pair = np.full((n, n), np.inf)
    steps = max(t_n - 1, 0)
    per_step = np.full(steps, np.inf)
    pair = np.zeros(steps, int)
    if not len(iu) or not steps:
        return per_step, pair, per_pair
    chunk = max(1, elements // len(iu))
    best = np.full(len(iu), np.inf)  # squared distances until the end
    xs = [np.ascontiguousarray(x[..., c]) for c in range(x.shape[2])]
    for k0 in range(0, steps, chunk):
        k1 = min(steps, k0 + chunk)
        d = [xc[k0:k1 + 1][:, iu] - xc[k0:k1 + 1][:, ju] for xc in xs]  # per axis (b + 1, P)
        d0 = [q[:-1] for q in d]
        dd = [q[1:] - q[:-1] for q in d]
        den = sum(q * q for q in dd)
        s = np.clip(-sum(a * b for a, b in zip(d0, dd)) / np.where(den > 0.0, den, 1.0), 0.0, 1.0)
        m2 = sum((a + s * b) ** 2 for a, b in zip(d0, dd))  # (b, P)
        a = m2.argmin(axis=1)
        per_step[k0:k1] = m2[np.arange(k1 - k0), a]
        pair[k0:k1] = a
        np.minimum(best, m2.min(axis=0), out=best)
    per_step = np.sqrt(per_step)
    best = np.sqrt(best)
    per_pair[iu, ju] = best
    per_pair[ju, iu] = best
    return per_step, pair, per_pair


# --------------------------------------------------------------------------- the model the plan is flown in
@dataclass(frozen=True)
class PlanDynamics:
    """What the plan assumes of the bridge's assembly commands and of each vehicle's response.

    The commands are the bridge's: to a slot at ``min(speed_max, gain·d, sqrt(accel_max·d))`` towards it
    (``d`` its distance), a held spot at ``gain`` times the offset, the climb rate ``altitude_gain`` times
    the height error up to ``climb_rate_max``. The vehicle flies its set-point with a first-order lag
    ``tau_s`` and at most ``accel_max`` (as sitl_mock's ideal vehicle and, identified, the real autopilots).
    """

    dt_s: float = 0.05
    speed_max_m_s: float = 10.0
    accel_max_m_s2: float = 1.6
    gain_1_s: float = 0.8
    altitude_gain_1_s: float = 1.0
    climb_rate_max_m_s: float = CLIMB_RATE_MAX_M_S
    tau_s: float = 0.6

    @classmethod
    def of(cls, cfg: BridgeConfig) -> "PlanDynamics":
        return cls(1.0 / cfg.rate_hz, cfg.speed_max_m_s, cfg.accel_max_m_s2, cfg.runup_gain_1_s,
                   cfg.altitude_gain_1_s, CLIMB_RATE_MAX_M_S, max(cfg.velocity_time_constant_s, 1e-3))

    def join_m_s(self, err_m: np.ndarray) -> np.ndarray:
        """The set-points (N, 2) that fly to slots ``err_m`` (N, 2) away."""
        d = np.hypot(err_m[:, 0], err_m[:, 1])
        sp = np.minimum(np.minimum(self.speed_max_m_s, self.gain_1_s * d), np.sqrt(self.accel_max_m_s2 * d))
        return err_m * (sp / np.maximum(d, 1e-9))[:, None]


class _Model:
    """Every vehicle's position and velocity under :class:`PlanDynamics`, one tick at a time (vectorised)."""

    def __init__(self, dyn: PlanDynamics, p0_m: np.ndarray, z0_m: np.ndarray):
        self.dyn = dyn
        self.p = np.array(p0_m, float)
        self.v = np.zeros_like(self.p)
        self.z = np.array(z0_m, float)
        self.vz = np.zeros_like(self.z)
        self._alpha = 1.0 - math.exp(-dyn.dt_s / dyn.tau_s)
        self._lim = dyn.accel_max_m_s2 * dyn.dt_s

    def step(self, cmd_m_s: np.ndarray, climb_m_s: np.ndarray | float = 0.0) -> None:
        dt, a, lim = self.dyn.dt_s, self._alpha, self._lim
        dv = (cmd_m_s - self.v) * a
        h = np.hypot(dv[:, 0], dv[:, 1])
        self.v += dv * np.minimum(1.0, lim / np.maximum(h, 1e-12))[:, None]
        self.p += self.v * dt
        self.vz += np.clip((climb_m_s - self.vz) * a, -lim, lim)
        self.z += self.vz * dt


class _Sequencer:
    """The order of the assembly, the same in the plan's model and in flight.

    ``movers``, ``wave``, ``group`` per follower (wave and descent group numbered from 0 among the movers).
    :meth:`step` takes what is true now (in its layer, over its slot, at its formation altitude) and
    returns what changed: ``(what, k)`` or None.
    """

    def __init__(self, movers: np.ndarray, wave: np.ndarray, group: np.ndarray):
        self.movers = np.asarray(movers, bool)
        self.wave = np.asarray(wave, int)
        self.group = np.asarray(group, int)
        any_mover = bool(self.movers.any())
        self.n_waves = int(self.wave[self.movers].max()) + 1 if any_mover else 0
        self.n_groups = int(self.group[self.movers].max()) + 1 if any_mover else 0
        self.st = np.where(self.movers, CLIMB, JOINED)
        self.phase = "climb" if any_mover else "done"
        self.w = self.g = 0
        self._in_layer = np.zeros(len(self.movers), bool)  # each counts once it has been in its layer

    def step(self, in_layer: np.ndarray, at_slot: np.ndarray, at_alt: np.ndarray) -> tuple[str, int] | None:
        st = self.st
        if self.phase == "climb":
            self._in_layer |= in_layer & (st == CLIMB)
            if self._in_layer[self.movers].all():
                st[self.movers] = WAIT
                st[self.movers & (self.wave == 0)] = TRANSIT
                self.phase = "transit"
                return ("transit", 0)
        elif self.phase == "transit":
            st[(st == TRANSIT) & at_slot] = ARRIVED
            if not (st == TRANSIT).any():
                self.w += 1
                if self.w < self.n_waves:
                    st[(st == WAIT) & (self.wave == self.w)] = TRANSIT
                    return ("wave", self.w)
                self.phase = "descend"
                st[(st == ARRIVED) & (self.group == 0)] = DESCEND
                return ("descend", 0)
        elif self.phase == "descend":
            st[(st == DESCEND) & at_slot & at_alt] = JOINED
            if not (st == DESCEND).any():
                self.g += 1
                if self.g < self.n_groups:
                    st[(st == ARRIVED) & (self.group == self.g)] = DESCEND
                    return ("group", self.g)
                self.phase = "done"
                return ("done", 0)
        return None


# --------------------------------------------------------------------------- the plan
class AssemblyPlan:
    """The conflict-free assembly of ``n`` followers: layers, waves, the check, and the stages in flight.

    Parameters
    ----------
    n : int
        Followers (indices 0..n-1, in formation order; the leader is not in the plan).
    altitude_m : float
        The formation altitude (relative to home): the leader's, and where the followers start.
    min_separation_m : float
        The separation guard; the layer step is at least the guard plus both layers' tolerance.
    formation_altitudes_m : sequence of float, optional
        Where each follower flies in the formation (``bridge.formation_layer_m`` staggers them).
    cfg : BridgeConfig, optional
        The commands' and the vehicles' limits the plan is flown with (:class:`PlanDynamics`).
    names : sequence of str, optional
        The vehicles' names, leader first (for the refusals).
    """

    STAGES = STAGE_NAMES

    def __init__(self, n: int, altitude_m: float, min_separation_m: float,
                 formation_altitudes_m: Sequence[float] | None = None, cfg: BridgeConfig | None = None,
                 names: Sequence[str] | None = None):
        self.n = n
        self.altitude_m = float(altitude_m)  # the leader's
        #: where each follower flies in the formation (``bridge.formation_layer_m`` staggers them)
        self.formation_altitudes_m = ([self.altitude_m] * n if formation_altitudes_m is None
                                      else [float(a) for a in formation_altitudes_m])
        self.min_separation_m = float(min_separation_m)
        self.dynamics = PlanDynamics.of(cfg if cfg is not None else BridgeConfig())
        self.names = list(names) if names is not None else ["leader"] + [f"follower {i + 1}" for i in range(n)]
        self.layer_step_m = max(STAGGER_M, self.min_separation_m + 2.0 * LAYER_TOL_M + 0.5)
        top = max([self.altitude_m, *self.formation_altitudes_m])
        #: the transit layers' altitudes (at most MAX_LAYERS, whatever n)
        self.layers_m = [top + self.layer_step_m * (k + 1) for k in range(MAX_LAYERS)]
        self.layer = [-1] * n  # per follower: its transit layer (index into layers_m), -1: joins at once
        self.wave = [-1] * n  # per follower: its wave
        self.relaxed = False  # same-layer pairs as close as at their spots or slots (no margin) were needed
        self.spots_m: list[tuple[float, float]] = []  # where each follower took off (NE)
        self.slots_m: list[tuple[float, float]] = []
        self.leader_spot_m: tuple[float, float] | None = None
        self.planned_m: dict[str, float] = {}
        self.kept_m: dict[str, float] = {p: math.inf for p in PHASES}
        self.duration_s = math.nan  # the plan's, in its model
        #: the plan's model: time (T,) and every vehicle's track (T, n + 1, 3: north, east, altitude)
        self.track_t_s: np.ndarray | None = None
        self.track_m: np.ndarray | None = None
        self._seq: _Sequencer | None = None
        self._layer_alt = np.full(n, math.nan)

    # ---------------------------------------------------------------- planning
    def start(self, positions_m: Sequence[Sequence[float]], slots_m: Sequence[Sequence[float]],
              altitudes_m: Sequence[float] | None = None) -> dict[str, float]:
        """Fix the plan from every vehicle's NE position (leader first) and the followers' slots.

        ``altitudes_m``: where each vehicle is now (leader first; default: all at ``altitude_m``, the
        take-off's). Returns the planned separation per phase (m); raises :class:`AssemblyUnsafe` when no
        plan keeps the separation guard.
        """
        n, guard = self.n, self.min_separation_m
        p = np.array([[float(q[0]), float(q[1])] for q in positions_m], float).reshape(-1, 2)
        s = np.array([[float(q[0]), float(q[1])] for q in slots_m], float).reshape(-1, 2)
        if len(p) != n + 1 or len(s) != n:
            raise ValueError(f"AssemblyPlan.start: expected {n + 1} positions and {n} slots, got {len(p)}, {len(s)}")
        z0 = np.full(n + 1, self.altitude_m)
        if altitudes_m is not None:
            z = np.asarray(altitudes_m, float)
            z0 = np.where(np.isfinite(z), z, z0)
        f_alt = np.asarray(self.formation_altitudes_m, float)
        self.spots_m = [(float(a), float(b)) for a, b in p[1:]]
        self.slots_m = [(float(a), float(b)) for a, b in s]
        self.leader_spot_m = (float(p[0, 0]), float(p[0, 1]))
        # what no plan changes: climbing over the take-off spots, and the formation itself
        d, a, b = _closest_pair(p)
        if d < guard:
            self._refuse("climb", d, "two take-off spots are closer than the guard", a, b)
        d, a, b = _closest_pair(np.vstack([[*p[0], self.altitude_m], np.column_stack([s, f_alt])]))
        if d < guard:
            self._refuse("descend", d, "the formation's own slots are closer than the guard", a, b)
        movers = np.hypot(s[:, 0] - p[1:, 0], s[:, 1] - p[1:, 1]) >= JOIN_RADIUS_M
        group = np.unique(np.round(f_alt, 3), return_inverse=True)[1].reshape(-1).astype(int)
        if movers.any():  # descend lowest first; numbered among the movers
            group = np.searchsorted(np.unique(group[movers]), group)
        else:  # nobody moves: nothing to plan
            self.layer, self.wave, self.planned_m, self.duration_s = [-1] * n, [-1] * n, {}, 0.0
            self._seq = _Sequencer(movers, np.zeros(n, int), np.zeros(n, int))
            return {}
        failure = ""
        for relaxed in (False, True):
            candidates = self._placements(p[1:], s, movers, f_alt, relaxed)
            if not candidates:
                failure = failure or (
                    f"no conflict-free assembly: the followers' paths pass too close to one another, their "
                    f"take-off spots or their slots (the {guard:g} m guard + {CONFLICT_MARGIN_M:g} m) for "
                    f"{MAX_LAYERS} layers in any order of waves")
            for wave, layer in candidates:
                try:
                    planned = self._fly(p, z0, s, movers, wave, layer, group)
                except AssemblyUnsafe as exc:
                    failure = str(exc)
                    continue
                self.relaxed = relaxed
                self.layer, self.wave = layer.tolist(), wave.tolist()
                self.planned_m = planned
                self._layer_alt = np.array([self.layers_m[k] if k >= 0 else math.nan for k in layer])
                self._seq = _Sequencer(movers, wave, group)
                return dict(planned)
        raise AssemblyUnsafe(failure)

    def _refuse(self, phase: str, d: float, why: str, a: int, b: int, at: str = "") -> None:
        raise AssemblyUnsafe(f"no conflict-free assembly: planned separation {d:.2f} m in the {phase} stage < "
                             f"{self.min_separation_m:g} m guard ({why}: {self.names[a]}-{self.names[b]}{at})")

    def _same_layer_conflicts(self, spots: np.ndarray, slots: np.ndarray, relaxed: bool
                              ) -> tuple[np.ndarray, np.ndarray]:
        """Which movers may not share a layer: ``(same_wave, before)`` (m, m) bool.

        ``same_wave[i, j]``: flown together (one wave) they come within the guard plus the margin at some
        instant (the model, every tick). ``before[e, l]``: with ``e`` in an earlier wave, ``e``'s path
        passes ``l`` waiting over its spot, or ``l``'s passes ``e`` over the last ``JOIN_RADIUS_M`` to its
        slot (the next wave starts there), within the guard plus the margin. ``relaxed``: pairs whose
        spots (or slots) are closer than that may be as close as there (the take-off and the formation
        keep that much anyway).
        """
        dyn, m = self.dynamics, len(spots)
        thr = self.min_separation_m + CONFLICT_MARGIN_M
        model = _Model(dyn, spots, np.zeros(m))
        track = [model.p.copy()]
        for _ in range(int(PLAN_MAX_S / dyn.dt_s)):
            model.step(dyn.join_m_s(slots - model.p))
            track.append(model.p.copy())
            if (np.hypot(*(slots - model.p).T) < 0.02).all() and (np.hypot(*model.v.T) < 0.02).all():
                break
        _, _, together = _track_minima(np.array(track))
        d_spot = np.linalg.norm(spots[:, None] - spots[None, :], axis=-1)
        d_slot = np.linalg.norm(slots[:, None] - slots[None, :], axis=-1)
        if relaxed:
            thr_same = np.minimum(thr, np.maximum(self.min_separation_m,
                                                  np.minimum(d_spot, d_slot) - _END_TOL_M))
            thr_spot = np.minimum(thr, np.maximum(self.min_separation_m, d_spot - _END_TOL_M))
            thr_slot = np.minimum(thr, np.maximum(self.min_separation_m, d_slot - _END_TOL_M))
        else:
            thr_same = thr_spot = thr_slot = np.full((m, m), thr)
        same_wave = together < thr_same
        u = slots - spots
        u = u / np.maximum(np.hypot(*u.T), 1e-9)[:, None]
        end0 = slots - JOIN_RADIUS_M * u  # where a follower may still be when the next wave starts
        passes_spot = _point_segment_m(spots[None, :], spots[:, None], slots[:, None])  # [e, l]: e's path, l's spot
        passes_end = _segment_segment_m(spots[None, :], slots[None, :], end0[:, None], slots[:, None])  # [e, l]
        before = (passes_spot < thr_spot) | (passes_end < thr_slot)
        np.fill_diagonal(same_wave, False)
        np.fill_diagonal(before, False)
        return same_wave, before

    def _placements(self, spots: np.ndarray, slots: np.ndarray, movers: np.ndarray, f_alt: np.ndarray,
                    relaxed: bool):
        """Candidate (wave, layer) per follower, fewest waves, then fewest layers first (greedy colourings)."""
        mv = np.flatnonzero(movers)
        if not len(mv):
            return []
        same_wave, before = self._same_layer_conflicts(spots[mv], slots[mv], relaxed)
        thr = self.min_separation_m + CONFLICT_MARGIN_M
        # descents: one that descends first (lower formation altitude) never from a higher layer past another
        # whose slot is near its own (that one hovers in its layer meanwhile)
        near = np.linalg.norm(slots[mv][:, None] - slots[mv][None, :], axis=-1) < thr
        fa = f_alt[mv]
        lower = near & (fa[:, None] < fa[None, :] - 1e-3)  # [i, j]: i descends before j: layer[i] <= layer[j]
        length = np.hypot(*(slots[mv] - spots[mv]).T)
        degree = same_wave.sum(1) + before.sum(1) + before.sum(0)
        orders = [np.lexsort((-length, -degree)), np.argsort(-length, kind="stable"), np.arange(len(mv))]
        found = {}
        for order in orders:
            got = _greedy(order, same_wave, before, lower)
            if got is not None:
                w, lay = got
                key = (int(w.max()) + 1, len(set(lay.tolist())))
                found.setdefault(key, (w, lay))
        out = []
        for key in sorted(found):
            w, lay = found[key]
            wave = np.full(self.n, -1)
            layer = np.full(self.n, -1)
            wave[mv], layer[mv] = w, lay
            out.append((wave, layer))
        return out

    def _fly(self, p: np.ndarray, z0: np.ndarray, s: np.ndarray, movers: np.ndarray, wave: np.ndarray,
             layer: np.ndarray, group: np.ndarray) -> dict[str, float]:
        """Fly the plan in its model (every vehicle, every tick); the planned separation per phase, or raise."""
        dyn, n = self.dynamics, self.n
        seq = _Sequencer(movers, wave, group)
        lay_alt = np.array([self.layers_m[k] if k >= 0 else math.nan for k in layer])
        f_alt = np.asarray(self.formation_altitudes_m, float)
        model = _Model(dyn, p, z0)
        spot = p.copy()
        slot = np.vstack([p[:1], s])  # the leader's "slot" is its spot
        track = [np.column_stack([model.p, model.z])]
        phases: list[int] = []
        steps = int(PLAN_MAX_S / dyn.dt_s)
        for _ in range(steps):
            f = model.p[1:]
            in_layer = np.abs(model.z[1:] - lay_alt) < LAYER_TOL_M
            at_slot = np.hypot(*(s - f).T) < JOIN_RADIUS_M
            at_alt = np.abs(model.z[1:] - f_alt) < JOIN_ALT_TOL_M
            seq.step(in_layer, at_slot, at_alt)
            if seq.phase == "done":
                break
            phases.append(PHASES.index(seq.phase))
            hold = np.concatenate([[True], seq.st <= WAIT])
            cmd = np.where(hold[:, None], dyn.gain_1_s * (spot - model.p), dyn.join_m_s(slot - model.p))
            sp = np.hypot(*cmd.T)
            cmd *= np.minimum(1.0, dyn.speed_max_m_s / np.maximum(sp, 1e-12))[:, None]
            target = np.concatenate([[self.altitude_m], np.where(seq.st <= ARRIVED, lay_alt, f_alt)])
            climb = np.clip(dyn.altitude_gain_1_s * (target - model.z), -dyn.climb_rate_max_m_s,
                            dyn.climb_rate_max_m_s)
            model.step(cmd, climb)
            track.append(np.column_stack([model.p, model.z]))
        else:
            raise AssemblyUnsafe(f"no conflict-free assembly: the plan does not complete within {PLAN_MAX_S:g} s "
                                 f"(in its model; stuck in its {seq.phase} phase)")
        x = np.array(track)
        per_step, pair, _ = _track_minima(x)
        ph = np.array(phases, int)
        iu, ju = np.triu_indices(n + 1, 1)
        planned = {}
        for k, name in enumerate(PHASES):
            sel = np.flatnonzero(ph == k)
            if len(sel):
                j = sel[int(np.argmin(per_step[sel]))]
                planned[name] = float(per_step[j])
                if per_step[j] < self.min_separation_m:
                    why = {"climb": "climbing over the take-off spots", "transit": "in the transit layers",
                           "descend": "descending over the slots"}[name]
                    self._refuse(name, float(per_step[j]), why, int(iu[pair[j]]), int(ju[pair[j]]),
                                 f", {j * dyn.dt_s:.1f} s into the plan")
        self.duration_s = len(phases) * dyn.dt_s
        self.track_t_s = np.arange(len(x)) * dyn.dt_s
        self.track_m = x
        return planned

    # ---------------------------------------------------------------- flying it
    @property
    def started(self) -> bool:
        return self._seq is not None

    @property
    def stage(self) -> list[str]:
        """Each follower's stage (``STAGES``)."""
        if self._seq is None:
            return ["climb"] * self.n
        return [STAGE_NAMES[k] for k in self._seq.st]

    @property
    def phase(self) -> str:
        """The swarm's phase: climb, transit, descend, done."""
        return "climb" if self._seq is None else self._seq.phase

    @property
    def n_waves(self) -> int:
        return 0 if self._seq is None else self._seq.n_waves

    @property
    def layers_used_m(self) -> list[float]:
        """The transit layers the plan flies (altitudes, lowest first)."""
        return [self.layers_m[k] for k in sorted({k for k in self.layer if k >= 0})]

    def update(self, altitudes_m: Sequence[float], slot_errors_m: Sequence[float], separation_m: float) -> list[str]:
        """Advance the stages from the followers' altitudes and slot errors; return what changed (events).

        ``separation_m``: the smallest 3-D distance between two vehicles this tick (kept per phase).
        """
        seq = self._seq
        if seq is None or seq.phase == "done":
            return []
        if separation_m < self.kept_m[seq.phase]:
            self.kept_m[seq.phase] = separation_m
        alt = np.asarray(altitudes_m, float)
        err = np.asarray(slot_errors_m, float)
        with np.errstate(invalid="ignore"):
            got = seq.step(np.abs(alt - self._layer_alt) < LAYER_TOL_M, err < JOIN_RADIUS_M,
                           np.abs(alt - np.asarray(self.formation_altitudes_m)) < JOIN_ALT_TOL_M)
        return [] if got is None or got[0] == "done" else [self._describe(*got)]

    def _describe(self, what: str, k: int) -> str:
        seq = self._seq
        waves = f" (wave 1 of {seq.n_waves})" if seq.n_waves > 1 else ""
        if what == "transit":
            used = ", ".join(f"{alt:g} m: {sum(1 for x in self.layer if x == j)}"
                             for j, alt in enumerate(self.layers_m) if j in self.layer)
            return f"every follower in its layer ({used}): flying to the slots{waves}"
        if what == "wave":
            return f"wave {k} of {seq.n_waves} over its slots: wave {k + 1} flying to the slots"
        alt = [a for i, a in enumerate(self.formation_altitudes_m) if seq.group[i] == k and seq.movers[i]]
        if what == "descend":
            first = f" (to {alt[0]:g} m first, 1 of {seq.n_groups})" if seq.n_groups > 1 else ""
            return f"every follower over its slot: descending{first}"
        return f"descending to {alt[0]:g} m ({k + 1} of {seq.n_groups})"

    def holds_spot(self, i: int) -> bool:
        """Follower ``i`` keeps its take-off spot (climbing to its layer, or waiting there for its wave)."""
        return self._seq is None or self._seq.st[i] <= WAIT

    def altitude_for(self, i: int) -> float:
        """The altitude follower ``i`` flies at in its stage."""
        if self._seq is not None and self._seq.st[i] <= ARRIVED:
            return float(self._layer_alt[i])
        return self.formation_altitudes_m[i]

    def transit_altitude_m(self, i: int) -> float:
        """The layer follower ``i`` flies its join in (the lowest for one that joins at once)."""
        k = self.layer[i] if self.layer and self.layer[i] >= 0 else 0
        return self.layers_m[k]

    @property
    def done(self) -> bool:
        return self._seq is not None and self._seq.phase == "done"

    def kept_summary(self) -> str:
        """'climb 4.1 m, transit 2.6 m, descend 3.0 m' of the separation kept so far (phases flown)."""
        return ", ".join(f"{s} {d:.2f} m" for s, d in self.kept_m.items() if math.isfinite(d))

    def planned_summary(self) -> str:
        """'climb 4.1 m, transit 2.6 m, descend 3.0 m' of the separation the plan keeps."""
        return ", ".join(f"{s} {d:.2f} m" for s, d in self.planned_m.items() if math.isfinite(d))


def _greedy(order: np.ndarray, same_wave: np.ndarray, before: np.ndarray, lower: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray] | None:
    """Place each mover, in ``order``, in the first (wave, layer) where it conflicts with nobody placed:
    waves from the first, layers from the lowest (a greedy colouring that overflows into waves).

    A new last wave is as good as any later one, so a mover that fits in none of the waves so far nor a
    new one fits nowhere: None.
    """
    m = len(order)
    wave = np.full(m, -1)
    layer = np.full(m, -1)
    for i in order:
        placed = wave >= 0
        top = int(wave[placed].max()) if placed.any() else -1
        spot = None
        for w in range(top + 2):
            for k in range(MAX_LAYERS):
                same = placed & (layer == k)
                if (same & (wave == w) & same_wave[i]).any():
                    continue
                if (same & (wave < w) & before[:, i]).any() or (same & (wave > w) & before[i, :]).any():
                    continue
                if (placed & lower[i] & (layer < k)).any() or (placed & lower[:, i] & (layer > k)).any():
                    continue
                spot = (w, k)
                break
            if spot is not None:
                break
        if spot is None:
            return None
        wave[i], layer[i] = spot
    return wave, layer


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


