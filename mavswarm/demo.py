"""``mavswarm demo``: the paper's scenario, end to end, in one command.

Starts ``sitl-mock`` (three vehicles, a subprocess, UDP on 127.0.0.1 at a
speed-up), builds the embedded paper scenario with the delay shim (the
wireless model at the chosen density) between the vehicles, and flies it
with the same bridge that flies real vehicles: take-off, run-up, the paper's
law, hold. One line per simulated second, a summary at the end, logs and
figures in ``--log-dir``. Every process it started is stopped on exit,
Ctrl-C and SIGTERM included.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .bridge import Bridge, link_lines, make_links
from .clock import WallClock
from .config import BridgeConfig, Endpoint, VehiclesConfig, load_scenario
from .vehicle import TlogWriter, Vehicle, open_transport

__all__ = ["run_demo", "start_mock", "MockProcess"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class MockProcess:
    """A ``sitl-mock`` subprocess and the connection strings its ready lines announced."""

    def __init__(self, count: int, personality: str, speedup: float, timeout_s: float = 20.0, ideal: bool = False):
        cmd = [sys.executable, "-m", "sitl_mock.cli", "--count", str(count), "--personality", personality,
               "--base-port", "0", "--speedup", f"{speedup:g}", "--quiet"] + (["--ideal"] if ideal else [])
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        self.connections: list[str] = []
        lines: queue.Queue[str | None] = queue.Queue()

        def pump(stream) -> None:  # readline blocks: read in a thread, wait on the queue with a deadline
            for line in stream:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=pump, args=(self.proc.stdout,), daemon=True).start()
        deadline = time.monotonic() + timeout_s
        try:
            while len(self.connections) < count:
                left = deadline - time.monotonic()
                try:
                    line = lines.get(timeout=max(left, 0.0)) if left > 0 else None
                except queue.Empty:
                    line = None
                if line is None:
                    self.proc.poll()
                    err = ""
                    if self.proc.returncode is not None:
                        err = self.proc.stderr.read().strip()
                    raise RuntimeError(f"sitl-mock did not become ready: {err or 'timeout'}")
                m = re.search(r"ready: (\S+)", line)
                if m:
                    self.connections.append(m.group(1))
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """Terminate (then kill) the mock and its process group."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f:
                f.close()


def start_mock(count: int = 3, personality: str = "ardupilot", speedup: float = 1.0,
               ideal: bool = False) -> MockProcess:
    """Start sitl-mock and wait for its ready lines (``ideal``: its ideal vehicle, ``--ideal``)."""
    return MockProcess(count, personality, speedup, ideal=ideal)


def _demo_scenario(connections: list[str], density: float):
    from .config import Node
    from .shim import parse_shim_section

    sc = load_scenario()
    eps = [Endpoint("leader", connections[0], 1)] + [
        Endpoint(f"follower{f.id}", connections[k + 1], k + 2) for k, f in enumerate(sc.formation.followers)
    ]
    sc = dataclasses.replace(
        sc,
        vehicles=VehiclesConfig("auto", eps[0], tuple(eps[1:]), 10.0, 60.0),
        bridge=BridgeConfig(velocity_time_constant_s=0.6, accel_max_m_s2=1.6, runup_s=20.0),
    )
    shim = parse_shim_section(Node({"mode": "model", "density_per_m2": density, "seed": 1,
                                    "preserve_order": False}, "demo", "shim"), sc)
    return dataclasses.replace(sc, shim=shim)


def _delay_brief(links) -> str:
    from .linkstats import headline

    parts = []
    for name, s in links.stats(model=False).items():
        if isinstance(s, dict) and s.get("count"):
            h = headline(s)
            parts.append(f"{name} {h['median_delay_s'] * 1e3:.1f}/{h['p95_delay_s'] * 1e3:.1f} ms/{h['within_tau']:.0%}")
    return ("  delay median/p95/within τ: " + ", ".join(parts)) if parts else ""


def run_demo(args: argparse.Namespace) -> int:
    """The body of ``mavswarm demo`` (see the module docstring); returns the exit status."""
    out = Path(args.log_dir) / time.strftime("demo-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    stop = {"signal": 0}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    mock = None
    vehicles: list[Vehicle] = []
    tlog = None
    taps: list = []
    try:
        print(f"mavswarm demo: starting sitl-mock (3 {args.personality} vehicles, {args.speedup:g}x real time)",
              flush=True)
        try:
            mock = start_mock(3, args.personality, args.speedup)
        except RuntimeError as exc:
            print(f"mavswarm demo: {exc}", file=sys.stderr)
            return EXIT_FAILED
        sc = _demo_scenario(mock.connections, args.density)
        clock = WallClock(args.speedup)
        tlog = TlogWriter(str(out / "flight.tlog"), epoch_s=time.time() - clock.now())
        for ep in (sc.vehicles.leader, *sc.vehicles.followers):
            vehicles.append(Vehicle(ep.role, open_transport(ep.connection), clock, ep.system_id, "auto", tlog))
        links = make_links(sc, clock)
        from .watching import WatchError, open_taps

        try:
            taps += open_taps("mavswarm demo", sc, vehicles, links, getattr(args, "gcs", None),
                              getattr(args, "view", None), lambda m: print(m, flush=True))
        except WatchError as exc:
            print(f"mavswarm demo: {exc}", file=sys.stderr)
            return EXIT_USAGE
        ticks: dict[str, list] = {"t": [], "pos": [], "err": []}
        bridge = Bridge(
            sc, vehicles, clock, links=links, log_dir=out, stop_requested=lambda: stop["signal"] != 0,
            on_second=lambda line: print(line + (_delay_brief(links) if line.startswith("t=") else ""), flush=True),
            on_tick=lambda t, p, e: (ticks["t"].append(t), ticks["pos"].append(p), ticks["err"].append(e)),
            taps=taps,
        )
        print(f"mavswarm demo: delay shim = wireless model, λ = {args.density:g} UAV/m², "
              f"requirement {sc.stability.delay_requirement_s * 1e3:.1f} ms; logs in {out}", flush=True)
        failed = bridge.try_setup()
        if failed is not None:
            print(f"mavswarm demo: {failed}", file=sys.stderr)
            return EXIT_FAILED if not stop["signal"] else 128 + stop["signal"]
        summary = bridge.run(args.duration)
        d = summary.to_dict()
        print(f"mavswarm demo: {summary.headline()}")
        for line in link_lines(d["links"]):
            print(line)
        if not args.no_figures and ticks["t"]:
            _figures(sc, ticks, out, d["links"])
        from .watching import final_report

        final_report("mavswarm demo", out, lambda m: print(m, flush=True))
        print(f"mavswarm demo: logs in {out}")
        if stop["signal"]:
            return 128 + stop["signal"]
        return EXIT_OK if summary.converged else EXIT_FAILED
    finally:
        from .watching import close_taps

        close_taps(taps)
        for v in vehicles:
            v.close()
        if tlog is not None:
            tlog.close()
        if mock is not None:
            mock.stop()
        for sig, h in old.items():
            signal.signal(sig, h)


def _figures(sc, ticks, out: Path, links: dict | None = None) -> None:
    try:
        from . import figures
    except ImportError:
        print("mavswarm demo: figures skipped (matplotlib is not installed: pip install 'mavswarm[plot]')")
        return
    ids = [f.id for f in sc.formation.followers]
    figures.fig2(np.array(ticks["t"]), np.array(ticks["err"]), ids, out / "fig2_errors.png",
                 "Errors over time (this demo: delays from the wireless model)")
    observed = [(name, s["mean_distance_m"], s["observed_reliability"], s["observed_reliability_stderr"])
                for name, s in (links or {}).items()
                if isinstance(s, dict) and s.get("count") and s.get("mean_distance_m") is not None]
    figures.fig3(sc.wireless.link, list(sc.wireless.interferer_densities_per_m2), sc.stability.delay_requirement_s,
                 out / "fig3_reliability.png", target=sc.reliability.target, observed=observed)
    figures.trajectories(np.array(ticks["pos"]), ["leader"] + [f"follower{i}" for i in ids],
                         out / "trajectories.png")
    print(f"mavswarm demo: figures fig2_errors.png, fig3_reliability.png, trajectories.png in {out}")
