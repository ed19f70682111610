#!/usr/bin/env python3
"""Benchmark sitl_mock and print JSON figures.

* ``realtime``: N vehicles (default 100) served over UDP on the wall clock,
  each streaming GLOBAL_POSITION_INT, LOCAL_POSITION_NED and ATTITUDE at
  50 Hz (plus HEARTBEAT) to one UDP peer; reports process CPU per vehicle and
  whether the server kept up with real time (messages actually sent vs due).
* ``virtual``: 3 vehicles (calibrated defaults: every response and noise
  effect on) stepped on the virtual clock through memory links,
  every frame encoded by the vehicles and decoded by a pymavlink client;
  reports simulated seconds per wall second for several telemetry loads.

Usage: ``python bench/mock.py [--vehicles 100] [--seconds 5] [--virtual-seconds 60]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import pymavlink  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl_mock import Fleet, MockConfig, UdpFleetServer, VirtualClock, WallClock  # noqa: E402

RATES_50HZ = {"GLOBAL_POSITION_INT": 50, "LOCAL_POSITION_NED": 50, "ATTITUDE": 50}


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "logical_cpus": os.cpu_count(), "python": platform.python_version(),
            "pymavlink": getattr(pymavlink, "__version__", "?"), "platform": platform.platform()}


def bench_realtime(n: int, seconds: float) -> dict:
    cfg = MockConfig(ekf_ready_delay_s=0.0, telemetry_rates_hz=RATES_50HZ, physics_dt_s=0.02)
    fleet = Fleet(n, "ardupilot", clock=WallClock(), config=cfg)
    srv = UdpFleetServer(fleet, base_port=0)
    srv.open()
    # one peer per vehicle; it says hello once, then never reads (the kernel drops what overflows)
    peers = []
    mav = mavlink.MAVLink(None, 255, 190)
    hello = mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)
    for p in srv.udp_ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.sendto(hello, ("127.0.0.1", p))
        peers.append(s)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    time.sleep(1.0)  # warm-up: peers registered, streams running
    tx0 = sum(v.counters["tx_msgs"] for v in fleet.vehicles)
    c0, w0 = time.process_time(), time.monotonic()
    time.sleep(seconds)
    c1, w1 = time.process_time(), time.monotonic()
    tx1 = sum(v.counters["tx_msgs"] for v in fleet.vehicles)
    srv.request_stop()
    t.join(5)
    srv.close()
    for s in peers:
        s.close()
    wall = w1 - w0
    cpu_frac = (c1 - c0) / wall
    msgs_per_s = (tx1 - tx0) / wall
    due_per_s = n * (3 * 50 + 1)
    return {
        "vehicles": n,
        "telemetry": "GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE at 50 Hz + HEARTBEAT 1 Hz, UDP to one peer each",
        "wall_s": round(wall, 2),
        "cpu_fraction_of_one_core": round(cpu_frac, 3),
        "cpu_per_vehicle_ms_per_s": round(1000 * cpu_frac / n, 3),
        "vehicles_per_core_real_time": int(n / cpu_frac) if cpu_frac > 0 else None,
        "messages_sent_per_s": round(msgs_per_s),
        "messages_due_per_s": due_per_s,
        "kept_real_time": msgs_per_s >= 0.97 * due_per_s,
    }


def bench_virtual(sim_s: float) -> list[dict]:
    out = []
    cases = [
        ("ardupilot", {"GLOBAL_POSITION_INT": 20}, 0.05, "GLOBAL_POSITION_INT 20 Hz (ArduPilot, bridge-style request)"),
        ("ardupilot", {"GLOBAL_POSITION_INT": 50}, 0.02, "GLOBAL_POSITION_INT 50 Hz (ArduPilot)"),
        ("ardupilot", RATES_50HZ, 0.02, "GLOBAL_POSITION_INT + LOCAL_POSITION_NED + ATTITUDE 50 Hz"),
        ("px4", {"GLOBAL_POSITION_INT": 20}, 0.05, "PX4 default streams + GLOBAL_POSITION_INT 20 Hz"),
    ]
    for personality, rates, dt, label in cases:
        fleet = Fleet(3, personality, clock=VirtualClock(),
                      config=MockConfig(ekf_ready_delay_s=0.0, telemetry_rates_hz=rates, physics_dt_s=dt))
        links = [fleet.memory_link(i) for i in range(3)]
        parsers = [mavlink.MAVLink(None, 255, 190) for _ in range(3)]
        n_msgs = 0
        steps = int(sim_s / dt)
        best = None
        reps = 3
        best_cpu = None
        for _rep in range(reps):
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(steps):
                fleet.step(dt)
                for link, p in zip(links, parsers):
                    n_msgs += len(p.parse_buffer(link.read()) or [])
            w, c = time.perf_counter() - t0, time.process_time() - c0
            best = w if best is None else min(best, w)
            best_cpu = c if best_cpu is None else min(best_cpu, c)
        out.append({"case": label, "vehicles": 3, "step_s": dt, "simulated_s": sim_s,
                    "speed_x_real_time": round(sim_s / best, 1),
                    "speed_x_per_cpu_second": round(sim_s / best_cpu, 1),
                    "messages_decoded_per_vehicle_per_sim_s": round(n_msgs / (reps * 3 * sim_s), 1)})
    return out


def bench_closed_loop(sim_s: float) -> dict:
    """3 PX4 vehicles in OFFBOARD: each step a client encodes a velocity set-point per vehicle, the
    vehicles decode it, fly, and stream GLOBAL_POSITION_INT at 20 Hz, which the client decodes."""
    off = {k: 0 for k in ("ATTITUDE", "LOCAL_POSITION_NED", "VFR_HUD", "SYS_STATUS", "GPS_RAW_INT",
                          "BATTERY_STATUS", "SYSTEM_TIME", "EXTENDED_SYS_STATE", "HOME_POSITION")}
    fleet = Fleet(3, "px4", clock=VirtualClock(),
                  config=MockConfig(ekf_ready_delay_s=0.0, physics_dt_s=0.05,
                                    telemetry_rates_hz={"GLOBAL_POSITION_INT": 20, **off}))
    links = [fleet.memory_link(i) for i in range(3)]
    gcs = [mavlink.MAVLink(None, 255, 190) for _ in range(3)]

    def send(i, msg):
        links[i].write(msg.pack(gcs[i]))
        gcs[i].seq = (gcs[i].seq + 1) & 0xFF

    def setpoint(i):
        send(i, gcs[i].set_position_target_local_ned_encode(0, i + 1, 1, 1, 0x0DC7, 0, 0, 0, 1.0, 0.5, 0,
                                                            0, 0, 0, 0, 0))
    for i in range(3):
        send(i, gcs[i].command_long_encode(i + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        send(i, gcs[i].command_long_encode(i + 1, 1, 22, 0, *[float("nan")] * 7))
    for _ in range(200):
        fleet.step(0.05)
    for _ in range(3):
        for i in range(3):
            setpoint(i)
        fleet.step(0.05)
    for i in range(3):
        send(i, gcs[i].command_long_encode(i + 1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
    fleet.step(0.05)
    assert all(v.mode == "OFFBOARD" for v in fleet.vehicles), [v.mode for v in fleet.vehicles]
    for i in range(3):
        gcs[i].parse_buffer(links[i].read())
    steps = int(sim_s / 0.05)
    best = None
    for _rep in range(3):
        t0 = time.perf_counter()
        for _ in range(steps):
            for i in range(3):
                setpoint(i)
            fleet.step(0.05)
            for i in range(3):
                gcs[i].parse_buffer(links[i].read())
        w = time.perf_counter() - t0
        best = w if best is None else min(best, w)
    return {"case": "closed loop: 3 PX4 vehicles in OFFBOARD, velocity set-points in and GLOBAL_POSITION_INT "
                    "out at 20 Hz, all encoded and decoded", "vehicles": 3, "step_s": 0.05,
            "response": "calibrated defaults: every effect on (PX4 response model, dead time, cruise wobble, telemetry noise)",
            "simulated_s": sim_s, "speed_x_real_time": round(sim_s / best, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--virtual-seconds", type=float, default=60.0)
    args = ap.parse_args()
    result = {"machine": machine(), "realtime": bench_realtime(args.vehicles, args.seconds),
              "virtual_clock": bench_virtual(args.virtual_seconds) + [bench_closed_loop(args.virtual_seconds)]}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
