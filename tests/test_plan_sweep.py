"""Sweeps: the points are the grid (or list) asked for, each point is the plan at those values, the table,
figure and design rule come out of them, and an interrupted sweep resumes to the same table."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mavswarm.config import ConfigError, Node, load_scenario_text
from mavswarm.plan import PlanSettings
from mavswarm.sweep import SweepSettings, parse_sweep_section, point_scenario, run_sweep, sweep_points, write_sweep
from mockutil import paper_plan_dict

REPO = Path(__file__).resolve().parents[1]
SMALL = PlanSettings(dry_run_s=20.0, runup_s=12.0, monte_carlo_runs=4, monte_carlo_hold_s=2.0, workers=1, seed=2)


@pytest.fixture(scope="module")
def sc():
    d = paper_plan_dict()
    return load_scenario_text(yaml.safe_dump(d), "sweep-test.yaml", allow_unstable=True)


def test_grid_and_list_points():
    g = parse_sweep_section(Node({"spacing_m": [1.0, 2.0, 3.0], "density_per_m2": [0.01, 0.1]}, "s.yaml", "sweep"))
    pts = sweep_points(g)
    assert len(pts) == 6 and pts[0] == {"spacing_m": 1.0, "density_per_m2": 0.01}
    assert pts[-1] == {"spacing_m": 3.0, "density_per_m2": 0.1}
    li = parse_sweep_section(Node({"spacing_m": [1.0, 2.0], "personality": ["ardupilot", "px4"], "mode": "list"},
                                  "s.yaml", "sweep"))
    assert sweep_points(li) == [{"spacing_m": 1.0, "personality": "ardupilot"},
                                {"spacing_m": 2.0, "personality": "px4"}]


@pytest.mark.parametrize("section, message", [
    ({}, "sweep: expected at least one axis"),
    ({"spacing_m": [1.0, -2.0]}, "sweep.spacing_m[1]: expected"),
    ({"spacing_m": [1.0, 2.0], "gain_scale": [1.0], "mode": "list"}, "same number of values"),
    ({"personality": ["ardupilot", "betaflight"]}, "sweep.personality[1]: expected one of"),
    ({"spacing_m": [1.0], "spacing": [2.0]}, "sweep.spacing: unknown key"),
])
def test_sweep_section_errors_name_the_key(section, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_sweep_section(Node(section, "s.yaml", "sweep"))


def test_a_point_is_the_plan_at_those_values(sc):
    p, st = point_scenario(sc, SMALL, {"spacing_m": 4.24, "density_per_m2": 0.05, "gain_scale": 2.0,
                                       "delay_requirement_s": 0.03, "personality": "px4"})
    assert p.formation.follower_spacing_m() == pytest.approx(4.24)
    f0, g0 = sc.formation.followers[0], p.formation.followers[0]
    assert math.atan2(*g0.offset_m) == pytest.approx(math.atan2(*f0.offset_m))  # the shape kept, scaled
    assert g0.gains_x.a == 2 * f0.gains_x.a and g0.gains_y.b_hat == 2 * f0.gains_y.b_hat
    assert p.stability.delay_requirement_s == 0.03
    assert p.wireless.interferer_densities_per_m2 == (0.05,) and st.density_per_m2 == 0.05
    assert st.personality == "px4"


def test_a_sweep_gives_the_table_the_figure_and_the_design_rule(sc, tmp_path):
    sw = SweepSettings(spacing_m=(1.41, 4.24), density_per_m2=(0.01, 0.1), convergence_target=0.99)
    rep = run_sweep(sc, SMALL, sw, checkpoint_dir=tmp_path)
    assert [(r["spacing_m"], r["density_per_m2"]) for r in rep.rows] == [(1.41, 0.01), (1.41, 0.1), (4.24, 0.01),
                                                                         (4.24, 0.1)]
    by = {(r["spacing_m"], r["density_per_m2"]): r for r in rep.rows}
    # 4.24 m at λ = 0.1: the follower link falls below the 90 % target (the paper's rule allows 2.79 m)
    assert by[(4.24, 0.1)]["verdict"] == "NO-GO" and "reliability" in by[(4.24, 0.1)]["failed_checks"]
    assert by[(4.24, 0.01)]["verdict"] == "GO" and by[(1.41, 0.1)]["verdict"] == "GO"
    assert all(r["monte_carlo_runs"] == 4 and r["convergence_rate"] == 1.0 for r in rep.rows)
    assert by[(4.24, 0.1)]["worst_follower_link_reliability"] < 0.9 < by[(1.41, 0.1)]["worst_follower_link_reliability"]
    out = write_sweep(rep, tmp_path)
    assert out["figures"] == ["sweep.png"] and (tmp_path / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    rows = list(csv.DictReader(open(tmp_path / "sweep.csv")))
    assert len(rows) == 4 and rows[3]["verdict"] == "NO-GO" and float(rows[0]["convergence_rate"]) == 1.0
    d = json.loads((tmp_path / "sweep.json").read_text())
    rule = {r["density_per_m2"]: r for r in d["design_rule"]}
    assert rule[0.1]["largest_spacing_m_go"] == 1.41 and rule[0.01]["largest_spacing_m_go"] == 4.24
    assert rule[0.1]["largest_spacing_m_meeting_convergence"] == 4.24
    assert d["throughput"]["runs"] == 16 and d["throughput"]["point_runs_per_s"] > 0
    md = (tmp_path / "sweep.md").read_text()
    assert "at λ = 0.1" in md and "largest spacing with every check passed (GO): 1.41 m" in md
    # resumed from its checkpoints (every point finished): the same table
    again = run_sweep(sc, SMALL, sw, checkpoint_dir=tmp_path)
    strip = ("wall_s",)
    assert [{k: v for k, v in r.items() if k not in strip} for r in again.rows] == \
        [{k: v for k, v in r.items() if k not in strip} for r in rep.rows]


def test_cli_runs_a_sweep_file(tmp_path):
    d = paper_plan_dict()
    d["plan"] = {"dry_run_s": 20, "runup_s": 12, "monte_carlo_runs": 3, "monte_carlo_hold_s": 2, "workers": 2}
    d["sweep"] = {"spacing_m": [1.41, 2.0], "convergence_target": 0.9}
    f = tmp_path / "sw.yaml"
    f.write_text(yaml.safe_dump(d))
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--out", str(tmp_path / "o"),
                        "--no-figures"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "largest spacing with ≥ 90.0% convergence: 2.00 m" in r.stdout
    assert (tmp_path / "o" / "sweep.csv").exists() and "point 2/2" in r.stderr
    d["sweep"] = {"spacing_m": "wide"}
    f.write_text(yaml.safe_dump(d))
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "sweep.spacing_m" in r.stderr and "Traceback" not in r.stderr


def test_the_repo_sweep_file_loads():
    from mavswarm.plan import load_plan

    sc, st = load_plan(REPO / "configs" / "plan-sweep-paper.yaml")
    sw = parse_sweep_section(Node(sc.raw_sections["sweep"], sc.source, "sweep"))
    assert len(sweep_points(sw)) == 12 and sw.monte_carlo_runs == 200
