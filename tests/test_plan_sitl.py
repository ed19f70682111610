"""Plans for the real autopilots (issue 20, point 3): the SITL plan files, take-off spots drawn per run as the
campaign draws them, the predictions set beside a campaign (--compare), and what the verdict rests on.

The numbers the dry runs give belong to the mock's personalities (which are recalibrated from time to time):
these tests hold the mechanism, not today's numbers."""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mavswarm.checkpoint import Checkpoint, CheckpointMismatch
from mavswarm.config import ConfigError, Node
from mavswarm.executors import InProcess
from mavswarm.mcstats import MonteCarloStats
from mavswarm.montecarlo import fly_chunk, replay_run, run_job, run_monte_carlo, run_spots
from mavswarm.plan import load_plan, monte_carlo_spec, parse_plan_section, run_plan, write_report
from mavswarm.plan_basis import PERSONALITIES
from mavswarm.takeoff import TakeoffDraw, closest_pair_m, draw_spots

REPO = Path(__file__).resolve().parents[1]
PLANS = {"ardupilot": REPO / "configs" / "plan-ardupilot-sitl.yaml", "px4": REPO / "configs" / "plan-px4-sitl.yaml"}
WALL = ("wall_s", "wall_s_total", "executor", "resumed_from_runs")


def without_walls(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in WALL}


def short(personality: str = "ardupilot", **changes):
    """A plan file's scenario and settings, with a short formation (the prefix stays the plan's)."""
    sc, st = load_plan(PLANS[personality])
    return sc, dataclasses.replace(st, **{"dry_run_s": 4.0, "monte_carlo_hold_s": 1.0, "workers": 1, **changes})


def planned_climb_m(summary: dict) -> float:
    """The assembly's planned separation in its climb stage, as the bridge logged it."""
    for e in summary["events"]:
        m = re.search(r"planned separation climb ([0-9.]+) m", e["event"])
        if m:
            return float(m.group(1))
    raise AssertionError("no 'planned separation climb' event: " + "; ".join(e["event"] for e in summary["events"]))


# --------------------------------------------------------------------------- #
# The plan files
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_the_sitl_plan_files_load_as_the_campaign_flies(personality):
    sc, st = load_plan(PLANS[personality])
    profile = yaml.safe_load(PLANS[personality].read_text())
    assert profile["extends"] == f"{personality}-sitl.yaml"
    assert st.personality == personality
    assert (st.dry_run_s, st.runup_s, st.monte_carlo_hold_s) == (60.0, 25.0, 0.0)  # 60 s of formation, as flown
    assert st.runup_s == sc.bridge.runup_s  # the profile's run-up
    assert st.takeoff == TakeoffDraw(16.0, 2.5, 0)  # bench/sitl.py's square and spacing, spots per run
    assert st.shim == "none" and st.shim_mode == "none"
    assert st.initial_errors_about == "scenario" and sc.simulation.initial_conditions
    assert sc.vehicles is not None and sc.bridge.formation_layer_m > 0  # the profile's bridge, not the paper's
    # every plan value is commented
    for line in PLANS[personality].read_text().splitlines():
        if re.match(r"^  [a-z_]+: \S", line):
            assert "#" in line, f"uncommented plan value: {line!r}"


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_a_short_version_of_each_sitl_plan_runs_to_a_verdict(personality, tmp_path):
    sc, st = short(personality, monte_carlo_runs=2)
    rep = run_plan(sc, st, figures=False, executor=InProcess())
    d = rep.to_dict()
    assert d["verdict"] in ("GO", "NO-GO") and d["reasons"]
    assert [c["check"] for c in d["checks"]][-1] == "Monte Carlo convergence rate"
    assert d["monte_carlo"]["runs"] == 2
    assert all("spots_ne_m" in w for w in d["monte_carlo"]["worst_runs"])
    # the dry run took off from run 0's spots
    assert planned_climb_m(d["dry_run"]["summary"]) == pytest.approx(closest_pair_m(run_spots(
        monte_carlo_spec(sc, st), 0)), abs=0.05)
    b = d["basis"]
    assert b["personality"] == personality
    assert b["calibrated_against"]["autopilot"] == PERSONALITIES[personality].autopilot
    assert ("90700977c5" if personality == "ardupilot" else "752ecd3d") in b["statement"]
    write_report(rep, tmp_path, figures=False)
    md = (tmp_path / "report.md").read_text()
    assert "## What the verdict rests on" in md and PERSONALITIES[personality].step_response in md
    assert "Predicted and flown" not in md  # no campaign given


def test_every_recording_the_basis_names_is_in_tests_data():
    for name, p in PERSONALITIES.items():
        for path in (p.step_response, p.identified_model, *p.closed_loop):
            assert glob.glob(str(REPO / path)), f"{name}: {path} is not in the repository"


# --------------------------------------------------------------------------- #
# Take-off spots
# --------------------------------------------------------------------------- #


def test_takeoff_spots_are_drawn_as_the_campaign_draws_them():
    sys.path.insert(0, str(REPO / "bench"))
    try:
        import sitl as bench_sitl
    finally:
        sys.path.remove(str(REPO / "bench"))
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(20):  # the same generator calls: the same spots
        assert draw_spots(a, 3, bench_sitl.SQUARE_M, bench_sitl.MIN_APART_M) == bench_sitl.draw_spots(b)


def test_takeoff_spots_are_per_run_reproducible_apart_and_inside_the_square():
    sc, st = load_plan(PLANS["ardupilot"])
    spec = monte_carlo_spec(sc, st, runs=300)
    t = st.takeoff
    sets = [run_spots(spec, k) for k in range(300)]
    assert sets == [run_spots(spec, k) for k in range(300)]  # a function of (seed, k)
    assert len(set(sets)) == 300  # every run its own
    assert run_spots(monte_carlo_spec(sc, dataclasses.replace(st, seed=2), runs=300), 5) != sets[5]
    for spots in sets:
        p = np.array(spots)
        assert len(p) == len(sc.formation.followers) + 1 and tuple(p[0]) == (0.0, 0.0)  # relative to the leader
        assert (p.max(0) - p.min(0) <= t.square_m).all()  # inside one square_m x square_m square
        assert closest_pair_m(p) >= t.min_apart_m
    # uniform in the square: the followers' offsets from the leader spread over (-16, 16) in both axes
    rel = np.concatenate([np.array(s)[1:] for s in sets])
    assert rel.min() < -12 and rel.max() > 12 and abs(rel.mean()) < 1.0
    # the spots are a stream of their own: a run's initial errors are the same with and without them
    plain = monte_carlo_spec(sc, dataclasses.replace(st, takeoff=None), runs=300)
    for k in (0, 7):
        assert run_job(spec, k).scenario == run_job(plain, k).scenario
        assert run_job(plain, k).homes_ned_m is None and run_job(plain, k).prefix_id == 0  # as before
        assert run_job(spec, k).prefix_id is None  # spots of its own: its own prefix


def test_each_run_flies_its_own_drawn_spots_bit_for_bit_in_a_chunk():
    """The assembly a run plans is from its drawn spots (climbing over them, the closest pair of spots is
    the planned climb separation); a chunk's runs are exactly the runs replayed alone."""
    sc, st = short(monte_carlo_runs=2)
    spec = dataclasses.replace(monte_carlo_spec(sc, st), chunk_size=2)
    replays = [replay_run(spec, k, record=False) for k in range(2)]
    climbs = [planned_climb_m(r.summary) for r in replays]
    for k, climb in enumerate(climbs):
        assert climb == pytest.approx(closest_pair_m(run_spots(spec, k)), abs=0.02)
    assert abs(climbs[0] - climbs[1]) > 0.05  # (these two draws differ: the spots did take effect)
    chunk = fly_chunk(spec, 0, "own-prefix")
    alone = MonteCarloStats()
    for k, r in enumerate(replays):
        job = run_job(spec, k)
        alone.add(k, r, job.scenario.simulation.initial_conditions, [h[:2] for h in job.homes_ned_m])
    assert without_walls(chunk.to_dict()) == without_walls(alone.to_dict())
    assert [w["spots_ne_m"] for w in sorted(chunk.worst, key=lambda w: w["run"])] == [
        [list(s) for s in run_spots(spec, k)] for k in range(2)]


def test_the_runs_of_a_spot_set_share_its_prefix_bit_for_bit():
    sc, st = short(monte_carlo_runs=4, takeoff=TakeoffDraw(spot_sets=2))
    spec = dataclasses.replace(monte_carlo_spec(sc, st), chunk_size=4)
    assert run_spots(spec, 0) == run_spots(spec, 2) != run_spots(spec, 1) == run_spots(spec, 3)
    assert [run_job(spec, k).prefix_id for k in range(4)] == [0, 1, 0, 1]
    chunk = fly_chunk(spec, 0, "spot-sets")
    alone = MonteCarloStats()
    for k in range(4):
        job = run_job(spec, k)
        r = replay_run(spec, k, record=False)
        assert planned_climb_m(r.summary) == pytest.approx(closest_pair_m(run_spots(spec, k)), abs=0.02)
        alone.add(k, r, job.scenario.simulation.initial_conditions, [h[:2] for h in job.homes_ned_m])
    assert without_walls(chunk.to_dict()) == without_walls(alone.to_dict())


def _StopAfter(n: int):
    """In-process, then Ctrl-C after ``n`` chunks, one worker (tests/test_plan_scale.py's)."""
    from test_plan_scale import _StopAfter as StopAfter

    return StopAfter(n, workers=1)


def test_a_monte_carlo_with_drawn_spots_resumes_to_the_uninterrupted_result(tmp_path):
    sc, st = short(monte_carlo_runs=4)
    spec = dataclasses.replace(monte_carlo_spec(sc, st), chunk_size=1)
    whole = run_monte_carlo(spec, InProcess())
    ck = Checkpoint(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        run_monte_carlo(spec, _StopAfter(2), checkpoint=ck)
    assert ck.saved_runs == 2
    resumed = run_monte_carlo(spec, InProcess(), checkpoint=Checkpoint(tmp_path))
    assert without_walls(resumed.to_dict()) == without_walls(whole.to_dict())
    assert resumed.sim_s_total == whole.sim_s_total
    # the take-off draw is part of what the checkpoint belongs to
    for other in (dataclasses.replace(spec, takeoff=None), dataclasses.replace(spec, takeoff=TakeoffDraw(12.0)),
                  dataclasses.replace(spec, shim_mode=None), dataclasses.replace(spec, errors_about="zero")):
        with pytest.raises(CheckpointMismatch, match="another plan"):
            Checkpoint(tmp_path).load(other)


def test_a_spec_without_the_new_settings_keeps_its_fingerprint():
    """Checkpoints written before take-off spots, shims and initial-error centres existed still resume."""
    sc, st = load_plan(REPO / "configs" / "plan-paper.yaml")
    spec = monte_carlo_spec(sc, st)
    base = dataclasses.replace(spec.base, raw_sections={}, source="")
    old = hashlib.sha256(repr(dataclasses.replace(spec, base=base, runs=0, chunk_size=1)).encode()).hexdigest()[:16]
    assert spec.fingerprint() == old
    assert dataclasses.replace(spec, takeoff=TakeoffDraw()).fingerprint() != old


def test_takeoff_section_validation(tmp_path):
    node = Node({"takeoff": {"square_m": 16, "min_apart": 2.5}}, "p.yaml", "plan")
    with pytest.raises(ConfigError, match="plan.takeoff.min_apart: unknown key"):
        parse_plan_section(node)
    with pytest.raises(ConfigError, match="plan.takeoff.spot_sets: expected an integer >= 0 and <= 64"):
        parse_plan_section(Node({"takeoff": {"spot_sets": 65}}, "p.yaml", "plan"))
    with pytest.raises(ConfigError, match="plan.takeoff.min_apart_m: .*cannot fit"):
        parse_plan_section(Node({"takeoff": {"square_m": 2, "min_apart_m": 3}}, "p.yaml", "plan"))
    with pytest.raises(ConfigError, match="plan.shim: expected one of auto, none"):
        parse_plan_section(Node({"shim": "model"}, "p.yaml", "plan"))
    assert parse_plan_section(Node({"takeoff": None}, "p.yaml", "plan")).takeoff is None
    # spots that do not fit are refused when the plan is loaded, naming the key
    f = tmp_path / "crowded.yaml"
    f.write_text(f"extends: {PLANS['ardupilot']}\nplan: {{takeoff: {{square_m: 3, min_apart_m: 2.9}}}}\n")
    with pytest.raises(ConfigError, match=r"crowded.yaml: plan.takeoff: 3 take-off spots at least 2.9 m apart"):
        load_plan(f)


# --------------------------------------------------------------------------- #
# --compare
# --------------------------------------------------------------------------- #


def campaign_doc(personality: str = "ardupilot") -> dict:
    """A bench/sitl.py campaign JSON with four draws: three flown (two converged), one not flown."""
    rows = [
        {"spots_ne_m": [[0, 0], [-5.9, 0.0], [-3.2, -8.4]], "outcome": "converged", "settling_time_s": 12.0,
         "worst_spacing_error_m": 2.3, "min_separation_m": 1.8},
        {"spots_ne_m": [[0, 0], [-0.4, -5.4], [-3.1, -6.2]], "outcome": "converged", "settling_time_s": 14.0,
         "worst_spacing_error_m": 2.5, "min_separation_m": 1.6},
        {"spots_ne_m": [[0, 0], [8.8, 0.3], [4.5, 11.5]], "outcome": "not converged", "settling_time_s": None,
         "worst_spacing_error_m": 3.1, "min_separation_m": 1.4},
        {"spots_ne_m": [[0, 0], [2.0, 2.0], [9.0, 1.0]], "outcome": "not flown: no SITL build at X on Y"},
    ]
    return {"seed": 1, "duration_s": 60.0, "square_m": 16.0, "min_apart_m": 2.5,
            personality: {"binary": "/opt/arducopter", "draws": len(rows), "rows": rows}}


class _Run:
    def __init__(self, settle, worst, sep) -> None:
        conv = settle is not None
        self.seed, self.density_per_m2, self.wall_s, self.sim_s = 1, 0.0, 0.1, 80.0
        self.summary = {"converged": conv, "outcome": "converged" if conv else "not converged",
                        "settling_time_s": settle, "worst_spacing_error_m": worst, "min_separation_m": sep,
                        "formation_duration_s": 60.0}

    def within_tau(self):
        return 0, 0


def test_the_comparison_sets_the_predicted_figures_beside_the_flown(tmp_path):
    from mavswarm.campaign_compare import compare, compare_markdown, load_campaign

    path = tmp_path / "campaign.json"
    path.write_text(json.dumps(campaign_doc()))
    c = load_campaign(path, "ardupilot")
    assert (c.draws, c.flown, c.converged, c.settling_s) == (4, 3, 2, (12.0, 14.0))
    mc = MonteCarloStats()
    for k, args in enumerate([(10.0, 2.0, 2.0), (11.0, 2.2, 1.9), (12.0, 2.4, 1.7), (None, 3.0, 1.5)]):
        mc.add(k, _Run(*args))
    _, st = load_plan(PLANS["ardupilot"])
    d = compare(mc, c, st)
    assert d["flown_figures"]["convergence_rate"] == pytest.approx(2 / 3)
    assert d["flown_figures"]["settling_time_s_median"] == 13.0
    assert d["flown_figures"]["settling_time_s_p90"] == pytest.approx(13.8)
    assert d["flown_figures"]["worst_spacing_error_m_max"] == 3.1 and d["flown_figures"]["min_separation_m_min"] == 1.4
    assert d["predicted"]["convergence_rate"] == 0.75 and d["predicted"]["settling_time_s_median"] == 11.0
    assert d["predicted"]["worst_spacing_error_m_median"] == pytest.approx(2.3)
    assert d["settling_median_ratio"] == pytest.approx(11.0 / 13.0)
    assert d["min_separation_difference_m"] == pytest.approx(0.1)
    assert d["flown_values"]["settling_time_s"] == [12.0, 14.0]
    assert any("small sample" in n for n in d["notes"])
    md = "\n".join(compare_markdown(d, "compare.png"))
    assert "| settling time, median | 11.00 s | 13.00 s | -2.00 s |" in md
    assert "| minimum separation, smallest | 1.50 m | 1.40 m | +0.10 m |" in md


def test_cli_compare_writes_the_figure_the_table_and_the_json_block(tmp_path):
    pytest.importorskip("matplotlib")
    camp = tmp_path / "campaign.json"
    camp.write_text(json.dumps(campaign_doc()))
    plan = tmp_path / "plan.yaml"
    plan.write_text(f"extends: {PLANS['ardupilot']}\nplan: {{dry_run_s: 4, monte_carlo_hold_s: 1, workers: 1}}\n")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(plan), "--runs", "2", "--out", str(out),
                        "--compare", str(camp)], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode in (0, 1), r.stderr
    assert "compare with" in r.stderr and "settling median" in r.stderr
    assert (out / "compare.png").stat().st_size > 10_000
    d = json.loads((out / "report.json").read_text())
    c = d["compare"]
    assert c["flown"] == 3 and c["draws"] == 4 and c["predicted_runs"] == 2
    assert c["flown_figures"]["settling_time_s_median"] == 13.0
    for key in ("convergence_rate", "settling_time_s_median", "settling_time_s_p90", "worst_spacing_error_m_max",
                "min_separation_m_min"):
        assert key in c["predicted"] and key in c["flown_figures"]
    assert "compare.png" in d["figures"]
    pc = d["basis"]["predicted_campaign"]
    assert pc["campaign"] == str(camp) and pc["settling_median_ratio"] == c["settling_median_ratio"]
    md = (out / "report.md").read_text()
    assert "## Predicted and flown" in md and "| convergence rate | " in md and "| 66.7% |" in md
    assert "![compare.png](compare.png)" in md
    assert "settling median predicted / flown" in md  # the basis says how well it predicted the campaign


@pytest.mark.parametrize("content, message", [
    (None, "cannot read it"),
    ("{not json", "not a JSON file"),
    (json.dumps([1, 2]), "expected a bench/sitl.py campaign"),
    (json.dumps(campaign_doc("px4")), "no ardupilot campaign in it (the plan flies the ardupilot personality; "
                                      "the file has px4)"),
    (json.dumps({"ardupilot": {"rows": [{"outcome": "not flown: no build"}]}}), "none of its 1 ardupilot draws flew"),
])
def test_cli_a_bad_compare_file_is_one_clear_line_and_exit_2(tmp_path, content, message):
    camp = tmp_path / "campaign.json"
    if content is not None:
        camp.write_text(content)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(PLANS["ardupilot"]), "--out",
                        str(tmp_path / "out"), "--no-figures", "--compare", str(camp)],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"mavswarm plan: --compare {camp}: "), r.stderr
    assert message in lines[0]
    assert not (tmp_path / "out" / "report.json").exists()  # nothing flown, nothing written


def test_the_run_count_estimate_counts_the_prefix_each_run_flies():
    """With spots per run every run flies its take-off, assembly and run-up: the estimate says so."""
    from mavswarm.montecarlo import estimate_wall_s

    sc, st = load_plan(PLANS["ardupilot"])
    per_run = monte_carlo_spec(sc, st, runs=100)
    shared = monte_carlo_spec(sc, dataclasses.replace(st, takeoff=None), runs=100)
    sets = monte_carlo_spec(sc, dataclasses.replace(st, takeoff=TakeoffDraw(spot_sets=4)), runs=100)
    lead = shared.base.bridge.runup_ic_s
    assert estimate_wall_s(shared, 100.0, 2, 60.0, prefix_s=50.0) == pytest.approx(100 * (lead + 60.0) / 100.0 / 2)
    assert estimate_wall_s(per_run, 100.0, 2, 60.0, prefix_s=50.0) == pytest.approx(100 * 110.0 / 100.0 / 2)
    assert estimate_wall_s(sets, 100.0, 2, 60.0, prefix_s=50.0) == pytest.approx(
        100 * (lead + 60.0) / 100.0 / 2 + 4 * 50.0 / 100.0)
