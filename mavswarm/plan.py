"""Field-plan dry runs: is this plan safe, and how much margin does it have?

:func:`run_plan` composes the analysis (:mod:`mavswarm.analysis`), dry runs of
the whole plan on in-process sitl_mock vehicles with the delay shim on the
virtual clock (:func:`dry_run`, the same :class:`~mavswarm.bridge.Bridge`
code that flies real vehicles) and a Monte Carlo over many dry runs spread
over the machine's cores, into a :class:`PlanReport` with a GO / NO-GO
verdict and the reasons behind it. :func:`write_report` writes it as
Markdown, JSON and PNG figures (figures need the ``plot`` extra).

A plan file is a scenario (usually ``extends: paper-triangle.yaml``) with an
optional ``plan:`` section::

    plan:
      bound: time_varying        # which stability bound the delay requirement must meet:
                                 # time_varying (certified, default) | constant | corollary1
      dry_run_s: 30              # formation seconds of each dry run (after a 20 s run-up)
      personality: ardupilot     # of the mock vehicles: ardupilot | px4
      density_per_m2: null       # interferer density of the dry runs (default: the largest planned)
      monte_carlo_runs: 100
      monte_carlo_s: null        # longest formation of a Monte Carlo run (default: dry_run_s)
      monte_carlo_hold_s: 5      # ... which ends early, converged, once within tolerance this long (0: never)
      initial_spacing_error_m: 0.5      # Monte Carlo: uniform in [-a, a] per axis and follower
      initial_velocity_error_m_s: 0.5
      min_convergence_rate: 0.95
      seed: 0
      workers: null              # processes (default: the machine's cores)
"""

from __future__ import annotations

import copy
import dataclasses
import gc
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import reliability as rel
from .analysis import AnalysisReport, analyze_scenario
from .config import InitialCondition, Node, Scenario, load_scenario
from .stability import is_hurwitz

__all__ = ["PlanSettings", "parse_plan_section", "dry_run", "DryRunResult", "PlanReport", "run_plan",
           "write_report", "load_plan"]

BOUNDS = ("time_varying", "constant", "corollary1")


@dataclass(frozen=True)
class PlanSettings:
    """The ``plan:`` section (defaults in the module docstring)."""

    bound: str = "time_varying"
    dry_run_s: float = 30.0
    runup_s: float = 20.0
    personality: str = "ardupilot"
    density_per_m2: float | None = None
    monte_carlo_runs: int = 100
    monte_carlo_s: float | None = None  # None: dry_run_s
    monte_carlo_hold_s: float = 5.0
    initial_spacing_error_m: float = 0.5
    initial_velocity_error_m_s: float = 0.5
    min_convergence_rate: float = 0.95
    seed: int = 0
    workers: int | None = None


def parse_plan_section(node: Node) -> PlanSettings:
    """Validate a ``plan:`` section; errors name the file and key path."""
    if node.value is None:
        return PlanSettings()
    d = PlanSettings()
    dens = node.child("density_per_m2", None)
    workers = node.child("workers", None)
    mcs = node.child("monte_carlo_s", None)
    out = PlanSettings(
        bound=node.get_str("bound", d.bound, choices=BOUNDS),
        dry_run_s=node.get_float("dry_run_s", d.dry_run_s, gt=0.0, le=3600.0),
        runup_s=node.get_float("runup_s", d.runup_s, ge=0.0, le=600.0),
        personality=node.get_str("personality", d.personality, choices=("ardupilot", "px4")),
        density_per_m2=None if dens.value is None else dens.as_float(ge=0.0, le=100.0),
        monte_carlo_runs=node.get_int("monte_carlo_runs", d.monte_carlo_runs, ge=0, le=1_000_000),
        monte_carlo_s=None if mcs.value is None else mcs.as_float(gt=0.0, le=3600.0),
        monte_carlo_hold_s=node.get_float("monte_carlo_hold_s", d.monte_carlo_hold_s, ge=0.0, le=3600.0),
        initial_spacing_error_m=node.get_float("initial_spacing_error_m", d.initial_spacing_error_m, ge=0.0, le=100.0),
        initial_velocity_error_m_s=node.get_float("initial_velocity_error_m_s", d.initial_velocity_error_m_s,
                                                  ge=0.0, le=20.0),
        min_convergence_rate=node.get_float("min_convergence_rate", d.min_convergence_rate, ge=0.0, le=1.0),
        seed=node.get_int("seed", d.seed, ge=0),
        workers=None if workers.value is None else workers.as_int(ge=1, le=256),
    )
    node.done()
    return out


def load_plan(path: str | Path) -> tuple[Scenario, PlanSettings]:
    """Load a plan file: the scenario (unstable gains allowed: they are a NO-GO, not an error) and its settings."""
    sc = load_scenario(path, allow_unstable=True)
    node = Node(sc.raw_sections.get("plan"), sc.source, "plan")
    return sc, parse_plan_section(node)


# --------------------------------------------------------------------------- #
# Dry runs
# --------------------------------------------------------------------------- #


@dataclass
class DryRunResult:
    """One dry run: the bridge's summary and what the links saw."""

    seed: int
    density_per_m2: float
    summary: dict
    wall_s: float
    sim_s: float
    trajectory: dict | None = None  # t_s, pos (K, n+1, 2), errors (K, n, 4) when recorded

    @property
    def converged(self) -> bool:
        return bool(self.summary["converged"])

    def within_tau(self) -> tuple[int, int]:
        """(messages within tau_max, messages) over every link."""
        ok = n = 0
        for st in self.summary["links"].values():
            if isinstance(st, dict) and "count" in st:
                n += st["count"]
                p = st.get("observed_reliability")
                if p is not None and not (isinstance(p, float) and math.isnan(p)):
                    ok += round(p * st["count"])
        return ok, n


def _shim_for(scenario: Scenario, mode: str | None, density: float, seed: int):
    from .shim import parse_shim_section

    section: dict[str, Any] = {"seed": int(seed), "density_per_m2": float(density)}
    if mode is not None:
        section["mode"] = mode
    elif scenario.shim is not None:
        sh = scenario.shim
        section.update(mode=sh.mode, policy=sh.policy, preserve_order=sh.preserve_order)
        if sh.mode == "constant":
            section["constant_delay_s"] = sh.constant_delay_s
        if sh.mode == "uniform":
            section["uniform_max_s"] = sh.uniform_max_s
        if sh.mode == "trace":
            section["trace_csv"] = str(sh.trace_csv)
        if sh.sinr_floor_db is not None:
            section["sinr_floor_db"] = sh.sinr_floor_db
        if sh.redraw == "coherence_time":
            section.update(redraw="coherence_time", coherence_time_s=sh.coherence_time_s)
    else:
        section.update(mode="model", preserve_order=False)
    if section.get("mode") != "model":
        section.pop("density_per_m2", None)
    return parse_shim_section(Node(section, scenario.source, "shim"), scenario, base_dir=Path("/"))


@dataclass(frozen=True)
class _Job:
    """What varies between the dry runs of a Monte Carlo: the initial conditions (in
    ``scenario``), the seed of the shim and of the mock's noise, and the interferer density."""

    scenario: Scenario
    seed: int
    density_per_m2: float
    shim_mode: str | None = None


class _Served(BaseException):
    """The shared prefix of a Monte Carlo chunk reached its branch point (and was copied there)."""


class _World:
    """In-process sitl_mock vehicles, their MAVLink links and a bridge on one virtual clock.

    Everything before the bridge's branch point (take-off, assembly, the run-up
    until the initial conditions start to matter) depends only on the scenario
    without its initial conditions, the personality and ``prefix_seed``: the
    neighbour links are a pass-through until then (no state crosses a link before
    the formation engages). At the branch point :meth:`branch_to` puts in one
    job's initial conditions, its delay shim and its noise seed; a Monte Carlo
    flies the prefix once and each job from a :meth:`copy` taken there.
    """

    def __init__(self, scenario: Scenario, runup_s: float, personality: str, prefix_seed: int,
                 record: bool = False, link_model_figures: bool = True) -> None:
        from sitl_mock import Fleet, MockConfig
        from sitl_mock import VirtualClock as MockClock

        from .bridge import Bridge
        from .clock import VirtualClock
        from .vehicle import MemoryTransport, Vehicle

        self.t0 = time.perf_counter()
        # on the virtual clock telemetry and control ticks are phase-locked: position at the control rate suffices
        self.sc = dataclasses.replace(scenario, bridge=dataclasses.replace(
            scenario.bridge, runup_s=runup_s,
            telemetry_rate_hz=scenario.bridge.telemetry_rate_hz or scenario.bridge.rate_hz))
        n = len(self.sc.formation.followers)
        # the mock integrates in two sub-steps per control tick (its velocity lag is integrated exactly)
        mock_cfg = MockConfig(physics_dt_s=min(0.5 / self.sc.bridge.rate_hz, MockConfig().physics_dt_s * 1.25))
        self.fleet = Fleet(count=n + 1, personality=personality, clock=MockClock(), seed=prefix_seed,
                           config=mock_cfg)
        self.clock = VirtualClock()
        self.clock.on_advance(self.fleet.step)
        names = ["leader"] + [f"follower{f.id}" for f in self.sc.formation.followers]
        vehicles = [Vehicle(names[i], MemoryTransport(self.fleet.memory_link(i), f"mem{i}"), self.clock, i + 1)
                    for i in range(n + 1)]
        self.trajectory: dict[str, list] | None = {"t_s": [], "pos": [], "err": []} if record else None
        self.bridge = Bridge(self.sc, vehicles, self.clock, on_tick=None if self.trajectory is None else self._record)
        self.bridge.link_model_figures = link_model_figures
        self.job: _Job | None = None

    def _record(self, t: float, pos: np.ndarray, err: np.ndarray) -> None:  # a method: a copy records its own
        tr = self.trajectory
        tr["t_s"].append(t)
        tr["pos"].append(pos)
        tr["err"].append(err)

    def copy(self) -> "_World":
        """An independent copy of the whole world (vehicles, links, clocks, bridge), taken in the
        bridge's :attr:`~mavswarm.bridge.Bridge.on_branch`; :meth:`resume` flies it on from there."""
        return copy.deepcopy(self)

    def resume(self) -> DryRunResult:
        """Fly a copy taken at the branch point on to the end of its run (as :meth:`fly` would have)."""
        return self._result(self.bridge.resume)

    def branch_to(self, job: _Job) -> None:
        from .bridge import make_links

        self.job = job
        self.bridge.set_initial_conditions(job.scenario.simulation.initial_conditions)
        shim = _shim_for(self.sc, job.shim_mode, job.density_per_m2, job.seed)
        self.bridge.links = make_links(dataclasses.replace(self.sc, shim=shim), self.clock)
        self.fleet.reseed(job.seed)

    def fly(self, duration_s: float, settle_hold_s: float | None = None) -> DryRunResult:
        def setup_and_run() -> Any:
            self.bridge.setup()
            return self.bridge.run(duration_s, settle_hold_s)

        return self._result(setup_and_run)

    def _result(self, run: Callable[[], Any]) -> DryRunResult:
        """``run()`` (the bridge's summary) as a result; a run that fails is a finding, not a crash."""
        bridge = self.bridge
        try:
            summary = run()
        except Exception as exc:  # noqa: BLE001
            bridge.summary.outcome = f"aborted: {exc}"
            summary = bridge.summary
        traj = None
        tr = self.trajectory
        if tr is not None and tr["t_s"]:
            traj = {k: np.array(v) for k, v in tr.items()}
            traj["t_engage_s"] = bridge.t_engage_s
        job = self.job
        return DryRunResult(job.seed if job else -1, job.density_per_m2 if job else math.nan, summary.to_dict(),
                            time.perf_counter() - self.t0, self.clock.now(), traj)


def dry_run(
    scenario: Scenario,
    seed: int = 0,
    density_per_m2: float | None = None,
    duration_s: float = 30.0,
    runup_s: float = 20.0,
    personality: str = "ardupilot",
    shim_mode: str | None = None,
    record: bool = False,
    prefix_seed: int | None = None,
    settle_hold_s: float | None = None,
    link_model_figures: bool = True,
) -> DryRunResult:
    """Fly the scenario on three (or more) in-process sitl_mock vehicles on the virtual clock.

    The same :class:`~mavswarm.bridge.Bridge` that flies real vehicles, the
    same MAVLink encode/decode (through in-memory byte links), the delay shim
    between every pair that exchanges states (its ``shim:`` section, or the
    wireless model at ``density_per_m2``).

    Parameters
    ----------
    scenario : Scenario
    seed : int
        Seeds the shim's generators and the mock's noise from the branch point on
        (``bridge.runup_ic_s`` plus the velocity time constant before engagement, see :class:`_World`).
    density_per_m2 : float, optional
        Interferer density of the wireless model (default: the scenario's largest).
    duration_s, runup_s : float
        Formation time and run-up time (simulated seconds).
    personality : {"ardupilot", "px4"}
    shim_mode : str, optional
        Force a shim mode (e.g. ``"uniform"`` for the paper's Fig. 2).
    record : bool
        Keep the trajectory (positions and errors per tick) in the result.
    prefix_seed : int, optional
        The mock's noise seed until the branch point (default ``seed``). A Monte
        Carlo run is exactly ``dry_run(..., prefix_seed=plan.seed, settle_hold_s=plan.monte_carlo_hold_s,
        link_model_figures=False)``.
    settle_hold_s : float, optional
        End the formation early, converged, once within tolerance this long.
    link_model_figures : bool
        The summary's link statistics include Lemma 1 at each link's mean distance (False: ``None``;
        the Monte Carlo leaves these integrals out, the plan evaluates Lemma 1 once per planned link).
    """
    dens = max(scenario.wireless.interferer_densities_per_m2) if density_per_m2 is None else density_per_m2
    world = _World(scenario, runup_s, personality, seed if prefix_seed is None else prefix_seed, record,
                   link_model_figures)
    job = _Job(scenario, int(seed), float(dens), shim_mode)
    if runup_s > 0:
        world.bridge.on_branch = lambda _bridge: world.branch_to(job)
    else:  # no run-up, no branch point: the job from the start
        world.branch_to(job)
    return world.fly(duration_s, settle_hold_s)


def _mc_worker_init() -> None:
    """Monte Carlo workers leave Ctrl-C to the plan (which then terminates them) and die on SIGTERM."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):  # started with both held back (see _hold_signals)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def _hold_signals() -> Callable[[], None]:
    """Hold Ctrl-C and SIGTERM back (POSIX); the returned function lets them through again, and a
    signal that arrived meanwhile is then handled (at that call)."""
    import signal

    if not hasattr(signal, "pthread_sigmask"):
        return lambda: None
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    return lambda: signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _mc_chunk(args: tuple) -> list[DryRunResult]:
    """Dry runs of a Monte Carlo chunk, bit for bit ``dry_run(job..., prefix_seed=prefix_seed,
    settle_hold_s=hold_s, link_model_figures=False)`` each.

    The shared prefix (take-off, assembly, most of the run-up) is flown once; at
    the branch point the whole world is copied, and each job flies on from a
    fresh copy of that (:meth:`_World.copy`, :meth:`_World.resume`). A run-up too
    short to hold the branch point (the initial conditions matter from its first
    tick) flies every job from the start.
    """
    base, jobs, duration_s, runup_s, personality, prefix_seed, hold_s = args
    world = _World(base, runup_s, personality, prefix_seed, link_model_figures=False)
    b = world.bridge
    if runup_s <= b.ic_lead_s + b.cfg.velocity_time_constant_s + 2.0 / b.cfg.rate_hz:
        return [dry_run(j.scenario, j.seed, j.density_per_m2, duration_s, runup_s, personality,
                        prefix_seed=prefix_seed, settle_hold_s=hold_s, link_model_figures=False) for j in jobs]
    at_branch: list[_World] = []

    def serve(_bridge: Any) -> None:
        at_branch.append(world.copy())
        raise _Served

    world.bridge.on_branch = serve
    try:
        res = world.fly(duration_s, hold_s)
    except _Served:
        pass
    else:  # the shared prefix ended before the branch point (e.g. the assembly failed): so would every job
        return [dataclasses.replace(res, seed=j.seed, density_per_m2=j.density_per_m2) for j in jobs]
    del world
    at_branch[0].bridge.gc_freeze = False  # the heap is frozen here, around all the runs (so every copy)
    # What exists now lives through the chunk (frozen: no collection looks at it again); each run's
    # copy is young, and collected as soon as the run is done (a run leaves reference cycles behind).
    gc.collect()
    gc.freeze()
    results: list[DryRunResult] = []
    try:
        for job in jobs:
            t0 = time.perf_counter()
            w = at_branch[0].copy()
            w.t0 = t0  # the run's wall time includes its copy
            w.branch_to(job)
            results.append(w.resume())
            del w
            gc.collect()
    finally:
        gc.unfreeze()
    return results


def _mc_base(scenario: Scenario, settings: PlanSettings) -> Scenario:
    """The scenario every Monte Carlo run shares: the plan's run-up, and one run-up lead for the
    largest initial errors the plan draws (so that the runs share their prefix)."""
    from .bridge import ic_lead_s

    b = dataclasses.replace(scenario.bridge, runup_s=settings.runup_s)
    lead = ic_lead_s(b, math.sqrt(2.0) * settings.initial_spacing_error_m,
                     math.sqrt(2.0) * settings.initial_velocity_error_m_s)
    return dataclasses.replace(scenario, bridge=dataclasses.replace(b, runup_ic_s=lead))


def _initial_separation_m(scenario: Scenario, delta: np.ndarray, z: np.ndarray) -> float:
    """Smallest distance between two UAVs over the run-up's approach to the initial conditions
    (the slots of :func:`mavswarm.bridge.slot_shift`, relative to the leader)."""
    from .bridge import ic_lead_s, slot_shift

    offs = np.array([f.offset_m for f in scenario.formation.followers])
    b = scenario.bridge
    runup = b.runup_s
    lead = ic_lead_s(b, float(np.hypot(*delta.T).max()), float(np.hypot(*z.T).max()))
    ts = np.linspace(-min(lead, runup), 0.0, 25) if runup > 0 else np.zeros(1)
    pos = np.array([[np.zeros(2)] + [-offs[i] + slot_shift(delta[i], z[i], t, runup, lead)[0]
                                     for i in range(len(offs))] for t in ts])  # (T, n+1, 2)
    diff = pos[:, :, None, :] - pos[:, None, :, :]
    d = np.sqrt((diff ** 2).sum(-1))
    iu = np.triu_indices(pos.shape[1], 1)
    return float(d[:, iu[0], iu[1]].min())


def _random_initial_conditions(scenario: Scenario, rng: np.random.Generator, a_m: float, b_m_s: float) -> Scenario:
    """Uniform random initial spacing and velocity errors, redrawn (up to 100 times) until the start
    configuration keeps every pair of UAVs 25 % farther apart than the separation guard."""
    n = len(scenario.formation.followers)
    need = 1.25 * scenario.bridge.min_separation_m
    for _ in range(100):
        delta = rng.uniform(-a_m, a_m, (n, 2))
        z = rng.uniform(-b_m_s, b_m_s, (n, 2))
        if _initial_separation_m(scenario, delta, z) >= need:
            break
    ics = tuple(InitialCondition(f.id, tuple(delta[i]), tuple(z[i])) for i, f in enumerate(scenario.formation.followers))
    return dataclasses.replace(scenario, simulation=dataclasses.replace(scenario.simulation, initial_conditions=ics))


# --------------------------------------------------------------------------- #
# The plan
# --------------------------------------------------------------------------- #


@dataclass
class PlanReport:
    """Everything :func:`run_plan` found; :meth:`to_dict` is the JSON report."""

    scenario: Scenario
    settings: PlanSettings
    stable_without_delay: bool
    analysis: AnalysisReport | None
    requirement_s: float
    bound_s: float
    link_rows: list[dict] = field(default_factory=list)
    dry: DryRunResult | None = None
    fig2_run: DryRunResult | None = None
    monte_carlo: list[DryRunResult] = field(default_factory=list)
    monte_carlo_wall_s: float = math.nan
    reasons: list[str] = field(default_factory=list)
    checks: list[tuple[str, bool, str]] = field(default_factory=list)  # (name, passed, detail)

    @property
    def go(self) -> bool:
        return all(ok for _, ok, _ in self.checks)

    def mc_stats(self) -> dict:
        runs = self.monte_carlo
        if not runs:
            return {"runs": 0}
        conv = [r for r in runs if r.converged]
        settle = np.array([r.summary["settling_time_s"] for r in conv if r.summary["settling_time_s"] is not None])
        worst = np.array([r.summary["worst_spacing_error_m"] for r in runs
                          if r.summary["worst_spacing_error_m"] is not None])
        sep = np.array([r.summary["min_separation_m"] for r in runs if r.summary["min_separation_m"] is not None])
        ok = tot = 0
        for r in runs:
            a, b = r.within_tau()
            ok += a
            tot += b
        outcomes: dict[str, int] = {}
        for r in runs:
            key = _outcome_class(r.summary["outcome"])
            outcomes[key] = outcomes.get(key, 0) + 1
        return {
            "runs": len(runs),
            "convergence_rate": len(conv) / len(runs),
            "outcomes": outcomes,
            "settling_time_s_median": float(np.median(settle)) if settle.size else None,
            "settling_time_s_p95": float(np.percentile(settle, 95)) if settle.size else None,
            "worst_spacing_error_m_max": float(worst.max()) if worst.size else None,
            "min_separation_m_min": float(sep.min()) if sep.size else None,
            "fraction_within_tau_max": ok / tot if tot else None,
            "messages": tot,
            "wall_s_total": float(sum(r.wall_s for r in runs)),
            "wall_s": self.monte_carlo_wall_s,
        }

    def to_dict(self) -> dict:
        d: dict[str, Any] = {
            "scenario": self.scenario.name,
            "source": self.scenario.source,
            "verdict": "GO" if self.go else "NO-GO",
            "reasons": self.reasons,
            "checks": [{"check": n, "passed": ok, "detail": det} for n, ok, det in self.checks],
            "delay_requirement_s": self.requirement_s,
            "bound_used": self.settings.bound,
            "bound_s": None if math.isinf(self.bound_s) else self.bound_s,
            "stable_without_delay": self.stable_without_delay,
            "analysis": self.analysis.to_dict() if self.analysis else None,
            "links": self.link_rows,
            "settings": dataclasses.asdict(self.settings),
        }
        if self.dry is not None:
            d["dry_run"] = {"summary": self.dry.summary, "wall_s": self.dry.wall_s, "sim_s": self.dry.sim_s,
                            "density_per_m2": self.dry.density_per_m2}
        d["monte_carlo"] = self.mc_stats()
        return d


def vehicle_margin_check(scenario: Scenario, bound: str, analysis: AnalysisReport | None = None,
                         ideal_bound_s: float | None = None):
    """The with-vehicle margin check when the scenario has a ``vehicle_model:`` (None otherwise).

    Returns a :class:`mavswarm.analysis.BindingLimit`: GO/NO-GO of the requirement
    against the with-vehicle bound (``corollary1`` falls back to the certified
    time-varying bound: Corollary 1 has no with-vehicle form), and which limit —
    radio delay or vehicle response — binds, by how much.
    """
    from .analysis import binding_limit

    w = analysis.vehicle if analysis is not None else None
    kind = "constant" if bound == "constant" else "time_varying"
    return binding_limit(scenario, kind, ideal_bound_s if bound == kind else None, w)


def _planned_links(scenario: Scenario) -> list[tuple[str, float, bool]]:
    """(name, target distance, follower-to-follower?) for every directed link a follower listens to."""
    out = []
    for f in scenario.formation.followers:
        out.append((f"1->{f.id}", math.hypot(*f.offset_m), False))
        for j in f.neighbours:
            dx, dy = scenario.formation.pair_target_m(j, f.id)
            out.append((f"{j}->{f.id}", math.hypot(dx, dy), True))
    return out


def run_plan(
    scenario: Scenario,
    settings: PlanSettings,
    progress: Callable[[str], None] | None = None,
    figures: bool = True,
) -> PlanReport:
    """Analyse the plan, dry-run it, run the Monte Carlo and decide GO / NO-GO."""
    say = progress or (lambda _s: None)
    req = scenario.stability.delay_requirement_s
    axes = scenario.axis_matrices()
    stable = all(is_hurwitz(m1 + m2) for m1, m2 in axes.values())
    rep = PlanReport(scenario, settings, stable, None, req, 0.0)
    if not stable:
        ev = max((np.linalg.eigvals(m1 + m2) for m1, m2 in axes.values()), key=lambda e: e.real.max())
        worst = ev[np.argmax(ev.real)]
        rep.checks.append(("stable without delay", False,
                           f"M1 + M2 has eigenvalue {worst.real:.4g}{worst.imag:+.4g}j: unstable even without delay"))
        rep.reasons.append("the gains make the formation unstable even without delay")
        return rep
    say("analysis: stability bounds and link reliability")
    rep.analysis = analyze_scenario(scenario, monte_carlo_n=20_000 if figures else 0, seed=settings.seed)
    s = rep.analysis.stability
    rep.bound_s = {"time_varying": s.time_varying_bound_s, "constant": s.constant_delay_margin_s,
                   "corollary1": s.corollary1_s}[settings.bound]
    ok = req < rep.bound_s or (settings.bound == "corollary1" and req <= rep.bound_s)
    label = {"time_varying": "certified bound for time-varying delays", "constant": "constant-delay margin",
             "corollary1": "Corollary 1"}[settings.bound]
    rep.checks.append(("delay requirement within the stability bound", ok,
                       f"requirement {req * 1e3:.2f} ms vs {label} "
                       f"{'inf' if math.isinf(rep.bound_s) else f'{rep.bound_s * 1e3:.2f} ms'}"))
    if not ok:
        rep.reasons.append(f"the delay requirement {req * 1e3:.2f} ms exceeds the {label}")
    vcheck = vehicle_margin_check(scenario, settings.bound, rep.analysis, rep.bound_s)  # issue 14
    if vcheck is not None:
        rep.checks.append(("delay requirement within the with-vehicle bound", vcheck.ok, vcheck.detail))
        if not vcheck.ok:
            rep.reasons.append(f"with the identified vehicle response the formation does not meet the delay "
                               f"requirement: the {vcheck.binds} binds")

    # reliability of every link at the planned spacing, every planned density
    link = scenario.wireless.link
    target = scenario.reliability.target
    dens = scenario.wireless.interferer_densities_per_m2
    worst_ff = math.inf
    for name, d, ff in _planned_links(scenario):
        for lam in dens:
            ap = float(rel.reliability_approx(d, lam, req, link))
            ex = float(rel.reliability_exact(d, lam, req, link))
            rep.link_rows.append({"link": name, "follower_link": ff, "spacing_m": d, "density_per_m2": lam,
                                  "approx": ap, "exact": ex, "meets_target": ex >= target})
            if ff:
                worst_ff = min(worst_ff, ex)
    ff_rows = [r for r in rep.link_rows if r["follower_link"]]
    okr = all(r["meets_target"] for r in ff_rows)
    bad = [r for r in ff_rows if not r["meets_target"]]
    detail = (f"worst follower link {worst_ff:.4f} (exact) vs target {target:g}" if not bad else
              "; ".join(f"{r['link']} at {r['spacing_m']:.2f} m, λ={r['density_per_m2']:g}: {r['exact']:.4f}"
                        for r in bad[:4]))
    rep.checks.append(("follower-link reliability meets the target", okr, detail))
    if not okr:
        smax = min(rep.analysis.max_spacing_exact_m)
        rep.reasons.append(f"follower links below the {target:g} reliability target: at the largest density the "
                           f"spacing must be below {smax:.2f} m")

    # the dry run
    say(f"dry run: {settings.dry_run_s:g} s formation on mock {settings.personality} vehicles with the delay shim")
    rep.dry = dry_run(scenario, settings.seed, settings.density_per_m2, settings.dry_run_s, settings.runup_s,
                      settings.personality, record=True)
    sm = rep.dry.summary
    rep.checks.append(("dry run converges", rep.dry.converged,
                       f"{sm['outcome']}; settling {_f(sm['settling_time_s'])} s, worst spacing error "
                       f"{_f(sm['worst_spacing_error_m'])} m, min separation {_f(sm['min_separation_m'])} m "
                       f"({rep.dry.sim_s:.0f} s simulated in {rep.dry.wall_s:.2f} s)"))
    if not rep.dry.converged:
        rep.reasons.append(f"the dry run did not converge: {sm['outcome']}")
    if figures:
        say("dry run with delays uniform in (0, requirement), for Fig. 2")
        rep.fig2_run = dry_run(scenario, settings.seed, None, settings.dry_run_s, settings.runup_s,
                               settings.personality, shim_mode="uniform", record=True)

    # the Monte Carlo
    nmc = settings.monte_carlo_runs
    if nmc > 0:
        t0 = time.perf_counter()
        rng = np.random.default_rng(settings.seed)
        dens_mc = [settings.density_per_m2] if settings.density_per_m2 is not None else list(dens)
        base = _mc_base(scenario, settings)
        workers = max(1, min(settings.workers or os.cpu_count() or 1, nmc))
        # chunks: each flies the shared prefix once; three per worker keep the progress lines coming
        size = max(1, math.ceil(nmc / (workers * 3)))
        horizon = settings.dry_run_s if settings.monte_carlo_s is None else settings.monte_carlo_s
        hold = settings.monte_carlo_hold_s or None
        say(f"monte carlo: {nmc} dry runs (formation up to {horizon:g} s"
            f"{f', ending {hold:g} s after settling' if hold else ''}) on {workers} processes")

        def chunks():  # drawn in order (reproducible), handed out as soon as each is drawn
            for k0 in range(0, nmc, size):
                jobs = [_Job(_random_initial_conditions(base, rng, settings.initial_spacing_error_m,
                                                        settings.initial_velocity_error_m_s),
                             settings.seed + 1 + k, float(dens_mc[k % len(dens_mc)]))
                        for k in range(k0, min(k0 + size, nmc))]
                yield (base, jobs, horizon, settings.runup_s, settings.personality, settings.seed, hold)

        def report(rs: list[DryRunResult]) -> None:
            rep.monte_carlo.extend(rs)
            say(f"monte carlo: {len(rep.monte_carlo)}/{nmc} ({time.perf_counter() - t0:.1f} s)")

        if workers == 1:
            for c in chunks():
                report(_mc_chunk(c))
        else:
            import multiprocessing as mp

            ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
            # a signal while the workers start is handled once the pool exists (and can be terminated)
            release = _hold_signals()
            pool = None
            try:
                pool = ctx.Pool(workers, initializer=_mc_worker_init)
                release()
                for rs in pool.imap(_mc_chunk, chunks()):  # in order: the report lists the runs as drawn
                    report(rs)
                pool.close()
            except BaseException:  # Ctrl-C, SIGTERM, an error: no worker outlives the plan
                if pool is not None:
                    pool.terminate()
                raise
            finally:
                release()
                if pool is not None:
                    pool.join()
        rep.monte_carlo_wall_s = time.perf_counter() - t0
        st = rep.mc_stats()
        okm = st["convergence_rate"] >= settings.min_convergence_rate
        rep.checks.append(("Monte Carlo convergence rate", okm,
                           f"{st['convergence_rate']:.1%} of {nmc} runs converged (need "
                           f"{settings.min_convergence_rate:.0%}); outcomes {st['outcomes']}"))
        if not okm:
            rep.reasons.append(f"only {st['convergence_rate']:.1%} of the Monte Carlo dry runs converged")
    if rep.go:
        rep.reasons.append("every check passed")
    return rep


def _outcome_class(outcome: str) -> str:
    """'aborted: minimum separation 0.8 m < 1 m' -> 'aborted (minimum separation)'."""
    if not outcome.startswith("aborted"):
        return outcome
    why = outcome.split(":", 1)[1].strip() if ":" in outcome else ""
    for k in ("minimum separation", "lost link", "geofence", "interrupted", "takeoff", "not ready"):
        if k in why:
            return f"aborted ({k})"
    return "aborted (" + " ".join(why.split()[:3]) + ")"


def _f(x: Any) -> str:
    return "n/a" if x is None else f"{x:.2f}"


# --------------------------------------------------------------------------- #
# Output
# --------------------------------------------------------------------------- #


def _markdown(rep: PlanReport, figures: list[str], skipped: list[str]) -> str:
    d = rep.to_dict()
    lines = [f"# Field plan: {rep.scenario.name}", "", f"**Verdict: {d['verdict']}** — " + "; ".join(rep.reasons), "",
             "| check | result | detail |", "|---|---|---|"]
    for n, ok, det in rep.checks:
        lines.append(f"| {n} | {'pass' if ok else '**FAIL**'} | {det} |")
    if rep.analysis is not None:
        s = rep.analysis.stability
        lines += ["", "## Stability", "",
                  f"* delay requirement: {rep.requirement_s * 1e3:.2f} ms; checked against: **{rep.settings.bound}**",
                  f"* Corollary 1 as printed: {s.corollary1_s * 1e3:.2f} ms",
                  "* constant-delay margin: " + ("stable for every constant delay" if s.delay_independent
                                                else f"{s.constant_delay_margin_s * 1e3:.2f} ms"),
                  f"* certified bound for any time-varying delay in [0, h]: h < {s.time_varying_bound_s * 1e3:.2f} ms"]
    if rep.link_rows:
        lines += ["", "## Link reliability at the planned spacings", "",
                  "| link | spacing | density /m² | Lemma 1 | exact | meets target |", "|---|---|---|---|---|---|"]
        for r in rep.link_rows:
            lines.append(f"| {r['link']}{'' if r['follower_link'] else ' (leader)'} | {r['spacing_m']:.2f} m | "
                         f"{r['density_per_m2']:g} | {r['approx']:.4f} | {r['exact']:.4f} | "
                         f"{'yes' if r['meets_target'] else 'no'} |")
        a = rep.analysis
        lines += ["", f"Largest follower spacing for reliability ≥ {a.target:g}: " + ", ".join(
            f"λ={lam:g}: {e:.2f} m (Lemma 1 {x:.2f} m)" for lam, x, e in
            zip(a.densities_per_m2, a.max_spacing_approx_m, a.max_spacing_exact_m))]
    if rep.dry is not None:
        sm = rep.dry.summary
        lines += ["", "## Dry run", "", f"{rep.dry.sim_s:.0f} s simulated in {rep.dry.wall_s:.2f} s wall, "
                  f"wireless model at λ = {rep.dry.density_per_m2:g}: {sm['outcome']}, settling "
                  f"{_f(sm['settling_time_s'])} s, worst spacing error {_f(sm['worst_spacing_error_m'])} m, "
                  f"minimum separation {_f(sm['min_separation_m'])} m.", "",
                  "| link | messages | within τ_max | Lemma 1 exact at mean distance |", "|---|---|---|---|"]
        for name, st in sm["links"].items():
            if isinstance(st, dict) and "count" in st:
                lem = st.get("lemma1") or {}
                lines.append(f"| {name} | {st['count']} | {st['observed_reliability']:.4f} ± "
                             f"{st['observed_reliability_stderr']:.4f} | "
                             f"{lem.get('exact', float('nan')):.4f} at {lem.get('distance_m', float('nan')):.2f} m |")
    st = rep.mc_stats()
    if st["runs"]:
        lines += ["", "## Monte Carlo", "", "| quantity | value |", "|---|---|"]
        for k, v in st.items():
            lines.append(f"| {k} | {v if not isinstance(v, float) else f'{v:.4g}'} |")
        se = rep.settings
        horizon = se.dry_run_s if se.monte_carlo_s is None else se.monte_carlo_s
        lines += ["", f"Each run: initial spacing errors uniform in ±{se.initial_spacing_error_m:g} m and velocity "
                      f"errors in ±{se.initial_velocity_error_m_s:g} m/s per axis, its own seed, the planned densities "
                      f"in turn; formation up to {horizon:g} s"
                      + (f", ending {se.monte_carlo_hold_s:g} s after every error settled within tolerance"
                         if se.monte_carlo_hold_s else "")
                      + ". The runs share one take-off, assembly and run-up, each going on from a copy taken where "
                        "its initial conditions start to matter (bit for bit the run flown from the start)."]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    if skipped:
        lines += ["", "Figures skipped: " + "; ".join(skipped)]
    return "\n".join(lines) + "\n"


def write_report(rep: PlanReport, out_dir: str | Path, figures: bool = True) -> dict:
    """Write report.md, report.json and the figures into ``out_dir``; return what was written and skipped."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written, skipped = [], []
    if figures:
        try:
            from . import figures as figs

            written = figs.plan_figures(rep, out)
        except ImportError as exc:
            skipped.append(f"matplotlib is not installed ({exc.name}); pip install 'mavswarm[plot]'")
    else:
        skipped.append("--no-figures")
    d = rep.to_dict()
    d["figures"] = written
    d["figures_skipped"] = skipped
    (out / "report.json").write_text(json.dumps(d, indent=2, default=_json_default))
    (out / "report.md").write_text(_markdown(rep, written, skipped))
    return {"dir": str(out), "figures": written, "skipped": skipped}


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and (math.isnan(o) or math.isinf(o)):
        return None
    raise TypeError(type(o).__name__)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: mavswarm plan PLAN.yaml")
