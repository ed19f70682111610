"""``mavswarm plan`` on a swarm (issue 21, point 4): a 10-vehicle V given by shape (configs/v-10.yaml) with a small
plan section — the analysis of every directed link at its own distance, the dry run and a Monte Carlo of two runs on
ten mock vehicles, the report of a plan folder with ten vehicles."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mavswarm.config import load_scenario
from mavswarm.reliability import reliability_exact

REPO = Path(__file__).resolve().parents[1]

PLAN = """extends: {base}
plan:
  bound: time_varying
  dry_run_s: 20
  runup_s: 10
  personality: ardupilot
  monte_carlo_runs: 2
  monte_carlo_hold_s: 2
  initial_spacing_error_m: 0.5
  initial_velocity_error_m_s: 0.5
  min_convergence_rate: 0.5
  seed: 0
"""


def test_plan_of_a_ten_vehicle_v(tmp_path):
    plan = tmp_path / "plan-v-10.yaml"
    plan.write_text(PLAN.format(base=REPO / "configs" / "v-10.yaml"))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(plan), "--out", str(out), "--workers", "1",
                        "--no-figures", "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    rep = json.loads(r.stdout)  # --json: the document alone
    assert rep["verdict"] == "GO", rep["reasons"]
    sc = load_scenario(REPO / "configs" / "v-10.yaml")
    links = {lk.name: lk.distance_m for lk in sc.formation.links()}
    assert len(links) == 18
    # every directed link at its own planned distance, its reliability the exact form's there
    rows = {row["link"]: row for row in rep["links"]}
    assert set(rows) == set(links)
    for name, d in links.items():
        row = rows[name]
        assert row["spacing_m"] == pytest.approx(d) and row["follower_link"] == (not name.startswith("1->"))
        want = float(reliability_exact(d, 1e-2, sc.stability.delay_requirement_s, sc.wireless.link))
        assert row["exact"] == pytest.approx(want, rel=1e-9)
    assert rows["1->10"]["spacing_m"] == pytest.approx(30.0) and not rows["1->10"]["meets_target"]
    # the dry run flew all ten through the shim on every link, never closer than the guard
    dry = rep["dry_run"]["summary"]
    assert dry["converged"] and set(dry["links"]) == set(links)
    assert dry["min_separation_m"] >= sc.bridge.min_separation_m
    mc = rep["monte_carlo"]
    assert mc["runs"] == 2 and mc["outcomes"] == {"converged": 2}
    assert mc["min_separation_m_min"] >= sc.bridge.min_separation_m
    # the plan folder's report shows the ten vehicles of its dry run
    header = (out / "dry-run" / "ticks.csv").read_text().splitlines()[0].split(",")
    assert sum(c.endswith("_n_m") for c in header) == 10
    assert (out / "report.html").stat().st_size > 100_000
