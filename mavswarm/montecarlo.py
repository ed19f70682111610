"""Streaming Monte Carlo of dry runs: drawn, dispatched and reduced in chunks.

A Monte Carlo is a :class:`MonteCarloSpec` (the shared scenario, how many runs,
how each is drawn and flown). Run ``k`` is a function of the spec and ``k``
alone (:func:`run_job`: its initial conditions from ``default_rng([seed, k])``,
its shim and noise seed ``seed + 1 + k``, the planned densities in turn), so the
runs can be flown anywhere, in any order, and any one of them replayed
(:func:`replay_run`). With ``spec.takeoff`` (:class:`~mavswarm.takeoff.TakeoffDraw`) run ``k``
also takes off from spots of its own, drawn from ``default_rng([seed, SPOT_STREAM, set])`` (set
``k``, or ``k % spot_sets``) as a field campaign draws them (:func:`run_spots`).

:func:`run_monte_carlo` cuts the runs into chunks of :attr:`MonteCarloSpec.chunk_size`
(a function of the run count only), hands at most a few chunks per worker to an
executor (:mod:`mavswarm.executors`: this process, a local pool, a Dask
cluster) and reduces each finished chunk's :class:`~mavswarm.mcstats.MonteCarloStats`
into the total in chunk order: memory stays bounded whatever the run count,
and the result is the same bit for bit on any executor, in any order of
completion, and after an interruption and ``--resume``
(:class:`~mavswarm.checkpoint.Checkpoint`).

A chunk (:func:`fly_chunk`) flies the shared prefix (take-off, assembly, most of
the run-up) once per worker process and keeps the world copied at the branch
point (:func:`fly_jobs`; the cache holds the last two specs), then flies each of
its runs on from a fresh copy of it. The prefix depends on the take-off spots: with spots drawn per
run (``spot_sets: 0``) every run flies its own prefix, from the start (slower, but each run is the
run flown alone); with ``spot_sets: S`` the runs of one set share that set's prefix (one cached
world per set and process).
"""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

from .config import InitialCondition, PlanFaults, PlanWind, Scenario
from .dryrun import DryRunResult, _Job, _Served, _World, dry_run
from .mcstats import MonteCarloStats
from .takeoff import TakeoffDraw, draw_spots, homes_ned_m

__all__ = ["MonteCarloSpec", "run_job", "run_spots", "replay_run", "fly_jobs", "fly_chunk", "run_monte_carlo",
           "monte_carlo_base", "random_initial_conditions", "scenario_errors", "chunk_size_for", "estimate_wall_s",
           "Progress", "SPOT_STREAM", "run_wind", "run_faults"]

SPOT_STREAM = 0x5B0751  # the take-off spots' generator stream: default_rng([seed, SPOT_STREAM, set])
WIND_STREAM = 0x3111D  # the wind directions' offset: default_rng([seed, WIND_STREAM])
FAULT_STREAM = 0xFA17  # run k's faults: default_rng([seed, FAULT_STREAM, k])
ERRORS_ABOUT = ("zero", "scenario")


def chunk_size_for(runs: int) -> int:
    """Runs per chunk: about 1/24 of the runs, 1 to 50 (progress, checkpoints and the pool's load balance
    stay fine-grained; the shared prefix is flown once per worker, not per chunk, so small chunks cost little)."""
    return max(1, min(50, math.ceil(runs / 24)))


@dataclass(frozen=True)
class MonteCarloSpec:
    """What a Monte Carlo flies. ``base`` is the scenario every run shares (:func:`monte_carlo_base`)."""

    base: Scenario
    runs: int
    seed: int
    densities_per_m2: tuple[float, ...]
    horizon_s: float
    runup_s: float
    hold_s: float | None
    personality: str
    spacing_error_m: float
    velocity_error_m_s: float
    chunk_size: int = 0  # 0: chunk_size_for(runs)
    # (added later: out of the repr, so that a spec without them keeps its fingerprint; see fingerprint())
    takeoff: TakeoffDraw | None = field(default=None, repr=False)  # None: the mock's instance offsets
    shim_mode: str | None = field(default=None, repr=False)  # None: the scenario's shim or the wireless model
    errors_about: str = field(default="zero", repr=False)  # the initial errors are drawn about: zero | scenario
    wind: PlanWind | None = field(default=None, repr=False)  # the weather every run flies in
    faults: PlanFaults | None = field(default=None, repr=False)  # the faults each run may draw

    def __post_init__(self) -> None:
        if self.chunk_size <= 0:
            object.__setattr__(self, "chunk_size", chunk_size_for(self.runs))
        if self.errors_about not in ERRORS_ABOUT:
            raise ValueError(f"errors_about: expected one of {ERRORS_ABOUT}, got {self.errors_about!r}")

    @property
    def shares_one_prefix(self) -> bool:
        """Do all runs go on from one take-off, assembly and run-up (no spots drawn)?"""
        return self.takeoff is None

    @property
    def chunks(self) -> int:
        return math.ceil(self.runs / self.chunk_size) if self.runs else 0

    def chunk_range(self, i: int) -> tuple[int, int]:
        k0 = i * self.chunk_size
        return k0, min(k0 + self.chunk_size, self.runs)

    def fingerprint(self) -> str:
        """A digest of everything that decides the results (not the run count: a plan resumed with more
        runs is not the same plan; the checkpoint compares the two separately)."""
        base = dataclasses.replace(self.base, raw_sections={}, source="")  # the numbers, not where they came from
        text = repr(dataclasses.replace(self, base=base, runs=0, chunk_size=1))
        extra = [(k, getattr(self, k)) for k, default in (("takeoff", None), ("shim_mode", None),
                                                          ("errors_about", "zero"), ("wind", None),
                                                          ("faults", None)) if getattr(self, k) != default]
        if extra:
            text += repr(extra)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def scenario_errors(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The scenario's own initial spacing and velocity errors, (n, 2) each in follower order (zero for a
    follower it gives none): what ``mavswarm fly`` and a SITL campaign fly."""
    given = {c.follower_id: c for c in scenario.simulation.initial_conditions}
    fs = scenario.formation.followers
    delta = np.array([given[f.id].spacing_error_m if f.id in given else (0.0, 0.0) for f in fs], float).reshape(-1, 2)
    z = np.array([given[f.id].velocity_error_m_s if f.id in given else (0.0, 0.0) for f in fs], float).reshape(-1, 2)
    return delta, z


def monte_carlo_base(scenario: Scenario, runup_s: float, spacing_error_m: float, velocity_error_m_s: float,
                     errors_about: str = "zero") -> Scenario:
    """The scenario every Monte Carlo run shares: the plan's run-up, and one run-up lead for the
    largest initial errors the plan draws (so that the runs share their prefix). ``errors_about``:
    the errors are drawn about zero, or about the scenario's own initial conditions (the lead then
    covers those plus the draw)."""
    from .bridge import ic_lead_s

    b = dataclasses.replace(scenario.bridge, runup_s=runup_s)
    d_max, z_max = math.sqrt(2.0) * spacing_error_m, math.sqrt(2.0) * velocity_error_m_s
    if errors_about == "scenario":
        delta, z = scenario_errors(scenario)
        if len(delta):
            d_max += float(np.hypot(*delta.T).max())
            z_max += float(np.hypot(*z.T).max())
    lead = ic_lead_s(b, d_max, z_max)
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


def random_initial_conditions(scenario: Scenario, rng: np.random.Generator, a_m: float, b_m_s: float,
                              about: tuple[np.ndarray, np.ndarray] | None = None) -> Scenario:
    """Uniform random initial spacing and velocity errors (in ``[-a, a]`` and ``[-b, b]`` per axis, about
    ``about = (delta, z)`` when given, else about zero), redrawn (up to 100 times) until the start
    configuration keeps every pair of UAVs 25 % farther apart than the separation guard."""
    n = len(scenario.formation.followers)
    need = 1.25 * scenario.bridge.min_separation_m
    d0, z0 = (0.0, 0.0) if about is None else about
    for _ in range(100):
        delta = d0 + rng.uniform(-a_m, a_m, (n, 2))
        z = z0 + rng.uniform(-b_m_s, b_m_s, (n, 2))
        if _initial_separation_m(scenario, delta, z) >= need:
            break
    ics = tuple(InitialCondition(f.id, tuple(delta[i]), tuple(z[i])) for i, f in enumerate(scenario.formation.followers))
    return dataclasses.replace(scenario, simulation=dataclasses.replace(scenario.simulation, initial_conditions=ics))


def run_spots(spec: MonteCarloSpec, k: int) -> tuple[tuple[float, float], ...] | None:
    """The take-off spots (north, east; m, relative to the leader's, leader first) of run ``k``; None
    without ``spec.takeoff``. Drawn from ``default_rng([seed, SPOT_STREAM, set])``: a stream of its own,
    so the initial errors of run ``k`` are the same with and without spots."""
    t = spec.takeoff
    if t is None:
        return None
    rng = np.random.default_rng([spec.seed, SPOT_STREAM, t.set_index(k)])
    return tuple(draw_spots(rng, len(spec.base.formation.followers) + 1, t.square_m, t.min_apart_m))


def run_wind(spec: MonteCarloSpec, k: int) -> tuple | None:
    """The wind run ``k`` flies in: ``(mean_m_s, gust_m_s, direction_deg, model)``, or None (calm). A random
    direction is one of ``direction_sets`` evenly spaced from an offset drawn from
    ``default_rng([seed, WIND_STREAM])`` (a stream of its own: the other draws are the same with and without
    wind)."""
    w = spec.wind
    if w is None or (w.mean_m_s <= 0.0 and w.gust_m_s <= 0.0):
        return None
    offset = float(np.random.default_rng([spec.seed, WIND_STREAM]).uniform(0.0, 360.0))
    return (w.mean_m_s, w.gust_m_s, w.direction_of(k, offset), w.model)


def run_faults(spec: MonteCarloSpec, k: int) -> tuple:
    """The faults of run ``k``: sitl_mock ``faults:`` entries (as tuples of items), their ``at_s`` counted from
    the formation's engagement. From ``default_rng([seed, FAULT_STREAM, k])``, the same numbers drawn for every
    kind whatever its probability (a probability changed leaves the other kinds' draws alone)."""
    f = spec.faults
    if f is None:
        return ()
    rng = np.random.default_rng([spec.seed, FAULT_STREAM, k])
    n = len(spec.base.formation.followers)
    within = f.within_s if f.within_s is not None else spec.horizon_s / 2.0
    out = []
    for kind, p in (("reboot", f.reboot), ("gps_jump", f.gps_glitch), ("outage", f.telemetry_loss)):
        u, vehicle, at_s, angle = rng.random(), int(rng.integers(1, n + 1)), float(rng.uniform(0.0, within)), \
            float(rng.uniform(0.0, 2.0 * math.pi))
        if u >= p:
            continue
        entry: dict[str, Any] = {"kind": kind, "vehicle": vehicle, "at_s": at_s}
        if kind == "gps_jump":
            entry["offset_ned_m"] = (f.gps_glitch_m * math.cos(angle), f.gps_glitch_m * math.sin(angle), 0.0)
        elif kind == "outage":
            entry["duration_s"] = f.telemetry_loss_s
        out.append(tuple(entry.items()))
    return tuple(out)


def run_job(spec: MonteCarloSpec, k: int) -> _Job:
    """Run ``k`` of the Monte Carlo: a function of the spec and ``k`` alone."""
    rng = np.random.default_rng([spec.seed, k])
    about = scenario_errors(spec.base) if spec.errors_about == "scenario" else None
    sc = random_initial_conditions(spec.base, rng, spec.spacing_error_m, spec.velocity_error_m_s, about)
    dens = float(spec.densities_per_m2[k % len(spec.densities_per_m2)])
    spots = run_spots(spec, k)
    weather = dict(wind=run_wind(spec, k), faults=run_faults(spec, k))
    if spots is None:
        return _Job(sc, spec.seed + 1 + k, dens, spec.shim_mode, **weather)
    t = spec.takeoff
    return _Job(sc, spec.seed + 1 + k, dens, spec.shim_mode, homes_ned_m(spots),
                None if t.spot_sets == 0 else t.set_index(k), **weather)


def _fly_alone(job: _Job, duration_s: float, runup_s: float, personality: str, prefix_seed: int,
               hold_s: float | None, record: bool = False) -> DryRunResult:
    """``job`` flown from the start (its own take-off, assembly and run-up)."""
    return dry_run(job.scenario, job.seed, job.density_per_m2, duration_s, runup_s, personality,
                   shim_mode=job.shim_mode, record=record, prefix_seed=prefix_seed, settle_hold_s=hold_s,
                   link_model_figures=False, homes_ned_m=job.homes_ned_m, wind=job.wind, faults=job.faults)


def replay_run(spec: MonteCarloSpec, k: int, record: bool = True) -> DryRunResult:
    """Fly run ``k`` again, from the start, as :func:`dry_run` (bit for bit the run of the Monte Carlo;
    ``record`` keeps its trajectory). The report's worst runs name their ``k``."""
    return _fly_alone(run_job(spec, k), spec.horizon_s, spec.runup_s, spec.personality, spec.seed, spec.hold_s,
                      record)


# --------------------------------------------------------------------------- #
# Flying chunks (in the workers)
# --------------------------------------------------------------------------- #

_BRANCH_CACHE: "OrderedDict[tuple, Any]" = OrderedDict()  # per process: the world at the branch point, per prefix
_CACHE_SIZE = 2


_NO_BRANCH = "no branch point"


def _branch_world(base: Scenario, duration_s: float, runup_s: float, personality: str, prefix_seed: int,
                  hold_s: float | None, key: tuple | None, homes: tuple | None = None,
                  cache_size: int = _CACHE_SIZE, wind: tuple | None = None) -> Any:
    """The world copied at the branch point (a :class:`_World`); the prefix's own result when the
    shared prefix ended before it (e.g. the assembly failed: so would every job); or
    :data:`_NO_BRANCH` when the run-up is too short to hold a branch point. ``homes``: the
    vehicles' take-off spots (None: the mock's instance offsets)."""
    if key is not None and key in _BRANCH_CACHE:
        _BRANCH_CACHE.move_to_end(key)
        return _BRANCH_CACHE[key]
    world = _World(base, runup_s, personality, prefix_seed, link_model_figures=False, homes_ned_m=homes, wind=wind)
    b = world.bridge
    if runup_s <= b.ic_lead_s + b.cfg.velocity_time_constant_s + 2.0 / b.cfg.rate_hz:
        out: Any = _NO_BRANCH
    else:
        at_branch: list[_World] = []

        def serve(_bridge: Any) -> None:
            at_branch.append(world.copy())
            raise _Served

        b.on_branch = serve
        try:
            out = world.fly(duration_s, hold_s)
        except _Served:
            out = at_branch[0]
            out.bridge.gc_freeze = False  # the chunk freezes the heap around its runs (so every copy)
    del world
    if key is not None:
        _BRANCH_CACHE[key] = out
        while len(_BRANCH_CACHE) > max(1, cache_size):
            _BRANCH_CACHE.popitem(last=False)
    return out


def fly_jobs(base: Scenario, jobs: list[_Job], duration_s: float, runup_s: float, personality: str,
             prefix_seed: int, hold_s: float | None, cache_key: tuple | None = None,
             cache_size: int = _CACHE_SIZE) -> list[DryRunResult]:
    """Dry runs of some jobs of a Monte Carlo, bit for bit ``dry_run(job..., shim_mode=job.shim_mode,
    prefix_seed=prefix_seed, settle_hold_s=hold_s, link_model_figures=False,
    homes_ned_m=job.homes_ned_m)`` each, in the order given.

    Jobs with the same ``prefix_id``, take-off spots and wind share their prefix (take-off, assembly, most
    of the run-up): it is flown once (once per process for a given ``cache_key``, at most
    ``cache_size`` prefixes kept); at the branch point the whole world is copied, and each job flies
    on from a fresh copy of that (:meth:`_World.copy`, :meth:`_World.resume`). A job whose
    ``prefix_id`` is None (take-off spots of its own) flies from the start, as does every job when the
    run-up is too short to hold the branch point (the initial conditions matter from its first tick).
    """
    results: list[DryRunResult | None] = [None] * len(jobs)
    groups: dict[tuple, list[int]] = {}
    for i, job in enumerate(jobs):
        if job.prefix_id is None:
            results[i] = _fly_alone(job, duration_s, runup_s, personality, prefix_seed, hold_s)
            gc.collect()  # (a run leaves reference cycles behind)
        else:
            groups.setdefault((job.prefix_id, job.homes_ned_m, job.wind), []).append(i)
    for (pid, homes, wind), idx in groups.items():
        key = None if cache_key is None else (*cache_key, pid, homes, wind)
        branch = _branch_world(base, duration_s, runup_s, personality, prefix_seed, hold_s, key, homes, cache_size,
                               wind)
        for i, r in zip(idx, _fly_from(branch, [jobs[i] for i in idx], duration_s, runup_s, personality,
                                       prefix_seed, hold_s)):
            results[i] = r
    return results  # type: ignore[return-value]


def _fly_from(branch: Any, jobs: list[_Job], duration_s: float, runup_s: float, personality: str,
              prefix_seed: int, hold_s: float | None) -> list[DryRunResult]:
    """``jobs`` (of one prefix) on from ``branch`` (:func:`_branch_world`)."""
    if isinstance(branch, str):
        return [_fly_alone(j, duration_s, runup_s, personality, prefix_seed, hold_s) for j in jobs]
    if isinstance(branch, DryRunResult):
        return [dataclasses.replace(branch, seed=j.seed, density_per_m2=j.density_per_m2) for j in jobs]
    # What exists now lives through the chunk (frozen: no collection looks at it again); each run's
    # copy is young, and collected as soon as the run is done (a run leaves reference cycles behind).
    gc.collect()
    gc.freeze()
    results: list[DryRunResult] = []
    try:
        for job in jobs:
            t0 = time.perf_counter()
            w = branch.copy()
            w.t0 = t0  # the run's wall time includes its copy
            w.branch_to(job)
            results.append(w.resume())
            del w
            gc.collect()
    finally:
        gc.unfreeze()
    return results


def fly_chunk(spec: MonteCarloSpec, index: int, token: str) -> MonteCarloStats:
    """Chunk ``index`` of the Monte Carlo, flown and reduced where it runs (a worker)."""
    k0, k1 = spec.chunk_range(index)
    jobs = [run_job(spec, k) for k in range(k0, k1)]
    sets = spec.takeoff.spot_sets if spec.takeoff is not None else 0
    if spec.wind is not None and spec.wind.direction_deg is None:  # a prefix per spot set and wind direction
        sets = max(sets, 1) * spec.wind.direction_sets
    results = fly_jobs(spec.base, jobs, spec.horizon_s, spec.runup_s, spec.personality, spec.seed, spec.hold_s,
                       cache_key=(token,), cache_size=max(_CACHE_SIZE, sets + 1))
    st = MonteCarloStats()
    for k, job, r in zip(range(k0, k1), jobs, results):
        spots = None if job.homes_ned_m is None else [h[:2] for h in job.homes_ned_m]
        st.add(k, r, job.scenario.simulation.initial_conditions, spots)
    return st


# --------------------------------------------------------------------------- #
# The Monte Carlo (in the plan's process)
# --------------------------------------------------------------------------- #


class Progress:
    """Progress lines with rate and ETA, at most one every ``every_s`` seconds (and the last one)."""

    def __init__(self, say: Callable[[str], None], total: int, done: int = 0, every_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.say, self.total, self.every_s, self.clock = say, total, every_s, clock
        self.t0 = clock()
        self.done0 = done
        self.last = -math.inf

    def update(self, done: int) -> None:
        now = self.clock()
        if done < self.total and now - self.last < self.every_s:
            return
        self.last = now
        el = now - self.t0
        rate = (done - self.done0) / el if el > 0 else math.nan
        eta = (self.total - done) / rate if rate and rate > 0 and not math.isnan(rate) else math.nan
        pct = 100.0 * done / self.total if self.total else 100.0
        msg = f"monte carlo: {done}/{self.total} runs ({pct:.0f} %)"
        if rate == rate:
            msg += f", {rate:.1f} runs/s"
        if done < self.total and eta == eta:
            msg += f", ETA {_duration(eta)}"
        self.say(msg)


def _duration(s: float) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    if s < 2 * 365 * 86400:
        return f"{s / 86400:.0f} days"
    return f"{s / (365.25 * 86400):.3g} years"


def estimate_wall_s(spec: MonteCarloSpec, sim_speed_x: float, workers: int, typical_formation_s: float,
                    prefix_s: float = 0.0) -> float:
    """Wall time the Monte Carlo should take: each run flies from the branch point (the run-up's last
    ``runup_ic_s`` + a few ticks) through ``typical_formation_s`` at ``sim_speed_x`` times real time.

    ``prefix_s``: simulated seconds of a dry run before its formation (take-off, assembly, run-up).
    With take-off spots per run every run flies that too; with ``spot_sets`` each worker may fly
    every set's prefix once."""
    speed = max(sim_speed_x, 1e-9)
    lead = spec.base.bridge.runup_ic_s or 0.0
    per_run = (min(lead, spec.runup_s) + typical_formation_s) / speed
    t = spec.takeoff
    if t is not None and t.spot_sets == 0:
        per_run = (max(prefix_s, min(lead, spec.runup_s)) + typical_formation_s) / speed
    total = spec.runs * per_run / max(workers, 1)
    if t is not None and t.spot_sets:
        total += min(t.spot_sets, spec.runs) * prefix_s / speed
    return total


def run_monte_carlo(spec: MonteCarloSpec, executor: Any, say: Callable[[str], None] | None = None,
                    checkpoint: Any = None, window_per_worker: int = 2) -> MonteCarloStats:
    """Fly the Monte Carlo on ``executor`` and reduce it; ``checkpoint`` (a
    :class:`~mavswarm.checkpoint.Checkpoint`) starts from what it holds and is kept up to date, and
    on any interruption (Ctrl-C, SIGTERM, an error) it is saved before the exception goes on."""
    from .checkpoint import MonteCarloState

    token = spec.fingerprint()
    state = checkpoint.load(spec) if checkpoint is not None else None
    if state is None:
        state = MonteCarloState(token, spec.runs, spec.chunk_size)
    done_runs = state.total.runs + sum(p.runs for p in state.pending.values())
    progress = Progress(say or (lambda _m: None), spec.runs, done_runs)

    def tasks() -> Iterator[tuple]:
        for i in range(state.next_chunk, spec.chunks):
            if i not in state.pending:
                yield i, fly_chunk, (spec, i, token)

    try:
        if state.next_chunk < spec.chunks:
            for i, part in executor.run_unordered(tasks(), max(1, executor.workers * window_per_worker)):
                if i < state.next_chunk or i in state.pending:  # counted once, whatever a cluster re-sends
                    continue
                state.pending[i] = part
                while state.next_chunk in state.pending:  # in chunk order: the same sums in any completion order
                    state.total.merge(state.pending.pop(state.next_chunk))
                    state.next_chunk += 1
                done_runs += part.runs
                progress.update(done_runs)
                if checkpoint is not None:
                    checkpoint.save(state, force=False)
    except BaseException:
        if checkpoint is not None:
            checkpoint.save(state, force=True)
        raise
    if checkpoint is not None:
        checkpoint.save(state, force=True)
    return state.total
