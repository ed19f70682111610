"""Benchmark of the delay proxy (``mavswarm shim``); prints JSON.

1. Fidelity in real time: 3 links (MAVLink systems 1, 2, 3) at 50 Hz each go
   through the proxy in ``uniform`` mode (delays in (0, 30 ms)). Each packet
   is time-stamped when the bench sends it and when the bench receives it
   (``time.perf_counter``, CLOCK_MONOTONIC, shared with the proxy process; on
   receipt the kernel's SO_TIMESTAMPNS stamp, so the bench's own wake-up
   latency is not charged to the proxy);
   the requested delay comes from the proxy's ``--log-csv``. Reported:
   ``|applied - requested|`` p50/p99/max (the target is p99 <= 0.25 ms; the
   kernel's netem is the usual reference, and this kernel has no netem), the
   same for a direct loopback path without proxy (the floor), and the
   proxy's own scheduler lateness.
2. Throughput: one link, as fast as the proxy forwards it, with a bounded
   number of packets in flight (so nothing is lost in socket buffers): a mix of
   ATTITUDE frames and one GLOBAL_POSITION_INT in ten (those are decoded), in
   ``model`` mode at a fixed 1 m (delays of tens of microseconds, so the proxy
   draws, queues and schedules every packet). The proxy is one thread: one core.

Usage: ``python bench/shim.py [--packets 10000] [--throughput-packets 100000]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

REPO = Path(__file__).resolve().parents[1]
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _start_proxy(model: Path, listen: int, forward: int, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen(
        [sys.executable, "-m", "mavswarm.cli", "shim", "--listen", f"127.0.0.1:{listen}",
         "--forward", f"127.0.0.1:{forward}", "--model", str(model), "--stats-interval-s", "0", "--json", *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    line = p.stderr.readline()
    if "listening on" not in line:
        p.kill()
        raise SystemExit(f"proxy did not start: {line}{p.stderr.read()}")
    return p


def _stop_proxy(p: subprocess.Popen) -> dict:
    p.terminate()
    out, err = p.communicate(timeout=30)
    if p.returncode != 0:
        raise SystemExit(f"proxy exited with {p.returncode}: {err}")
    return json.loads(out)


def _pct(x: np.ndarray) -> dict:
    return {"p50_ms": float(np.percentile(x, 50) * 1e3), "p99_ms": float(np.percentile(x, 99) * 1e3),
            "max_ms": float(x.max() * 1e3), "n": int(x.size)}


def _run_links(target: tuple[str, int], rx: socket.socket, n_packets: int, rate_hz: float, n_links: int):
    """Send ``n_packets`` round-robin over ``n_links`` systems at ``rate_hz`` each; stamp tx and rx."""
    tx_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx_sock.bind(("127.0.0.1", 0))
    mavs = [mavlink2.MAVLink(None, srcSystem=s + 1, srcComponent=1) for s in range(n_links)]
    tx: dict[tuple[int, int], float] = {}
    rx_t: dict[tuple[int, int], float] = {}
    period = 1.0 / rate_hz
    rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    rt_offset_ns = time.time_ns() - time.perf_counter_ns()
    start = time.perf_counter() + 0.05
    # link l sends at start + k*period + l*period/n_links
    schedule = [(start + (k // n_links) * period + (k % n_links) * period / n_links, k % n_links)
                for k in range(n_packets)]
    i = 0
    deadline = schedule[-1][0] + 2.0
    while True:
        now = time.perf_counter()
        if i >= n_packets and (len(rx_t) >= n_packets or now > deadline):
            break
        timeout = 0.05 if i >= n_packets else max(schedule[i][0] - now, 0.0)
        r, _, _ = select.select([rx], [], [], timeout)
        if r:
            while True:
                try:
                    data, anc, _f, _a = rx.recvmsg(65535, 64)
                except BlockingIOError:
                    break
                t = time.perf_counter()
                for level, kind, cdata in anc:  # kernel receive stamp: the bench's own wake-up is not counted
                    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                        sec, nsec = struct.unpack_from("@qq", cdata)
                        t_k = (sec * 1_000_000_000 + nsec - rt_offset_ns) * 1e-9
                        if t - 1.0 < t_k <= t:
                            t = t_k
                rx_t[(data[5], data[4] | (data[6] << 8))] = t  # (sysid, seq | wrap-count in compid)
        if i < n_packets and time.perf_counter() >= schedule[i][0]:
            l = schedule[i][1]
            m = mavs[l]
            wrap = (i // n_links) // 256
            m.srcComponent = 1 + (wrap % 255)  # disambiguates wrapped sequence numbers
            buf = m.global_position_int_encode(i, 473977420, 85455940, 100000, 10000, 0, 0, 0, 0).pack(m)
            m.seq = (m.seq + 1) % 256
            t = time.perf_counter()
            tx_sock.sendto(buf, target)
            tx[(buf[5], buf[4] | (buf[6] << 8))] = t
            i += 1
    tx_sock.close()
    return tx, rx_t


def fidelity(n_packets: int, rate_hz: float = 50.0, n_links: int = 3, max_delay_s: float = 0.03,
             realtime: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as d:
        model = Path(d) / "m.yaml"
        model.write_text(f"shim:\n  mode: uniform\n  uniform_max_s: {max_delay_s}\n  preserve_order: false\n  seed: 1\n")
        log = Path(d) / "log.csv"
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        listen = _free_port()
        proxy = _start_proxy(model, listen, rx.getsockname()[1], "--log-csv", str(log),
                             *(["--realtime"] if realtime else []))
        pinned = False
        if hasattr(os, "sched_setaffinity") and (os.cpu_count() or 1) >= 2:
            # the proxy on one core, the measuring side on the other (as netem would run in the kernel)
            os.sched_setaffinity(proxy.pid, {1})
            os.sched_setaffinity(0, {0})
            pinned = True
        old_policy = None
        if realtime:  # the measuring side too, so the bench does not add its own scheduling noise
            try:
                old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            except OSError:
                old_policy = None
        try:
            tx, rx_t = _run_links(("127.0.0.1", listen), rx, n_packets, rate_hz, n_links)
        finally:
            if old_policy is not None:
                os.sched_setscheduler(0, *old_policy)
            if pinned:
                os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
            summary = _stop_proxy(proxy)
        req = {}
        with open(log) as fh:
            for row in csv.DictReader(fh):
                # the log has sysid and seq; compid (wrap count) is not logged: match in order per (sysid, seq)
                req.setdefault((int(row["sysid"]), int(row["seq"])), []).append(float(row["requested_delay_s"]))
        # rebuild the (sysid, seq|wrap<<8) keys in send order
        counters: dict[tuple[int, int], int] = {}
        errs, per_link = [], {l + 1: [] for l in range(n_links)}
        for key in sorted(tx, key=tx.get):
            sysid, seqw = key
            seq = seqw & 0xFF
            k = counters.get((sysid, seq), 0)
            counters[(sysid, seq)] = k + 1
            lst = req.get((sysid, seq), [])
            if key in rx_t and k < len(lst):
                e = (rx_t[key] - tx[key]) - lst[k]
                errs.append(e)
                per_link[sysid].append(e)
        errs = np.array(errs)
        # the floor: the same path without the proxy
        direct = _loopback_floor(500)
        rx.close()
    absd = np.abs(errs)
    return {
        "proxy_realtime": realtime, "cores_pinned": pinned, "links": n_links, "rate_hz_per_link": rate_hz, "packets_sent": len(tx), "packets_received": len(rx_t),
        "matched": int(errs.size), "mode": f"uniform (0, {max_delay_s * 1e3:g} ms)",
        "abs_applied_minus_requested": _pct(absd),
        "applied_minus_requested_min_ms": float(errs.min() * 1e3),
        "per_link_p99_ms": {f"up/{k}": float(np.percentile(np.abs(v), 99) * 1e3) for k, v in per_link.items() if v},
        "loopback_without_proxy": _pct(direct),
        "proxy_scheduler_lateness": {k: (v * 1e3 if k != "n" else v) for k, v in
                                     summary["scheduler_lateness_s"].items()},
        "target_p99_ms": 0.25,
        "target_met": bool(np.percentile(absd, 99) <= 0.25e-3),
    }


def _loopback_floor(n: int) -> np.ndarray:
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b.bind(("127.0.0.1", 0))
    b.setblocking(False)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        a.sendto(b"x" * 40, b.getsockname())
        select.select([b], [], [], 1.0)
        b.recv(100)
        out.append(time.perf_counter() - t)
        time.sleep(0.001)  # benchmark pacing, not logic
    a.close()
    b.close()
    return np.array(out)


def throughput(n_packets: int, window: int = 256) -> dict:
    with tempfile.TemporaryDirectory() as d:
        model = Path(d) / "m.yaml"
        model.write_text("shim:\n  mode: model\n  density_per_m2: 0.05\n  preserve_order: false\n  seed: 1\n")
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        listen = _free_port()
        proxy = _start_proxy(model, listen, rx.getsockname()[1], "--distance-m", "1.0")
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.bind(("127.0.0.1", 0))
        m = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        frames = []
        for k in range(256):
            if k % 10 == 0:
                f = m.global_position_int_encode(k, 473977420, 85455940, 100000, 10000, 0, 0, 0, 0).pack(m)
            else:
                f = m.attitude_encode(k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(m)
            m.seq = (m.seq + 1) % 256
            frames.append(f)
        target = ("127.0.0.1", listen)
        sent = got = 0
        # warm-up
        for f in frames[:50]:
            tx.sendto(f, target)
        time.sleep(0.5)  # benchmark warm-up, not logic
        try:
            while True:
                rx.recv(65535)
        except BlockingIOError:
            pass
        t0 = time.perf_counter()
        t_end = t0 + 60.0
        while got < n_packets and time.perf_counter() < t_end:
            while sent - got < window and sent < n_packets:
                tx.sendto(frames[sent & 0xFF], target)
                sent += 1
            r, _, _ = select.select([rx], [], [], 0.2)
            if not r:
                break  # nothing for 0.2 s: the rest was lost in flight
            while True:
                try:
                    rx.recv(65535)
                    got += 1
                except BlockingIOError:
                    break
        elapsed = time.perf_counter() - t0
        summary = _stop_proxy(proxy)
        tx.close()
        rx.close()
    rate = got / elapsed
    return {"packets": got, "sent": sent, "elapsed_s": elapsed, "packets_per_s": rate,
            "mode": "model (lambda 0.05, d 1 m), 1 in 10 GLOBAL_POSITION_INT decoded",
            "proxy_counters": summary["counters"], "target_packets_per_s": 20000, "target_met": rate >= 20000}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packets", type=int, default=10_000, help="fidelity packets over all links")
    ap.add_argument("--throughput-packets", type=int, default=100_000)
    ap.add_argument("--skip-fidelity", action="store_true")
    ap.add_argument("--no-realtime", action="store_true", help="skip the run with the proxy under SCHED_FIFO")
    a = ap.parse_args()
    out = {"cpu_count": os.cpu_count(), "load_avg_1m": os.getloadavg()[0]}
    if not a.skip_fidelity:
        out["fidelity"] = fidelity(a.packets)
        if not a.no_realtime:
            out["fidelity_realtime"] = fidelity(a.packets, realtime=True)
    out["throughput"] = throughput(a.throughput_packets)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
