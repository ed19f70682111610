"""An assembly that scales (issue 21, point 2): 30 vehicles from random take-off spots to a grid, V, line or ring.

The followers are assigned to slots by least total path (no two paths cross), climb over their spots to
at most three transit layers, fly straight to their slots (in waves when three layers are not enough) and
descend; the plan is checked, in a model of the bridge's commands and the vehicles' response, before
anything moves. Flown here in memory on sitl_mock's ideal vehicles on the virtual clock (the mock's
calibration does not matter to the plan's logic); the formations' slots are built by hand.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from mavswarm.bridge import AssemblyPlan, AssemblyUnsafe, Bridge
from mavswarm.bridge.assembly import MAX_LAYERS, optimal_assignment
from mavswarm.clock import VirtualClock
from mavswarm.config import Follower
from mavswarm.vehicle import MemoryTransport, Vehicle
from sitl_mock import Fleet, MockConfig
from sitl_mock import VirtualClock as MockClock
from test_bridge import mock_scenario

N_VEHICLES = 30  # the leader and 29 followers
SPACING_M = 4.0


# ------------------------------------------------------------------ formations and fields, by hand
def slots_m(shape: str, n: int, s: float) -> np.ndarray:
    """Follower minus leader (north, east) of ``n`` followers ``s`` apart, the leader at the origin."""
    k = np.arange(n)
    if shape == "line":  # single file behind the leader
        return np.column_stack([-(k + 1) * s, np.zeros(n)])
    if shape == "v":  # 30-degree arms, alternating right and left
        j = k // 2 + 1
        side = np.where(k % 2 == 0, 1.0, -1.0)
        return np.column_stack([-j * s * math.cos(math.radians(30)), side * j * s * math.sin(math.radians(30))])
    if shape == "ring":  # around the leader, no two closer than s
        r = max(s, s / (2 * math.sin(math.pi / n)))
        a = math.pi + 2 * math.pi * k / n
        return np.column_stack([r * np.cos(a), r * np.sin(a)])
    if shape == "grid":  # ceil(sqrt(n + 1)) columns, the leader in the front row's middle
        c = math.ceil(math.sqrt(n + 1))
        q = np.arange(n + 1)
        pts = np.column_stack([-(q // c) * s, (q % c - (c - 1) // 2) * s])
        lead = (c - 1) // 2
        return np.delete(pts, lead, axis=0) - pts[lead]
    raise ValueError(shape)


def scenario_with_slots(rel_m: np.ndarray, **bridge):
    """configs/mock.yaml with explicit followers (ids 2, 3, ...) at ``rel_m``, each listening to its nearest; at one
    height unless ``formation_layer_m`` says otherwise (mock.yaml staggers the paper's 1.41-m triangle)."""
    bridge.setdefault("formation_layer_m", 0.0)
    sc = mock_scenario(**bridge)
    g = sc.formation.followers[0]
    ids = list(range(2, 2 + len(rel_m)))
    d = np.linalg.norm(rel_m[:, None] - rel_m[None, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    fs = tuple(Follower(ids[i], (-float(rel_m[i, 0]), -float(rel_m[i, 1])), g.gains_x, g.gains_y,
                        (ids[int(np.argmin(d[i]))],)) for i in range(len(rel_m)))
    return dataclasses.replace(
        sc, formation=dataclasses.replace(sc.formation, followers=fs, shape=None),
        simulation=dataclasses.replace(sc.simulation, initial_conditions=()))


def random_spots(seed: int, count: int = N_VEHICLES, half_m: float = 25.0, apart_m: float = 2.0) -> np.ndarray:
    """Take-off spots uniform in a square, pairwise at least ``apart_m`` (twice the 1 m guard); the leader's first."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < count:
        q = rng.uniform(-half_m, half_m, 2)
        if all(np.hypot(*(q - r)) >= apart_m for r in out):
            out.append(q)
    spots = np.array(out)
    return spots - spots[0]


def paths_cross(a0, a1, b0, b1) -> bool:
    """Do segments a0-a1 and b0-b1 properly cross (an independent orientation test)?"""
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
    return (orient(a0, a1, b0) * orient(a0, a1, b1) < 0) and (orient(b0, b1, a0) * orient(b0, b1, a1) < 0)


def crossings(spots: np.ndarray, slots: np.ndarray, vehicle_of_slot) -> int:
    return sum(paths_cross(spots[vehicle_of_slot[i]], slots[i], spots[vehicle_of_slot[j]], slots[j])
               for i in range(len(slots)) for j in range(i + 1, len(slots)))


# ------------------------------------------------------------------ flying a swarm in memory
class PacketIndex:
    """A tap that records which system id each bridge index's frames come from."""

    def __init__(self):
        self.sysids: dict[int, set] = {}

    def on_tick(self, record):
        pass

    def on_event(self, t_s, text):
        if text.startswith("assignment"):  # from here on the bridge's indices are the followers played
            self.sysids.clear()

    def on_packet(self, k, raw):
        self.sysids.setdefault(k, set()).add(raw[5] if raw[0] == 0xFD else raw[3])


def fly_assembly(sc, spots: np.ndarray, tmp_path, taps=()):
    """Set up and fly ``sc`` on ideal mock vehicles taking off at ``spots`` until assembled (then stop).

    Returns (summary, bridge, fleet, true minimum 3-D separation during the assembly, wall seconds).
    """
    t0 = time.perf_counter()
    fleet = Fleet(count=len(spots), personality="ardupilot", clock=MockClock(), config=MockConfig(ideal=True),
                  homes_ned_m=[(float(n), float(e), 0.0) for n, e in spots])
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    names = ["leader"] + [f"follower{f.id}" for f in sc.formation.followers]
    vs = [Vehicle(names[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1)
          for i in range(len(spots))]
    box: dict = {}
    bridge = Bridge(sc, vs, clock, log_dir=tmp_path, taps=taps,
                    stop_requested=lambda: math.isfinite(box["bridge"].t_engage_s))  # stop once assembled
    box["bridge"] = bridge
    homes = np.column_stack([spots, np.zeros(len(spots))])
    iu = np.triu_indices(len(spots), 1)
    true_min = [math.inf]

    def hook(_dt):  # the true separation (the mock's own positions), not only what telemetry said
        if math.isinf(bridge.t_engage_s):
            p = homes + np.array([v.position_ned_m for v in fleet.vehicles])
            d = np.linalg.norm(p[:, None] - p[None, :], axis=-1)[iu].min()
            true_min[0] = min(true_min[0], float(d))

    clock.on_advance(hook)
    failed = bridge.try_setup()
    summary = bridge.summary if failed is not None else bridge.run(5.0)
    return summary, bridge, fleet, true_min[0], time.perf_counter() - t0


def event(summary, prefix):
    return next(((t, e) for t, e in summary.events if e.startswith(prefix)), (None, None))


# ------------------------------------------------------------------ the assignment
def test_the_least_total_path_assignment_has_no_crossing_paths():
    for seed in range(20):
        spots = random_spots(seed)[1:]
        for shape in ("grid", "v", "line", "ring"):
            slots = slots_m(shape, len(spots), SPACING_M)
            a = optimal_assignment(spots, slots)
            assert sorted(a) == list(range(len(spots)))
            assert crossings(spots, slots, a) == 0, (seed, shape)
            # ... and no pairwise swap shortens it (what rules crossings out)
            length = np.hypot(*(spots[a] - slots).T)
            i, j = np.triu_indices(len(a), 1)
            swapped = np.hypot(*(spots[np.array(a)[j]] - slots[i]).T) + np.hypot(*(spots[np.array(a)[i]] - slots[j]).T)
            assert (swapped >= length[i] + length[j] - 1e-9).all()
    # a configured order whose paths cross is uncrossed
    spots = np.array([(-6.0, -2.0), (-2.0, -7.0)])
    slots = np.array([(-3.0, -4.0), (-4.0, -3.0)])
    assert crossings(spots, slots, [0, 1]) == 1 and optimal_assignment(spots, slots) == [1, 0]


def test_squared_distances_would_not_do():
    """Why the cost is the path length: the least *squared* distance assignment can cross (the docstring's
    example), the least total length cannot."""
    from scipy.optimize import linear_sum_assignment

    spots = np.array([(0.0, 0.0), (-8.0, -0.9)])
    slots = np.array([(10.0, 0.0), (2.0, 0.1)])
    sq = ((spots[:, None] - slots[None, :]) ** 2).sum(-1)
    rows, cols = linear_sum_assignment(sq)
    by_squares = list(rows[np.argsort(cols)])
    assert by_squares == [0, 1] and crossings(spots, slots, by_squares) == 1
    assert optimal_assignment(spots, slots) == [1, 0] and crossings(spots, slots, [1, 0]) == 0


# ------------------------------------------------------------------ the plan
def plan_for(shape, seed, **kw):
    spots = random_spots(seed, **kw)
    slots = spots[0] + slots_m(shape, len(spots) - 1, SPACING_M)
    a = optimal_assignment(spots[1:], slots)
    positions = np.vstack([spots[:1], spots[1:][a]])
    plan = AssemblyPlan(len(slots), 10.0, 1.0, cfg=mock_scenario(formation_layer_m=0.0).bridge)
    return plan, positions, slots


@pytest.mark.parametrize("shape", ["grid", "v", "line", "ring"])
def test_the_plan_keeps_the_guard_in_at_most_three_layers(shape):
    for seed in range(4):
        plan, positions, slots = plan_for(shape, seed)
        planned = plan.start(positions, slots)
        assert 1 <= len(plan.layers_used_m) <= MAX_LAYERS
        assert min(planned.values()) >= 1.0
        # the plan's own tracks: nobody closer than the guard at any tick, every vehicle at most 3 layers high
        x = plan.track_m
        d = np.linalg.norm(x[:, :, None] - x[:, None, :], axis=-1)
        d[:, np.arange(x.shape[1]), np.arange(x.shape[1])] = np.inf
        assert d.min() >= 1.0 - 1e-9
        assert x[:, :, 2].max() <= max(plan.layers_m) + 0.5
        assert plan.duration_s < 90.0, plan.duration_s


def test_followers_fly_in_waves_when_three_layers_are_not_enough(tmp_path):
    """Take-off spots in a tight cluster, the slots of a line across it: more conflicts than three layers can
    separate, so some followers wait over their spots for others to pass (still at most three layers, still
    safe), in the plan and in flight."""
    found = None
    rel = np.column_stack([np.full(15, 3.0), np.linspace(-12, 12, 15)])  # a line across, 1.7 m apart
    for seed in range(40):
        spots = random_spots(seed, count=16, half_m=5.0, apart_m=1.6)
        slots = spots[0] + rel
        a = optimal_assignment(spots[1:], slots)
        plan = AssemblyPlan(15, 10.0, 1.0, cfg=mock_scenario(formation_layer_m=0.0).bridge)
        try:
            plan.start(np.vstack([spots[:1], spots[1:][a]]), slots)
        except AssemblyUnsafe:
            continue
        if plan.n_waves > 1:
            found = plan
            break
    assert found is not None
    assert len(found.layers_used_m) <= MAX_LAYERS and min(found.planned_m.values()) >= 1.0
    assert sorted({w for w in found.wave if w >= 0}) == list(range(found.n_waves))
    x = found.track_m
    d = np.linalg.norm(x[:, :, None] - x[:, None, :], axis=-1)
    d[:, np.arange(x.shape[1]), np.arange(x.shape[1])] = np.inf
    assert d.min() >= 1.0 - 1e-9
    # flown: the same plan (the bridge assigns the same slots from the same spots), wave after wave
    summary, bridge, _, true_min, _ = fly_assembly(scenario_with_slots(rel), spots, tmp_path)
    assert summary.outcome == "interrupted", summary.outcome
    assert bridge.assembly.wave == found.wave and bridge.assembly.layer == found.layer
    t = [t for t, e in summary.events if e.startswith(("assembly: every follower in its layer",
                                                        "assembly: wave", "assembly: every follower over"))]
    assert len(t) == found.n_waves + 1 and t == sorted(t)
    assert summary.min_separation_m >= 1.0 and true_min >= 1.0


def test_an_unsafe_plan_is_refused_with_the_reason():
    plan, positions, slots = plan_for("grid", 0)
    too_close = positions.copy()
    too_close[7] = too_close[3] + (0.4, 0.3)  # two take-off spots 0.5 m apart
    with pytest.raises(AssemblyUnsafe, match=r"planned separation 0\.50 m in the climb stage < 1 m guard "
                                             r"\(two take-off spots are closer than the guard: follower 3-follower 7"):
        AssemblyPlan(len(slots), 10.0, 1.0).start(too_close, slots)
    bad_slots = slots.copy()
    bad_slots[5] = bad_slots[4] + (0.6, 0.0)
    with pytest.raises(AssemblyUnsafe, match=r"0\.60 m in the descend stage < 1 m guard \(the formation's own "
                                             r"slots are closer than the guard"):
        AssemblyPlan(len(slots), 10.0, 1.0).start(positions, bad_slots)
    # four followers in one lane (0.6 m apart across it), each taking off behind the next and landing ahead
    # of it: in one layer any two meet, whether together (one overtakes the other) or one after the other
    # (the first passes the second's spot, or the second the first's slot). Three layers separate three,
    # not four.
    k = np.arange(4)
    spots4 = np.column_stack([3.0 * k, 0.6 * k])  # 3.06 m apart
    slots4 = np.column_stack([40.0 - 2.0 * k, 0.6 * k])  # 2.09 m apart
    assert optimal_assignment(spots4, slots4) == [0, 1, 2, 3]
    leader = [[0.0, -20.0]]
    plan3 = AssemblyPlan(3, 10.0, 1.0)
    plan3.start(np.vstack([leader, spots4[:3]]), slots4[:3])
    assert sorted(plan3.layer) == [0, 1, 2] and plan3.n_waves == 1
    with pytest.raises(AssemblyUnsafe, match=r"no conflict-free assembly: the followers' paths pass too close .* "
                                             r"for 3 layers in any order of waves"):
        AssemblyPlan(4, 10.0, 1.0).start(np.vstack([leader, spots4]), slots4)


# ------------------------------------------------------------------ flown: 30 vehicles in memory
@pytest.mark.parametrize("shape,seed", [("grid", 0), ("v", 1), ("line", 2), ("ring", 3)])
def test_thirty_vehicles_assemble_from_random_spots(shape, seed, tmp_path):
    spots = random_spots(seed)
    sc = scenario_with_slots(slots_m(shape, N_VEHICLES - 1, SPACING_M))
    summary, bridge, fleet, true_min, wall_s = fly_assembly(sc, spots, tmp_path)
    guard = sc.bridge.min_separation_m
    events = [e for _, e in summary.events]
    assert summary.outcome == "interrupted", summary.outcome  # stopped once assembled (fly_assembly)
    assert not any("minimum separation" in e for e in events)  # the guard never tripped
    assert summary.min_separation_m >= guard and true_min >= guard, (summary.min_separation_m, true_min)
    plan = bridge.assembly
    assert 1 <= len(plan.layers_used_m) <= MAX_LAYERS
    alts = [v.state.relative_alt_m for v in bridge.vehicles]
    assert max(alts) < max(plan.layers_m) + 1.0
    # assembled, in bounded time: within the limit the bridge gave it and not much beyond the plan
    t_plan, planned = event(summary, "assembly: followers climb to their layers")
    t_alt, _ = event(summary, "all at altitude")
    t_done, kept = event(summary, "assembled at hover")
    assert t_done is not None and t_done - t_alt <= bridge._assembly_limit_s()
    assert t_done - t_alt <= 1.5 * plan.duration_s + 15.0, (t_done - t_alt, plan.duration_s)
    assert "planned separation climb" in planned and "(guard 1 m)" in planned
    kept_m = [float(x.split()[1]) for x in kept.split("kept: ")[1].split(")")[0].split(", ")]
    assert min(kept_m) >= guard
    # the assignment has no crossing paths, and every vehicle is the follower it plays
    slots = spots[0] + slots_m(shape, N_VEHICLES - 1, SPACING_M)
    assert crossings(spots[1:], slots, bridge.assignment) == 0
    assert bridge.assignment == optimal_assignment(spots[1:], slots)
    for j, v in enumerate(bridge.vehicles[1:]):
        assert v.target_system == bridge.assignment[j] + 2 and v.name == f"follower{j + 2}"
    _, assigned = event(summary, "assignment")
    assert f"vehicle sysid {bridge.assignment[0] + 2} -> follower2" in assigned
    # each at its slot at the formation altitude
    lead = np.array(bridge.vehicles[0].state.pos_ned_m[:2])
    err = [np.hypot(*(lead - np.array(o) - np.array(v.state.pos_ned_m[:2])))
           for o, v in zip(bridge._offsets, bridge.vehicles[1:])]
    assert max(err) < 1.0
    assert all(abs(a - 10.0) < 0.5 for a in alts)
    assert wall_s < 30.0, wall_s


def test_the_records_name_each_vehicle_as_the_follower_it_plays(tmp_path):
    """The assignment permutes the vehicles before anything moves: guards, links, taps and records follow."""
    import csv

    spots = random_spots(5, count=8)
    sc = scenario_with_slots(slots_m("grid", 7, SPACING_M))
    slots = spots[0] + slots_m("grid", 7, SPACING_M)
    a = optimal_assignment(spots[1:], slots)
    assert a != list(range(7))  # this field needs a permutation
    tap = PacketIndex()
    summary, bridge, fleet, _, _ = fly_assembly(sc, spots, tmp_path, taps=[tap])
    assert summary.outcome == "interrupted", summary.outcome
    # from the assignment on, the taps see follower j's frames under index j + 1, from the vehicle that plays it
    assert tap.sysids[0] == {1}
    for j, k in enumerate(a):
        assert tap.sysids[j + 1] == {k + 2}, (j, tap.sysids[j + 1])
    # ticks.csv: follower j's column starts at the take-off spot of the vehicle that plays it
    row = next(csv.DictReader(open(tmp_path / "ticks.csv")))
    for j, k in enumerate(a):
        name = f"follower{j + 2}"
        assert math.hypot(float(row[f"{name}_n_m"]) - spots[k + 1][0],
                          float(row[f"{name}_e_m"]) - spots[k + 1][1]) < 0.5, name
    # the guards know them by their new index too
    assert bridge.separation.names == [v.name for v in bridge.vehicles]
    assert bridge.jumps.vehicles == bridge.vehicles and bridge.modes.vehicles == bridge.vehicles


def test_take_off_spots_closer_than_the_guard_are_refused_before_anything_moves(tmp_path):
    spots = random_spots(0)
    spots[9] = spots[4] + (0.3, 0.4)  # 0.5 m apart
    sc = scenario_with_slots(slots_m("grid", N_VEHICLES - 1, SPACING_M))
    summary, bridge, fleet, _, _ = fly_assembly(sc, spots, tmp_path)
    assert summary.outcome.startswith("aborted: no conflict-free assembly: planned separation 0.50 m in the "
                                      "climb stage < 1 m guard (two take-off spots are closer than the guard"), \
        summary.outcome
    assert not any(v.armed for v in fleet.vehicles)  # refused on the ground
    assert max(abs(v.position_ned_m[2]) for v in fleet.vehicles) < 0.01
    assert (tmp_path / "summary.json").exists()
