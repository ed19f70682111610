"""Real autopilots: the bridge on ArduCopter SITL and PX4 SITL (SIH), from the crossing take-off spots.

Run with the builds given (they are not part of this project; see docs/bridge.md, "Real autopilots"):

    MAVSWARM_ARDUCOPTER=.../build/sitl/bin/arducopter MAVSWARM_PX4=.../build/px4_sitl_default/bin/px4 \\
        ip netns exec swarm python -m pytest -m sitl tests/test_sitl.py

SITL listens on every interface, so these run only inside a network namespace that has nothing but
loopback. Without a build, or outside such a namespace, each test reports why it was not run.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from types import SimpleNamespace

import pytest

REPO = Path(__file__).resolve().parents[1]
CROSSING_SPOTS_NE_M = [(0.0, 0.0), (-6.0, -2.0), (-2.0, -7.0)]  # issue 12: follower paths cross
ENV = {"ardupilot": "MAVSWARM_ARDUCOPTER", "px4": "MAVSWARM_PX4"}

pytestmark = pytest.mark.sitl


def campaign_module():
    spec = importlib.util.spec_from_file_location("bench_sitl", REPO / "bench" / "sitl.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def sitl_build(autopilot: str) -> Path:
    path = os.environ.get(ENV[autopilot])
    if not path or not Path(path).is_file():
        pytest.skip(f"not run: no SITL build ({ENV[autopilot]} names none)")
    mod = campaign_module()
    if not mod.only_loopback():
        pytest.skip("not run: SITL must run in a loopback-only network namespace (ip netns exec NAME ...)")
    busy = mod.instances_free(autopilot)
    if busy:
        pytest.skip(f"not run: {busy}")
    return Path(path)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_crossing_take_off_spots_assemble_and_fly_without_tripping_a_guard(autopilot, tmp_path):
    binary = sitl_build(autopilot)
    mod = campaign_module()
    args = SimpleNamespace(speedup=1.0, duration=40.0, bridge=[])
    row = mod.fly_draw(autopilot, binary, CROSSING_SPOTS_NE_M, tmp_path, args)
    assert row["joins_cross"]
    assert not str(row["outcome"]).startswith(("aborted", "no summary", "not flown")), row
    guard = mod.load_scenario(mod.CONFIGS[autopilot]).bridge.min_separation_m
    assert row["assembly_min_separation_m"] >= guard, row
    assert row["min_separation_m"] >= guard, row
    # both converge (the campaign, docs/bridge.md "Real autopilots": ArduCopter 10 of 10, PX4 10 of 10), near
    # the reference: ArduCopter's raw errors within 6-7 % RMS of it; PX4's raw ones carry its cruise wobble,
    # which no simulator run reproduces sample by sample, so as the settle rule sees both (2-s means: 7-11 %)
    assert row["outcome"] == "converged", row
    if autopilot == "ardupilot":
        assert row["reference_rms"] < 0.25, row
    else:
        assert row["reference_rms_smoothed"] < 0.25, row


# ------------------------------------------------------------------------------------------ swarms (issue 21)
SWARM = """\
extends: {config}
formation:
  shape: v
  count: 5
  spacing_m: 6.0
  heading_deg: 0
  gains: {{a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}
bridge:
  formation_layer_m: 0   # 6 m between slots: no height stagger needed
"""


def swarm_config(autopilot: str, tmp_path: Path) -> Path:
    """configs/ARDUPILOT-sitl.yaml (or px4-sitl.yaml) with a 5-vehicle V (6 m) instead of the paper's triangle; its
    vehicles: section (the base config's) names two followers: `mavswarm sitl` prints all five endpoints, and
    `fly --sitl` takes the swarm's (mavswarm.sitl_instances.swarm_scenario)."""
    p = tmp_path / f"{autopilot}-v5.yaml"
    p.write_text(SWARM.format(config=REPO / "configs" / f"{autopilot}-sitl.yaml"))
    return p


def swarm_build(autopilot: str) -> Path:
    """The build, in a loopback-only namespace with five free instances (else the test says why it is skipped)."""
    path = os.environ.get(ENV[autopilot])
    if not path or not Path(path).is_file():
        pytest.skip(f"not run: no SITL build ({ENV[autopilot]} names none)")
    from mavswarm.sitl_instances import block_busy
    from mavswarm.sitl_launcher import only_loopback

    if not only_loopback():
        pytest.skip("not run: SITL must run in a loopback-only network namespace (ip netns exec NAME ...)")
    from mavswarm.sitl_instances import max_instances

    # the launcher takes the lowest free block of five (other SITL runs on this machine may hold some)
    reasons = [block_busy(autopilot, k0, 5) for k0 in range(0, min(max_instances(autopilot), 60) - 4)]
    if all(reasons):
        pytest.skip(f"not run: no free block of five instances ({reasons[0]})")
    return Path(path)


def _sitl_processes(binary: Path, under: Path) -> list[int]:
    """Processes running ``binary`` in a directory under ``under``: the test's instances that are still running."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if Path(os.readlink(d / "exe")) == binary.resolve() and \
                        Path(os.readlink(d / "cwd")).is_relative_to(under.resolve()):
                    out.append(int(d.name))
            except OSError:
                pass
    return out


def _flown(run_dir: Path, guard_m: float) -> dict:
    import json

    summary = json.loads(next(run_dir.glob("*/summary.json")).read_text())
    assert summary["outcome"] == "converged", summary["outcome"]
    assert summary["min_separation_m"] >= guard_m, summary["min_separation_m"]
    events = [e["event"] for e in summary["events"]]
    assert any(e.startswith("assembled at hover") for e in events)
    assert not any("guard" in e and "abort" in e for e in events), events
    return summary


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_five_vehicles_fly_through_fly_sitl(autopilot, tmp_path):
    """`mavswarm fly CONFIG --sitl BUILD` on a V of five whose config names two followers' endpoints: starts five
    instances, assembles the V from the launcher's take-off grid, converges without the guard, and stops every
    instance. (PX4: the five are switched to OFFBOARD and armed together, each climbing as soon as it is armed;
    one by one, the leader sat armed on the ground for > 10 s and PX4 disarmed it: COM_DISARM_PRFLT.)"""
    import subprocess
    import sys

    binary = swarm_build(autopilot)
    cfg = swarm_config(autopilot, tmp_path)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--sitl", str(binary), "--duration",
                        "40", "--log-dir", str(tmp_path / "runs")], capture_output=True, text=True, timeout=600,
                       cwd=REPO)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    name = "ArduCopter" if autopilot == "ardupilot" else "PX4"
    assert f"stopped 5 {name} instances" in r.stderr, r.stderr[-2000:]
    _flown(tmp_path / "runs", 1.0)
    assert not _sitl_processes(binary, tmp_path)  # none left running


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_five_vehicles_fly_on_the_swarm_mavswarm_sitl_starts(autopilot, tmp_path):
    """`mavswarm sitl` starts five instances and prints the vehicles: section; `mavswarm fly` with it converges;
    SIGTERM stops the supervisor and every instance."""
    import signal
    import subprocess
    import sys

    import yaml

    from mockutil import OutputLines, stop_process

    binary = swarm_build(autopilot)
    cfg = swarm_config(autopilot, tmp_path)
    sup = subprocess.Popen([sys.executable, "-m", "mavswarm.cli", "sitl", str(cfg), "--autopilot", autopilot,
                            "--binary", str(binary), "--workdir", str(tmp_path / "sitl"), "--ready-timeout", "120"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        lines, got = OutputLines(sup.stdout), []
        for line in lines.new_lines(180):
            got.append(line)
            if len(got) == 5 + 5:  # vehicles:, dialect, 2 timeouts, leader, followers:, 4 followers
                break
        vehicles = yaml.safe_load("".join(got))
        assert len(vehicles["vehicles"]["followers"]) == 4, got
        flown = tmp_path / "flown.yaml"
        flown.write_text(cfg.read_text() + "".join(got))
        r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(flown), "--duration", "40",
                            "--log-dir", str(tmp_path / "runs")], capture_output=True, text=True, timeout=600,
                           cwd=REPO)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        _flown(tmp_path / "runs", 1.0)
        assert sup.poll() is None  # the swarm is still supervised after the flight
        assert len(_sitl_processes(binary, tmp_path)) >= 5
        sup.send_signal(signal.SIGTERM)
        assert sup.wait(60) == 0
    finally:
        if sup.poll() is None:
            stop_process(sup, 30)
    assert not _sitl_processes(binary, tmp_path)
