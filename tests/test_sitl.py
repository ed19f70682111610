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
