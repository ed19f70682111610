"""Benchmark of the field-plan dry runs; prints JSON figures.

    python bench/plan.py [--runs N] [--workers W] [--compare-runs M] [--no-dask] [--sweep-runs R]

* one dry run of 60 simulated seconds of formation flight (3 vehicles, full
  MAVLink encode/decode through in-memory links, the wireless delay shim)
  — target <= 0.5 s wall; the set-up (take-off, assembly) and the 20 s
  run-up are reported separately since the target names the 60 s flight;
* a Monte Carlo of N dry runs (default 1000; formation up to 30 s, ending
  5 s after the errors settle within tolerance) on W processes, each worker
  flying its runs on from a copy of one shared take-off, assembly and run-up
  — target <= 60 s on 2 cores; the per-run wall time (copy and flight after
  the branch point) and the simulated seconds per run are reported;
* executors: the same Monte Carlo of M runs (default 2000) on the local process
  pool and on a Dask LocalCluster of W worker processes (127.0.0.1) — target:
  Dask within 1.25x of the local pool — wall time with and without starting the
  workers, and whether the two results are the same (they must be, bit for bit);
* a sweep of the paper's plan (2 spacings x 2 densities, R runs per point):
  its throughput in point-runs per second.

The machine is shared: quote the figures with the load they ran under.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

from mavswarm.config import load_scenario
from mavswarm.plan import PlanSettings, dry_run, monte_carlo_spec, run_plan


def compare_executors(sc, runs: int, workers: int) -> dict:
    """The same Monte Carlo on the local pool and on a Dask LocalCluster."""
    from mavswarm.executors import DaskExecutor, LocalPool
    from mavswarm.montecarlo import run_monte_carlo

    spec = monte_carlo_spec(sc, PlanSettings(dry_run_s=30.0, runup_s=20.0, monte_carlo_hold_s=5.0, seed=3), runs=runs)
    out: dict = {"runs": runs, "workers": workers, "load_average_before": os.getloadavg()}
    results = {}
    for name, make in (("local_pool", lambda: LocalPool(workers)), ("dask_local_cluster", lambda: DaskExecutor("local", workers))):
        t0 = time.perf_counter()
        with make() as ex:
            t1 = time.perf_counter()
            st = run_monte_carlo(spec, ex)
            t2 = time.perf_counter()
        t3 = time.perf_counter()
        results[name] = st
        out[name] = {"wall_s": t3 - t0, "wall_s_runs_only": t2 - t1, "wall_s_start_workers": t1 - t0,
                     "wall_s_stop_workers": t3 - t2, "runs_per_s": runs / (t3 - t0), "convergence_rate": st.convergence_rate}
    out["dask_over_local"] = out["dask_local_cluster"]["wall_s"] / out["local_pool"]["wall_s"]
    out["dask_over_local_runs_only"] = (out["dask_local_cluster"]["wall_s_runs_only"]
                                        / out["local_pool"]["wall_s_runs_only"])
    strip = ("wall_s", "wall_s_total")
    a, b = ({k: v for k, v in r.to_dict().items() if k not in strip} for r in results.values())
    out["same_results"] = a == b
    out["target_dask_over_local"] = 1.25
    out["load_average_after"] = os.getloadavg()
    return out


def sweep_throughput(sc, runs: int, workers: int) -> dict:
    from mavswarm.sweep import SweepSettings, run_sweep

    st = PlanSettings(dry_run_s=30.0, runup_s=20.0, monte_carlo_hold_s=5.0, seed=3, workers=workers)
    sw = SweepSettings(spacing_m=(1.41, 4.24), density_per_m2=(0.01, 0.1), monte_carlo_runs=runs)
    rep = run_sweep(sc, st, sw)
    th = rep.throughput()
    th["runs_per_point"] = runs
    th["verdicts"] = [r["verdict"] for r in rep.rows]
    return th


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--compare-runs", type=int, default=2000, help="runs of the local-pool vs Dask comparison (0: skip)")
    ap.add_argument("--no-dask", action="store_true", help="skip the local-pool vs Dask comparison")
    ap.add_argument("--sweep-runs", type=int, default=50, help="Monte Carlo runs per sweep point (0: skip)")
    args = ap.parse_args()
    load0 = os.getloadavg()
    # the paper's scenario as its plan flies it (configs/plan-paper.yaml: the followers 1.5 m apart in height)
    sc = load_scenario(Path(__file__).resolve().parents[1] / "configs" / "plan-paper.yaml")
    dry_run(sc, seed=0, duration_s=5.0, runup_s=5.0)  # warm imports

    t0 = time.perf_counter()
    short = dry_run(sc, seed=1, duration_s=1e-3, runup_s=20.0)
    t_setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    full = dry_run(sc, seed=1, duration_s=60.0, runup_s=20.0)
    t_full = time.perf_counter() - t0

    settings = PlanSettings(dry_run_s=30.0, runup_s=20.0, monte_carlo_runs=args.runs, monte_carlo_hold_s=5.0,
                            workers=args.workers, seed=3)
    t0 = time.perf_counter()
    rep = run_plan(sc, settings, figures=False)
    t_plan = time.perf_counter() - t0
    mc = rep.mc_stats()
    load1 = os.getloadavg()
    compare = None if args.no_dask or args.compare_runs <= 0 else compare_executors(sc, args.compare_runs, args.workers)
    sweep = None if args.sweep_runs <= 0 else sweep_throughput(sc, args.sweep_runs, args.workers)
    print(json.dumps({
        "machine": {"python": platform.python_version(), "cpu": platform.machine(), "cores": os.cpu_count(),
                    "load_average_1_5_15_min_at_start": load0, "load_average_after_monte_carlo": load1},
        "dry_run_60s": {
            "wall_s_total": t_full,
            "sim_s_total": full.sim_s,
            "wall_s_setup_and_runup": t_setup,
            "wall_s_60s_formation": t_full - t_setup,
            "speed_x_real_time": full.sim_s / t_full,
            "outcome": full.summary["outcome"],
            "target_wall_s": 0.5,
        },
        "monte_carlo": {
            "runs": mc["runs"], "workers": args.workers, "wall_s": t_plan,
            "wall_s_per_run_per_worker": t_plan * args.workers / max(mc["runs"], 1),
            "wall_s_monte_carlo_only": mc["wall_s"],
            "wall_s_per_run_mean": mc["wall_s_total"] / max(mc["runs"], 1),
            "sim_s_per_run_mean": mc.get("sim_s_per_run_mean"),
            "formation_s_per_run_mean": mc.get("formation_s_per_run_mean"),
            "settling_time_s_median": mc["settling_time_s_median"], "settling_time_s_p95": mc["settling_time_s_p95"],
            "convergence_rate": mc["convergence_rate"], "outcomes": mc["outcomes"],
            "target_wall_s": 60.0,
        },
        "executors": compare,
        "sweep": sweep,
        "short_run_sim_s": short.sim_s,
        "peak_rss_mb": {"main": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                        "largest_worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024},
    }, indent=2))


if __name__ == "__main__":
    main()
