"""``mavswarm demo``: the paper's scenario, or a swarm of any shape, end to end, in one command.

Starts ``sitl-mock`` (one vehicle per slot, a subprocess, UDP on 127.0.0.1 at a
speed-up), builds the scenario — the embedded paper scenario (three vehicles)
by default, or ``--count N --shape {triangle,line,v,grid,ring} [--spacing M]``
over it (:mod:`mavswarm.formations`: the slots and the derived neighbour
graph) — with the delay shim (the wireless model at the chosen density: one
delay line per directed link the graph uses, each drawn at its own live
distance) between the vehicles, and flies it with the same bridge that flies
real vehicles: take-off, assembly, run-up, the paper's law, hold. One line per
simulated second, a summary at the end, logs and figures in ``--log-dir``.
Every process it started is stopped on exit, Ctrl-C and SIGTERM included.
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

__all__ = ["run_demo", "start_mock", "MockProcess", "demo_formation", "DemoInputError", "MAX_COUNT",
           "DEFAULT_SPACING_M"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: vehicles the demo can start: sitl-mock's fleet (system ids 1..250, a free UDP port each)
MAX_COUNT = 250
#: ``--spacing`` when a shape is given without one: room for the assembly's paths between the slots
DEFAULT_SPACING_M = 6.0


class DemoInputError(ValueError):
    """A ``--count``/``--shape``/``--spacing`` the demo cannot fly (one line, for exit status 2)."""


def demo_formation(shape: str | None, count: int | None, spacing_m: float | None):
    """The demo's scenario before its vehicles and shim: the embedded paper scenario when neither ``shape``
    nor ``count`` is given; else the paper's scenario with ``formation: {shape, count, spacing_m}`` (shape
    default ``triangle``, count default 3, spacing default :data:`DEFAULT_SPACING_M`), the paper's gains for
    every follower, the neighbour graph derived (:func:`mavswarm.formations.nearest_neighbours`).

    Raises
    ------
    DemoInputError
        An unknown shape, a count outside 3..:data:`MAX_COUNT`, a spacing not > 0, or a spacing without a shape.
    """
    import math

    from .config import ConfigError, default_scenario_path, load_scenario_text
    from .formations import SHAPES

    if shape is None and count is None:
        if spacing_m is not None:
            raise DemoInputError("--spacing needs --shape or --count (the paper's triangle has its own slots)")
        return load_scenario()
    shape = "triangle" if shape is None else shape
    if shape not in SHAPES:
        raise DemoInputError(f"--shape: unknown shape {shape!r}: expected one of {', '.join(SHAPES)}")
    count = 3 if count is None else count
    if isinstance(count, bool) or int(count) != count or not 3 <= count <= MAX_COUNT:
        raise DemoInputError(f"--count: expected an integer from 3 (the leader and two followers) to {MAX_COUNT} "
                             f"(sitl-mock's fleet: system ids 1..{MAX_COUNT}), got {count}")
    spacing_m = DEFAULT_SPACING_M if spacing_m is None else float(spacing_m)
    if not (math.isfinite(spacing_m) and 0.0 < spacing_m <= 1e4):
        raise DemoInputError(f"--spacing: expected metres > 0 (at most 10000), got {spacing_m:g}")
    g = load_scenario().formation.followers[0].gains_x  # the paper's Table I, for every follower
    text = (f"extends: {default_scenario_path().name}\nname: demo-{shape}-{int(count)}\n"
            f"formation: {{shape: {shape}, count: {int(count)}, spacing_m: {spacing_m!r}, "
            f"gains: {{a: {g.a!r}, b: {g.b!r}, a_hat: {g.a_hat!r}, b_hat: {g.b_hat!r}}}}}\n")
    try:
        return load_scenario_text(text, f"mavswarm demo --shape {shape} --count {int(count)}",
                                  default_scenario_path().parent)
    except ConfigError as exc:  # e.g. a graph whose stability check fails
        raise DemoInputError(str(exc)) from None


class MockProcess:
    """A ``sitl-mock`` subprocess and the connection strings its ready lines announced."""

    def __init__(self, count: int, personality: str, speedup: float, timeout_s: float = 20.0, ideal: bool = False):
        cmd = [sys.executable, "-m", "sitl_mock.cli", "--count", str(count), "--personality", personality,
               "--base-port", "0", "--speedup", f"{speedup:g}", "--quiet", "--exit-with-parent"]
        cmd += ["--ideal"] if ideal else []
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


#: slots closer than this (the paper's 1.41 m) fly a height layer apart in the demo
CLOSE_SLOTS_M = 3.0


def _closest_slots_m(formation) -> float:
    """The smallest target distance between two vehicles of the formation (the leader's slot included)."""
    p = np.vstack([[0.0, 0.0], [f.offset_m for f in formation.followers]])
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    return float(d[np.triu_indices(len(p), 1)].min())


def _demo_scenario(connections: list[str], density: float, base=None):
    from .config import Node
    from .shim import parse_shim_section

    sc = load_scenario() if base is None else base
    eps = [Endpoint("leader", connections[0], 1)] + [
        Endpoint(f"follower{f.id}", connections[k + 1], k + 2) for k, f in enumerate(sc.formation.followers)
    ]
    sc = dataclasses.replace(
        sc,
        vehicles=VehiclesConfig("auto", eps[0], tuple(eps[1:]), 10.0, 60.0),
        # followers a layer apart in height (as configs/ardupilot-sitl.yaml flies ArduCopter SITL): with the
        # calibrated dead time the paper's 1.41-m slots come within 1 m of each other at one height. Slots
        # CLOSE_SLOTS_M apart or more (a shape's default 6 m) fly at one height: a stack of N - 1 layers would
        # put a 10-vehicle V's last follower 13.5 m up and make its assembly descend follower by follower
        bridge=BridgeConfig(velocity_time_constant_s=0.6, accel_max_m_s2=1.6, runup_s=20.0,
                            formation_layer_m=1.5 if _closest_slots_m(sc.formation) < CLOSE_SLOTS_M else 0.0),
    )
    shim = parse_shim_section(Node({"mode": "model", "density_per_m2": density, "seed": 1,
                                    "preserve_order": False}, "demo", "shim"), sc)
    return dataclasses.replace(sc, shim=shim)


#: links named one by one in the live line and the final listing; beyond, the weakest this many and a count
BRIEF_LINKS = 4


def _weakest(stats: dict, k: int) -> tuple[list[tuple[str, dict]], int]:
    """The ``k`` links with the lowest fraction within τ (ties: the higher p95 delay), and how many links had data."""
    from .linkstats import headline

    heads = [(name, headline(s)) for name, s in stats.items() if isinstance(s, dict) and s.get("count")]

    def num(x: float, missing: float) -> float:
        return missing if x is None or x != x else x

    heads.sort(key=lambda nh: (num(nh[1]["within_tau"], -1.0), -num(nh[1]["p95_delay_s"], 0.0)))
    return heads[:k], len(heads)


def _delay_brief(links) -> str:
    stats = links.stats(model=False)
    n_links = sum(1 for s in stats.values() if isinstance(s, dict) and s.get("count"))
    heads, n = _weakest(stats, BRIEF_LINKS if n_links > BRIEF_LINKS else n_links)
    if not heads:
        return ""
    if n <= BRIEF_LINKS:  # in the links' own order, as the summary lists them
        order = {name: k for k, name in enumerate(stats)}
        heads.sort(key=lambda nh: order[nh[0]])
    parts = [f"{name} {h['median_delay_s'] * 1e3:.1f}/{h['p95_delay_s'] * 1e3:.1f} ms/{h['within_tau']:.0%}"
             for name, h in heads]
    head = "  delay median/p95/within τ: " if n <= BRIEF_LINKS else \
        f"  delay median/p95/within τ, weakest {len(heads)} of {n} links: "
    return head + ", ".join(parts)


def _link_listing(links: dict) -> list[str]:
    """The final per-link lines: every link for a few, else the weakest :data:`BRIEF_LINKS` (all are in
    summary.json and the report)."""
    if sum(1 for s in links.values() if isinstance(s, dict) and s.get("count")) <= BRIEF_LINKS:
        return link_lines(links)
    heads, n = _weakest(links, BRIEF_LINKS)
    return [f"mavswarm demo: {n} delayed links; the weakest {len(heads)} (every link in summary.json and "
            "report.html):"] + link_lines({name: links[name] for name, _ in heads})


def _fleet_words(sc, personality: str) -> str:
    """'3 ardupilot vehicles' (the paper's), or '10 ardupilot vehicles, a v 6 m apart' (a shape)."""
    shape = sc.formation.shape
    return f"{1 + len(sc.formation.followers)} {personality} vehicles" + (
        "" if shape is None else f", a {shape.name} {shape.spacing_m:g} m apart")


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
        base = getattr(args, "scenario", None) or demo_formation(
            getattr(args, "shape", None), getattr(args, "count", None), getattr(args, "spacing", None))
        n = 1 + len(base.formation.followers)
        print(f"mavswarm demo: starting sitl-mock ({_fleet_words(base, args.personality)}, {args.speedup:g}x real "
              "time)", flush=True)
        try:
            mock = start_mock(n, args.personality, args.speedup)
        except RuntimeError as exc:
            print(f"mavswarm demo: {exc}", file=sys.stderr)
            return EXIT_FAILED
        sc = _demo_scenario(mock.connections, args.density, base)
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
        for line in _link_listing(d["links"]):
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
    far_m = max((d for _, d, _, _ in observed), default=0.0)  # a swarm's longest links on the chart too
    figures.fig3(sc.wireless.link, list(sc.wireless.interferer_densities_per_m2), sc.stability.delay_requirement_s,
                 out / "fig3_reliability.png", target=sc.reliability.target, observed=observed,
                 spacing_max_m=max(20.0, 1.1 * far_m))
    figures.trajectories(np.array(ticks["pos"]), ["leader"] + [f"follower{i}" for i in ids],
                         out / "trajectories.png")
    print(f"mavswarm demo: figures fig2_errors.png, fig3_reliability.png, trajectories.png in {out}")
