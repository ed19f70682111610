"""``mavswarm identify``: the excitation flight, the fit, the outputs (issue 14)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavswarm.config import load_scenario
from mavswarm.identify import (
    IdentifyAborted,
    IdentifySettings,
    excitation,
    fit_recording,
    fly_excitation,
    fragment_yaml,
    read_recording,
    write_outputs,
    write_recording,
)

from mockutil import free_port_block, stop_process, wait_for

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"


def mock_world(personality="ardupilot", **cfg):
    from sitl_mock import Fleet, MockConfig
    from sitl_mock import VirtualClock as MockClock

    from mavswarm.clock import VirtualClock
    from mavswarm.vehicle import MemoryTransport, Vehicle

    fleet = Fleet(count=1, personality=personality, clock=MockClock(), config=MockConfig(physics_dt_s=0.01, ideal=True, **cfg))  # known response: the lag and limit set, nothing else
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    v = Vehicle("probe", MemoryTransport(fleet.memory_link(0), "mem0"), clock, 1)
    return fleet, clock, v


def test_the_excitation_is_short_and_covers_both_axes():
    segs = excitation(IdentifySettings())
    total = sum(s.duration_s for s in segs)
    assert total <= 60.0
    assert any(s.vn_m_s > 0 for s in segs) and any(s.vn_m_s < 0 for s in segs)
    assert any(s.ve_m_s > 0 for s in segs) and any(s.ve_m_s < 0 for s in segs)
    held = [s for s in segs if s.heldout]
    assert held and held[0].vn_m_s == 3.0 and not any(s.heldout for s in segs[: segs.index(held[0])])


@pytest.mark.parametrize("personality, tau, amax", [("ardupilot", 0.45, 2.2), ("px4", 0.8, 1.2)])
def test_identify_recovers_the_mocks_lag_and_acceleration_limit(personality, tau, amax):
    _, clock, v = mock_world(personality, velocity_tau_s=tau, accel_max_m_s2=amax, velocity_noise_m_s=0.03)
    rec = fly_excitation(v, clock, IdentifySettings())
    cmd, _ = rec.arrays()
    assert cmd[-1, 0] - cmd[0, 0] <= 60.0  # at most 60 s of excitation flight
    res = fit_recording(rec)
    m = res.fit.model
    assert m.lag_s == pytest.approx(tau, rel=0.05)
    assert m.accel_max_m_s2 == pytest.approx(amax, rel=0.10)
    assert m.gain == pytest.approx(1.0, abs=0.02)
    assert m.noise_m_s == pytest.approx(0.03, rel=0.25)
    assert "accel" in res.fit.structure
    assert res.heldout_rms_fraction < 0.15
    # the confidence intervals are honest about it
    assert abs(m.lag_s - tau) < 4 * res.fit.ci95["lag_s"] + 0.005


def test_leaving_the_box_aborts_and_holds():
    _, clock, v = mock_world()
    with pytest.raises(IdentifyAborted, match="left the box"):
        fly_excitation(v, clock, IdentifySettings(box_half_m=6.0))
    assert v.mode == "BRAKE"


def test_a_stop_request_aborts_and_holds():
    _, clock, v = mock_world("px4")
    t_stop = {}

    def stop():
        if v.state.relative_alt_m > 9.5:
            t_stop.setdefault("t", clock.now())
        return "t" in t_stop and clock.now() > t_stop["t"] + 5.0

    with pytest.raises(IdentifyAborted, match="interrupted"):
        fly_excitation(v, clock, IdentifySettings(), stop_requested=stop)
    assert v.mode == "AUTO.LOITER"


def test_recording_round_trip_and_outputs(tmp_path):
    _, clock, v = mock_world()
    rec = fly_excitation(v, clock, IdentifySettings())
    write_recording(rec, tmp_path / "r.csv")
    back = read_recording(tmp_path / "r.csv")
    assert len(back.cmd) == len(rec.cmd) and len(back.vel) == len(rec.vel)
    assert [s.heldout for s in back.segments] == [s.heldout for s in rec.segments]
    res = fit_recording(back)
    paths = write_outputs(None, res, tmp_path / "out", "mock", figures=True)
    assert (tmp_path / "out" / "identify.png").stat().st_size > 10_000
    fit = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert fit["structure"] == res.fit.structure and fit["ci95"]["lag_s"] > 0
    # the fragment is a scenario section: extends it from the paper scenario
    frag = tmp_path / "out" / "vehicle_model.yaml"
    assert frag in paths
    sc_file = tmp_path / "sc.yaml"
    sc_file.write_text(f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}\n" + frag.read_text())
    sc = load_scenario(sc_file)
    assert sc.vehicle_model[0].lag_s == pytest.approx(res.fit.model.lag_s, rel=1e-3)
    assert "vehicle_model:" in fragment_yaml(res, "x")


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "mavswarm.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def test_cli_bad_input_exit_2(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    for args in (["identify", "--recording", str(bad)], ["identify", "--recording", str(tmp_path / "none.csv")],
                 ["identify", str(REPO / "configs" / "paper-triangle.yaml")], ["identify"],
                 ["identify", "udpfoo:127.0.0.1:1"], ["identify", "--recording", str(bad), "--box", "-1"]):
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr


def test_cli_identifies_a_sitl_mock_over_udp(tmp_path):
    base = free_port_block(1)
    cfg = tmp_path / "mock.json"
    cfg.write_text(json.dumps({"velocity_tau_s": 0.5, "accel_max_m_s2": 1.8, "ideal": True}))  # known response only
    mock = subprocess.Popen([sys.executable, "-m", "sitl_mock", "--exit-with-parent", "--count", "1",
                             "--base-port", str(base),
                             "--speedup", "4", "--config", str(cfg), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: mock.stdout.readline(), 20, "sitl-mock ready line")
        # 4x: at 8x a 10-ms stall of either process on a loaded 2-core machine is 80 ms of simulated time, and
        # the fit once took it for the vehicle's (lag 0.26 s instead of 0.5)
        r = run_cli("identify", f"udpout:127.0.0.1:{base}", "--speedup", "4", "--out", str(tmp_path / "id"),
                    "--no-figures", "--json", timeout=240)
    finally:
        stop_process(mock)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    fit = json.loads(r.stdout)  # --json: stdout is the document alone; progress went to stderr
    assert "armed; climbing to" in r.stderr and "held-out north" in r.stderr and "wrote " in r.stderr
    assert fit["model"]["lag_s"] == pytest.approx(0.5, rel=0.05)
    assert fit["model"]["accel_max_m_s2"] == pytest.approx(1.8, rel=0.1)
    assert (tmp_path / "id" / "recording.csv").exists() and (tmp_path / "id" / "flight.tlog").stat().st_size > 0


@pytest.mark.parametrize("name", ["arducopter", "px4-sih"])
def test_recorded_sitl_excitation_is_predicted_within_15_percent(name, tmp_path):
    """Real autopilot recordings (tests/data, flown with `mavswarm identify` on SITL; docs/vehicle-response.md)."""
    path = DATA / f"identify-{name}.csv"
    rec = read_recording(path)
    res = fit_recording(rec)
    assert res.heldout_rms_fraction < 0.15
    ref = json.loads((DATA / f"identify-{name}.fit.json").read_text())
    assert res.fit.structure == ref["structure"]
    for k, v in ref["params"].items():
        assert res.fit.params[k] == pytest.approx(v, rel=0.02, abs=1e-3), k
    r = run_cli("identify", "--recording", str(path), "--out", str(tmp_path), "--no-figures")
    assert r.returncode == 0 and "held-out" in r.stdout, r.stderr


def _mock(tmp_path, speedup="8"):
    base = free_port_block(1)
    mock = subprocess.Popen([sys.executable, "-m", "sitl_mock", "--exit-with-parent", "--count", "1",
                             "--base-port", str(base),
                             "--speedup", speedup, "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    wait_for(lambda: mock.stdout.readline(), 20, "sitl-mock ready line")
    return mock, base


def test_cli_identify_exit_1_when_a_guard_aborts(tmp_path):
    mock, base = _mock(tmp_path)
    try:
        r = run_cli("identify", f"udpout:127.0.0.1:{base}", "--speedup", "8", "--box", "6",
                    "--out", str(tmp_path / "id"), timeout=240)
    finally:
        stop_process(mock)
    assert r.returncode == 1, (r.stdout[-1000:], r.stderr[-1000:])
    assert "left the box" in r.stderr and "Traceback" not in r.stderr
    assert (tmp_path / "id" / "recording.csv").exists()  # what was flown is kept


def test_cli_identify_sigterm_holds_and_exits_143(tmp_path):
    import signal

    mock, base = _mock(tmp_path)
    try:
        p = subprocess.Popen([sys.executable, "-m", "mavswarm.cli", "identify", f"udpout:127.0.0.1:{base}",
                              "--speedup", "8", "--out", str(tmp_path / "id")], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=REPO)
        lines = []
        wait_for(lambda: (lines.append(p.stdout.readline()) or "north +small" in lines[-1]), 120,
                 "the excitation to start")
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    finally:
        stop_process(mock)
    assert p.returncode == 143, (out[-1000:], err[-1000:])
    assert "interrupted" in err and "Traceback" not in err
    assert (tmp_path / "id" / "flight.tlog").stat().st_size > 0


def test_vehicle_times_take_out_stalls_and_follow_a_drifting_clock():
    """Receive times = true times + latency, with stalls of tens of ms (a loaded machine); the vehicle's clock
    runs 1 % fast against ours. The samples are put back on our clock within the least latency seen."""
    from mavswarm.identify import vehicle_times

    rng = np.random.default_rng(4)
    t_true = np.arange(0.0, 60.0, 0.025)
    latency = 0.001 + rng.exponential(0.002, t_true.size)
    stall = rng.random(t_true.size) < 0.05
    latency[stall] += rng.uniform(0.02, 0.4, stall.sum())
    boot = 100.0 + 1.01 * t_true  # the vehicle's own clock: another origin, 1 % fast
    t = vehicle_times(t_true + latency, boot)
    assert np.abs(t - t_true).max() < 0.01  # the stalls (up to 0.4 s) are gone; drift followed
    assert np.abs((t_true + latency) - t_true).max() > 0.3


def test_identify_on_a_noise_free_mock_keeps_the_structure_that_made_it():
    """The mock's 20-ms physics step (its default) on a noise-free vehicle: a richer structure fits the stepping
    a little better, but no better than the telemetry's resolution and the residuals' colour allow; counted at
    n samples the BIC chose a 5 % "lag" of 0.28 s plus a 95 % slow part for a true 0.5-s lag."""
    from sitl_mock import Fleet, MockConfig
    from sitl_mock import VirtualClock as MockClock

    from mavswarm.clock import VirtualClock
    from mavswarm.vehicle import MemoryTransport, Vehicle

    fleet = Fleet(count=1, personality="ardupilot", clock=MockClock(),
                  config=MockConfig(physics_dt_s=0.02, ideal=True, velocity_tau_s=0.5, accel_max_m_s2=1.8))
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    v = Vehicle("probe", MemoryTransport(fleet.memory_link(0), "mem0"), clock, 1)
    res = fit_recording(fly_excitation(v, clock, IdentifySettings()))
    assert res.fit.structure == "lag+accel", res.fit.candidates
    assert res.fit.model.lag_s == pytest.approx(0.5, rel=0.05)
    assert res.fit.model.accel_max_m_s2 == pytest.approx(1.8, rel=0.05)
