"""Benchmark of the field-plan dry runs; prints JSON figures.

    python bench/plan.py [--runs N] [--workers W]

* one dry run of 60 simulated seconds of formation flight (3 vehicles, full
  MAVLink encode/decode through in-memory links, the wireless delay shim)
  — target <= 0.5 s wall; the set-up (take-off, assembly) and the 20 s
  run-up are reported separately since the target names the 60 s flight;
* a Monte Carlo of N dry runs (default 1000; formation up to 30 s, ending
  5 s after the errors settle within tolerance) on W processes, each worker
  flying its runs on from a copy of one shared take-off, assembly and run-up
  — target <= 60 s on 2 cores; the per-run wall time (copy and flight after
  the branch point) and the simulated seconds per run are reported.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time

from mavswarm.config import load_scenario
from mavswarm.plan import PlanSettings, dry_run, run_plan


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    sc = load_scenario()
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
    print(json.dumps({
        "machine": {"python": platform.python_version(), "cpu": platform.machine(), "cores": os.cpu_count()},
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
            "sim_s_per_run_mean": sum(r.sim_s for r in rep.monte_carlo) / max(mc["runs"], 1),
            "formation_s_per_run_mean": sum(r.summary["formation_duration_s"] for r in rep.monte_carlo)
            / max(mc["runs"], 1),
            "settling_time_s_median": mc["settling_time_s_median"], "settling_time_s_p95": mc["settling_time_s_p95"],
            "convergence_rate": mc["convergence_rate"], "outcomes": mc["outcomes"],
            "target_wall_s": 60.0,
        },
        "short_run_sim_s": short.sim_s,
        "peak_rss_mb": {"main": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                        "largest_worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024},
    }, indent=2))


if __name__ == "__main__":
    main()
