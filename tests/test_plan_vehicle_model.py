"""`mavswarm plan` on a plan with a `vehicle_model:` section (the fragment `mavswarm identify` writes): a verdict and a
report.json carrying the with-vehicle figures, never a traceback (issue 20, point 5)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WITH_VEHICLE_CHECK = "delay requirement within the with-vehicle bound"


def vehicle_plan(tmp_path: Path) -> Path:
    """A small, fast plan on the identified ArduCopter profile."""
    f = tmp_path / "plan-vehicle.yaml"
    f.write_text(f"extends: {REPO / 'configs' / 'vehicle-arducopter.yaml'}\n"
                 "plan: {bound: time_varying, dry_run_s: 20, runup_s: 10, personality: ardupilot, "
                 "monte_carlo_runs: 4, workers: 2, initial_spacing_error_m: 0.5, "
                 "initial_velocity_error_m_s: 0.5, seed: 0}\n")
    return f


def plan_cli(plan: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(plan), "--out", str(out),
                           "--no-figures", *extra], capture_output=True, text=True, timeout=300, cwd=REPO)


def check_with_vehicle_report(d: dict) -> None:
    assert d["verdict"] in ("GO", "NO-GO")
    wv = d["analysis"]["with_vehicle"]
    assert wv["vehicle_models"] and wv["vehicle_models"][0]["lag_s"] == 0.497
    assert wv["velocity_time_constant_s"] > 0
    for key in ("constant_delay_margin_s", "time_varying_bound_s"):
        assert wv[key] == "inf" or (isinstance(wv[key], float) and wv[key] > 0), (key, wv[key])
    assert isinstance(wv["requirement_met"]["constant_delay"], bool)
    assert isinstance(wv["requirement_met"]["time_varying_bound"], bool)
    assert WITH_VEHICLE_CHECK in [c["check"] for c in d["checks"]]
    assert d["monte_carlo"]["runs"] == 4


def test_plan_with_a_vehicle_model_writes_its_report_and_a_verdict(tmp_path):
    plan = vehicle_plan(tmp_path)
    r = plan_cli(plan, tmp_path / "o")
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode in (0, 1), r.stderr
    first = r.stdout.splitlines()[0]
    assert first.startswith(("GO: ", "NO-GO: ")), r.stdout
    assert f"] {WITH_VEHICLE_CHECK}: " in r.stdout
    d = json.loads((tmp_path / "o" / "report.json").read_text())
    check_with_vehicle_report(d)
    assert first.split(":")[0] == d["verdict"]
    assert "Verdict: " + d["verdict"] in (tmp_path / "o" / "report.md").read_text()

    # --json: stdout is the JSON document alone, the same report
    r = plan_cli(plan, tmp_path / "j", "--json")
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode in (0, 1), r.stderr
    dj = json.loads(r.stdout)
    check_with_vehicle_report(dj)
    assert dj["verdict"] == d["verdict"]


def test_json_ready_turns_numpy_values_into_plain_python():
    from mavswarm.jsonable import json_default, json_ready

    d = json_ready({"b": np.bool_(True), "f": np.float64(0.5), "i": np.int64(3), "a": np.arange(3),
                    "nested": [(np.float32(1.5), np.False_)], "c": np.complex128(1 - 2j), "p": Path("/x"),
                    "inf": math.inf})
    assert d == {"b": True, "f": 0.5, "i": 3, "a": [0, 1, 2], "nested": [[1.5, False]], "c": [1.0, -2.0],
                 "p": "/x", "inf": math.inf}
    assert type(d["b"]) is bool and type(d["f"]) is float and type(d["i"]) is int
    assert type(d["nested"][0][1]) is bool
    # and as json.dumps' default, for anything that did not go through json_ready
    assert json.loads(json.dumps({"b": np.bool_(False), "x": np.float64(2.0)}, default=json_default)) == \
        {"b": False, "x": 2.0}
