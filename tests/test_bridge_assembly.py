"""The assembly from arbitrary take-off spots: conflict-free by construction, the guard never tripped.

The crossing case is the one real ArduCopter and PX4 SITL showed (issue 12): follower 2 takes off
about 6 m south and 2 m west of the leader, follower 3 about 2 m south and 7 m west, and their
straight paths to their slots (3, 4) and (4, 3) m behind the leader cross. The assembly that
translated while it climbed aborted there at 0.95-0.96 m on both autopilots; on this test's mock
(calibrated to them, sitl_mock's defaults) it aborts too: `aborted: minimum separation 0.94 m < 1 m
(follower2-follower3, assembly)` on the ArduPilot personality and 0.93 m on PX4, flown with the
bridge of commit de74989 (0.96 m and 0.99 m on the mock before its calibration).

Since issue 21 the bridge assigns the slots by least total path at setup: here the vehicle that took
off as follower 3 plays follower 2 and the other way round, and the paths no longer cross. The two
slots are 1.41 m apart, less than the guard plus the plan's margin, so the two still fly in two
layers (13 and 16 m). Many followers: tests/test_bridge_assembly_scale.py.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from mavswarm.bridge import AssemblyPlan, AssemblyUnsafe, Bridge
from mavswarm.clock import VirtualClock
from mavswarm.vehicle import MemoryTransport, TlogWriter, Vehicle
from sitl_mock import Fleet
from sitl_mock import VirtualClock as MockClock
from sitl_mock.fleet import LocalFrame
from sitl_mock.personalities import make_vehicle
from test_bridge import NAMES, mock_scenario

CROSSING_SPOTS_NE_M = [(0.0, 0.0), (-6.0, -2.0), (-2.0, -7.0)]  # leader, follower 2, follower 3


def fleet_at(personality, spots_ne_m, **mock):
    """A mock fleet whose vehicle i takes off at ``spots_ne_m[i]`` (metres north/east of the leader's home)."""
    fleet = Fleet(count=len(spots_ne_m), personality=personality, clock=MockClock())
    base = LocalFrame(fleet.vehicles[0].lat_deg, fleet.vehicles[0].lon_deg, fleet.vehicles[0].alt_m)
    cfg = fleet.config.replace(**mock) if mock else fleet.config
    fleet.vehicles = [make_vehicle(personality, index=i, sysid=i + 1, home=base.offset(n, e, 0.0), config=cfg,
                                   clock=fleet.clock, seed=fleet.seed, t_s=fleet.clock.now())
                      for i, (n, e) in enumerate(spots_ne_m)]
    return fleet


def fly(personality, spots, tmp_path, duration_s=25.0, **bridge_cfg):
    sc = mock_scenario(**bridge_cfg)
    fleet = fleet_at(personality, spots)
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    origin = (fleet.vehicles[0].lat_deg, fleet.vehicles[0].lon_deg, fleet.vehicles[0].alt_m)
    true_min = {"assembly": math.inf, "all": math.inf}
    tlog = TlogWriter(str(tmp_path / "flight.tlog"))
    vs = [Vehicle(NAMES[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1, tlog=tlog)
          for i in range(3)]
    bridge = Bridge(sc, vs, clock, log_dir=tmp_path)

    def hook(_dt):
        p = np.array([pymap3d.geodetic2ned(v.lat_deg, v.lon_deg, v.alt_m, *origin) for v in fleet.vehicles])
        d = float(np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))[np.triu_indices(len(p), 1)].min())
        true_min["all"] = min(true_min["all"], d)
        if math.isinf(bridge.t_engage_s):
            true_min["assembly"] = min(true_min["assembly"], d)

    clock.on_advance(hook)
    bridge.setup()
    summary = bridge.run(duration_s)
    tlog.close()
    return summary, bridge, true_min


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_crossing_take_off_paths_assemble_without_tripping_the_guard(personality, tmp_path):
    # the followers' formation heights staggered as both real-autopilot profiles fly them: the paper's slots are
    # 1.41 m apart, and a wobbling PX4 run-up comes within 0.41 m of them (0.98 m seen with the guard at 1 m)
    summary, bridge, true_min = fly(personality, CROSSING_SPOTS_NE_M, tmp_path, formation_layer_m=1.5)
    events = [e for _, e in summary.events]
    assert not summary.outcome.startswith("aborted"), summary.outcome
    guard = bridge.cfg.min_separation_m
    assert true_min["assembly"] >= guard, true_min  # the true separation, not only what telemetry said
    assert true_min["all"] >= guard
    # the plan and what it kept are in the log
    plan = next(e for e in events if e.startswith("assembly: followers climb to their layers"))
    assert "planned separation climb" in plan and "(guard 1 m)" in plan
    # the assignment swapped the two (their configured paths cross), before anything moved
    swap = next(e for e in events if e.startswith("assignment"))
    assert "vehicle sysid 3 -> follower2, vehicle sysid 2 -> follower3" in swap
    assert bridge.assignment == [1, 0] and [v.target_system for v in bridge.vehicles] == [1, 3, 2]
    # slots 1.41 m apart (< guard + margin): one layer each
    lo, hi = bridge.assembly.layers_m[:2]  # 3 m apart above the highest formation height (11.5 m)
    assert (lo, hi) == (14.5, 17.5)
    assert f"({lo:g} m: follower2; {hi:g} m: follower3)" in plan
    assert any(e.startswith(f"assembly: every follower in its layer ({lo:g} m: 1, {hi:g} m: 1)") for e in events)
    kept = next(e for e in events if e.startswith("assembled at hover (separation kept:"))
    kept_m = [float(x.split()[1]) for x in kept.split("kept: ")[1].split(")")[0].split(", ")]
    assert min(kept_m) >= guard
    # the stages ran in order: nobody moved sideways before every follower was in its layer
    t_layers = next(t for t, e in summary.events if e.startswith("assembly: every follower in its layer"))
    t_plan = next(t for t, e in summary.events if e.startswith("assembly: followers climb"))
    assert t_layers > t_plan


def test_followers_hold_their_spots_until_every_one_is_in_its_layer(tmp_path):
    """ticks.csv: before the last follower reaches its layer, no follower has moved sideways."""
    import csv

    summary, bridge, _ = fly("ardupilot", CROSSING_SPOTS_NE_M, tmp_path, duration_s=5.0)
    t_layers = next(t for t, e in summary.events if e.startswith("assembly: every follower in its layer"))
    rows = [r for r in csv.DictReader(open(tmp_path / "ticks.csv")) if r["phase"] == "assemble"]
    before = [r for r in rows if float(r["t_s"]) < t_layers]
    assert len(before) > 20
    # each follower's spot is that of the vehicle that plays it (the assignment swapped the two)
    spots = [CROSSING_SPOTS_NE_M[1 + k] for k in bridge.assignment]
    for name, (n0, e0) in zip(NAMES[1:], spots):
        drift = max(math.hypot(float(r[f"{name}_n_m"]) - n0, float(r[f"{name}_e_m"]) - e0) for r in before)
        assert drift < 0.3, (name, drift)
    assert min(float(r["min_separation_m"]) for r in rows) >= bridge.cfg.min_separation_m


def test_the_plan_refuses_take_off_spots_closer_than_the_guard():
    plan = AssemblyPlan(2, 10.0, 1.0)
    with pytest.raises(AssemblyUnsafe, match=r"planned separation 0\.60 m in the climb stage < 1 m guard"):
        plan.start([(0.0, 0.0), (-6.0, -2.0), (-6.0, -1.4)], [(-3.0, -4.0), (-4.0, -3.0)])


def test_layers_are_apart_by_more_than_the_guard_and_both_tolerances():
    plan = AssemblyPlan(3, 10.0, 4.0)  # a large guard widens the layer step
    step = plan.layers_m[1] - plan.layers_m[0]
    assert step >= 4.0 + 2 * 0.5
    planned = plan.start([(0.0, 0.0), (-10.0, 0.0), (0.0, -10.0), (-10.0, -10.0)],
                         [(-5.0, 0.0), (0.0, -5.0), (-5.0, -5.0)])
    assert planned["transit"] >= 4.0 and planned["climb"] == pytest.approx(10.0)


def test_a_follower_that_takes_off_at_its_slot_joins_at_once():
    plan = AssemblyPlan(2, 10.0, 1.0)
    plan.start([(0.0, 0.0), (-3.0, -4.0), (-2.0, -9.0)], [(-3.0, -4.0), (-4.0, -3.0)])
    assert plan.stage == ["joined", "climb"]
    # follower 2 (index 1) climbs alone, to the lowest layer; in it, it transits, and over its slot descends
    layer = plan.transit_altitude_m(1)
    assert layer == 13.0 and plan.altitude_for(1) == layer and plan.holds_spot(1)
    assert plan.update([10.0, layer], [0.0, 6.1], 5.0) and plan.stage[1] == "transit"
    assert not plan.holds_spot(1)
    plan.update([10.0, layer], [0.0, 0.5], 5.0)
    assert plan.stage[1] == "descend" and plan.altitude_for(1) == 10.0
    plan.update([10.0, 10.1], [0.0, 0.5], 1.5)
    assert plan.done


def test_formation_layers_stagger_the_followers_in_height_and_the_plan_counts_them(tmp_path):
    """bridge.formation_layer_m: follower i flies the formation i layers higher; the assembly's layers
    sit above the highest, and the planned separation of the descent counts the height."""
    summary, bridge, true_min = fly("ardupilot", CROSSING_SPOTS_NE_M, tmp_path, duration_s=20.0,
                                    formation_layer_m=1.5)
    assert summary.outcome == "converged", summary.outcome
    # the transit layers sit above the highest formation altitude (11.5 m); the slots are 1.41 m apart (< guard +
    # margin), so the two fly in two of them, the one that descends first (to 10 m) in the lower
    assert bridge.assembly.layers_m == [14.5, 17.5, 20.5] and bridge.assembly.layers_used_m == [14.5, 17.5]
    assert bridge.assembly.transit_altitude_m(0) == 14.5 and bridge.assembly.transit_altitude_m(1) == 17.5
    alts = [v.state.relative_alt_m for v in bridge.vehicles]
    assert alts[0] == pytest.approx(10.0, abs=0.3) and alts[1] == pytest.approx(10.0, abs=0.3)
    assert alts[2] == pytest.approx(11.5, abs=0.3)
    plan = next(e for _, e in summary.events if e.startswith("assembly: followers climb"))
    # the lower descends first, the higher after it: never closer than hypot(1.41, 1.5) = 2.06 m, the slots'
    # 1.41 m apart and 1.5 m in height (the plan ends with both within the join radius of their slots)
    descend = float(plan.split("descend ")[1].split(" m")[0])
    assert 2.06 <= descend < 2.5
    assert any(e.startswith("assembly: every follower over its slot: descending (to 10 m first") for _, e in
               summary.events)
    assert true_min["all"] >= 1.5  # never less than the layer: the height difference holds throughout
