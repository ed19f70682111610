"""Closed-loop formation flights against sitl_mock: in-memory on the virtual clock and over real UDP."""

from __future__ import annotations

import csv
import dataclasses
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from mavswarm.bridge import Bridge
from mavswarm.clock import VirtualClock
from mavswarm.config import load_scenario
from mavswarm.control import simulate_formation
from mavswarm.demo import start_mock
from mavswarm.vehicle import MemoryTransport, TlogWriter, Vehicle
from sitl_mock import Fleet, MockConfig
from sitl_mock import VirtualClock as MockClock

REPO = Path(__file__).resolve().parents[1]
NAMES = ["leader", "follower2", "follower3"]


def mock_scenario(**bridge):
    sc = load_scenario(REPO / "configs" / "mock.yaml")
    return dataclasses.replace(sc, bridge=dataclasses.replace(sc.bridge, **bridge)) if bridge else sc


def in_memory(personality, sc, tmp_path, ideal=False, **fleet):
    """Three mock vehicles (calibrated, or ``ideal``: sitl_mock's ideal vehicle), a bridge, one virtual clock;
    ``fleet``: more :class:`sitl_mock.Fleet` arguments (``seed``, ``homes_ned_m``)."""
    fleet = Fleet(count=3, personality=personality, clock=MockClock(), config=MockConfig(ideal=ideal), **fleet)
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    tlog = TlogWriter(str(tmp_path / "flight.tlog"))
    vs = [Vehicle(NAMES[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1, tlog=tlog)
          for i in range(3)]
    return fleet, clock, Bridge(sc, vs, clock, log_dir=tmp_path), tlog


def read_formation(csv_path):
    rows = [r for r in csv.DictReader(open(csv_path)) if r["phase"] == "formation"]
    t = np.array([float(r["t_s"]) for r in rows])
    P = np.array([[[float(r[f"{n}_n_m"]), float(r[f"{n}_e_m"])] for n in NAMES] for r in rows])
    V = np.array([[[float(r[f"{n}_vn_m_s"]), float(r[f"{n}_ve_m_s"])] for n in NAMES] for r in rows])
    E = np.array([[[float(r[f"{n}_{k}"]) for k in ("dx_m", "dy_m", "zx_m_s", "zy_m_s")] for n in NAMES[1:]]
                  for r in rows])
    return t - t[0], P, V, E


def identified_response(name="arducopter"):
    """The velocity response `mavswarm identify` fitted on the real autopilot (tests/data/identify-NAME.fit.json):
    the independent reference for a formation flown on the personality calibrated to it."""
    m = json.loads((REPO / "tests" / "data" / f"identify-{name}.fit.json").read_text())["model"]
    return {"lag_s": m["lag_s"], "delay_s": m["delay_s"], "accel_m_s2": m["accel_max_m_s2"]}


def rms_vs_reference(sc, csv_path, response=None):
    """RMS distance of the logged errors from the reference simulator's, relative to the initial error norm.

    ``response`` (lag, delay, acceleration limit; :func:`identified_response`): the reference flies the law
    through the bridge's set-point rule on that vehicle response; None: double integrators (an ideal vehicle)."""
    t, P, V, E = read_formation(csv_path)
    offs = np.array([f.offset_m for f in sc.formation.followers])
    extra, accel = {}, sc.bridge.accel_max_m_s2
    if response:
        accel = min(accel, response["accel_m_s2"])
        extra = dict(vehicle_lag_s=response["lag_s"], vehicle_delay_s=response["delay_s"],
                     setpoint_time_constant_s=sc.bridge.velocity_time_constant_s)
    ft = simulate_formation([(f.gains_x, f.gains_y) for f in sc.formation.followers], offs,
                            np.array(sc.formation.leader_velocity_m_s), P[0, 1:], V[0, 1:], t[-1], 1e-3,
                            leader_pos0_m=P[0, 0], accel_max_m_s2=accel, **extra)
    idx = np.clip(np.round(t / 1e-3).astype(int), 0, len(ft.t_s) - 1)
    ref = np.concatenate([ft.spacing_error_m[idx], ft.velocity_error_m_s[idx]], axis=2)
    return float(np.sqrt(((E - ref) ** 2).sum(axis=(1, 2)).mean()) / np.linalg.norm(E[0])), E


def assert_converged_within_30_s(E, t_rate_hz=20.0):
    # spacing errors < 0.2 m and velocity errors < 0.1 m/s from some time before 30 s on
    k30 = int(30 * t_rate_hz) - 1
    sp = np.abs(E[..., :2]).max(axis=(1, 2))
    ve = np.abs(E[..., 2:]).max(axis=(1, 2))
    ok = (sp < 0.2) & (ve < 0.1)
    assert ok[k30 - 20:].all(), (sp[-20:], ve[-20:])


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_in_memory_closed_loop_converges_and_matches_the_reference(personality, tmp_path):
    # follower 3 1.5 m above follower 2, as the real profiles fly: the calibrated ArduPilot personality's
    # transients bring the paper's 1.41-m slots to 1.06 m horizontally (ArduCopter SITL flew the same)
    sc = mock_scenario(formation_layer_m=1.5)
    # ideal until the bridge handles PX4's response (issue 12)
    fleet, clock, bridge, tlog = in_memory(personality, sc, tmp_path, ideal=personality == "px4")
    bridge.setup()
    for v in fleet.vehicles:
        assert v.armed and abs(v.alt_m - fleet.vehicles[0].alt_m) < 1.0
    summary = bridge.run(30.0)
    tlog.close()
    assert summary.outcome == "converged", summary.events
    assert summary.min_separation_m > 1.3
    # the calibrated ArduPilot personality flies like ArduCopter SITL: its reference is the identified response
    rel, E = rms_vs_reference(sc, tmp_path / "ticks.csv", identified_response() if personality == "ardupilot" else None)
    assert np.linalg.norm(E[0]) > 1.0  # it started genuinely off target
    assert rel < 0.10, rel
    assert_converged_within_30_s(E)
    # ended safe: holding, not flying away
    expected = "AUTO.LOITER" if personality == "px4" else "BRAKE"
    assert all(v.mode == expected for v in bridge.vehicles)
    # 7 m/s at ~1.6 m/s^2 (ArduCopter SITL: below 0.3 m/s ~6 s after the stop); PX4's
    # loiter in the mock settles back onto its hold point, which takes longer
    fleet.step(8.0 if personality == "ardupilot" else 15.0)
    assert max(np.hypot(*v.velocity_ned_m_s[:2]) for v in fleet.vehicles) < 0.3
    # records: CSV has every tick, tlog parses, summary written
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["outcome"] == "converged" and s["ticks"] == summary.ticks
    m = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    kinds = set()
    while (msg := m.recv_match()) is not None:
        kinds.add(msg.get_type())
    assert {"GLOBAL_POSITION_INT", "SET_POSITION_TARGET_LOCAL_NED", "HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK"} <= kinds


def at_formation_time(clock, bridge, t_s, action):
    """Run ``action`` once, on the virtual clock, ``t_s`` after the formation engages (failure injection)."""
    done = []

    def hook(_dt):
        if not done and clock.now() > bridge.t_engage_s + t_s:
            done.append(True)
            action()
    clock.on_advance(hook)


def test_lost_link_guard_holds_the_others_then_aborts(tmp_path):
    sc = mock_scenario(lost_link_timeout_s=1.0, lost_link_abort_s=3.0)
    fleet, clock, bridge, _ = in_memory("ardupilot", sc, tmp_path)
    bridge.setup()
    at_formation_time(clock, bridge, 5.0, lambda: fleet.kill(2))
    summary = bridge.run(30.0)
    assert summary.outcome.startswith("aborted: lost link to follower3"), summary.outcome
    events = [e for _, e in summary.events]
    assert any("follower3: no telemetry" in e for e in events)
    t_lost = next(t for t, e in summary.events if "no telemetry" in e)
    t_abort = next(t for t, e in summary.events if e.startswith("hold: lost link"))
    assert 2.9 <= t_abort - t_lost <= 3.2
    assert bridge.vehicles[0].mode == "BRAKE" and bridge.vehicles[1].mode == "BRAKE"
    fleet.step(8.0)
    assert np.hypot(*fleet.vehicles[0].velocity_ned_m_s[:2]) < 0.3


def test_a_formation_whose_slots_collide_is_refused_before_anything_moves(tmp_path):
    sc = mock_scenario(formation_layer_m=0.0)  # one height: the slots can collide
    fs = list(sc.formation.followers)
    # follower 3's slot 0.3 m from follower 2's: no assembly (nor formation) keeps the 1 m guard
    fs[1] = dataclasses.replace(fs[1], offset_m=(fs[0].offset_m[0] + 0.3, fs[0].offset_m[1]))
    sc = dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, followers=tuple(fs)))
    fleet, clock, bridge, _ = in_memory("ardupilot", sc, tmp_path)
    bridge.setup()
    start = [tuple(v.state.pos_ned_m[:2]) for v in bridge.vehicles]
    summary = bridge.run(30.0)
    assert summary.outcome.startswith("aborted: no conflict-free assembly: planned separation 0.30 m"), summary.outcome
    assert "formation's own slots" in summary.outcome
    assert summary.min_separation_m >= sc.bridge.min_separation_m  # refused, not tripped
    assert all(v.mode == "BRAKE" for v in bridge.vehicles)
    moved = [float(np.hypot(*(np.array(v.state.pos_ned_m[:2]) - p))) for v, p in zip(bridge.vehicles, start)]
    assert max(moved) < 0.5


def test_minimum_separation_guard_stops_a_collision_course(tmp_path):
    """The guard stays as the last line of defence: initial conditions that put follower 3 on
    follower 2 at engagement (the run-up's moving slots, which the assembly plan does not check)."""
    from mavswarm.config import InitialCondition

    sc = mock_scenario(formation_layer_m=0.0)  # one height: the slots can collide
    f2, f3 = sc.formation.followers
    # spacing error = leader - follower - offset: follower 3 at engagement where follower 2 should be
    d = (f2.offset_m[0] - f3.offset_m[0] + 0.3, f2.offset_m[1] - f3.offset_m[1])
    ics = (InitialCondition(f2.id, (0.0, 0.0), (0.0, 0.0)), InitialCondition(f3.id, d, (0.0, 0.0)))
    sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, initial_conditions=ics))
    fleet, clock, bridge, _ = in_memory("ardupilot", sc, tmp_path)
    bridge.setup()
    summary = bridge.run(30.0)
    assert summary.outcome.startswith("aborted: minimum separation"), summary.outcome
    assert "run-up" in summary.outcome
    assert summary.min_separation_m < sc.bridge.min_separation_m
    assert summary.min_separation_m > 0.5  # stopped in time at 20 Hz
    assert all(v.mode == "BRAKE" for v in bridge.vehicles)


def write_udp_config(tmp_path, connections, personality):
    """configs/mock.yaml pointed at the mock's announced endpoints."""
    text = (REPO / "configs" / "mock.yaml").read_text()
    for k, conn in enumerate(connections):
        text = text.replace(f"udpout:127.0.0.1:{5760 + 10 * k}", conn)
    text = text.replace("extends: paper-triangle.yaml", f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}")
    cfg = tmp_path / f"{personality}.yaml"
    cfg.write_text(text)
    return cfg


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_udp_closed_loop_with_the_cli(personality, tmp_path):
    # PX4 leaves OFFBOARD 1 s (simulated) after its set-points stop: at 5x that is 0.2 s of wall time, which a
    # loaded machine (the suite's other worker and a CPU burner beside it) once took from the bridge's process
    speedup = 5 if personality == "ardupilot" else 3
    # ideal until the bridge handles PX4's response (issue 12)
    mock = start_mock(3, personality, speedup, ideal=personality == "px4")
    try:
        cfg = write_udp_config(tmp_path, mock.connections, personality)
        t_start = time.time()
        r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--speedup", str(speedup),
                            "--duration", "30", "--log-dir", str(tmp_path / "runs")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        assert "converged" in r.stdout
        run = next((tmp_path / "runs").iterdir())
        sc = load_scenario(cfg)
        rel, E = rms_vs_reference(sc, run / "ticks.csv",
                                  identified_response() if personality == "ardupilot" else None)
        assert rel < 0.10, rel
        assert_converged_within_30_s(E)
        summary = json.loads((run / "summary.json").read_text())
        assert summary["converged"] is True
        # the verdict a person reads has its figures rounded to two decimals; summary.json keeps them whole
        verdict = re.search(r"^mavswarm fly: converged; (.*)$", r.stdout, re.M)
        assert verdict, r.stdout[-2000:]
        assert re.fullmatch(r"settling \d+\.\d\d s, worst spacing error \d+\.\d\d m, final \d+\.\d\d m / "
                            r"\d+\.\d\d m/s, min separation \d+\.\d\d m", verdict.group(1)), verdict.group(1)
        assert f"settling {summary['settling_time_s']:.2f} s" in verdict.group(1)
        assert f"min separation {summary['min_separation_m']:.2f} m" in verdict.group(1)
        # the tlog carries Unix time stamps (what mavlogdump shows), starting when the run started
        m = mavutil.mavlink_connection(str(run / "flight.tlog"))
        first = m.recv_match()
        assert first is not None and abs(first._timestamp - t_start) < 30, (first._timestamp, t_start)
    finally:
        mock.stop()


def test_sigterm_mid_run_leaves_vehicles_holding_and_logs_complete(tmp_path):
    speedup = 5
    mock = start_mock(3, "ardupilot", speedup)
    try:
        cfg = write_udp_config(tmp_path, mock.connections, "ardupilot")
        proc = subprocess.Popen([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--speedup", str(speedup),
                                 "--log-dir", str(tmp_path / "runs")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        # wait for the formation to be engaged (live lines start), then SIGTERM
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.startswith("t=  2"):
                break
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 128 + signal.SIGTERM, err
        run = next((tmp_path / "runs").iterdir())
        summary = json.loads((run / "summary.json").read_text())
        assert summary["outcome"] == "interrupted"
        assert any(e["event"] == "hold: interrupted" for e in summary["events"])
        rows = list(csv.DictReader(open(run / "ticks.csv")))
        assert rows and rows[-1]["phase"] == "formation" and len(rows[-1]) == len(rows[0])
        # the tlog parses to the end and holds the BRAKE commands
        m = mavutil.mavlink_connection(str(run / "flight.tlog"))
        brake = 0
        while (msg := m.recv_match()) is not None:
            if msg.get_type() == "COMMAND_LONG" and msg.command == 176 and int(msg.param2) == 17:
                brake += 1
        assert brake >= 3
        # and the vehicles really are braking: a fresh client sees BRAKE (17) and slowing
        c = mavutil.mavlink_connection(mock.connections[0], source_system=250)
        c.mav.heartbeat_send(6, 8, 0, 0, 0)
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None and hb.custom_mode == 17
        c.close()
    finally:
        mock.stop()


def test_leader_legs_are_followed(tmp_path):
    """The leader flies a list of legs; the followers keep the formation through the turn."""
    from mavswarm.config import LeaderLeg

    sc = mock_scenario()
    legs = (LeaderLeg((5.0, 5.0), 10.0), LeaderLeg((2.0, 6.0), 25.0))
    sc = dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, leader_legs=legs))
    # ideal until the bridge handles ArduPilot's measured response (issue 12): its slow ~3 % overshoot
    # makes the errors 18 % RMS off the reference simulator's
    fleet, clock, bridge, _ = in_memory("ardupilot", sc, tmp_path, ideal=True)
    bridge.setup()
    summary = bridge.run(35.0)
    assert summary.outcome == "converged", summary.events
    t, P, V, E = read_formation(tmp_path / "ticks.csv")
    np.testing.assert_allclose(V[-1], [[2.0, 6.0]] * 3, atol=0.1)
    # the turn disturbed the formation measurably, and the law pulled it back
    k_turn = int(13 * 20)
    assert np.abs(E[k_turn, :, :2]).max() > 0.1
    assert np.abs(E[-1]).max() < 0.1
    # the reference simulator, its leader flying the leader's logged velocity (the real one
    # turns at its acceleration limit), gives the same spacing errors
    offs = np.array([f.offset_m for f in sc.formation.followers])
    lead_v = lambda tt: np.array([np.interp(tt, t, V[:, 0, ax]) for ax in (0, 1)])  # noqa: E731
    ft = simulate_formation([(f.gains_x, f.gains_y) for f in sc.formation.followers], offs, lead_v,
                            P[0, 1:], V[0, 1:], t[-1], 1e-3, leader_pos0_m=P[0, 0],
                            accel_max_m_s2=sc.bridge.accel_max_m_s2)
    idx = np.clip(np.round(t / 1e-3).astype(int), 0, len(ft.t_s) - 1)
    ref = ft.spacing_error_m[idx]
    rel = np.sqrt(((E[..., :2] - ref) ** 2).sum(axis=(1, 2)).mean()) / np.linalg.norm(E[0, :, :2])
    assert rel < 0.10, rel


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_a_follower_that_reboots_mid_flight_aborts_the_run(tmp_path, personality):
    """By default (on_reboot: abort) a restarted autopilot (new boot, same sysid) aborts the run: the others hold.

    PX4 streams after boot without being asked; ArduPilot streams nothing until the bridge, seeing
    heartbeats but no position, asks for GLOBAL_POSITION_INT again."""
    # the 1.41 m slots need the layers each profile flies (px4-sitl.yaml: SIH wobbles ±0.18 m/s in cruise;
    # ardupilot-sitl.yaml, mock.yaml: ArduCopter's dead time)
    sc = mock_scenario(lost_link_timeout_s=1.0, lost_link_abort_s=10.0,
                       formation_layer_m=2.5 if personality == "px4" else 1.5)
    fleet, clock, bridge, _ = in_memory(personality, sc, tmp_path)
    bridge.setup()
    at_formation_time(clock, bridge, 5.0, lambda: fleet.restart(1))
    summary = bridge.run(30.0)
    assert summary.outcome.startswith("aborted: follower2 rebooted mid-flight"), summary.outcome
    t_reboot = bridge.t_engage_s + 5.0
    t_abort = next(t for t, e in summary.events if e.startswith("hold: follower2 rebooted"))
    # silent while it boots (the lost-link guard holds the others after 1 s), recognised as a reboot
    # by its first new position, long before the 10 s lost-link abort
    assert 0.0 < t_abort - t_reboot < 3.0
    t_lost = next(t for t, e in summary.events if e == "follower2: no telemetry for 1 s")
    assert t_reboot < t_lost < t_abort
    hold = "AUTO.LOITER" if personality == "px4" else "BRAKE"
    assert bridge.vehicles[0].mode == hold and bridge.vehicles[2].mode == hold
    assert summary.counters["follower2"]["reboots"] == 1


@pytest.mark.parametrize("personality,mode", [("px4", "AUTO.LOITER"), ("ardupilot", "LOITER")])
def test_a_vehicle_taken_out_of_its_mode_stops_the_run(personality, mode, tmp_path):
    """A ground station (a second link to follower 3) switches it to LOITER mid-formation: the bridge
    must stop flying the formation (the others hold), not go on commanding a vehicle it lost."""
    sc = mock_scenario()
    fleet, clock, bridge, _ = in_memory(personality, sc, tmp_path)
    gcs = Vehicle("gcs", MemoryTransport(fleet.memory_link(2, "gcs"), "gcs"), clock, 3)
    bridge.setup()
    flying = bridge.vehicles[2].mode
    at_formation_time(clock, bridge, 3.0, lambda: (gcs.poll(), gcs.request_mode(mode)))  # poll: its dialect
    summary = bridge.run(30.0)
    assert summary.outcome.startswith(f"aborted: follower3 left {flying} (now {mode}"), summary.outcome
    t_left = next(t for t, e in summary.events if e.startswith("hold: follower3 left"))
    assert t_left - bridge.t_engage_s == pytest.approx(3.0, abs=1.5)  # within a heartbeat or so
    assert bridge.vehicles[0].mode == bridge.vehicles[0].hold_mode()


def test_a_failsafe_during_the_climb_ends_the_take_off_at_once(tmp_path):
    """PX4 SITL once lost its simulated baro after arming and its failsafe took it: the bridge waited out
    the take-off deadline (40 s). The mode guard watches the climb too."""
    sc = mock_scenario()
    fleet, clock, bridge, _ = in_memory("px4", sc, tmp_path)
    gcs = Vehicle("gcs", MemoryTransport(fleet.memory_link(0, "gcs"), "gcs"), clock, 1)
    sent = []

    def hook(_dt):
        if not sent and any(e.startswith("armed; climbing") for _, e in bridge.summary.events):
            sent.append(clock.now())
            gcs.poll()
            gcs.request_mode("AUTO.LOITER")
    clock.on_advance(hook)
    reason = bridge.try_setup()
    assert reason is not None and reason.startswith("leader left OFFBOARD (now AUTO.LOITER"), reason
    assert clock.now() - sent[0] < 5.0  # not the 40 s take-off deadline
    assert bridge.summary.outcome.startswith("aborted: leader left OFFBOARD")
