"""Benchmark of the formation bridge against sitl_mock; prints JSON figures.

    python bench/bridge.py [--seconds S] [--gcs] [--view] [--only N]
    python bench/bridge.py --memory [--count 100] [--shape grid] [--seconds S] [--profile]

* control-tick latency — from the moment a tick has read the telemetry to the
  moment its last set-point is written to the socket — p50/p99, for 3 and 30
  vehicles (``--only 100``: 100) flown over real UDP on 127.0.0.1 against sitl-mock processes
  (targets p99 <= 2 ms at 3, <= 5 ms at 30, <= 10 ms at 100), and the same span in the bridge thread's
  CPU time (``tick_cpu_ms_*``: what a tick costs, whatever else the machine runs);
* the bridge's CPU share (process CPU time / wall time) at 20 Hz;
* with ``--gcs`` and/or ``--view``, each case is flown ``--repeat`` times
  without and with the watchers, alternately, latencies pooled
  (:mod:`mavswarm.gcs` forwarding every vehicle's traffic to a
  ground-station process that reads it and beats once a second;
  :mod:`mavswarm.view` serving a process that polls ``/api/state`` at 10 Hz,
  as the page does), and reports the tick latency p99 of both beside each
  other, with what the taps cost the bridge's thread per tick
  (``Taps.cost_s``: on_tick plus the packets and events since the last tick)
  and that cost's p99 as a share of the p99 tick latency without them
  (target <= 10 %).

For 30 vehicles the formation is the paper's law generalised: 29 followers
in a line behind the leader, each listening to its neighbours (``--only 100``
flies 100 the same way).

With ``--memory`` the fleet is in-process (:class:`sitl_mock.Fleet`, the
same MAVLink encode/decode through in-memory byte links, as ``mavswarm plan``
dry-runs) on a virtual clock, for ``--count`` vehicles (default 100) in a
formation from a shape (``--shape``, default ``grid``, 6 m spacing; each
vehicle takes off at its slot, so the assembly is a climb and a descent), the
formation flown for ``--seconds`` simulated seconds:

* the bridge's tick latency p50/p99 (as above: from the moment a tick has
  read the telemetry to its last set-point written; target p99 <= 10 ms at
  100 vehicles);
* the speed: simulated seconds per wall second of the whole flight (setup,
  assembly, run-up and formation; the mock's physics included) and of the
  loop alone (target >= 50x at 100 vehicles);
* with ``--profile``, the loop's top functions by own time (cProfile) on stderr.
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


GCS_PEER = r"""
import sys, time
from pymavlink import mavutil
c = mavutil.mavlink_connection(sys.argv[1], source_system=255, source_component=230)
t_hb = 0.0
while True:
    c.recv_match(blocking=True, timeout=0.2)
    if time.time() - t_hb > 1.0:
        c.mav.heartbeat_send(6, 8, 0, 0, 0)
        t_hb = time.time()
"""

VIEW_PEER = r"""
import json, sys, time, urllib.request
url, since = sys.argv[1], 0
while True:
    t = time.time()
    try:
        since = json.load(urllib.request.urlopen(f"{url}api/state?since={since}", timeout=2))["seq"]
    except Exception:
        pass
    time.sleep(max(0.0, 0.1 - (time.time() - t)))
"""


def _peer(code: str, arg: str, cpus: set | None):
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", code, arg], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if cpus:
        os.sched_setaffinity(p.pid, cpus)
    return p


def run(count: int, seconds: float, gcs: bool = False, view: bool = False) -> dict:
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
        taps, peers = [], []
        if gcs:
            from mavswarm.gcs import GcsForwarder

            port = _free_udp_port()
            peers.append(_peer(GCS_PEER, f"udpin:127.0.0.1:{port}", {1} if pinned else None))
            taps.append(GcsForwarder(f"udpout:127.0.0.1:{port}", vs, [f.id for f in sc.formation.followers]))
            if pinned:  # its server process with the mock and the peers
                os.sched_setaffinity(taps[-1].pid, {1})
        if view:
            from mavswarm.view import LiveView, meta_of

            lv = LiveView("127.0.0.1", 0, meta_of([v.name for v in vs], [f.id for f in sc.formation.followers],
                                                  [f.offset_m for f in sc.formation.followers], None, "bench"))
            taps.append(lv)
            if pinned:  # the view's server process with the mock and the peers, as the mock: measure the bridge
                os.sched_setaffinity(lv.pid, {1})
            peers.append(_peer(VIEW_PEER, lv.url, {1} if pinned else None))
        b = Bridge(sc, vs, clock, taps=taps)
        b.setup()
        cpu0, wall0 = time.process_time(), time.perf_counter()
        summary = b.run(seconds)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        lat = np.array(b.tick_latency_s) * 1e3
        tick_cpu = np.array(b.tick_cpu_s) * 1e3  # the same span in the bridge thread's CPU time
        cost = np.array(b.taps.cost_s) * 1e3
        extra = {}
        for t in taps:
            t.close()
            if hasattr(t, "counters"):  # the forwarder
                extra["gcs_counters"] = dict(t.counters)
            else:  # the view
                extra["view_lines"] = {"sent": t.sent, "dropped": t.dropped}
        for p in peers:
            p.terminate()
            p.wait(timeout=5)
        for v in vs:
            v.close()
        return {
            "vehicles": count,
            "watchers": [w for w, on in (("gcs", gcs), ("view", view)) if on] or "none",
            "ticks": int(lat.size),
            "tick_latency_ms_p50": float(np.percentile(lat, 50)),
            "tick_latency_ms_p99": float(np.percentile(lat, 99)),
            "tick_latency_ms_max": float(lat.max()),
            "tick_cpu_ms_p50": float(np.percentile(tick_cpu, 50)),
            "tick_cpu_ms_p99": float(np.percentile(tick_cpu, 99)),
            "bridge_cpu_share": cpu / wall,
            "outcome": summary.outcome,
            "cores_pinned": pinned,
            "target_p99_ms": 2.0 if count <= 3 else 5.0 if count <= 30 else 10.0,
            **({"taps_cost_ms_p50": float(np.percentile(cost, 50)), "taps_cost_ms_p99": float(np.percentile(cost, 99)),
                "taps_cost_ms_max": float(cost.max())} if cost.size else {}),
            **extra,
            "_lat": lat, "_cost": cost,
        }
    finally:
        mock.stop()
        if pinned:
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))


def shape_scenario(count: int, shape: str, spacing_m: float = 6.0) -> dict:
    """``count`` vehicles in a formation by shape (mavswarm.formations) on the mock's calibrated profile."""
    d = yaml.safe_load((REPO / "configs" / "paper-triangle.yaml").read_text())
    d["formation"].pop("followers", None)
    d["formation"].pop("pair_targets_m", None)
    d["formation"].update(shape=shape, count=count, spacing_m=spacing_m,
                          gains={"a": 1.0, "b": 1.0, "a_hat": 1.5, "b_hat": 1.5})
    d["simulation"]["initial_conditions"] = []
    d["vehicles"] = {"leader": {"connection": "udpout:127.0.0.1:5760", "system_id": 1},
                     "followers": [{"id": k, "connection": f"udpout:127.0.0.1:{5750 + 10 * k}", "system_id": k}
                                   for k in range(2, count + 1)]}
    # telemetry at the tick rate, as the plan's dry runs fly the mock (mavswarm.dryrun)
    d["bridge"] = {"rate_hz": 20, "telemetry_rate_hz": 20, "velocity_time_constant_s": 0.6, "accel_max_m_s2": 1.6,
                   "runup_s": 20.0, "min_separation_m": 1.0, "geofence_radius_m": 5000}
    return d


def run_memory(count: int, shape: str, seconds: float, profile: bool = False) -> dict:
    """Fly ``count`` in-process mock vehicles in ``shape`` on a virtual clock; the bridge's figures."""
    import cProfile
    import io
    import pstats
    import sys

    from sitl_mock import Fleet, MockConfig
    from sitl_mock import VirtualClock as MockClock

    from mavswarm.bridge import Bridge
    from mavswarm.clock import VirtualClock
    from mavswarm.config import load_scenario_text
    from mavswarm.vehicle import MemoryTransport, Vehicle

    sc = load_scenario_text(yaml.safe_dump(shape_scenario(count, shape)), f"bench-{shape}-{count}")
    homes = [(0.0, 0.0, 0.0)] + [(-f.offset_m[0], -f.offset_m[1], 0.0) for f in sc.formation.followers]
    fleet = Fleet(count=count, personality="ardupilot", clock=MockClock(), seed=1,
                  config=MockConfig(physics_dt_s=min(0.5 / sc.bridge.rate_hz, MockConfig().physics_dt_s * 1.25)),
                  homes_ned_m=homes)
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    names = ["leader"] + [f"follower{f.id}" for f in sc.formation.followers]
    vs = [Vehicle(names[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1) for i in range(count)]
    b = Bridge(sc, vs, clock)
    w0, s0, c0 = time.perf_counter(), clock.now(), time.process_time()
    b.setup()
    w1, s1, c1 = time.perf_counter(), clock.now(), time.process_time()
    prof = cProfile.Profile() if profile else None
    if prof:
        prof.enable()
    summary = b.run(seconds)
    if prof:
        prof.disable()
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(30)
        print(out.getvalue(), file=sys.stderr)
    w2, s2, c2 = time.perf_counter(), clock.now(), time.process_time()
    lat = np.array(b.tick_latency_s) * 1e3
    cpu = np.array(b.tick_cpu_s) * 1e3
    return {
        "vehicles": count, "shape": shape, "fleet": "in-memory sitl_mock, virtual clock",
        "outcome": summary.outcome, "ticks": int(lat.size),
        "tick_latency_ms_p50": float(np.percentile(lat, 50)), "tick_latency_ms_p99": float(np.percentile(lat, 99)),
        "tick_latency_ms_max": float(lat.max()), "target_p99_ms": 10.0,
        # the same span in the bridge thread's CPU time: what a tick costs whatever else the machine runs
        "tick_cpu_ms_p50": float(np.percentile(cpu, 50)), "tick_cpu_ms_p99": float(np.percentile(cpu, 99)),
        "setup_sim_s": s1 - s0, "setup_wall_s": w1 - w0, "setup_cpu_s": c1 - c0,
        "loop_sim_s": s2 - s1, "loop_wall_s": w2 - w1, "loop_cpu_s": c2 - c1,
        "loop_speed_x": (s2 - s1) / (w2 - w1), "loop_speed_x_cpu": (s2 - s1) / (c2 - c1),
        "flight_speed_x": (s2 - s0) / (w2 - w0), "flight_speed_x_cpu": (s2 - s0) / (c2 - c0),
        "target_speed_x": 50.0,
        "formation_s": summary.formation_duration_s, "min_separation_m": summary.min_separation_m,
        "profiled": profile,
    }


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0, help="formation seconds per case (real time)")
    ap.add_argument("--gcs", action="store_true", help="also fly each case forwarding to a ground station")
    ap.add_argument("--view", action="store_true", help="also fly each case serving the live view to a poller")
    ap.add_argument("--only", type=int, choices=(3, 30, 100), default=None, help="only this vehicle count")
    ap.add_argument("--memory", action="store_true", help="the in-memory fleet on a virtual clock (see above)")
    ap.add_argument("--count", type=int, default=100, help="with --memory: vehicles, the leader included")
    ap.add_argument("--shape", default="grid", choices=("triangle", "line", "v", "grid", "ring"),
                    help="with --memory: the formation's shape (default grid)")
    ap.add_argument("--profile", action="store_true", help="with --memory: cProfile the loop (stderr)")
    ap.add_argument("--repeat", type=int, default=3, help="with --gcs/--view: off/on pairs flown, pooled (default 3)")
    args = ap.parse_args()
    machine = {"python": platform.python_version(), "cpu": platform.machine(), "cores": os.cpu_count(),
               "load_average_1min": os.getloadavg()[0]}
    if args.memory:
        if not 3 <= args.count <= 250:
            ap.error(f"--count: expected 3..250 vehicles (the mock's fleet), got {args.count}")
        case = run_memory(args.count, args.shape, args.seconds, args.profile)
        print(json.dumps({"machine": machine, "rate_hz": 20, "cases": [case]}, indent=2))
        return
    counts = [args.only] if args.only else [3, 30]
    cases, watch = [], []
    for n in counts:
        lat_off, lat_on, cost_on = [], [], []
        for _ in range(args.repeat if (args.gcs or args.view) else 1):  # alternate: the machine's load drifts
            off = run(n, args.seconds)
            lat_off.append(off.pop("_lat"))
            off.pop("_cost")
            cases.append(off)
            if args.gcs or args.view:
                on = run(n, args.seconds, gcs=args.gcs, view=args.view)
                lat_on.append(on.pop("_lat"))
                cost_on.append(on.pop("_cost"))
                cases.append(on)
        if lat_on:
            p99_off = float(np.percentile(np.concatenate(lat_off), 99))
            p99_on = float(np.percentile(np.concatenate(lat_on), 99))
            c99 = float(np.percentile(np.concatenate(cost_on), 99))
            watch.append({"vehicles": n, "watchers": cases[-1]["watchers"], "runs_each": len(lat_on),
                          "tick_latency_ms_p50_off": float(np.percentile(np.concatenate(lat_off), 50)),
                          "tick_latency_ms_p50_on": float(np.percentile(np.concatenate(lat_on), 50)),
                          "tick_latency_ms_p99_off": p99_off, "tick_latency_ms_p99_on": p99_on,
                          "p99_increase": p99_on / p99_off - 1.0,
                          "taps_cost_ms_p99": c99, "taps_cost_share_of_p99_off": c99 / p99_off,
                          "target_share": 0.10})
    out = {"machine": machine, "rate_hz": 20, "cases": cases}
    if watch:
        out["watchers"] = watch
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
