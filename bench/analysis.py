"""Benchmark of the analysis core; prints JSON figures.

    python bench/analysis.py [--repeat N]

Figures:
* reliability on a 100 x 100 (spacing x density) grid, Lemma 1 and exact (target <= 20 ms);
* Monte Carlo throughput in network draws per second on one core (target >= 1e6);
* the exact stability analysis of the paper scenario, both axes (target <= 100 ms);
* the same with the vehicles in the loop (three vehicles: two followers with an identified
  lag, delay and acceleration limit, one of them with PX4's slow part), both axes: margin,
  certified bound, rightmost roots (target <= 200 ms), and with the lag range and the
  largest vehicle delay found by bisection as well (no target: reported).

BLAS threads are pinned to one so that "one core" means one core.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from mavswarm import reliability as rel  # noqa: E402
from mavswarm.config import load_scenario  # noqa: E402
from mavswarm.stability import analyze_axes, analyze_axes_with_vehicles  # noqa: E402
from mavswarm.vehicle_model import VehicleModel  # noqa: E402


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--draws", type=int, default=2_000_000)
    args = ap.parse_args()
    sc = load_scenario()
    link = sc.wireless.link
    req = sc.stability.delay_requirement_s
    d = np.linspace(0.5, 20.0, 100)[:, None]
    lam = np.logspace(-3, -0.5, 100)[None, :]

    grid_approx = best_of(lambda: rel.reliability_approx(d, lam, req, link), args.repeat)
    grid_exact = best_of(lambda: rel.reliability_exact(d, lam, req, link), args.repeat)

    mc = {}
    t0 = time.process_time()
    w0 = time.perf_counter()
    res = rel.monte_carlo_reliability(4.0, 5e-2, req, link, n=args.draws, seed=1)
    cpu = time.process_time() - t0
    wall = time.perf_counter() - w0
    mc = {
        "draws": args.draws,
        "wall_s": wall,
        "cpu_s": cpu,
        "draws_per_s_wall": args.draws / wall,
        "draws_per_s_cpu": args.draws / cpu,
        "estimate": res.p,
        "stderr": res.stderr,
        "exact": float(rel.reliability_exact(4.0, 5e-2, req, link)),
        "target_draws_per_s": 1e6,
    }
    axes, printed = sc.axis_matrices(), sc.printed_axis_matrices()
    stab = best_of(lambda: analyze_axes(axes, printed, sc.stability.k, req), max(3, args.repeat // 2))
    models = [VehicleModel(lag_s=0.45, delay_s=0.15, accel_max_m_s2=2.0),
              VehicleModel(lag_s=0.35, delay_s=0.05, gain=0.95, accel_max_m_s2=3.0, slow_fraction=0.15,
                           slow_lag_s=6.0)]
    T = sc.bridge.velocity_time_constant_s
    veh = best_of(lambda: analyze_axes_with_vehicles(axes, models, T, req, limits=False), max(3, args.repeat // 2))
    veh_lim = best_of(lambda: analyze_axes_with_vehicles(axes, models, T, req, limits=True), 3)

    print(json.dumps({
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
                    "cores_visible": os.cpu_count(), "blas_threads": os.environ["OMP_NUM_THREADS"]},
        "reliability_grid_100x100": {
            "approx_ms_best": grid_approx[0] * 1e3, "approx_ms_median": grid_approx[1] * 1e3,
            "exact_ms_best": grid_exact[0] * 1e3, "exact_ms_median": grid_exact[1] * 1e3,
            "target_ms": 20.0,
        },
        "monte_carlo": mc,
        "stability_analysis_both_axes": {
            "ms_best": stab[0] * 1e3, "ms_median": stab[1] * 1e3, "target_ms": 100.0,
            "includes": ["corollary1 (eq. 9 and printed M1)", "constant-delay margin sweep",
                         "H-infinity small-gain bound (both M1)", "rightmost root at the requirement"],
        },
        "stability_with_vehicles_both_axes": {
            "ms_best": veh[0] * 1e3, "ms_median": veh[1] * 1e3, "target_ms": 200.0,
            "vehicles": 3, "followers": [m.to_dict() for m in models],
            "includes": ["exact constant-delay margin (vehicle delays fixed)", "certified time-varying bound",
                         "rightmost root without link delay and at the requirement"],
            "with_limits_ms_best": veh_lim[0] * 1e3, "with_limits_ms_median": veh_lim[1] * 1e3,
            "limits": ["stable lag range at the requirement", "largest vehicle delay at the requirement"],
        },
    }, indent=2, default=lambda o: None if o == float("inf") else str(o)))


if __name__ == "__main__":
    main()
