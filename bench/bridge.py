"""Benchmark of the formation bridge against sitl_mock; prints JSON figures.

    python bench/bridge.py [--seconds S]

* control-tick latency — from the moment a tick has read the telemetry to the
  moment its last set-point is written to the socket — p50/p99, for 3 and 30
  vehicles flown over real UDP on 127.0.0.1 against sitl-mock processes
  (targets p99 <= 2 ms at 3, <= 5 ms at 30);
* the bridge's CPU share (process CPU time / wall time) at 20 Hz.

For 30 vehicles the formation is the paper's law generalised: 29 followers
in a line behind the leader, each listening to its neighbours.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]


def scenario(count: int, connections: list[str]) -> dict:
    d = yaml.safe_load((REPO / "configs" / "paper-triangle.yaml").read_text())
    gains = {"a": 1.0, "b": 1.0, "a_hat": 1.5, "b_hat": 1.5}
    if count > 3:
        followers = []
        for k in range(count - 1):
            fid = k + 2
            nb = [j for j in (fid - 1, fid + 1) if 2 <= j <= count]
            followers.append({"id": fid, "offset_m": [3.0 * (k + 1), 2.0 * ((k % 2) * 2 - 1)],
                              "gains": gains, "neighbours": nb})
        d["formation"]["followers"] = followers
        d["formation"].pop("pair_targets_m", None)
        d["simulation"]["initial_conditions"] = []
    ids = [f["id"] for f in d["formation"]["followers"]]
    d["vehicles"] = {
        "leader": {"connection": connections[0], "system_id": 1},
        "followers": [{"id": fid, "connection": connections[k + 1], "system_id": k + 2}
                      for k, fid in enumerate(ids)],
        "ready_timeout_s": 60,
    }
    d["bridge"] = {"rate_hz": 20, "accel_max_m_s2": 1.6, "runup_s": 5.0, "min_separation_m": 0.5,
                   "geofence_radius_m": 5000}
    return d


def run(count: int, seconds: float) -> dict:
    from mavswarm.bridge import Bridge
    from mavswarm.clock import WallClock
    from mavswarm.config import load_scenario_text
    from mavswarm.demo import start_mock
    from mavswarm.vehicle import Vehicle, open_transport

    mock = start_mock(count, "ardupilot", 1.0)
    pinned = False
    if hasattr(os, "sched_setaffinity") and (os.cpu_count() or 1) >= 2:
        # the bridge on one core, the mock vehicles on the other: measure the bridge, not the
        # scheduler handing our core to the mock each time a set-point wakes it
        os.sched_setaffinity(mock.proc.pid, {1})
        os.sched_setaffinity(0, {0})
        pinned = True
    try:
        sc = load_scenario_text(yaml.safe_dump(scenario(count, mock.connections)), f"bench-{count}")
        clock = WallClock()
        eps = [sc.vehicles.leader, *sc.vehicles.followers]
        vs = [Vehicle(e.role, open_transport(e.connection), clock, e.system_id) for e in eps]
        b = Bridge(sc, vs, clock)
        b.setup()
        cpu0, wall0 = time.process_time(), time.perf_counter()
        summary = b.run(seconds)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        lat = np.array(b.tick_latency_s) * 1e3
        for v in vs:
            v.close()
        return {
            "vehicles": count,
            "ticks": int(lat.size),
            "tick_latency_ms_p50": float(np.percentile(lat, 50)),
            "tick_latency_ms_p99": float(np.percentile(lat, 99)),
            "tick_latency_ms_max": float(lat.max()),
            "bridge_cpu_share": cpu / wall,
            "outcome": summary.outcome,
            "cores_pinned": pinned,
            "target_p99_ms": 2.0 if count <= 3 else 5.0,
        }
    finally:
        mock.stop()
        if pinned:
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0, help="formation seconds per case (real time)")
    args = ap.parse_args()
    out = {"machine": {"python": platform.python_version(), "cpu": platform.machine(), "cores": os.cpu_count()},
           "rate_hz": 20, "cases": [run(3, args.seconds), run(30, args.seconds)]}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
