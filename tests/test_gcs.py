"""Ground-station forwarding (``fly --gcs``): MAVProxy attached during a mock flight sees every vehicle and the
bridge's own values, and a mode change it sends reaches the vehicle. Plus the forwarder's never-block rule."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import mavwire
from mavswarm.gcs import BRIDGE_COMPONENT_ID, GcsForwarder
from mockutil import free_udp_port, stop_process, wait_for
from watchutil import Lines, MockFlight

pytestmark = [pytest.mark.interop, pytest.mark.slow]


def test_mavproxy_through_gcs_sees_the_swarm_and_commands_a_vehicle(tmp_path):
    port = free_udp_port()
    mp = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}", "--state-basedir",
         str(tmp_path), "--default-modules=mode,cmdlong,misc"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
        cwd=str(tmp_path))
    out = Lines(mp.stdout)

    def cmd(line):
        mp.stdin.write(line + "\n")
        mp.stdin.flush()

    flight = None
    try:
        flight = MockFlight(tmp_path, ["--gcs", f"udpout:127.0.0.1:{port}"], duration_s=60.0)
        for sysid in (1, 2, 3):  # every vehicle, with its own system id, through the one endpoint
            out.wait(rf"Detected vehicle {sysid}:1 on link", 40)
        # the bridge's own values, from its component (191) under each vehicle's system id: MAVProxy keeps
        # them per system, for the selected vehicle (1, the leader: the minimum separation) ...
        cmd("status NAMED_VALUE_FLOAT*")
        deadline = time.monotonic() + 60
        while not out.seen(r"NAMED_VALUE_FLOAT \{time_boot_ms : \d+, name : min_sep, value : [\d.]+"):
            assert time.monotonic() < deadline, "no min_sep from the bridge in MAVProxy's status"
            cmd("status NAMED_VALUE_FLOAT*")
        # ... and follower 2's spacing error once vehicle 2 is selected
        cmd("vehicle 2")
        deadline = time.monotonic() + 30
        while not (m := out.seen(r"NAMED_VALUE_FLOAT \{time_boot_ms : \d+, name : f2dx, value : (-?[\d.e+-]+)")):
            assert time.monotonic() < deadline, "no f2dx from the bridge in MAVProxy's status"
            cmd("status NAMED_VALUE_FLOAT*")
        assert abs(float(m.group(1))) < 100.0
        v3 = flight.fleet.vehicles[2]
        wait_for(lambda: v3.mode == "GUIDED", 30, "the bridge to fly vehicle 3 in GUIDED")
        cmd("vehicle 3")
        cmd("mode LOITER")
        wait_for(lambda: v3.mode == "LOITER", 20, "MAVProxy's mode change to reach vehicle 3")
        assert flight.fleet.vehicles[0].mode == "GUIDED"  # only the vehicle it named
    finally:
        stop_process(mp)
        if flight is not None:
            flight.stop()
    # the ground station's command went out on the vehicle's own link: its .tlog has it
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(flight.run_dir / "flight.tlog"))
    sources = set()
    while (msg := log.recv_match(type=["COMMAND_LONG", "SET_MODE"])) is not None:
        sources.add((msg.get_srcSystem(), msg.get_srcComponent(), msg.target_system))
    assert (255, 230, 3) in sources  # MAVProxy's system and component, to vehicle 3


class FakeVehicle:
    """What the forwarder uses of a vehicle: its system id and its send path."""

    def __init__(self, sysid):
        self.target_system = sysid
        self.sent = []
        self.mav = type("M", (), {"file": type("F", (), {"write": lambda _s, b: self.sent.append(bytes(b))})()})()


def _frame(sysid=1):
    mav = mavwire.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return bytes(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav))


def test_a_jammed_ground_station_drops_frames_never_blocks_the_bridge():
    import os
    import signal

    from mavswarm.taps import TickRecord

    port = free_udp_port()
    queue_len = 256
    fwd = GcsForwarder(f"udpout:127.0.0.1:{port}", [FakeVehicle(1), FakeVehicle(2), FakeVehicle(3)], [2, 3],
                       queue_len=queue_len)
    rec = TickRecord(1.0, "formation", 0.0, [[0, 0]] * 3, [[0, 0]] * 3, [[0, 0]] * 2, [[0, 0]] * 2, [[0, 0]] * 2, 2.0)
    raw = _frame()
    os.kill(fwd.pid, signal.SIGSTOP)  # the forwarder's process is stuck: its pipe fills
    try:
        offered, slowest = 0, 0.0
        for k in range(20_000):  # the bridge's thread: every call returns at once
            t0 = time.monotonic()
            fwd.on_packet(0, raw)
            offered += 1
            if k % 10 == 0:
                fwd.on_tick(rec)
                offered += 1
            slowest = max(slowest, time.monotonic() - t0)
        # no call waited on the stuck process (a blocked write would take until SIGCONT); 0.5 s leaves a loaded
        # machine's scheduling out of it
        assert slowest < 0.5, slowest
        # bounded: what is held is at most the queue, the writer's batch in hand and what the pipe took (each
        # item at least a frame's bytes); the rest is dropped and counted, whatever the machine's speed
        held_at_most = 2 * queue_len + 65536 // len(raw)
        assert offered - fwd.dropped <= held_at_most, (offered, fwd.dropped, held_at_most)
    finally:
        os.kill(fwd.pid, signal.SIGCONT)
        fwd.close()
    assert fwd.counters["to_gcs"] > 0  # what the pipe held went out once the process ran again
    assert BRIDGE_COMPONENT_ID == 191


def test_ground_station_frames_go_to_the_vehicle_they_name():
    from pymavlink import mavutil

    from mavswarm.taps import TickRecord

    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=230)
    vs = [FakeVehicle(1), FakeVehicle(2), FakeVehicle(3)]
    fwd = GcsForwarder(f"udpout:127.0.0.1:{port}", vs, [2, 3])
    rec = TickRecord(1.0, "formation", 0.0, [[0, 0]] * 3, [[0, 0]] * 3, [[0, 0]] * 2, [[0, 0]] * 2, [[0, 0]] * 2, 2.0)
    try:
        hb2 = _frame(2)

        def vehicle_frame_at_gcs():
            fwd.on_packet(1, hb2)
            fwd.on_tick(rec)
            m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            return m is not None and m.get_srcSystem() == 2
        wait_for(vehicle_frame_at_gcs, 10, "a vehicle's frame at the ground station, system id kept")
        mav = gcs.mav
        to3 = bytes(mav.command_long_encode(3, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0).pack(mav))
        hb = bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav))
        rates = bytes(mav.request_data_stream_encode(2, 1, 0, 4, 1).pack(mav))
        gcs.write(to3 + hb + rates)

        def delivered():
            fwd.on_tick(rec)  # the bridge's thread hands them on
            return vs[2].sent == [to3, hb]
        wait_for(delivered, 10, "the ground station's frames at their vehicles")
        assert vs[0].sent == [hb] and vs[1].sent == [hb]  # stream rates: the bridge's
    finally:
        fwd.close()
        gcs.close()
    assert fwd.counters["filtered"] == 1 and fwd.counters["to_vehicles"] == 2


def test_the_bridge_publishes_its_values_and_events_as_mavlink():
    """NAMED_VALUE_FLOAT per follower from (its system id, 191), STATUSTEXT for phases and events from the leader's."""
    from pymavlink import mavutil

    from mavswarm.taps import TickRecord

    V = FakeVehicle
    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    fwd = GcsForwarder(f"udpout:127.0.0.1:{port}", [V(1), V(2), V(3)], [2, 3], publish_rate_hz=50)
    seen: dict = {}
    try:
        rec = TickRecord(12.5, "formation", 10.0, [[0, 0], [-3, -4], [-4, -3]], [[7, 0], [7, 0], [7, 0]],
                         [[0.25, -0.5], [1.0, 2.0]], [[0.1, 0.2], [-0.3, 0.4]], [[0.01, 0.0], [0.02, 0.0]], 1.41)
        fwd.on_tick(rec)
        fwd.on_event(12.5, "follower3: information 1.20 s old (> 1 s): holding its velocity")

        def got_all():
            fwd.on_tick(dataclasses.replace(rec, t_s=rec.t_s + 1.0))
            while (m := gcs.recv_match(blocking=False)) is not None:
                key = m.name if m.get_type() == "NAMED_VALUE_FLOAT" else m.text if m.get_type() == "STATUSTEXT" else None
                if key is not None:
                    seen.setdefault(key, (m.get_srcSystem(), m.get_srcComponent(), getattr(m, "value", m.get_type())))
            return {"f2dx", "f3zy", "min_sep", "mavswarm: phase: formation"} <= set(seen) and any(
                k.startswith("mavswarm: follower3: information") for k in seen)
        wait_for(got_all, 10, "the bridge's values and events at the ground station")
    finally:
        fwd.close()
        gcs.close()
    assert seen["f2dx"] == (2, 191, pytest.approx(0.25))
    assert seen["f2dy"] == (2, 191, pytest.approx(-0.5))
    assert seen["f3zy"] == (3, 191, pytest.approx(0.4))
    assert seen["f2age"] == (2, 191, pytest.approx(0.01))
    assert seen["min_sep"] == (1, 191, pytest.approx(1.41))
    assert seen["mavswarm: phase: formation"][:2] == (1, 191)


class NamedVehicle(FakeVehicle):
    def __init__(self, sysid, name):
        super().__init__(sysid)
        self.name = name


def _published_sources(gcs, fwd, rec, names):
    """The (system, component, value) each of ``names`` (NAMED_VALUE_FLOAT) reaches the ground station from;
    ``rec``: a one-item list, the record published (advanced a second each time)."""
    seen: dict = {}

    def got_all():
        fwd.on_tick(rec[0])
        rec[0] = dataclasses.replace(rec[0], t_s=rec[0].t_s + 1.0)
        while (m := gcs.recv_match(type="NAMED_VALUE_FLOAT", blocking=False)) is not None:
            seen.setdefault(m.name, (m.get_srcSystem(), m.get_srcComponent(), m.value))
        return set(names) <= set(seen)
    wait_for(got_all, 10, f"{', '.join(names)} at the ground station")
    return seen


def test_values_are_labelled_by_the_vehicle_that_flies_the_slot_after_the_assignment():
    """The bridge's slot assignment reorders its vehicles and renames them after their slots; the forwarder keeps
    the list it was given in the config's order: follower 2's values must come from the vehicle now named
    follower2 (sysid 3 here), not from the config's second vehicle."""
    from pymavlink import mavutil

    from mavswarm.taps import TickRecord

    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    given = [NamedVehicle(1, "leader"), NamedVehicle(2, "follower2"), NamedVehicle(3, "follower3")]
    fwd = GcsForwarder(f"udpout:127.0.0.1:{port}", given, [2, 3], publish_rate_hz=50)
    rec = [TickRecord(1.0, "formation", 0.0, [[0, 0]] * 3, [[0, 0]] * 3, [[0.25, 0.0], [-0.75, 0.0]], [[0, 0]] * 2,
                      [[0, 0]] * 2, 2.0)]
    try:
        before = _published_sources(gcs, fwd, rec, ["f2dx", "f3dx"])
        assert before["f2dx"][:2] == (2, 191) and before["f3dx"][:2] == (3, 191)
        given[1].name, given[2].name = "follower3", "follower2"  # what Bridge._assign_and_plan does on a swap
        after = {}
        # the frames already under way drain: each name's first frame of a round may still be one sent before the
        # rename (f2dx's and f3dx's drain separately), so wait until both come from their new fliers
        while not after or (after["f2dx"][0], after["f3dx"][0]) != (3, 2):
            after = _published_sources(gcs, fwd, rec, ["f2dx", "f3dx"])
            assert rec[0].t_s < 200, after
    finally:
        fwd.close()
        gcs.close()
    assert after["f2dx"] == (3, 191, pytest.approx(0.25)) and after["f3dx"] == (2, 191, pytest.approx(-0.75))


def test_a_bridge_whose_assignment_swaps_two_followers_publishes_each_under_its_flier(tmp_path):
    """End to end on the mock: the crossing take-off spots make the bridge swap followers 2 and 3 (vehicle sysid 3
    flies follower 2's slot); at the ground station f2dx comes from system 3 and f3dx from system 2, equal to the
    bridge's own ticks, while every vehicle's own frames keep their system ids."""
    import csv
    import threading

    import math as _math

    from pymavlink import mavutil

    from mavswarm.bridge import Bridge
    from mavswarm.clock import VirtualClock
    from mavswarm.vehicle import MemoryTransport, TlogWriter, Vehicle
    from test_bridge import NAMES, mock_scenario
    from test_bridge_assembly import CROSSING_SPOTS_NE_M, fleet_at

    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    got: dict = {"values": [], "heartbeats": set()}
    done = threading.Event()

    def listen():
        while not done.is_set():
            m = gcs.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            if m.get_type() == "NAMED_VALUE_FLOAT" and m.name in ("f2dx", "f3dx"):
                got["values"].append((m.name, m.get_srcSystem(), m.time_boot_ms, m.value))
            elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                got["heartbeats"].add(m.get_srcSystem())

    reader = threading.Thread(target=listen, daemon=True)
    reader.start()
    sc = mock_scenario(formation_layer_m=1.5)
    fleet = fleet_at("ardupilot", CROSSING_SPOTS_NE_M)
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    tlog = TlogWriter(str(tmp_path / "flight.tlog"))
    vs = [Vehicle(NAMES[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1, tlog=tlog)
          for i in range(3)]
    fwd = GcsForwarder(f"udpout:127.0.0.1:{port}", vs, [f.id for f in sc.formation.followers], publish_rate_hz=2)
    try:
        bridge = Bridge(sc, vs, clock, log_dir=tmp_path, taps=[fwd])
        bridge.setup()
        assert [v.target_system for v in bridge.vehicles] == [1, 3, 2]  # the swap
        summary = bridge.run(10.0)
        tlog.close()
    finally:
        fwd.close()
        wait_for(lambda: {"f2dx", "f3dx"} <= {n for n, *_ in got["values"]}, 10, "the published values")
        done.set()
        reader.join(5)
        gcs.close()
    assert not summary.outcome.startswith("aborted"), summary.outcome
    assert got["heartbeats"] == {1, 2, 3}
    sources = {(n, s) for n, s, *_ in got["values"]}
    assert sources == {("f2dx", 3), ("f3dx", 2)}, sources
    # the values are the bridge's own for that slot (the ticks' follower2_dx_m at the same time)
    ticks = {round(float(r["t_s"]) * 1e3): r for r in csv.DictReader(open(next(tmp_path.glob("**/ticks.csv"))))}
    matched = 0
    for name, _s, t_ms, value in got["values"]:
        row = ticks.get(t_ms) or ticks.get(t_ms + 1) or ticks.get(t_ms - 1)
        if row is not None and _math.isfinite(value):
            assert value == pytest.approx(float(row[f"follower{name[1]}_dx_m"]), abs=1e-3)
            matched += 1
    assert matched >= 2
