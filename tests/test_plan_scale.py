"""Plans at scale: the streaming Monte Carlo gives one result on any executor, in any order of completion,
after an interruption and a resume, with a worker lost; memory stays bounded; absurd run counts are refused."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from mavswarm.checkpoint import Checkpoint, CheckpointMismatch
from mavswarm.config import load_scenario_text
from mavswarm.executors import DaskExecutor, Executor, InProcess, LocalPool
from mavswarm.mcstats import EXACT_CAP, MonteCarloStats
from mavswarm.montecarlo import fly_chunk, replay_run, run_job, run_monte_carlo
from mavswarm.plan import PlanSettings, monte_carlo_spec, run_plan
from mockutil import paper_plan_dict

REPO = Path(__file__).resolve().parents[1]
# short runs: 12 s run-up (the branch point 4.6 s before its end), formation up to 20 s, ending 2 s after settling
SMALL = PlanSettings(dry_run_s=20.0, runup_s=12.0, monte_carlo_runs=24, monte_carlo_hold_s=2.0, workers=2, seed=1)
WALL = ("wall_s", "wall_s_total", "executor", "resumed_from_runs")


def paper_dict():
    return paper_plan_dict()


@pytest.fixture(scope="module")
def sc():
    return load_scenario_text(yaml.safe_dump(paper_dict()), "plan-scale.yaml", allow_unstable=True)


def mc_without_walls(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in WALL}


def report_without_walls(rep) -> dict:
    return {"verdict": "GO" if rep.go else "NO-GO", "checks": [(n, ok) for n, ok, _ in rep.checks],
            "monte_carlo": mc_without_walls(rep.mc_stats())}


@pytest.fixture(scope="module")
def local_pool_report(sc):
    with LocalPool(2) as ex:
        return run_plan(sc, SMALL, figures=False, executor=ex)


@pytest.fixture(scope="module")
def cluster():
    """A Dask LocalCluster of 2 worker processes (one thread each) on 127.0.0.1, started and stopped here."""
    from mockutil import local_dask_cluster

    cl = local_dask_cluster()
    try:
        yield cl
    finally:
        cl.close(timeout=20)


def test_dask_local_cluster_gives_the_local_pools_report(sc, local_pool_report, cluster):
    assert local_pool_report.mc_stats()["runs"] == 24 and local_pool_report.go
    with DaskExecutor(cluster.scheduler_address) as ex:
        assert ex.workers == 2
        rep = run_plan(sc, SMALL, figures=False, executor=ex)
    assert "Dask" in rep.monte_carlo_executor
    assert report_without_walls(rep) == report_without_walls(local_pool_report)
    # and the same again in this process, one chunk after the other
    rep1 = run_plan(sc, dataclasses.replace(SMALL, workers=1), figures=False)
    assert report_without_walls(rep1) == report_without_walls(local_pool_report)


def test_a_worker_killed_mid_plan_still_counts_every_run_once(sc, local_pool_report, cluster):
    import distributed

    client = distributed.Client(cluster.scheduler_address, timeout=20)
    try:
        pids_before = set(client.run(os.getpid).values())
        killed: list[int] = []

        def say(msg: str) -> None:  # at the first progress line: runs done, more in flight on both workers
            if msg.startswith("monte carlo: ") and "/24 runs" in msg and not killed:
                pid = sorted(pids_before)[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        ex = DaskExecutor(cluster.scheduler_address)
        with ex:
            rep = run_plan(sc, SMALL, progress=say, figures=False, executor=ex)
        assert killed, "the plan ended before a worker could be killed"
        st = rep.mc_stats()
        assert st["runs"] == 24 and sum(st["outcomes"].values()) == 24
        assert report_without_walls(rep) == report_without_walls(local_pool_report)
        # the nanny brought a new worker process up in place of the killed one
        from mockutil import wait_for

        def replaced() -> bool:
            pids = set(client.run(os.getpid).values())
            return len(pids) == 2 and killed[0] not in pids
        wait_for(replaced, 60, "the nanny to restart the killed worker", poll_s=0.2)
    finally:
        client.close()


class _Shuffled(Executor):
    """Runs every task here, then hands the results back in a scrambled order."""

    workers = 3

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def run_unordered(self, tasks, window):
        batch = []
        for key, fn, args in tasks:
            batch.append((key, fn(*args)))
            if len(batch) == window:
                yield from (batch[i] for i in self.rng.permutation(len(batch)))
                batch = []
        yield from (batch[i] for i in self.rng.permutation(len(batch)))


def test_any_order_of_completion_gives_the_same_result_bit_for_bit(sc):
    spec = dataclasses.replace(monte_carlo_spec(sc, SMALL, runs=16), chunk_size=2)  # 8 chunks: windows of 6 shuffled
    base = run_monte_carlo(spec, InProcess())
    for seed in (1, 2):
        got = run_monte_carlo(spec, _Shuffled(seed))
        assert mc_without_walls(got.to_dict()) == mc_without_walls(base.to_dict())
        assert got.sim_s_total == base.sim_s_total and got.formation_s_total == base.formation_s_total


class _StopAfter(Executor):
    """In-process, then Ctrl-C after ``n`` chunks (``workers``: what it reports, which sizes the chunks)."""

    def __init__(self, n: int, workers: int = 2) -> None:
        self.n = n
        self.workers = workers

    def run_unordered(self, tasks, window):
        for i, (key, fn, args) in enumerate(tasks):
            if i == self.n:
                raise KeyboardInterrupt
            yield key, fn(*args)


def test_an_interrupted_monte_carlo_resumes_to_the_uninterrupted_result(sc, tmp_path):
    spec = dataclasses.replace(monte_carlo_spec(sc, SMALL, runs=20), chunk_size=3)
    whole = run_monte_carlo(spec, InProcess())
    ck = Checkpoint(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        run_monte_carlo(spec, _StopAfter(4), checkpoint=ck)
    assert ck.exists() and ck.saved_runs == 12
    again = Checkpoint(tmp_path)
    assert again.load(spec).runs_done == 12
    resumed = run_monte_carlo(spec, InProcess(), checkpoint=again)
    assert resumed.runs == 20
    assert mc_without_walls(resumed.to_dict()) == mc_without_walls(whole.to_dict())
    assert resumed.sim_s_total == whole.sim_s_total
    # a checkpoint is only resumed by the Monte Carlo it belongs to
    with pytest.raises(CheckpointMismatch, match="another plan"):
        Checkpoint(tmp_path).load(dataclasses.replace(spec, seed=2))
    with pytest.raises(CheckpointMismatch, match="made for 20 runs, not 21"):
        Checkpoint(tmp_path).load(dataclasses.replace(spec, runs=21))


def test_the_worst_runs_replay_bit_for_bit(sc, local_pool_report):
    spec = monte_carlo_spec(sc, SMALL)
    worst = local_pool_report.mc_stats()["worst_runs"]
    assert len(worst) == 10 and len({w["run"] for w in worst}) == 10
    ranked = sorted(worst, key=lambda w: (w["converged"], -w["worst_spacing_error_m"]))
    assert [w["run"] for w in ranked] == [w["run"] for w in worst]
    for w in worst[:2]:
        r = replay_run(spec, w["run"], record=False)
        assert (r.seed, r.density_per_m2, r.summary["outcome"]) == (w["seed"], w["density_per_m2"], w["outcome"])
        assert r.summary["worst_spacing_error_m"] == w["worst_spacing_error_m"]
        assert r.summary["settling_time_s"] == w["settling_time_s"]
        ics = run_job(spec, w["run"]).scenario.simulation.initial_conditions
        assert [list(c.spacing_error_m) for c in ics] == [c["spacing_error_m"] for c in w["initial_conditions"]]


def test_a_chunk_is_a_function_of_the_spec_and_its_index(sc):
    """Run k is drawn from (seed, k) alone: a chunk flown twice, or in another process, is the same."""
    spec = monte_carlo_spec(sc, SMALL, runs=6)
    a = fly_chunk(spec, 1, "t1")
    b = fly_chunk(spec, 1, "t2")  # another cache entry: the prefix flown again
    assert mc_without_walls(a.to_dict()) == mc_without_walls(b.to_dict())
    assert run_job(spec, 3).scenario == run_job(spec, 3).scenario
    assert run_job(spec, 3).scenario != run_job(spec, 4).scenario


class _Fake:
    def __init__(self, k: int, rng: np.random.Generator) -> None:
        conv = bool(rng.random() < 0.97)
        self.seed, self.density_per_m2, self.wall_s, self.sim_s = k + 1, 0.05, 0.01, 12.0
        self.summary = {"converged": conv, "outcome": "converged" if conv else "not converged",
                        "settling_time_s": float(rng.gamma(4.0, 0.7)) if conv else None,
                        "worst_spacing_error_m": float(rng.random()), "min_separation_m": float(1 + rng.random()),
                        "formation_duration_s": 7.0}

    def within_tau(self):
        return 900, 1000


def test_statistics_stay_small_and_merge_exactly():
    """100k runs: the statistics pickle to a few kB; quantiles from the sketch within its 0.5 %; a merge of
    parts in order is the same as adding every run to one."""
    rng = np.random.default_rng(0)
    runs = [_Fake(k, rng) for k in range(100_000)]
    whole = MonteCarloStats()
    for k, r in enumerate(runs):
        whole.add(k, r)
    assert whole.settle_exact is None and whole.runs == 100_000  # past the exact cap: the sketch
    assert len(pickle.dumps(whole)) < 64_000
    exact = np.array([r.summary["settling_time_s"] for r in runs if r.summary["converged"]])
    for q in (0.5, 0.95, 0.999):
        assert whole.settling_quantile_s(q) == pytest.approx(np.quantile(exact, q), rel=0.011)
    merged = MonteCarloStats()
    for k0 in range(0, 100_000, 7_000):
        part = MonteCarloStats()
        for k in range(k0, min(k0 + 7_000, 100_000)):
            part.add(k, runs[k])
        merged.merge(part)
    # (float sums depend on how the runs were grouped: the Monte Carlo keeps its chunking fixed for that)
    assert mc_without_walls(merged.to_dict()) == mc_without_walls(whole.to_dict())
    small = MonteCarloStats()
    for k in range(EXACT_CAP):
        small.add(k, runs[k])
    assert small.settle_exact is not None  # few: exact quantiles
    conv = [r.summary["settling_time_s"] for r in runs[:EXACT_CAP] if r.summary["converged"]]
    assert small.settling_quantile_s(0.95) == float(np.percentile(conv, 95))


# --------------------------------------------------------------------------- #
# The command line
# --------------------------------------------------------------------------- #


def _plan_file(tmp_path: Path, runs: int, **plan) -> Path:
    d = paper_dict()
    d["plan"] = {"dry_run_s": 20, "runup_s": 12, "monte_carlo_runs": runs, "monte_carlo_hold_s": 2, "workers": 2,
                 "seed": 4, **plan}
    f = tmp_path / "plan.yaml"
    f.write_text(yaml.safe_dump(d))
    return f


def _session_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return False
    except ProcessLookupError:
        return True


def test_sigterm_saves_the_work_and_resume_finishes_it_to_the_same_report(tmp_path):
    from mockutil import wait_for

    f = _plan_file(tmp_path, 24)  # 24 chunks of one run: the first checkpoint comes with most of them to go
    cmd = [sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--no-figures"]
    whole = subprocess.run(cmd + ["--out", str(tmp_path / "whole")], capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr
    out = tmp_path / "cut"
    p = subprocess.Popen(cmd + ["--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        wait_for(lambda: (out / "monte-carlo.checkpoint").exists(), 300, "the first chunks' checkpoint")
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        wait_for(lambda: p.poll() is not None, 30, "the plan to exit on SIGTERM")
        took = time.monotonic() - t0
        wait_for(lambda: _session_gone(p.pid), 10, "every process of the plan's session to exit")
        err = p.stderr.read()
        assert p.returncode == 143, err
        assert took < 2.0, f"SIGTERM took {took:.2f} s"
        assert "Traceback" not in err and "--resume" in err and err.strip().splitlines()[-1] == "mavswarm: terminated"
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.stdout.close()
        p.stderr.close()
    saved = Checkpoint(out)
    from mavswarm.plan import load_plan

    sc, st = load_plan(f)
    state = saved.load(monte_carlo_spec(sc, st))
    assert 0 < state.runs_done < 24
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--no-figures", "--resume", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"resuming after {state.runs_done} done" in r.stderr
    a = json.loads((tmp_path / "whole" / "report.json").read_text())["monte_carlo"]
    b = json.loads((out / "report.json").read_text())["monte_carlo"]
    assert b["resumed_from_runs"] == state.runs_done
    assert mc_without_walls(a) == mc_without_walls(b)
    # resuming from a folder without a checkpoint is bad input
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--resume", str(tmp_path / "none")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no Monte Carlo checkpoint" in r.stderr and "Traceback" not in r.stderr


def test_an_absurd_run_count_is_refused_with_the_estimate(tmp_path):
    f = _plan_file(tmp_path, 10)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--runs", "1000000000", "--no-figures",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("mavswarm plan: 1000000000 Monte Carlo runs would take about ")
    assert " days on 2 processes" in line or " years on 2 processes" in line
    assert "24 h limit" in line and "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 120
    assert not (tmp_path / "o" / "monte-carlo.checkpoint").exists()  # refused before any run was flown
    # a feasible but long one is told its estimate and goes ahead (here: stopped at once by the limit option)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--runs", "5000", "--no-figures",
                        "--max-hours", "0.001", "--out", str(tmp_path / "o")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "beyond the 0.001 h limit" in r.stderr


@pytest.mark.slow
def test_memory_stays_bounded_with_ten_times_the_runs(tmp_path):
    """Peak RSS of the plan's process and of its largest worker: 40 and 400 runs (ten times), within 20 %.

    (100 and 1000 cost the suite 100 s of CPU for the same property: each process's peak is reached in its
    first runs, and a per-run leak of 60 kB or more would still show at 400.)"""
    code = r"""
import json, resource, sys, dataclasses
from mavswarm.config import load_scenario
from mavswarm.plan import PlanSettings, run_plan
runs = int(sys.argv[1])
st = PlanSettings(dry_run_s=0.5, runup_s=6.0, monte_carlo_runs=runs, monte_carlo_hold_s=0.0, workers=2, seed=2,
                  min_convergence_rate=0.0)
rep = run_plan(load_scenario(), st, figures=False)
assert rep.mc_stats()["runs"] == runs
print(json.dumps({"main": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
"""
    peaks = {}
    for n in (40, 400):
        r = subprocess.run([sys.executable, "-c", code, str(n)], capture_output=True, text=True, timeout=900,
                           cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        peaks[n] = json.loads(r.stdout.strip().splitlines()[-1])
    for who in ("main", "worker"):
        assert peaks[400][who] <= 1.2 * peaks[40][who], peaks


def test_an_unreachable_scheduler_is_one_line_and_exit_2(tmp_path):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))  # a port nobody listens on
    port = s.getsockname()[1]
    s.close()
    f = _plan_file(tmp_path, 4)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--no-figures", "--out",
                        str(tmp_path / "o"), "--scheduler", f"tcp://127.0.0.1:{port}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"mavswarm plan: cannot reach the Dask scheduler at "
                                                        f"tcp://127.0.0.1:{port}")
    assert "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--scheduler", "127.0.0.1:8786"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--scheduler: expected tcp://HOST:PORT" in r.stderr


def test_sigterm_on_a_local_dask_cluster_stops_every_worker_within_2_s(tmp_path):
    """The plan's own LocalCluster: its workers are busy in chunks, so they are killed, not asked to close."""
    from mockutil import wait_for

    f = _plan_file(tmp_path, 400)
    p = subprocess.Popen([sys.executable, "-m", "mavswarm.cli", "plan", str(f), "--no-figures", "--scheduler", "local",
                          "--out", str(tmp_path / "o")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        for line in p.stderr:  # into the Monte Carlo, with runs done
            if "/400 runs (" in line:
                break
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        wait_for(lambda: p.poll() is not None, 30, "the plan to exit on SIGTERM")
        took = time.monotonic() - t0
        err = p.stderr.read()
        assert p.returncode == 143, err
        assert took < 2.0, f"SIGTERM took {took:.2f} s"
        assert "Traceback" not in err and err.strip().splitlines()[-1] == "mavswarm: terminated"
        wait_for(lambda: _session_gone(p.pid), 10, "every process of the plan's session to exit")
        assert (tmp_path / "o" / "monte-carlo.checkpoint").exists()
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.stdout.close()
        p.stderr.close()


def test_a_signal_inside_a_deferred_block_is_handled_once_the_block_is_done():
    """Client.submit cut in half by SIGTERM left a half-made Future that printed a traceback (seen in CI):
    the submit runs with signals deferred; the signal is then handled by the handler it would have met."""
    from mavswarm.executors import deferred_signals

    class Stop(BaseException):
        pass

    seen: list[str] = []

    def handler(signum, _frame):
        raise Stop(signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        with pytest.raises(Stop):
            with deferred_signals():
                os.kill(os.getpid(), signal.SIGTERM)
                for _ in range(1000):  # the Python-level handler would have run by now
                    seen.append("x")
                seen.append("block done")
        assert seen[-1] == "block done" and len(seen) == 1001
        assert signal.getsignal(signal.SIGTERM) is handler  # restored
        with deferred_signals():  # nothing pending: nothing raised
            pass
    finally:
        signal.signal(signal.SIGTERM, old)
