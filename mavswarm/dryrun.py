"""Dry runs: the whole plan flown on in-process sitl_mock vehicles on the virtual clock.

:func:`dry_run` flies a scenario on in-process mock vehicles with the delay
shim between them, through the same :class:`~mavswarm.bridge.Bridge` that
flies real vehicles (MAVLink encoded and decoded over in-memory byte links).
:class:`_World` is that set-up as an object: a Monte Carlo
(:mod:`mavswarm.montecarlo`) flies its shared prefix once and each run on
from a copy taken at the bridge's branch point.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import Node, Scenario

__all__ = ["DryRunResult", "dry_run"]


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
    ``scenario``), the seed of the shim and of the mock's noise, and the interferer density;
    with take-off spots drawn (:mod:`mavswarm.takeoff`), also where the vehicles take off.

    ``homes_ned_m``: every vehicle's take-off spot relative to the leader's (None: the mock's
    instance offsets). ``prefix_id``: which shared prefix the job goes on from (jobs with the same
    id and homes share their take-off, assembly and run-up); None: the job flies its own, from the
    start.
    """

    scenario: Scenario
    seed: int
    density_per_m2: float
    shim_mode: str | None = None
    homes_ned_m: tuple | None = None
    prefix_id: int | None = 0
    wind: tuple | None = None  # (mean_m_s, gust_m_s, direction_deg, model): from the start (the prefix's too)
    faults: tuple = ()  # sitl_mock faults: entries (tuples of items), at_s from the formation's engagement


def mock_config(physics_dt_s: float, personality: str, wind: tuple | None = None) -> Any:
    """The dry runs' sitl_mock config: the step, the personality's real time to be armable after a reboot, and
    the wind (at the flight altitude: no height profile)."""
    from sitl_mock import MockConfig, ardupilot, px4

    ready = (px4 if personality == "px4" else ardupilot).READY_AFTER_BOOT_S
    kw: dict[str, Any] = {}
    if wind is not None:
        mean, gust, direction, model = wind
        kw = dict(wind_speed_m_s=float(mean), wind_turbulence_m_s=float(gust), wind_direction_deg=float(direction),
                  wind_turbulence_model=model, wind_profile="none")
    return MockConfig(physics_dt_s=physics_dt_s, reboot_ready_delay_s=ready, **kw)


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
                 record: bool = False, link_model_figures: bool = True,
                 homes_ned_m: Any = None, wind: tuple | None = None) -> None:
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
        mock_cfg = mock_config(min(0.5 / self.sc.bridge.rate_hz, MockConfig().physics_dt_s * 1.25), personality, wind)
        self.fleet = Fleet(count=n + 1, personality=personality, clock=MockClock(), seed=prefix_seed,
                           config=mock_cfg, homes_ned_m=homes_ned_m)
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
        # "none": the neighbours' states as the bridge has them (a flight without the shim, as a campaign flies)
        shim = None if job.shim_mode == "none" else _shim_for(self.sc, job.shim_mode, job.density_per_m2, job.seed)
        self.bridge.links = make_links(dataclasses.replace(self.sc, shim=shim), self.clock)
        self.fleet.reseed(job.seed)
        # the job's faults, counted from the formation's engagement (from now when that is not yet known)
        t_engage = self.bridge.t_engage_s
        lead = t_engage - self.clock.now() if math.isfinite(t_engage) else 0.0
        for f in job.faults:
            entry = dict(f)
            entry["at_s"] = max(0.0, lead + entry["at_s"])
            self.fleet.add_fault(entry)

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
    homes_ned_m: Any = None,
    wind: tuple | None = None,
    faults: tuple = (),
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
        Force a shim mode (e.g. ``"uniform"`` for the paper's Fig. 2); ``"none"``: no shim at all, the
        neighbours' states as the bridge has them (what a flight without ``mavswarm shim`` flies).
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
    homes_ned_m : sequence of (n, e, d), optional
        Each vehicle's take-off spot relative to the leader's (leader first), as a field has them
        (default: the mock's instance offsets).
    wind : (mean_m_s, gust_m_s, direction_deg, model), optional
        The wind from the start (sitl_mock's, at the flight altitude).
    faults : tuple, optional
        sitl_mock ``faults:`` entries (tuples of items), ``at_s`` counted from the formation's engagement.
    """
    dens = max(scenario.wireless.interferer_densities_per_m2) if density_per_m2 is None else density_per_m2
    world = _World(scenario, runup_s, personality, seed if prefix_seed is None else prefix_seed, record,
                   link_model_figures, homes_ned_m, wind)
    job = _Job(scenario, int(seed), float(dens), shim_mode,
               None if homes_ned_m is None else tuple(tuple(float(x) for x in h) for h in homes_ned_m), None,
               wind, tuple(faults))
    if runup_s > 0:
        world.bridge.on_branch = lambda _bridge: world.branch_to(job)
    else:  # no run-up, no branch point: the job from the start
        world.branch_to(job)
    return world.fly(duration_s, settle_hold_s)
