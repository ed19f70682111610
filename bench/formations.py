"""Benchmark of formations by shape; prints JSON figures.

    python bench/formations.py [--repeat N] [--count 100] [--shape grid]

Figures:
* ``analyze`` of a 100-vehicle grid (the paper's gains and radio, spacing 4 m, each follower listening
  to the leader and its nearest follower): the scenario load and ``analyze_scenario`` — stability of the
  whole graph and every directed link's reliability — best and median of N (target <= 1 s);
* the same through the CLI, ``mavswarm analyze --json`` in a fresh process (import included; no target);
* the block analysis (mavswarm.graph_stability) against the dense one (mavswarm.stability.analyze_axes)
  on a 10-vehicle V: both times and the largest relative difference of the figures.

BLAS threads are pinned to one so that "one core" means one core (as in bench/analysis.py); a loaded
machine with several BLAS threads per process is slower.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from mavswarm.analysis import analyze_scenario  # noqa: E402
from mavswarm.config import load_scenario, load_scenario_text  # noqa: E402
from mavswarm.graph_stability import analyze_formation_axes  # noqa: E402
from mavswarm.stability import analyze_axes  # noqa: E402

GAINS = "{a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}"


def shape_yaml(shape: str, count: int, spacing_m: float = 4.0) -> str:
    return (f"extends: paper-triangle\nname: {shape}-{count}\nformation:\n  shape: {shape}\n  count: {count}\n"
            f"  spacing_m: {spacing_m}\n  gains: {GAINS}\n")


def timed(fn, repeat: int) -> tuple[float, float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times)), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--shape", default="grid")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / f"{args.shape}-{args.count}.yaml"
        cfg.write_text(shape_yaml(args.shape, args.count))
        load = timed(lambda: load_scenario(cfg), args.repeat)
        sc = load[2]
        an = timed(lambda: analyze_scenario(sc), args.repeat)
        rep = an[2]
        t0 = time.perf_counter()
        cli = subprocess.run([sys.executable, "-m", "mavswarm.cli", "analyze", str(cfg), "--json"],
                             capture_output=True, text=True, timeout=600)
        cli_s = time.perf_counter() - t0
        doc = json.loads(cli.stdout) if cli.returncode == 0 else None

    v10 = load_scenario_text(shape_yaml("v", 10), "v-10.yaml")
    axes = v10.axis_matrices()
    req = v10.stability.delay_requirement_s
    dense = timed(lambda: analyze_axes(axes, None, v10.stability.k, req), max(1, args.repeat // 2))
    blocks = timed(lambda: analyze_formation_axes(axes, None, v10.stability.k, req), args.repeat)
    diffs = {}  # min_z_modulus is a minimum over each sweep's grid: the block sweeps have their own grids
    for f in ("corollary1_x_s", "corollary1_y_s", "constant_delay_margin_s", "time_varying_bound_s",
              "min_z_modulus", "rightmost_root_at_requirement"):
        a, b = getattr(dense[2], f), getattr(blocks[2], f)
        diffs[f] = 0.0 if a == b else abs(a - b) / max(abs(a), 1e-300)

    st = rep.stability
    w = rep.links[rep.weakest_link]
    print(json.dumps({
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
                    "cores_visible": os.cpu_count(), "blas_threads": os.environ["OMP_NUM_THREADS"]},
        "analyze": {
            "shape": args.shape, "vehicles": args.count, "followers": len(sc.formation.followers),
            "directed_links": len(rep.links), "state_dimension_per_axis": 2 * len(sc.formation.followers),
            "load_s_best": load[0], "load_s_median": load[1],
            "analyze_s_best": an[0], "analyze_s_median": an[1], "target_s": 1.0,
            "figures": {"corollary1_s": st.corollary1_s, "time_varying_bound_s": st.time_varying_bound_s,
                        "constant_delay_margin_s": "inf" if math.isinf(st.constant_delay_margin_s)
                        else st.constant_delay_margin_s,
                        "weakest_link": w.name, "weakest_link_distance_m": w.distance_m,
                        "weakest_link_exact": list(w.exact)},
        },
        "cli_analyze_json": {"wall_s": cli_s, "exit": cli.returncode,
                             "same_time_varying_bound": None if doc is None else
                             doc["stability"]["time_varying_bound_s"] == st.time_varying_bound_s},
        "blocks_vs_dense_v10": {"dense_s_best": dense[0], "blocks_s_best": blocks[0],
                                "relative_difference": diffs},
    }, indent=2))


if __name__ == "__main__":
    main()
