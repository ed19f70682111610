"""How much vehicle response the paper's gains tolerate at the delay requirement; prints JSON.

    python bench/vehicle_response.py [--figure docs/figures/vehicle_tolerance.png]
                                     [--model NAME=vehicle_model.yaml ...]

For the paper's gains (Table I) and the 18.2 ms requirement, per vehicle lag
(first-order time constant), the largest pure vehicle delay (set-point sent to
velocity reported) with which the formation stays stable:

* the bridge's rule v_cmd = v + T u with T = 0.6 s (every shipped config):
  exact (rightmost root at a constant 18.2 ms) and certified (the small-gain
  bound for any time-varying delay in [0, 18.2 ms] still holds);
* the same rule with T set to the vehicle's lag;
* the naive integrating rule v_cmd' = u, for comparison (this is what lag alone
  destabilises).

``--model`` places identified models (``mavswarm identify``'s vehicle_model.yaml)
on the curves.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from mavswarm.config import load_scenario  # noqa: E402
from mavswarm.stability import (  # noqa: E402
    _edge,
    lag_interval_s,
    max_vehicle_delay_s,
    system_rightmost_root,
    system_time_varying_bound,
    vehicle_loop_system,
)
from mavswarm.vehicle_model import VehicleModel  # noqa: E402


def certified_max_delay(m1, m2, v, T, req, limit=2.0):
    def ok(d):
        return system_time_varying_bound(vehicle_loop_system(m1, m2, [dataclasses.replace(v, delay_s=d)] * 2, T)) > req

    if not ok(0.0):
        return math.nan
    return math.inf if ok(limit) else _edge(ok, 0.0, limit, rel=False)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--figure", default=None)
    ap.add_argument("--model", action="append", default=[], metavar="NAME=YAML")
    args = ap.parse_args()
    sc = load_scenario()
    req = sc.stability.delay_requirement_s
    axes = sc.axis_matrices()
    m1, m2 = axes["x"]  # Table I: both axes and both followers have the same gains
    T = sc.bridge.velocity_time_constant_s
    lags = [0.05, 0.1, 0.15, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.25, 1.5, 2.0, 3.0]
    t0 = time.perf_counter()
    rows = []
    for lag in lags:
        v = VehicleModel(lag)
        rows.append({
            "lag_s": lag,
            "max_delay_feedback_T_s": max_vehicle_delay_s(m1, m2, [v] * 2, T, req),
            "max_delay_feedback_T_certified_s": certified_max_delay(m1, m2, v, T, req),
            "max_delay_feedback_T_matched_s": max_vehicle_delay_s(m1, m2, [v] * 2, lag, req),
            "max_delay_integral_s": max_vehicle_delay_s(m1, m2, [v] * 2, T, req, setpoint_rule="integral"),
        })
    lag_int = lag_interval_s(m1, m2, [VehicleModel(0.5)] * 2, T, req, setpoint_rule="integral")
    placed = []
    for spec in args.model:
        name, path = spec.split("=", 1)
        sec = yaml.safe_load(open(path))["vehicle_model"]
        kw = {k: (math.inf if (k == "accel_max_m_s2" and v is None) else v) for k, v in sec.items()
              if k in {f.name for f in dataclasses.fields(VehicleModel)}}
        vm = VehicleModel(**kw)
        r = system_rightmost_root(vehicle_loop_system(m1, m2, [vm] * 2, T), req)
        placed.append({
            "name": name, "model": vm.to_dict(),
            "rightmost_root_real": r.real,
            "certified_bound_s": system_time_varying_bound(vehicle_loop_system(m1, m2, [vm] * 2, T)),
            "max_delay_s": max_vehicle_delay_s(m1, m2, [vm] * 2, T, req),
            "max_delay_T_matched_s": max_vehicle_delay_s(m1, m2, [dataclasses.replace(vm)] * 2, vm.lag_s, req),
        })
    out = {"requirement_s": req, "bridge_T_s": T, "gains": "Table I", "rows": rows,
           "integral_rule_stable_lag_s": list(lag_int), "models": placed,
           "wall_s": time.perf_counter() - t0}
    print(json.dumps(out, indent=2, default=lambda o: None))
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7.5, 4.8))
        x = np.array(lags)

        def col(k):
            return np.array([np.nan if r[k] is None or not math.isfinite(r[k]) else r[k] for r in rows]) * 1e3

        ax.plot(x, col("max_delay_feedback_T_s"), "-o", ms=3, label=f"bridge rule v + T·u, T = {T:g} s (exact)")
        ax.plot(x, col("max_delay_feedback_T_certified_s"), "--", label=f"same, certified for any delay ≤ {req*1e3:.1f} ms")
        ax.plot(x, col("max_delay_feedback_T_matched_s"), "-s", ms=3, label="bridge rule with T = the vehicle's lag")
        ax.plot(x, col("max_delay_integral_s"), "-^", ms=3, label="integrating rule v_cmd' = u (for comparison)")
        for i, p in enumerate(placed):
            m = p["model"]
            ax.plot([m["lag_s"]], [m["delay_s"] * 1e3], "*", ms=14, color=f"C{4 + i}",
                    label=f"{p['name']} (identified)")
        ax.set_xscale("log")
        ax.set_xlabel("vehicle lag τ (s)")
        ax.set_ylabel("largest vehicle pure delay (ms)")
        ax.set_title(f"Table I gains, link delay {req * 1e3:.1f} ms: stable below each curve", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        ax.set_ylim(0, None)
        fig.tight_layout()
        fig.savefig(args.figure, dpi=120)


if __name__ == "__main__":
    main()
