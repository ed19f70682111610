"""bench/sitl.py's analysis, without a SITL: a mock flight's records against the reference simulator, and
``--reanalyse`` (a campaign's figures recomputed from its run directories)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavswarm.config import load_scenario
from test_bridge import in_memory
from test_sitl import campaign_module

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def px4_mock_run(tmp_path_factory):
    """One flight of configs/px4-sitl.yaml on the calibrated PX4 mock (wobble, drift), its records in a run
    directory laid out as bench/sitl.py's draws are."""
    run = tmp_path_factory.mktemp("draw-00") / "runs" / "fly-mock"
    run.mkdir(parents=True)
    sc = load_scenario(REPO / "configs" / "px4-sitl.yaml")
    _, _, bridge, tlog = in_memory("px4", sc, run, seed=0, homes_ned_m=[(0, 0, 0), (-6, -2, 0), (-2, -7, 0)])
    bridge.setup()
    bridge.run(40.0)
    tlog.close()
    return run


def test_the_smoothed_rms_takes_the_wobble_out_not_the_trajectory(px4_mock_run):
    """The logged errors carry PX4's wobble, which no simulator run reproduces sample by sample; compared as
    the settle rule sees them (2-s means) the distance from the reference shrinks — and a trajectory that
    is wrong stays wrong (the reference from another engagement state is far in both)."""
    mod = campaign_module()
    sc = load_scenario(REPO / "configs" / "px4-sitl.yaml")
    ticks = mod.read_ticks(px4_mock_run / "ticks.csv")
    raw = mod.reference_rms(sc, ticks, mod.RESPONSE["px4"])
    smooth = mod.reference_rms(sc, ticks, mod.RESPONSE["px4"], sc.bridge.settle_window_s)
    assert 0.0 < smooth < 0.75 * raw, (smooth, raw)
    # a reference engaged with other initial errors: the spacing error flipped at the first formation tick
    first = next(i for i, r in enumerate(ticks) if r["phase"] == "formation")
    wrong = [dict(r) for r in ticks]
    for nm in ("follower2", "follower3"):
        for c in ("n_m", "e_m"):
            lead = float(wrong[first][f"leader_{c}"])
            wrong[first][f"{nm}_{c}"] = str(2 * lead - float(wrong[first][f"{nm}_{c}"]))
    assert mod.reference_rms(sc, wrong, mod.RESPONSE["px4"], sc.bridge.settle_window_s) > 3 * smooth


def test_moving_mean_is_causal_and_exact():
    mod = campaign_module()
    t = np.arange(10) * 0.5
    x = np.arange(10, dtype=float)[:, None]
    m = mod._moving_mean(t, x, 1.0)  # the rows of the last second: this one and the one before
    assert m[0, 0] == 0.0 and m[1, 0] == 0.5 and m[5, 0] == 4.5


def test_reanalyse_recomputes_a_campaign_from_its_run_directories(px4_mock_run, tmp_path):
    campaign = {"machine": {}, "px4": {"binary": "px4", "rows": [
        {"spots_ne_m": [[0, 0], [-6, -2], [-2, -7]], "joins_cross": True, "exit": 0, "wall_s": 1.0,
         "outcome": "stale", "run_dir": str(px4_mock_run)},
        {"spots_ne_m": [[0, 0], [1, 1], [2, 2]], "outcome": "not flown: busy"}]}}
    src = tmp_path / "campaign.json"
    src.write_text(json.dumps(campaign))
    r = subprocess.run([sys.executable, str(REPO / "bench" / "sitl.py"), "--reanalyse", str(src)],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)["px4"]
    flown, unflown = out["rows"]
    summary = json.loads((px4_mock_run / "summary.json").read_text())
    assert flown["outcome"] == summary["outcome"] != "stale" and flown["joins_cross"] is True
    assert 0.0 < flown["reference_rms_smoothed"] < flown["reference_rms"]
    assert unflown["outcome"] == "not flown: busy"
    assert out["draws"] == 2 and out["converged"] == (summary["outcome"] == "converged")


def test_reanalyse_of_a_missing_or_garbled_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "garbled.json"
    bad.write_text("{not json")
    for path in (tmp_path / "absent.json", bad):
        r = subprocess.run([sys.executable, str(REPO / "bench" / "sitl.py"), "--reanalyse", str(path)],
                           capture_output=True, text=True, timeout=60, cwd=REPO)
        assert r.returncode == 2 and "--reanalyse" in r.stderr and "Traceback" not in r.stderr, r.stderr
