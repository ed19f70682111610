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
      scheduler: null            # a Dask scheduler (tcp://HOST:8786) or "local" (a Dask LocalCluster)
                                 # to run the Monte Carlo on (default: a local process pool)
      monte_carlo_max_hours: 24  # a Monte Carlo estimated to take longer is refused before it starts
      shim: auto                 # the links of the dry runs: auto (the scenario's shim: section, else the
                                 # wireless model at the planned densities) | none (no shim: as a SITL campaign flies)
      initial_errors_about: zero # the Monte Carlo's initial errors are drawn about: zero | scenario (its own
                                 # simulation.initial_conditions, what `mavswarm fly` flies)
      takeoff: null              # {square_m: 16, min_apart_m: 2.5, spot_sets: 0}: every run takes off from spots
                                 # drawn as bench/sitl.py draws them (mavswarm.takeoff); null: the mock's offsets
      wind: null                 # {mean_m_s: 6, gust_m_s: 1, direction_deg: random, direction_sets: 8,
                                 #  model: dryden}: the wind at the flight altitude every run flies in (the mock's
                                 # sitl_mock.wind: Dryden gusts, or ArduPilot SITL's "sitl" ones); random: run k
                                 # from one of direction_sets directions evenly spaced (each set shares its prefix)
      faults: null               # {reboot: 0.1, gps_glitch: 0.05, gps_glitch_m: 3, telemetry_loss: 0.1,
                                 #  telemetry_loss_s: 2, within_s: null}: per run, the probability of each fault
                                 # on one follower drawn at random, at an instant uniform in the formation's first
                                 # within_s (default: half the Monte Carlo's horizon); a rebooted mock takes its
                                 # autopilot's real time to be armable again (ArduCopter 41 s, PX4 5.5 s)

and optionally a ``sweep:`` section (:mod:`mavswarm.sweep`).

``run_plan(..., compare=CAMPAIGN.json)`` (``mavswarm plan PLAN --compare``) sets the
Monte Carlo's distributions beside a real campaign's (:mod:`mavswarm.campaign_compare`);
the report says what its verdict rests on (:mod:`mavswarm.plan_basis`): the personality
and the recordings it is calibrated against, and how well it predicted that campaign.

The checks are one function each (:func:`check_stable_without_delay`,
:func:`check_stability_bound`, :func:`check_link_reliability`,
:func:`check_dry_run`, :func:`check_monte_carlo`); :func:`run_plan` calls them
in turn on one :class:`PlanReport`. The Monte Carlo streams
(:mod:`mavswarm.montecarlo`): bounded memory, progress with rate and ETA, a
checkpoint in the report folder that ``--resume`` continues from.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import reliability as rel
from .analysis import AnalysisReport, analyze_scenario
from .bridge.settle import LEADER_SHORT_FRACTION
from .campaign_compare import CampaignError, FlownCampaign, compare_line, compare_markdown, load_campaign
from .campaign_compare import compare as compare_campaign
from .config import Node, PlanFaults, PlanWind, Scenario, load_scenario, parse_plan_faults, parse_plan_wind
from .dryrun import DryRunResult, dry_run
from .jsonable import json_default as _json_default  # report.json's default= (sweep.py uses it too)
from .jsonable import json_ready
from .mcstats import MonteCarloStats
from .mcstats import outcome_class as _outcome_class  # noqa: F401  (the name earlier versions had here)
from .montecarlo import MonteCarloSpec, monte_carlo_base, run_spots, run_wind
from .plan_basis import basis_markdown, verdict_basis
from .stability import is_hurwitz
from .takeoff import SpotsImpossible, TakeoffDraw, homes_ned_m, parse_takeoff_section

__all__ = ["PlanSettings", "parse_plan_section", "dry_run", "DryRunResult", "PlanReport", "run_plan",
           "write_report", "load_plan", "monte_carlo_spec", "PlanError", "PlanTooLong",
           "check_stable_without_delay", "check_stability_bound", "check_vehicle_margin", "check_link_reliability",
           "check_dry_run", "check_monte_carlo", "compare_with_campaign", "dry_run_spots"]

BOUNDS = ("time_varying", "constant", "corollary1")
SHIMS = ("auto", "none")  # plan.shim
ERRORS_ABOUT = ("zero", "scenario")  # plan.initial_errors_about
SCHEDULER_RE = re.compile(r"^(tcp|tls|inproc|ucx|ws|wss)://[^\s/]+$")
WARN_LONGER_THAN_S = 600.0  # a Monte Carlo estimated longer than this says so (with the estimate) as it starts


class PlanError(ValueError):
    """The plan cannot be carried out as asked (bad input: the CLI exits 2)."""


class PlanTooLong(PlanError):
    """The Monte Carlo would take longer than ``monte_carlo_max_hours``."""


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
    scheduler: str | None = None
    monte_carlo_max_hours: float = 24.0
    shim: str = "auto"
    initial_errors_about: str = "zero"
    takeoff: TakeoffDraw | None = None
    wind: PlanWind | None = None
    faults: PlanFaults | None = None

    @property
    def shim_mode(self) -> str | None:
        """The dry runs' ``shim_mode`` (:func:`dry_run`): None (auto) or "none"."""
        return None if self.shim == "auto" else self.shim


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
        scheduler=_scheduler(node.child("scheduler", None)),
        monte_carlo_max_hours=node.get_float("monte_carlo_max_hours", d.monte_carlo_max_hours, gt=0.0, le=1e6),
        shim=node.get_str("shim", d.shim, choices=SHIMS),
        initial_errors_about=node.get_str("initial_errors_about", d.initial_errors_about, choices=ERRORS_ABOUT),
        takeoff=parse_takeoff_section(node.child("takeoff", None)),
        wind=parse_plan_wind(node.child("wind", None)),
        faults=parse_plan_faults(node.child("faults", None)),
    )
    node.done()
    return out


def _scheduler(node: Node) -> str | None:
    if node.value is None:
        return None
    v = node.as_str()
    if v != "local" and not SCHEDULER_RE.match(v):
        raise node.error(f"expected a Dask scheduler address (tcp://HOST:PORT) or 'local', got {v!r}")
    return v


def load_plan(path: str | Path) -> tuple[Scenario, PlanSettings]:
    """Load a plan file: the scenario (unstable gains allowed: they are a NO-GO, not an error) and its settings."""
    sc = load_scenario(path, allow_unstable=True)
    node = Node(sc.raw_sections.get("plan"), sc.source, "plan")
    settings = parse_plan_section(node)
    if settings.takeoff is not None:  # the spots must fit: refused here, not in a worker
        try:
            run_spots(monte_carlo_spec(sc, settings, runs=1), 0)
        except SpotsImpossible as exc:
            raise Node(None, sc.source, "plan.takeoff").error(str(exc)) from None
    return sc, settings



# --------------------------------------------------------------------------- #
# The plan
# --------------------------------------------------------------------------- #


def monte_carlo_spec(scenario: Scenario, settings: PlanSettings, runs: int | None = None) -> MonteCarloSpec:
    """The plan's Monte Carlo (run ``k`` of it replays with :func:`mavswarm.montecarlo.replay_run`)."""
    dens = ((settings.density_per_m2,) if settings.density_per_m2 is not None
            else tuple(float(x) for x in scenario.wireless.interferer_densities_per_m2))
    return MonteCarloSpec(
        base=_mc_base(scenario, settings),
        runs=settings.monte_carlo_runs if runs is None else runs, seed=settings.seed, densities_per_m2=dens,
        horizon_s=settings.dry_run_s if settings.monte_carlo_s is None else settings.monte_carlo_s,
        runup_s=settings.runup_s, hold_s=settings.monte_carlo_hold_s or None, personality=settings.personality,
        spacing_error_m=settings.initial_spacing_error_m, velocity_error_m_s=settings.initial_velocity_error_m_s,
        takeoff=settings.takeoff, shim_mode=settings.shim_mode, errors_about=settings.initial_errors_about,
        wind=settings.wind, faults=settings.faults)


def _mc_base(scenario: Scenario, settings: PlanSettings) -> Scenario:
    """The scenario every Monte Carlo run shares (:func:`mavswarm.montecarlo.monte_carlo_base`)."""
    return monte_carlo_base(scenario, settings.runup_s, settings.initial_spacing_error_m,
                            settings.initial_velocity_error_m_s, settings.initial_errors_about)


def dry_run_spots(scenario: Scenario, settings: PlanSettings) -> tuple | None:
    """Where the plan's dry run takes off: Monte Carlo run 0's spots with ``plan.takeoff``, else None
    (the mock's instance offsets)."""
    if settings.takeoff is None:
        return None
    return run_spots(monte_carlo_spec(scenario, settings, runs=1), 0)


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
    monte_carlo: MonteCarloStats | None = None  # streaming statistics of the runs (none are kept whole)
    monte_carlo_wall_s: float = math.nan
    monte_carlo_executor: str = ""
    monte_carlo_resumed_runs: int = 0
    campaign: FlownCampaign | None = None  # --compare: the campaign the predictions are set beside
    comparison: dict | None = None  # ... and the comparison (the report's "compare" block)
    reasons: list[str] = field(default_factory=list)
    checks: list[tuple[str, bool, str]] = field(default_factory=list)  # (name, passed, detail)

    @property
    def go(self) -> bool:
        return all(ok for _, ok, _ in self.checks)

    def add_check(self, name: str, ok: bool, detail: str, reason_if_failed: str | None = None) -> bool:
        """Record a check (and the reason for a NO-GO when it failed); returns ``ok``."""
        self.checks.append((name, ok, detail))
        if not ok and reason_if_failed:
            self.reasons.append(reason_if_failed)
        return ok

    def mc_stats(self) -> dict:
        if self.monte_carlo is None or not self.monte_carlo.runs:
            return {"runs": 0}
        d = self.monte_carlo.to_dict(self.monte_carlo_wall_s)
        d["executor"] = self.monte_carlo_executor
        d["resumed_from_runs"] = self.monte_carlo_resumed_runs
        return d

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
        d["basis"] = verdict_basis(self.settings, self.comparison)
        if self.comparison is not None:
            d["compare"] = self.comparison
        return json_ready(d)  # plain Python throughout (numpy scalars come up from the analysis and the runs)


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


def check_stable_without_delay(rep: PlanReport) -> bool:
    """Hurwitz M1 + M2 on every axis (else nothing else is worth checking)."""
    axes = rep.scenario.axis_matrices()
    rep.stable_without_delay = all(is_hurwitz(m1 + m2) for m1, m2 in axes.values())
    if rep.stable_without_delay:
        return True
    ev = max((np.linalg.eigvals(m1 + m2) for m1, m2 in axes.values()), key=lambda e: e.real.max())
    worst = ev[np.argmax(ev.real)]
    return rep.add_check("stable without delay", False,
                         f"M1 + M2 has eigenvalue {worst.real:.4g}{worst.imag:+.4g}j: unstable even without delay",
                         "the gains make the formation unstable even without delay")


def check_stability_bound(rep: PlanReport, monte_carlo_n: int = 0) -> bool:
    """The delay requirement against the chosen stability bound (runs the analysis)."""
    settings, req = rep.settings, rep.requirement_s
    rep.analysis = analyze_scenario(rep.scenario, monte_carlo_n=monte_carlo_n, seed=settings.seed)
    s = rep.analysis.stability
    rep.bound_s = {"time_varying": s.time_varying_bound_s, "constant": s.constant_delay_margin_s,
                   "corollary1": s.corollary1_s}[settings.bound]
    ok = req < rep.bound_s or (settings.bound == "corollary1" and req <= rep.bound_s)
    label = {"time_varying": "certified bound for time-varying delays", "constant": "constant-delay margin",
             "corollary1": "Corollary 1"}[settings.bound]
    return rep.add_check("delay requirement within the stability bound", ok,
                         f"requirement {req * 1e3:.2f} ms vs {label} "
                         f"{'inf' if math.isinf(rep.bound_s) else f'{rep.bound_s * 1e3:.2f} ms'}",
                         f"the delay requirement {req * 1e3:.2f} ms exceeds the {label}")


def check_vehicle_margin(rep: PlanReport) -> bool:
    """With a vehicle_model: section, the requirement against the with-vehicle bound, and which limit
    (radio delay or vehicle response) binds (issue 14); True without one."""
    vcheck = vehicle_margin_check(rep.scenario, rep.settings.bound, rep.analysis, rep.bound_s)
    if vcheck is None:
        return True
    return rep.add_check("delay requirement within the with-vehicle bound", vcheck.ok, vcheck.detail,
                         f"with the identified vehicle response the formation does not meet the delay "
                         f"requirement: the {vcheck.binds} binds")


def check_link_reliability(rep: PlanReport) -> bool:
    """Reliability of every link at the planned spacing and every planned density."""
    scenario, req = rep.scenario, rep.requirement_s
    link = scenario.wireless.link
    target = scenario.reliability.target
    worst_ff = math.inf
    for name, d, ff in _planned_links(scenario):
        for lam in scenario.wireless.interferer_densities_per_m2:
            ap = float(rel.reliability_approx(d, lam, req, link))
            ex = float(rel.reliability_exact(d, lam, req, link))
            rep.link_rows.append({"link": name, "follower_link": ff, "spacing_m": d, "density_per_m2": lam,
                                  "approx": ap, "exact": ex, "meets_target": ex >= target})
            if ff:
                worst_ff = min(worst_ff, ex)
    ff_rows = [r for r in rep.link_rows if r["follower_link"]]
    bad = [r for r in ff_rows if not r["meets_target"]]
    detail = (f"worst follower link {worst_ff:.4f} (exact) vs target {target:g}" if not bad else
              "; ".join(f"{r['link']} at {r['spacing_m']:.2f} m, λ={r['density_per_m2']:g}: {r['exact']:.4f}"
                        for r in bad[:4]))
    reason = None
    if bad:
        smax = min(rep.analysis.max_spacing_exact_m) if rep.analysis is not None else math.nan
        reason = (f"follower links below the {target:g} reliability target: at the largest density the "
                  f"spacing must be below {smax:.2f} m")
    return rep.add_check("follower-link reliability meets the target", not bad, detail, reason)


def check_dry_run(rep: PlanReport, say: Callable[[str], None], figures: bool = True) -> bool:
    """One dry run of the whole plan (and, for the figures, one with delays uniform in (0, requirement))."""
    settings = rep.settings
    spots = dry_run_spots(rep.scenario, settings)
    say(f"dry run: {settings.dry_run_s:g} s formation on mock {settings.personality} vehicles "
        + ("with the delay shim" if settings.shim_mode is None else "without a delay shim")
        + ("" if spots is None else ", taking off from Monte Carlo run 0's spots "
           + ", ".join(f"({n:.1f}, {e:.1f})" for n, e in spots) + " m"))
    wind = run_wind(monte_carlo_spec(rep.scenario, settings, runs=1), 0)  # Monte Carlo run 0's (no faults)
    if wind is not None:
        say(f"dry run in wind: {wind[0]:g} m/s from {wind[2]:.0f}°, gusts {wind[1]:g} m/s ({wind[3]})")
    rep.dry = dry_run(rep.scenario, settings.seed, settings.density_per_m2, settings.dry_run_s, settings.runup_s,
                      settings.personality, shim_mode=settings.shim_mode, record=True,
                      homes_ned_m=None if spots is None else homes_ned_m(spots), wind=wind)
    sm = rep.dry.summary
    ok = rep.add_check("dry run converges", rep.dry.converged,
                       f"{sm['outcome']}; settling {_f(sm['settling_time_s'])} s, worst spacing error "
                       f"{_f(sm['worst_spacing_error_m'])} m, min separation {_f(sm['min_separation_m'])} m "
                       f"({rep.dry.sim_s:.0f} s simulated in {rep.dry.wall_s:.2f} s)",
                       f"the dry run did not converge: {sm['outcome']}")
    if figures:
        say("dry run with delays uniform in (0, requirement), for Fig. 2")
        rep.fig2_run = dry_run(rep.scenario, settings.seed, None, settings.dry_run_s, settings.runup_s,
                               settings.personality, shim_mode="uniform", record=True)
    return ok


def estimate_monte_carlo_s(rep: PlanReport, spec: MonteCarloSpec, workers: int) -> float:
    """Wall time of the Monte Carlo, from the speed of the plan's dry run (NaN without one)."""
    from .montecarlo import estimate_wall_s

    if rep.dry is None or rep.dry.wall_s <= 0:
        return math.nan
    sm = rep.dry.summary
    typical = spec.horizon_s
    if spec.hold_s and sm.get("settling_time_s") is not None:
        typical = min(spec.horizon_s, sm["settling_time_s"] + spec.hold_s)
    prefix_s = max(0.0, rep.dry.sim_s - float(sm.get("formation_duration_s") or 0.0))
    return estimate_wall_s(spec, rep.dry.sim_s / rep.dry.wall_s, workers, typical, prefix_s)


def check_run_count(rep: PlanReport, spec: MonteCarloSpec, executor: Any, say: Callable[[str], None],
                    already_done: int = 0) -> None:
    """Refuse a Monte Carlo that cannot finish in ``monte_carlo_max_hours`` (:class:`PlanTooLong`, before
    any run is flown); say how long a long one will take."""
    from .montecarlo import _duration

    est = estimate_monte_carlo_s(rep, spec, executor.workers)
    if math.isnan(est):
        return
    est *= max(0, spec.runs - already_done) / max(spec.runs, 1)
    limit = rep.settings.monte_carlo_max_hours * 3600.0
    if est > limit:
        raise PlanTooLong(
            f"{spec.runs} Monte Carlo runs would take about {_duration(est)} on {executor.describe()} "
            f"(estimated from the dry run's speed), beyond the {rep.settings.monte_carlo_max_hours:g} h limit "
            "(plan.monte_carlo_max_hours, --max-hours): ask for fewer runs, or more workers "
            "(--scheduler tcp://HOST:8786), or a higher limit")
    if est > WARN_LONGER_THAN_S:
        say(f"monte carlo: estimated {_duration(est)} on {executor.describe()}; Ctrl-C or SIGTERM saves what is "
            "done, --resume DIR continues")


def run_monte_carlo_of(rep: PlanReport, say: Callable[[str], None], executor: Any = None,
                       checkpoint: Any = None) -> None:
    """The plan's Monte Carlo, on ``executor`` (default: the plan's: a local pool, or Dask with ``scheduler``)."""
    from .executors import executor_for, make_executor
    from .montecarlo import run_monte_carlo

    settings = rep.settings
    spec = monte_carlo_spec(rep.scenario, settings)
    t0 = time.perf_counter()
    with executor_for(executor, lambda: make_executor(settings.workers, settings.scheduler, spec.chunks)) as ex:
        state_runs = 0
        if checkpoint is not None:
            st = checkpoint.load(spec)
            state_runs = st.runs_done if st is not None else 0
        rep.monte_carlo_resumed_runs = state_runs
        check_run_count(rep, spec, ex, say, state_runs)
        rep.monte_carlo_executor = ex.describe()
        say(f"monte carlo: {spec.runs} dry runs (formation up to {spec.horizon_s:g} s"
            f"{f', ending {spec.hold_s:g} s after settling' if spec.hold_s else ''}) on {ex.describe()}"
            + (f"; resuming after {state_runs} done" if state_runs else ""))
        rep.monte_carlo = run_monte_carlo(spec, ex, say, checkpoint)
    rep.monte_carlo_wall_s = time.perf_counter() - t0


def check_monte_carlo(rep: PlanReport) -> bool:
    """The Monte Carlo's convergence rate against the plan's minimum."""
    settings, mc = rep.settings, rep.monte_carlo
    rate = mc.convergence_rate
    ci = mc.convergence_interval()
    outcomes = dict(sorted(mc.outcomes.items()))
    # runs whose leader could not make its target speed (a wind past the airspeed ceiling): no gain fixes those
    short = (f"; in {mc.leader_short} the leader made less than {LEADER_SHORT_FRACTION:.0%} of its target speed"
             if mc.leader_short else "")
    return rep.add_check("Monte Carlo convergence rate", rate >= settings.min_convergence_rate,
                         f"{rate:.1%} of {mc.runs} runs converged (95 % interval {ci[0]:.1%}–{ci[1]:.1%}; need "
                         f"{settings.min_convergence_rate:.0%}); outcomes {outcomes}{short}",
                         f"only {rate:.1%} of the Monte Carlo dry runs converged{short}")


def compare_with_campaign(rep: PlanReport, say: Callable[[str], None]) -> None:
    """With a campaign (``--compare``), the Monte Carlo's distributions beside its flown ones (the report's
    ``compare`` block; the predicted figures are n/a when no Monte Carlo was flown)."""
    if rep.campaign is None:
        return
    rep.comparison = compare_campaign(rep.monte_carlo, rep.campaign, rep.settings)
    say(compare_line(rep.comparison))


def run_plan(
    scenario: Scenario,
    settings: PlanSettings,
    progress: Callable[[str], None] | None = None,
    figures: bool = True,
    executor: Any = None,
    checkpoint: Any = None,
    compare: str | Path | None = None,
) -> PlanReport:
    """Analyse the plan, dry-run it, run the Monte Carlo and decide GO / NO-GO.

    ``executor`` (:mod:`mavswarm.executors`) runs the Monte Carlo's chunks (default: made from
    ``settings.workers`` and ``settings.scheduler``, closed at the end); ``checkpoint``
    (:class:`~mavswarm.checkpoint.Checkpoint`) keeps its progress and resumes from it. ``compare``: a
    ``bench/sitl.py`` campaign JSON whose flown draws of the plan's personality the predictions are set
    beside (read first: a bad file is a :class:`PlanError` before anything is flown).
    """
    say = progress or (lambda _s: None)
    rep = PlanReport(scenario, settings, True, None, scenario.stability.delay_requirement_s, 0.0)
    if compare is not None:
        try:
            rep.campaign = load_campaign(compare, settings.personality)
        except CampaignError as exc:
            raise PlanError(str(exc)) from None
    if not check_stable_without_delay(rep):
        compare_with_campaign(rep, say)
        return rep
    say("analysis: stability bounds and link reliability")
    check_stability_bound(rep, monte_carlo_n=20_000 if figures else 0)
    check_vehicle_margin(rep)
    check_link_reliability(rep)
    check_dry_run(rep, say, figures)
    if settings.monte_carlo_runs > 0:
        run_monte_carlo_of(rep, say, executor, checkpoint)
        check_monte_carlo(rep)
    compare_with_campaign(rep, say)
    if rep.go:
        rep.reasons.append("every check passed")
    return rep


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
    lines += [""] + basis_markdown(d["basis"])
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
        links = {name: st for name, st in sm["links"].items() if isinstance(st, dict) and "count" in st}
        spots = dry_run_spots(rep.scenario, rep.settings)
        lines += ["", "## Dry run", "", f"{rep.dry.sim_s:.0f} s simulated in {rep.dry.wall_s:.2f} s wall, "
                  + (f"wireless model at λ = {rep.dry.density_per_m2:g}" if rep.settings.shim_mode is None
                     else "no delay shim")
                  + ("" if spots is None else ", take-off spots " + ", ".join(f"({n:.2f}, {e:.2f})" for n, e in spots)
                     + " m (Monte Carlo run 0's)")
                  + f": {sm['outcome']}, settling "
                  f"{_f(sm['settling_time_s'])} s, worst spacing error {_f(sm['worst_spacing_error_m'])} m, "
                  f"minimum separation {_f(sm['min_separation_m'])} m."]
        if links:
            lines += ["", "| link | messages | within τ_max | Lemma 1 exact at mean distance |", "|---|---|---|---|"]
        for name, st in links.items():
            lem = st.get("lemma1") or {}
            lines.append(f"| {name} | {st['count']} | {st['observed_reliability']:.4f} ± "
                         f"{st['observed_reliability_stderr']:.4f} | "
                         f"{lem.get('exact', float('nan')):.4f} at {lem.get('distance_m', float('nan')):.2f} m |")
    st = rep.mc_stats()
    if st["runs"]:
        lines += ["", "## Monte Carlo", "", "| quantity | value |", "|---|---|"]
        for k, v in st.items():
            if k in ("worst_runs", "settling_time_s_quantiles"):
                continue
            if isinstance(v, list):
                v = "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
            if isinstance(v, dict) and k.endswith("_quantiles"):
                v = ", ".join(f"{q} {'n/a' if x is None else f'{x:.3f}'}" for q, x in v.items())
            lines.append(f"| {k} | {v if not isinstance(v, float) else f'{v:.4g}'} |")
        q = st["settling_time_s_quantiles"]
        lines.append("| settling_time_s quantiles | " + ", ".join(
            f"{k} {'n/a' if v is None else f'{v:.3f}'}" for k, v in q.items()) + f" ({st['settling_time_quantiles_method']}) |")
        lines += ["", f"Worst runs (replay one with `mavswarm plan {rep.scenario.source} --replay K`, or "
                      "`mavswarm.montecarlo.replay_run(monte_carlo_spec(scenario, settings), K)`):", "",
                  "| K | seed | λ /m² | outcome | settling | worst spacing error | min separation |",
                  "|---|---|---|---|---|---|---|"]
        with_spots = any("spots_ne_m" in w for w in st["worst_runs"])
        if with_spots:
            lines[-2] += " take-off spots (N, E) |"
            lines[-1] += "---|"
        for w in st["worst_runs"]:
            lines.append(f"| {w['run']} | {w['seed']} | {w['density_per_m2']:g} | {w['outcome']} | "
                         f"{_f(w['settling_time_s'])} s | {_f(w['worst_spacing_error_m'])} m | "
                         f"{_f(w['min_separation_m'])} m |"
                         + (" " + ", ".join(f"({a:.1f}, {b:.1f})" for a, b in w.get("spots_ne_m", [])) + " |"
                            if with_spots else ""))
        lines += ["", _monte_carlo_text(rep.settings)]
    if rep.comparison is not None:
        lines += [""] + compare_markdown(rep.comparison, "compare.png" if "compare.png" in figures else None)
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    if skipped:
        lines += ["", "Figures skipped: " + "; ".join(skipped)]
    return "\n".join(lines) + "\n"


def _monte_carlo_text(se: PlanSettings) -> str:
    """How each Monte Carlo run was drawn and flown (report.md)."""
    horizon = se.dry_run_s if se.monte_carlo_s is None else se.monte_carlo_s
    about = " about the scenario's own initial conditions" if se.initial_errors_about == "scenario" else ""
    text = (f"Each run: initial spacing errors uniform in ±{se.initial_spacing_error_m:g} m and velocity "
            f"errors in ±{se.initial_velocity_error_m_s:g} m/s per axis{about}, its own seed, "
            + ("the planned densities in turn" if se.shim_mode is None else "no delay shim")
            + (f", {se.takeoff.describe()}" if se.takeoff is not None else "")
            + (f"; in wind ({se.wind.describe()}, sitl_mock.wind)" if se.wind is not None else "")
            + (f"; faults: {se.faults.describe()} (sitl_mock's, as the real autopilot shows them)"
               if se.faults is not None else "")
            + f"; formation up to {horizon:g} s"
            + (f", ending {se.monte_carlo_hold_s:g} s after every error settled within tolerance"
               if se.monte_carlo_hold_s else "") + ". ")
    t = se.takeoff
    if se.wind is not None and se.wind.direction_deg is None and (t is None or t.spot_sets > 0):
        text += (f"The wind blows from the start: the runs of each of the {se.wind.direction_sets} wind directions"
                 + (" and spot sets" if t is not None else "") + " share their take-off, assembly and run-up. ")
        if t is None:
            return text + ("Each run goes on from a copy taken where its initial conditions start to matter (bit "
                           "for bit the run flown from the start).")
    if t is None:
        return text + ("The runs share one take-off, assembly and run-up, each going on from a copy taken where "
                       "its initial conditions start to matter (bit for bit the run flown from the start).")
    if t.spot_sets == 0:
        return text + ("Each run flies its own take-off, assembly and run-up from its own spots (the prefix "
                       "depends on them).")
    return text + ("The runs of a spot set share that set's take-off, assembly and run-up, each going on from a "
                   "copy taken where its initial conditions start to matter (bit for bit the run flown from the "
                   "start).")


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


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: mavswarm plan PLAN.yaml")
