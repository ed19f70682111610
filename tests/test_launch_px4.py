"""The launch of a PX4 swarm (issue 21): mode, arming and climb for N vehicles together.

Flown on 5 real PX4 SIH instances, the launch used to switch each vehicle to OFFBOARD and arm it one after
the other (~3 s each, the earlier vehicles' set-points gapped ~1.3 s meanwhile) before any climbed: the
leader sat armed on the ground ~11 s and PX4 disarmed it (COM_DISARM_PRFLT, 10 s). sitl_mock's PX4
personality models that pre-flight disarm (``disarm_delay_s``, its COM_DISARM_PRFLT parameter, 10 s by
default: armed, landed and no climb commanded for that long disarms). Here 10 mock PX4 vehicles, in memory
on one virtual clock, are watched from the mock's side: how long each sits armed on the ground before its
climb, the longest gap in each one's set-point stream, and how fast a stop request ends the launch.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavswarm.bridge import Bridge
from mavswarm.clock import VirtualClock
from mavswarm.vehicle import MemoryTransport, Vehicle
from sitl_mock import Fleet, MockConfig
from sitl_mock import VirtualClock as MockClock
from test_bridge_assembly_scale import random_spots, scenario_with_slots, slots_m

N_VEHICLES = 10


class GroundWatch:
    """From the mock's side, per vehicle: when it was armed, when it left the ground, whether it disarmed on
    the ground, and the longest gap in its set-point stream once streaming began (mock time)."""

    def __init__(self, fleet: Fleet):
        self.fleet = fleet
        n = len(fleet.vehicles)
        self.armed_at = [math.nan] * n
        self.lifted_at = [math.nan] * n
        self.disarmed_on_ground = [False] * n
        self.max_gap_s = [0.0] * n

    def __call__(self, _dt: float) -> None:
        for i, v in enumerate(self.fleet.vehicles):
            t = v.t_s
            if v.armed and math.isnan(self.armed_at[i]):
                self.armed_at[i] = t
            if not v.armed and math.isfinite(self.armed_at[i]) and math.isnan(self.lifted_at[i]):
                self.disarmed_on_ground[i] = True
            if math.isnan(self.lifted_at[i]) and v.armed and -v.position_ned_m[2] > 0.2:
                self.lifted_at[i] = t
            if math.isfinite(v._last_setpoint_s) and math.isnan(self.lifted_at[i]):
                self.max_gap_s[i] = max(self.max_gap_s[i], t - v._last_setpoint_s)

    def ground_s(self) -> list[float]:
        return [lift - arm for arm, lift in zip(self.armed_at, self.lifted_at)]


def px4_swarm(tmp_path, stop_requested=None):
    """10 ideal PX4 mock vehicles from random take-off spots, a V of 9 followers, one virtual clock."""
    spots = random_spots(7, count=N_VEHICLES, half_m=15.0)
    sc = scenario_with_slots(slots_m("v", N_VEHICLES - 1, 4.0))
    fleet = Fleet(count=N_VEHICLES, personality="px4", clock=MockClock(), config=MockConfig(ideal=True),
                  homes_ned_m=[(float(n), float(e), 0.0) for n, e in spots])
    assert all(v.cfg.disarm_delay_s == 10.0 for v in fleet.vehicles)  # COM_DISARM_PRFLT's default, modelled
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    watch = GroundWatch(fleet)
    clock.on_advance(watch)
    names = ["leader"] + [f"follower{f.id}" for f in sc.formation.followers]
    vs = [Vehicle(names[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1)
          for i in range(N_VEHICLES)]
    bridge = Bridge(sc, vs, clock, log_dir=tmp_path, stop_requested=stop_requested)
    return fleet, clock, bridge, watch


def test_no_px4_vehicle_waits_armed_on_the_ground_and_none_is_disarmed(tmp_path):
    """Every vehicle's climb begins within a few seconds of its arming (the old one-by-one launch kept the
    leader armed on the ground > 10 s with 10 vehicles, and the mock disarmed it as PX4 does); every PX4
    vehicle's set-points flow without a gap PX4 would notice from its first until its climb."""
    fleet, clock, bridge, watch = px4_swarm(tmp_path)
    failed = bridge.try_setup()
    assert failed is None, failed
    assert not any(watch.disarmed_on_ground), watch.disarmed_on_ground
    ground = watch.ground_s()
    assert all(math.isfinite(g) for g in ground), ground
    assert max(ground) < 5.0, ground  # COM_DISARM_PRFLT is 10 s
    assert max(watch.max_gap_s) < 0.25, watch.max_gap_s  # streamed at 20 Hz; PX4's COM_OF_LOSS_T is 1 s
    # all of them at the formation altitude, over their take-off spots
    alt = bridge.sc.formation.altitude_m
    for v in fleet.vehicles:
        assert -v.position_ned_m[2] == pytest.approx(alt, abs=0.6)
    events = [e for _, e in bridge.summary.events]
    assert any(e.startswith("armed; climbing to") for e in events) and "all at altitude" in events


def test_a_stop_request_during_the_arming_sequence_is_acted_on_at_once(tmp_path):
    """Asked to stop the moment the first vehicle enters OFFBOARD: the launch ends within a wait step (the old
    one went on through every vehicle's mode and arming first, > 10 s here), nobody takes off, and every
    vehicle is told to hold."""
    box: dict = {"stop_at": math.nan, "seen_at": math.nan}

    def stop_requested():
        if math.isfinite(box["stop_at"]) and math.isnan(box["seen_at"]):
            box["seen_at"] = box["clock"].now()
        return math.isfinite(box["stop_at"])

    fleet, clock, bridge, watch = px4_swarm(tmp_path, stop_requested)
    box["clock"] = clock

    def on_offboard(_dt):
        if math.isnan(box["stop_at"]) and any(v.mode == "OFFBOARD" for v in fleet.vehicles):
            box["stop_at"] = clock.now()

    clock.on_advance(on_offboard)
    failed = bridge.try_setup()
    assert failed is not None and "interrupted" in failed, failed
    assert math.isfinite(box["stop_at"])
    assert box["seen_at"] - box["stop_at"] < 0.3, (box["stop_at"], box["seen_at"])
    assert bridge.summary.outcome.startswith("aborted: interrupted"), bridge.summary.outcome
    assert any(e.startswith("hold: interrupted") for _, e in bridge.summary.events)
    assert all(math.isnan(t) for t in watch.lifted_at), watch.lifted_at
    heights = np.array([-v.position_ned_m[2] for v in fleet.vehicles])
    assert (heights < 0.2).all(), heights
