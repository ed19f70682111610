"""`mavswarm plan`: the verdict flips for the right reasons; every figure is written."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mavswarm.config import Node, load_scenario_text
from mavswarm.plan import PlanSettings, dry_run, load_plan, parse_plan_section, run_plan, write_report
from mockutil import paper_plan_dict

REPO = Path(__file__).resolve().parents[1]
QUICK = PlanSettings(dry_run_s=20.0, runup_s=15.0, monte_carlo_runs=4, workers=2, seed=1)


def paper_dict():
    return paper_plan_dict()


def scenario(d, allow_unstable=True):
    return load_scenario_text(yaml.safe_dump(d), "plan-test.yaml", allow_unstable=allow_unstable)


def test_paper_plan_is_go_and_writes_every_figure(tmp_path):
    sc = scenario(paper_dict())
    rep = run_plan(sc, QUICK)
    assert rep.go, rep.checks
    names = [n for n, _, _ in rep.checks]
    assert names == ["delay requirement within the stability bound", "follower-link reliability meets the target",
                     "dry run converges", "Monte Carlo convergence rate"]
    assert rep.mc_stats()["convergence_rate"] == 1.0
    out = write_report(rep, tmp_path)
    assert sorted(out["figures"]) == ["fig2_errors.png", "fig3_reliability.png", "trajectories.png"]
    for f in out["figures"]:
        data = (tmp_path / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    d = json.loads((tmp_path / "report.json").read_text())
    assert d["verdict"] == "GO" and d["bound_used"] == "time_varying"
    assert d["bound_s"] == pytest.approx(0.45417, abs=1e-4)
    assert d["monte_carlo"]["runs"] == 4
    md = (tmp_path / "report.md").read_text()
    assert "**Verdict: GO**" in md and "fig3_reliability.png" in md


def test_spacing_too_large_for_the_density_is_no_go():
    d = paper_dict()
    # follower 3 moved so the followers are 5 m apart: at λ = 0.1 the 90 % rule allows 2.79 m
    d["formation"]["followers"][1]["offset_m"] = [3.0 + 3.0, 4.0 - 4.0]
    d["formation"].pop("pair_targets_m")
    d["simulation"]["initial_conditions"] = []
    rep = run_plan(scenario(d), dataclasses.replace(QUICK, monte_carlo_runs=0), figures=False)
    assert not rep.go
    failed = [n for n, ok, _ in rep.checks if not ok]
    assert failed == ["follower-link reliability meets the target"]
    assert "spacing must be below 2.79 m" in " ".join(rep.reasons)
    # and with only the low density planned the same spacing is fine
    d["wireless"]["interferer_densities_per_m2"] = [1e-2]
    rep2 = run_plan(scenario(d), dataclasses.replace(QUICK, monte_carlo_runs=0), figures=False)
    assert rep2.go, rep2.checks


def test_unstable_gains_are_no_go_not_an_error():
    d = paper_dict()
    d["formation"]["followers"][0]["gains"] = {"a": 21.125, "b": 1.089, "a_hat": 0.288, "b_hat": 52.423}
    d["formation"]["followers"][1]["gains"] = {"a": 0.229, "b": 0.079, "a_hat": 20.922, "b_hat": 12.166}
    rep = run_plan(scenario(d), QUICK, figures=False)
    assert not rep.go
    assert rep.checks[0][0] == "stable without delay" and not rep.checks[0][1]
    assert "unstable even without delay" in rep.reasons[0]
    assert rep.dry is None and not rep.monte_carlo  # nothing flown


def test_requirement_beyond_the_chosen_bound_is_no_go():
    d = paper_dict()
    d["stability"]["delay_requirement_s"] = 0.030
    sc = scenario(d)
    # 30 ms: within the certified time-varying bound (454 ms), beyond Corollary 1 (34.8 ms)? no: within
    assert run_plan(sc, dataclasses.replace(QUICK, monte_carlo_runs=0, bound="corollary1"), figures=False).go is not False
    d["stability"]["delay_requirement_s"] = 0.040
    rep = run_plan(scenario(d), dataclasses.replace(QUICK, monte_carlo_runs=0, bound="corollary1"), figures=False)
    assert [n for n, ok, _ in rep.checks if not ok][0] == "delay requirement within the stability bound"
    rep_tv = run_plan(scenario(d), dataclasses.replace(QUICK, monte_carlo_runs=0), figures=False)
    assert rep_tv.checks[0][1]  # 40 ms is fine against the certified time-varying bound


def test_dry_run_is_deterministic_for_a_seed():
    sc = scenario(paper_dict())
    a = dry_run(sc, seed=5, duration_s=10.0, runup_s=10.0)
    b = dry_run(sc, seed=5, duration_s=10.0, runup_s=10.0)
    assert a.summary["final_spacing_error_m"] == b.summary["final_spacing_error_m"]
    assert a.summary["links"]["2->3"]["count"] == b.summary["links"]["2->3"]["count"] > 0
    assert a.sim_s > 30.0


def test_plan_section_validation():
    with pytest.raises(Exception) as exc:
        parse_plan_section(Node({"bound": "sometimes"}, "p.yaml", "plan"))
    assert "p.yaml: plan.bound: expected one of time_varying, constant, corollary1" in str(exc.value)
    with pytest.raises(Exception, match="plan.monte_carlo_runz: unknown key"):
        parse_plan_section(Node({"monte_carlo_runz": 3}, "p.yaml", "plan"))


def test_cli_plan_exit_codes(tmp_path):
    d = paper_dict()
    d["plan"] = {"dry_run_s": 20, "runup_s": 10, "monte_carlo_runs": 2, "workers": 1}  # ArduCopter settles in ~13 s
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(d))
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(good), "--out", str(tmp_path / "g"),
                        "--no-figures"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("GO:") and "monte carlo: 2/2" in r.stderr
    assert (tmp_path / "g" / "report.md").exists()
    assert "Figures skipped: --no-figures" in (tmp_path / "g" / "report.md").read_text()
    d["formation"]["followers"][1]["offset_m"] = [6.0, 0.0]
    d["formation"].pop("pair_targets_m")
    d["simulation"]["initial_conditions"] = []
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(d))
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(bad), "--out", str(tmp_path / "b"),
                        "--no-figures", "--runs", "0"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and r.stdout.startswith("NO-GO:")
    bad.write_text("plan: [1, 2\n")
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "invalid YAML" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("how", ["SIGTERM", "Ctrl-C"])
def test_plan_stopped_by_a_signal_leaves_no_worker_behind(tmp_path, how):
    """SIGTERM to the plan, or Ctrl-C to its whole process group (its pool workers included), mid
    Monte Carlo: one line, 143 / 130, and every process of the session gone."""
    import os
    import signal

    from mockutil import wait_for

    d = paper_dict()
    d["plan"] = {"dry_run_s": 15, "runup_s": 10, "monte_carlo_runs": 2000, "workers": 2}
    f = tmp_path / "long.yaml"
    f.write_text(yaml.safe_dump(d))
    p = subprocess.Popen([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--out", str(tmp_path / "o"),
                          "--no-figures"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        def session_size() -> int:  # processes in the plan's session (Linux /proc)
            n = 0
            for stat in Path("/proc").glob("[0-9]*/stat"):
                try:
                    n += int(stat.read_text().rsplit(")", 1)[1].split()[3]) == p.pid  # field 5: pgrp
                except (OSError, ValueError, IndexError):
                    pass
            return n
        # into the Monte Carlo: the plan and its two pool workers (started by the Monte Carlo)
        wait_for(lambda: session_size() >= 3, 60, "the Monte Carlo's workers")
        if how == "SIGTERM":
            p.send_signal(signal.SIGTERM)
        else:
            os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == (143 if how == "SIGTERM" else 130), err
        assert "Traceback" not in err and err.strip().splitlines()[-1] in ("mavswarm: terminated",
                                                                          "mavswarm: interrupted")

        def session_gone():
            try:
                os.killpg(p.pid, 0)
                return False
            except ProcessLookupError:
                return True
        wait_for(session_gone, 10, "every process of the plan's session to exit")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)


def test_a_run_that_fails_is_reported_not_fatal(monkeypatch):
    """An unexpected error in one resumed run is that run's outcome; the chunk goes on with the others."""
    import numpy as np

    from mavswarm.bridge import Bridge
    from mavswarm.dryrun import _Job
    from mavswarm.montecarlo import fly_jobs, random_initial_conditions
    from mavswarm.plan import _mc_base

    sc = _mc_base(scenario(paper_dict()), dataclasses.replace(QUICK, runup_s=12.0))
    rng = np.random.default_rng(3)
    jobs = [_Job(random_initial_conditions(sc, rng, 0.5, 0.5), 70 + k, 0.05) for k in range(3)]
    resume, calls = Bridge.resume, []

    def flaky(self):  # the second run of the chunk fails
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("injected fault")
        return resume(self)

    monkeypatch.setattr(Bridge, "resume", flaky)
    runs = fly_jobs(sc, jobs, 8.0, 12.0, "ardupilot", 2, 2.0)
    assert [r.seed for r in runs] == [70, 71, 72]
    assert runs[1].summary["outcome"] == "aborted: injected fault" and not runs[1].summary["converged"]
    assert runs[0].summary["outcome"] == runs[2].summary["outcome"] == "converged"


def test_a_long_monte_carlo_chunk_does_not_accumulate_memory(monkeypatch):
    """Each run's copy of the world leaves reference cycles behind; they must go with the run, not pile
    up over a chunk (live objects when the 25th run starts ~ when the 5th did)."""
    import gc

    import numpy as np

    from mavswarm import dryrun as planmod
    from mavswarm.dryrun import _Job
    from mavswarm.montecarlo import fly_jobs, random_initial_conditions
    from mavswarm.plan import _mc_base

    sc = _mc_base(scenario(paper_dict()), dataclasses.replace(QUICK, runup_s=12.0))
    rng = np.random.default_rng(9)
    jobs = [_Job(random_initial_conditions(sc, rng, 0.5, 0.5), 40 + k, 0.05) for k in range(25)]
    live: list[int] = []
    copy = planmod._World.copy

    def counting_copy(self):
        live.append(len(gc.get_objects()))
        return copy(self)

    monkeypatch.setattr(planmod._World, "copy", counting_copy)
    runs = fly_jobs(sc, jobs, 8.0, 12.0, "ardupilot", 2, 2.0)
    assert len(runs) == 25 and all(r.summary["outcome"] != "" for r in runs)
    per_run = (live[25] - live[5]) / 20  # live[0]: the copy at the branch point
    assert per_run < 50, live


def test_a_signal_while_the_pool_starts_is_handled_once_it_exists(monkeypatch):
    """SIGTERM between the pool's first worker and the pool object: held back, then raised where the
    pool can be terminated; no worker is left (the race a process-count wait cannot pin down)."""
    import multiprocessing
    import multiprocessing.pool
    import os
    import signal

    class Stop(BaseException):
        pass

    def stop(_signum, _frame):
        raise Stop

    start = multiprocessing.pool.Pool._repopulate_pool

    def repopulate_then_signal(self):
        start(self)
        os.kill(os.getpid(), signal.SIGTERM)  # the workers exist; Pool() has not returned yet

    monkeypatch.setattr(multiprocessing.pool.Pool, "_repopulate_pool", repopulate_then_signal)
    before = {p.pid for p in multiprocessing.active_children()}  # a module's fixture may hold some of its own
    old = signal.signal(signal.SIGTERM, stop)
    try:
        with pytest.raises(Stop):
            run_plan(scenario(paper_dict()), dataclasses.replace(QUICK, monte_carlo_runs=50), figures=False)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert [p for p in multiprocessing.active_children() if p.pid not in before] == []
    assert signal.pthread_sigmask(signal.SIG_BLOCK, set()) == set()  # nothing left held back


def test_repo_plan_file_loads():
    sc, st = load_plan(REPO / "configs" / "plan-paper.yaml")
    assert st.bound == "time_varying" and st.monte_carlo_runs == 200 and st.monte_carlo_hold_s == 5.0 and sc.name == "paper-triangle"


@pytest.fixture
def ideal_vehicles(monkeypatch):
    """The plan builds its own mock vehicles: make both personalities the ideal vehicle for one test.

    ideal until the bridge handles PX4's response and ArduPilot's slow overshoot (issue 12): the run-up,
    planned for a first-order lag, misses the configured initial conditions by up to 0.1 m / 0.1 m/s
    on the calibrated vehicles.
    """
    from sitl_mock import ArduPilotVehicle, PX4Vehicle
    from sitl_mock.dynamics import IDEAL
    monkeypatch.setattr(PX4Vehicle, "calibrated", IDEAL)
    monkeypatch.setattr(ArduPilotVehicle, "calibrated", IDEAL)


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_the_run_up_delivers_the_configured_initial_conditions(personality, request):
    """At engagement each follower is at its configured spacing error and near its velocity error."""
    import numpy as np

    request.getfixturevalue("ideal_vehicles")  # ideal until the bridge handles PX4's response (issue 12)

    sc = scenario(paper_dict())
    r = dry_run(sc, seed=1, duration_s=0.5, runup_s=20.0, personality=personality, record=True)
    err = r.trajectory["err"][0]  # (followers, [dx, dy, zx, zy]) at the first formation tick
    want = np.array([list(c.spacing_error_m) + list(c.velocity_error_m_s) for c in sc.simulation.initial_conditions])
    assert np.abs(err[:, :2] - want[:, :2]).max() < 0.1
    assert np.abs(err[:, 2:] - want[:, 2:]).max() < 0.12


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_monte_carlo_sized_initial_conditions_come_in_over_a_shorter_run_up(personality, request):
    """The Monte Carlo's ±0.5 m, ±0.5 m/s draws need a shorter approach (4.6 s, not the paper's 6 s)
    and still start the formation where they were drawn."""
    import numpy as np

    request.getfixturevalue("ideal_vehicles")  # ideal until the bridge handles PX4's response (issue 12)

    from mavswarm.montecarlo import random_initial_conditions
    from mavswarm.plan import _mc_base

    base = _mc_base(scenario(paper_dict()), PlanSettings())
    assert 4.0 < base.bridge.runup_ic_s < 5.0
    sc = random_initial_conditions(base, np.random.default_rng(11), 0.5, 0.5)
    r = dry_run(sc, seed=1, duration_s=0.5, runup_s=20.0, personality=personality, record=True)
    err = r.trajectory["err"][0]
    want = np.array([list(c.spacing_error_m) + list(c.velocity_error_m_s) for c in sc.simulation.initial_conditions])
    assert np.abs(err[:, :2] - want[:, :2]).max() < 0.05
    assert np.abs(err[:, 2:] - want[:, 2:]).max() < 0.1


def test_monte_carlo_runs_from_the_shared_prefix_are_exactly_runs_flown_from_the_start():
    """Going on from a copy of the shared prefix is an optimisation only: every result is bit for bit the
    cold run's, whatever ran from the same copy before (each job gets a fresh copy)."""
    import numpy as np

    from mavswarm.dryrun import _Job
    from mavswarm.montecarlo import fly_jobs, random_initial_conditions
    from mavswarm.plan import _mc_base

    sc = _mc_base(scenario(paper_dict()), dataclasses.replace(QUICK, runup_s=12.0))
    assert sc.bridge.runup_ic_s < 6.0  # small initial errors come in quicker than the paper's
    rng = np.random.default_rng(5)
    jobs = [_Job(random_initial_conditions(sc, rng, 0.5, 0.5), 11 + k, lam)
            for k, lam in enumerate((0.05, 0.1, 0.01))]
    runs = fly_jobs(sc, jobs, 12.0, 12.0, "ardupilot", 2, 3.0)
    assert len(runs) == 3
    for job, got in zip(jobs, runs):
        cold = dry_run(job.scenario, job.seed, job.density_per_m2, 12.0, 12.0, prefix_seed=2, settle_hold_s=3.0,
                       link_model_figures=False)
        assert got.summary == cold.summary and got.sim_s == cold.sim_s
        assert all(st["lemma1"] is None for st in got.summary["links"].values())  # judged once, by the plan
        assert (got.seed, got.density_per_m2) == (job.seed, job.density_per_m2)
        # the early stop: converged, and the formation ended 3 s after it settled, before the 12 s horizon
        s = got.summary
        assert s["converged"] and s["formation_duration_s"] < 12.0
        assert s["formation_duration_s"] == pytest.approx(s["settling_time_s"] + 3.0, abs=0.06)
        assert any("stopping early" in e["event"] for e in s["events"])
    # the initial conditions, seeds and densities did take effect
    assert len({r.summary["worst_spacing_error_m"] for r in runs}) == 3
    assert len({json.dumps(r.summary["links"], sort_keys=True) for r in runs}) == 3
    # nothing of one run leaks into the next from the same copy: another order, a repeat, the same results
    again = fly_jobs(sc, [jobs[2], jobs[0], jobs[2]], 12.0, 12.0, "ardupilot", 2, 3.0)
    assert [r.summary for r in again] == [runs[2].summary, runs[0].summary, runs[2].summary]
