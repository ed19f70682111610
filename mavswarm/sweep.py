"""Parameter sweeps of a field plan: which spacing, at which density, with which gains, holds?

A plan file with a ``sweep:`` section runs the plan's checks and its Monte Carlo
at every point of a grid (or a list) of parameters::

    sweep:
      spacing_m: [1.41, 2.0, 3.0, 4.0]   # follower-to-follower target distance (the formation scaled to it)
      density_per_m2: [0.01, 0.05, 0.1]  # interferer density (the link checks, the dry run, the Monte Carlo)
      gain_scale: [1.0]                  # every follower's gains times this
      delay_requirement_s: [0.0182]      # the requirement the stability bound and the links are checked at
      personality: [ardupilot]           # the mock vehicles' model: ardupilot | px4
      wind_m_s: [0, 2, 4, 6, 8]          # the mean wind (plan.wind's mean_m_s; its gusts scaled in proportion,
                                         # plan.wind's direction and model): the largest wind still GO
      mode: grid                         # grid: every combination; list: the i-th values together
      monte_carlo_runs: null             # runs per point (default: plan.monte_carlo_runs)
      convergence_target: 0.999          # the design rule: the largest spacing whose convergence rate meets it

An axis left out keeps the plan's value. For each point :func:`run_sweep` gives
the GO / NO-GO checks, the worst follower link's reliability, the stability
margin and the Monte Carlo's convergence rate (with its 95 % interval) and
settling quantiles; :func:`write_sweep` writes them as ``sweep.csv``,
``sweep.json`` and ``sweep.md`` with the design rule, and ``sweep.png`` (the
reliability margin, the convergence rate and the verdict over the two main axes). All points share one executor
(:mod:`mavswarm.executors`: a local pool or a Dask cluster); each point's Monte
Carlo keeps its own checkpoint (``point-NNN.checkpoint``), so an interrupted
sweep resumes where it stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .config import Node, Scenario

__all__ = ["SweepSettings", "parse_sweep_section", "sweep_points", "point_scenario", "run_sweep", "SweepReport",
           "write_sweep", "design_rule", "wind_rule", "point_wind", "run_sweep_cli"]

AXES = ("spacing_m", "density_per_m2", "gain_scale", "delay_requirement_s", "personality", "wind_m_s")
MAX_POINTS = 10_000


@dataclass(frozen=True)
class SweepSettings:
    """The ``sweep:`` section (see the module docstring); an axis of ``None`` keeps the plan's value."""

    spacing_m: tuple[float, ...] | None = None
    density_per_m2: tuple[float, ...] | None = None
    gain_scale: tuple[float, ...] | None = None
    delay_requirement_s: tuple[float, ...] | None = None
    personality: tuple[str, ...] | None = None
    wind_m_s: tuple[float, ...] | None = None
    mode: str = "grid"
    monte_carlo_runs: int | None = None
    convergence_target: float = 0.999


def _axis(node: Node, key: str, lo: float, hi: float, strictly: bool = True) -> tuple[float, ...] | None:
    ch = node.child(key, None)
    if ch.value is None:
        return None
    items = ch.items() if isinstance(ch.value, list) else [ch]
    if not items:
        raise node.error("expected at least one value", key)
    return tuple(c.as_float(gt=lo, le=hi) if strictly else c.as_float(ge=lo, le=hi) for c in items)


def parse_sweep_section(node: Node) -> SweepSettings:
    """Validate a ``sweep:`` section; errors name the file and key path."""
    if node.value is None:
        raise node.error("expected a mapping with at least one axis (" + ", ".join(AXES) + ")")
    node._mapping()
    pers = node.child("personality", None)
    personalities = None
    if pers.value is not None:
        items = pers.items() if isinstance(pers.value, list) else [pers]
        personalities = tuple(c.as_str(choices=("ardupilot", "px4")) for c in items)
    runs = node.child("monte_carlo_runs", None)
    st = SweepSettings(
        spacing_m=_axis(node, "spacing_m", 0.0, 1000.0),
        density_per_m2=_axis(node, "density_per_m2", 0.0, 100.0, strictly=False),
        gain_scale=_axis(node, "gain_scale", 0.0, 100.0),
        delay_requirement_s=_axis(node, "delay_requirement_s", 0.0, 10.0),
        personality=personalities,
        wind_m_s=_axis(node, "wind_m_s", 0.0, 30.0, strictly=False),
        mode=node.get_str("mode", "grid", choices=("grid", "list")),
        monte_carlo_runs=None if runs.value is None else runs.as_int(ge=0, le=10_000_000),
        convergence_target=node.get_float("convergence_target", 0.999, gt=0.0, le=1.0),
    )
    node.done()
    given = {a: getattr(st, a) for a in AXES if getattr(st, a) is not None}
    if not given:
        raise node.error("expected at least one axis (" + ", ".join(AXES) + ")")
    if st.mode == "list" and len({len(v) for v in given.values()}) > 1:
        raise node.error("mode list needs every axis to have the same number of values (" +
                         ", ".join(f"{k}: {len(v)}" for k, v in given.items()) + ")", "mode")
    n = len(sweep_points(st))
    if n > MAX_POINTS:
        raise node.error(f"{n} points: at most {MAX_POINTS}")
    return st


def sweep_points(st: SweepSettings) -> list[dict[str, Any]]:
    """The points, each a dict of the axes that were given."""
    given = [(a, getattr(st, a)) for a in AXES if getattr(st, a) is not None]
    names = [a for a, _ in given]
    if st.mode == "list":
        return [dict(zip(names, vals)) for vals in zip(*(v for _, v in given))]
    return [dict(zip(names, vals)) for vals in itertools.product(*(v for _, v in given))]


def point_scenario(scenario: Scenario, settings: Any, point: dict[str, Any]) -> tuple[Scenario, Any]:
    """The scenario and plan settings of one point."""
    sc = scenario
    fm = sc.formation
    if "spacing_m" in point:
        s0 = fm.follower_spacing_m()
        if not s0 > 0:
            raise ValueError("spacing_m needs a formation of two or more followers")
        k = point["spacing_m"] / s0
        fm = dataclasses.replace(fm, followers=tuple(
            dataclasses.replace(f, offset_m=(f.offset_m[0] * k, f.offset_m[1] * k)) for f in fm.followers),
            shape=None if fm.shape is None else dataclasses.replace(fm.shape, spacing_m=fm.shape.spacing_m * k))
    if "gain_scale" in point:
        g = point["gain_scale"]

        def scaled(gains):
            return dataclasses.replace(gains, a=gains.a * g, b=gains.b * g, a_hat=gains.a_hat * g,
                                       b_hat=gains.b_hat * g)
        fm = dataclasses.replace(fm, followers=tuple(
            dataclasses.replace(f, gains_x=scaled(f.gains_x), gains_y=scaled(f.gains_y)) for f in fm.followers))
    sc = dataclasses.replace(sc, formation=fm)
    if "delay_requirement_s" in point:
        sc = dataclasses.replace(sc, stability=dataclasses.replace(sc.stability,
                                                                   delay_requirement_s=point["delay_requirement_s"]))
    st = settings
    if "density_per_m2" in point:
        lam = float(point["density_per_m2"])
        sc = dataclasses.replace(sc, wireless=dataclasses.replace(sc.wireless, interferer_densities_per_m2=(lam,)))
        st = dataclasses.replace(st, density_per_m2=lam)
    if "personality" in point:
        st = dataclasses.replace(st, personality=point["personality"])
    if "wind_m_s" in point:
        st = dataclasses.replace(st, wind=point_wind(st.wind, float(point["wind_m_s"])))
    return sc, st


def point_wind(wind: Any, mean_m_s: float) -> Any:
    """The plan's wind at another mean speed: its gusts scaled in proportion (turbulence grows with the wind,
    MIL-F-8785C's sigma = 0.1 W20), its direction and model kept; without a plan wind, steady air from a random
    direction."""
    from .config import PlanWind

    w = wind if wind is not None else PlanWind()
    gust = w.gust_m_s * mean_m_s / w.mean_m_s if w.mean_m_s > 0 else w.gust_m_s
    return dataclasses.replace(w, mean_m_s=mean_m_s, gust_m_s=gust)


@dataclass
class SweepReport:
    """Every point's row, and what came out of them."""

    scenario: Scenario
    settings: Any
    sweep: SweepSettings
    rows: list[dict] = field(default_factory=list)
    wall_s: float = math.nan
    executor: str = ""

    @property
    def runs_total(self) -> int:
        return sum(r["monte_carlo_runs"] for r in self.rows)

    def throughput(self) -> dict:
        return {"points": len(self.rows), "runs": self.runs_total, "wall_s": self.wall_s,
                "point_runs_per_s": self.runs_total / self.wall_s if self.wall_s > 0 else None}

    def to_dict(self) -> dict:
        return {"scenario": self.scenario.name, "source": self.scenario.source, "sweep": dataclasses.asdict(self.sweep),
                "plan_settings": dataclasses.asdict(self.settings), "rows": self.rows,
                "design_rule": design_rule(self), "wind_rule": wind_rule(self), "throughput": self.throughput(),
                "executor": self.executor}


def _row(i: int, point: dict, rep: Any) -> dict:
    mc = rep.mc_stats()
    ff = [r for r in rep.link_rows if r["follower_link"]]
    row: dict[str, Any] = {"point": i}
    for a in AXES:
        row[a] = point.get(a)
    row.update(
        spacing_m=point.get("spacing_m", rep.scenario.formation.follower_spacing_m()),
        delay_requirement_s=rep.requirement_s,
        personality=rep.settings.personality,
        verdict="GO" if rep.go else "NO-GO",
        failed_checks="; ".join(n for n, ok, _ in rep.checks if not ok),
        stability_bound_s=None if math.isinf(rep.bound_s) else rep.bound_s,
        stability_margin_s=None if math.isinf(rep.bound_s) else rep.bound_s - rep.requirement_s,
        worst_follower_link_reliability=min((r["exact"] for r in ff), default=None),
        reliability_target=rep.scenario.reliability.target,
        monte_carlo_runs=mc["runs"],
        convergence_rate=mc.get("convergence_rate"),
        convergence_rate_ci_low=(mc.get("convergence_rate_95ci") or [None, None])[0],
        convergence_rate_ci_high=(mc.get("convergence_rate_95ci") or [None, None])[1],
        settling_time_s_p50=(mc.get("settling_time_s_quantiles") or {}).get("p50"),
        settling_time_s_p95=(mc.get("settling_time_s_quantiles") or {}).get("p95"),
        settling_time_s_p99=(mc.get("settling_time_s_quantiles") or {}).get("p99"),
        worst_spacing_error_m_max=mc.get("worst_spacing_error_m_max"),
        min_separation_m_min=mc.get("min_separation_m_min"),
        worst_run=(mc.get("worst_runs") or [{}])[0].get("run"),
        wind_m_s=rep.settings.wind.mean_m_s if rep.settings.wind is not None else 0.0,
        wind_gust_m_s=rep.settings.wind.gust_m_s if rep.settings.wind is not None else 0.0,
    )
    if "density_per_m2" not in point:
        row["density_per_m2"] = rep.settings.density_per_m2
    if "gain_scale" not in point:
        row["gain_scale"] = 1.0
    return row


def run_sweep(scenario: Scenario, settings: Any, sweep: SweepSettings, executor: Any = None,
              progress: Callable[[str], None] | None = None, checkpoint_dir: str | Path | None = None) -> SweepReport:
    """The plan at every point of the sweep (checks, reliability, Monte Carlo) on one executor."""
    from .checkpoint import Checkpoint
    from .executors import executor_for, make_executor
    from .plan import run_plan

    say = progress or (lambda _m: None)
    pts = sweep_points(sweep)
    if sweep.monte_carlo_runs is not None:
        settings = dataclasses.replace(settings, monte_carlo_runs=sweep.monte_carlo_runs)
    rep = SweepReport(scenario, settings, sweep)
    t0 = time.perf_counter()
    with executor_for(executor, lambda: make_executor(settings.workers, settings.scheduler)) as ex:
        rep.executor = ex.describe()
        for i, point in enumerate(pts):
            label = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in point.items())
            sc, st = point_scenario(scenario, settings, point)
            ck = Checkpoint(checkpoint_dir, f"point-{i:03d}.checkpoint") if checkpoint_dir is not None else None
            prep = run_plan(sc, st, progress=lambda m, i=i, label=label: say(f"point {i + 1}/{len(pts)} ({label}): {m}"),
                            figures=False, executor=ex, checkpoint=ck if st.monte_carlo_runs > 0 else None)
            rep.rows.append(_row(i, point, prep))
            rate = rep.rows[-1]["convergence_rate"]
            say(f"point {i + 1}/{len(pts)} ({label}): {rep.rows[-1]['verdict']}, convergence "
                + ("n/a" if rate is None else f"{rate:.1%}"))
    rep.wall_s = time.perf_counter() - t0
    return rep


def design_rule(rep: SweepReport) -> list[dict]:
    """Per combination of the other axes: the largest spacing whose convergence rate meets the target, and the
    largest spacing that is GO (every check passed)."""
    target = rep.sweep.convergence_target
    groups: dict[tuple, list[dict]] = {}
    for r in rep.rows:
        key = (r["density_per_m2"], r["gain_scale"], r["delay_requirement_s"], r["personality"], r["wind_m_s"])
        groups.setdefault(key, []).append(r)
    out = []
    for (lam, g, req, pers, _wind), rows in groups.items():
        rows = sorted(rows, key=lambda r: r["spacing_m"])
        conv = [r["spacing_m"] for r in rows if r["convergence_rate"] is not None and r["convergence_rate"] >= target]
        go = [r["spacing_m"] for r in rows if r["verdict"] == "GO"]
        out.append({"density_per_m2": lam, "gain_scale": g, "delay_requirement_s": req, "personality": pers,
                    "convergence_target": target,
                    "largest_spacing_m_meeting_convergence": max(conv) if conv else None,
                    "largest_spacing_m_go": max(go) if go else None,
                    "spacings_tried_m": [r["spacing_m"] for r in rows]})
    return out


def wind_rule(rep: SweepReport) -> list[dict]:
    """With a ``wind_m_s`` axis, per combination of the other axes: the largest mean wind for which the plan is GO
    (and every lighter wind tried too), and the largest whose convergence rate meets the target."""
    if rep.sweep.wind_m_s is None:
        return []
    target = rep.sweep.convergence_target
    groups: dict[tuple, list[dict]] = {}
    for r in rep.rows:
        key = (r["spacing_m"], r["density_per_m2"], r["gain_scale"], r["delay_requirement_s"], r["personality"])
        groups.setdefault(key, []).append(r)
    out = []
    for (spacing, lam, g, req, pers), rows in groups.items():
        rows = sorted(rows, key=lambda r: r["wind_m_s"])
        go = None
        for r in rows:  # the GO region from calm up: a NO-GO ends it
            if r["verdict"] != "GO":
                break
            go = r["wind_m_s"]
        conv = [r["wind_m_s"] for r in rows if r["convergence_rate"] is not None and r["convergence_rate"] >= target]
        out.append({"spacing_m": spacing, "density_per_m2": lam, "gain_scale": g, "delay_requirement_s": req,
                    "personality": pers, "convergence_target": target, "largest_wind_m_s_go": go,
                    "largest_wind_m_s_meeting_convergence": max(conv) if conv else None,
                    "winds_tried_m_s": [r["wind_m_s"] for r in rows],
                    "verdicts": [r["verdict"] for r in rows],
                    "convergence_rates": [r["convergence_rate"] for r in rows]})
    return out


def _wind_lines(rep: SweepReport) -> list[str]:
    lines = []
    for d in wind_rule(rep):
        go = d["largest_wind_m_s_go"]
        c = d["largest_wind_m_s_meeting_convergence"]
        lines.append(f"at spacing {d['spacing_m']:.2f} m ({d['personality']}): largest wind still GO: "
                     + ("none (NO-GO already at " + f"{d['winds_tried_m_s'][0]:g} m/s)" if go is None else f"{go:g} m/s")
                     + f"; largest with ≥ {d['convergence_target']:.1%} convergence: "
                     + ("none" if c is None else f"{c:g} m/s") + " (tried " + ", ".join(
                         f"{w:g}: {v}" for w, v in zip(d["winds_tried_m_s"], d["verdicts"])) + ")")
    return lines


def _rule_lines(rep: SweepReport) -> list[str]:
    lines = _wind_lines(rep)
    if lines:
        return lines  # with the wind swept, the spacing's rule is per wind: in sweep.json's design_rule
    for d in design_rule(rep):
        cond = f"λ = {d['density_per_m2']:g}" if d["density_per_m2"] is not None else "the planned densities"
        extra = [f"gains ×{d['gain_scale']:g}" if d["gain_scale"] != 1.0 else "",
                 f"requirement {d['delay_requirement_s'] * 1e3:.1f} ms", d["personality"]]
        cond += " (" + ", ".join(e for e in extra if e) + ")"
        c = d["largest_spacing_m_meeting_convergence"]
        g = d["largest_spacing_m_go"]
        lines.append(f"at {cond}: largest spacing with ≥ {d['convergence_target']:.1%} convergence: "
                     f"{'none of ' + str(d['spacings_tried_m']) if c is None else f'{c:.2f} m'}; "
                     f"largest spacing with every check passed (GO): {'none' if g is None else f'{g:.2f} m'}")
    return lines


CSV_COLUMNS = ("point", "spacing_m", "density_per_m2", "gain_scale", "delay_requirement_s", "personality", "verdict",
               "failed_checks", "stability_bound_s", "stability_margin_s", "worst_follower_link_reliability",
               "reliability_target", "monte_carlo_runs", "convergence_rate", "convergence_rate_ci_low",
               "convergence_rate_ci_high", "settling_time_s_p50", "settling_time_s_p95", "settling_time_s_p99",
               "worst_spacing_error_m_max", "min_separation_m_min", "worst_run", "wind_m_s", "wind_gust_m_s")


def _main_axes(rep: SweepReport) -> list[str]:
    varied = [a for a in AXES if getattr(rep.sweep, a) is not None and len(set(getattr(rep.sweep, a))) > 1]
    return varied[:2]


def sweep_figure(rep: SweepReport, path: Path) -> None:
    """Over the two main axes (the first two that vary): the reliability margin (the worst follower link's
    reliability minus the target) as colour, the Monte Carlo convergence rate and the verdict as text;
    over one axis: the convergence rate with its 95 % interval and the margin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    axes = _main_axes(rep)

    def fmt(v: Any) -> str:
        return f"{v:g}" if isinstance(v, float) else str(v)

    def margin(r: dict) -> float:
        w = r["worst_follower_link_reliability"]
        return np.nan if w is None else w - r["reliability_target"]

    runs = rep.rows[0]["monte_carlo_runs"] if rep.rows else 0
    fig, ax = plt.subplots(figsize=(7.5, 5.0), constrained_layout=True)
    if len(axes) == 2:
        xa, ya = axes
        xs = sorted({r[xa] for r in rep.rows})
        ys = sorted({r[ya] for r in rep.rows})
        marg = np.full((len(ys), len(xs)), np.nan)
        conv = np.full_like(marg, np.nan)
        nogo = np.zeros_like(marg, dtype=bool)
        for r in rep.rows:  # with more axes: the worst over the others
            i, j = ys.index(r[ya]), xs.index(r[xa])
            m = margin(r)
            c = np.nan if r["convergence_rate"] is None else r["convergence_rate"]
            marg[i, j] = m if np.isnan(marg[i, j]) else min(marg[i, j], m)
            conv[i, j] = c if np.isnan(conv[i, j]) else min(conv[i, j], c)
            nogo[i, j] |= r["verdict"] != "GO"
        lim = float(np.nanmax(np.abs(marg))) if np.isfinite(marg).any() else 1.0
        by_wind = "wind_m_s" in axes  # the links do not see the wind: colour by the convergence instead
        if by_wind:
            im = ax.imshow(conv, origin="lower", cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
        else:
            im = ax.imshow(marg, origin="lower", cmap="RdYlGn", vmin=-lim, vmax=lim, aspect="auto")
        for i in range(len(ys)):
            for j in range(len(xs)):
                txt = "n/a" if np.isnan(conv[i, j]) else f"conv. {conv[i, j]:.1%}"
                ax.text(j, i, f"{txt}\n{'NO-GO' if nogo[i, j] else 'GO'}", ha="center", va="center", fontsize=8,
                        fontweight="bold" if nogo[i, j] else "normal")
        ax.set_xticks(range(len(xs)), [fmt(x) for x in xs])
        ax.set_yticks(range(len(ys)), [fmt(y) for y in ys])
        ax.set_xlabel(xa)
        ax.set_ylabel(ya)
        if by_wind:
            fig.colorbar(im, ax=ax, label="Monte Carlo convergence rate")
            ax.set_title(f"{rep.scenario.name}: Monte Carlo convergence (colour) and verdict in wind "
                         f"({runs} runs a point)", fontsize=10)
        else:
            fig.colorbar(im, ax=ax, label="worst follower-link reliability − target")
            ax.set_title(f"{rep.scenario.name}: reliability margin (colour), Monte Carlo convergence "
                         f"({runs} runs a point)", fontsize=10)
    else:
        xa = axes[0] if axes else "spacing_m"
        rows = sorted(rep.rows, key=lambda r: r[xa])
        x = np.arange(len(rows))
        ys = [np.nan if r["convergence_rate"] is None else r["convergence_rate"] for r in rows]
        lo = [np.nan if r["convergence_rate_ci_low"] is None else r["convergence_rate_ci_low"] for r in rows]
        hi = [np.nan if r["convergence_rate_ci_high"] is None else r["convergence_rate_ci_high"] for r in rows]
        ax.plot(x, ys, "o-", label="Monte Carlo convergence rate")
        ax.fill_between(x, lo, hi, alpha=0.25, label="95 % interval")
        nogo = [i for i, r in enumerate(rows) if r["verdict"] != "GO"]
        ax.plot([x[i] for i in nogo], [0.0 if np.isnan(ys[i]) else ys[i] for i in nogo], "X", color="tab:red",
                ms=10, label="NO-GO")
        ax.axhline(rep.settings.min_convergence_rate, color="0.5", lw=0.8, ls=":")
        if xa == "wind_m_s":
            for d in wind_rule(rep)[:1]:
                go = d["largest_wind_m_s_go"]
                if go is not None:
                    j = [r[xa] for r in rows].index(go)
                    ax.axvline(x[j], color="tab:green", lw=1.2)
                    ax.text(x[j], 0.02, f" largest GO wind {go:g} m/s", color="tab:green", fontsize=9,
                            transform=ax.get_xaxis_transform())
        ax2 = ax.twinx()
        ax2.plot(x, [margin(r) for r in rows], "s--", color="tab:red", label="reliability margin")
        ax2.axhline(0.0, color="tab:red", lw=0.8)
        ax2.set_ylabel("worst follower-link reliability − target")
        ax.set_xticks(x, [fmt(r[xa]) for r in rows])
        ax.set_xlabel(xa)
        ax.set_ylabel("convergence rate")
        ax.legend(loc="lower left")
        ax2.legend(loc="lower right")
        wind = rep.settings.wind
        extra = (f", gusts {wind.gust_m_s / wind.mean_m_s:.0%} of the mean ({wind.model})"
                 if xa == "wind_m_s" and wind is not None and wind.mean_m_s > 0 else "")
        ax.set_title(f"{rep.scenario.name}: {runs} Monte Carlo runs a point{extra}", fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_sweep(rep: SweepReport, out_dir: str | Path, figures: bool = True) -> dict:
    """sweep.csv, sweep.json, sweep.md and (with matplotlib) sweep.png in ``out_dir``."""
    from .plan import _json_default

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rep.rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_COLUMNS})
    (out / "sweep.json").write_text(json.dumps(rep.to_dict(), indent=2, default=_json_default))
    written, skipped = [], []
    if figures:
        try:
            sweep_figure(rep, out / "sweep.png")
            written.append("sweep.png")
        except ImportError as exc:
            skipped.append(f"matplotlib is not installed ({exc.name}); pip install 'mavswarm[plot]'")
    else:
        skipped.append("--no-figures")
    th = rep.throughput()
    lines = [f"# Sweep: {rep.scenario.name}", "", "## Design rule", ""] + [f"* {x}" for x in _rule_lines(rep)]
    lines += ["", "## Points", "", "| # | spacing | λ /m² | gains × | requirement | vehicles | wind (gusts) | verdict "
              "| worst link | convergence (95 % interval) | settling p50 / p95 / p99 |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]

    def f3(x: Any) -> str:
        return "n/a" if x is None else f"{x:.3f}"
    for r in rep.rows:
        conv = ("n/a" if r["convergence_rate"] is None else
                f"{r['convergence_rate']:.1%} ({r['convergence_rate_ci_low']:.1%}–{r['convergence_rate_ci_high']:.1%})")
        lam = "planned" if r["density_per_m2"] is None else f"{r['density_per_m2']:g}"
        lines.append(f"| {r['point']} | {r['spacing_m']:.2f} m | {lam} | {r['gain_scale']:g} | "
                     f"{r['delay_requirement_s'] * 1e3:.1f} ms | {r['personality']} | "
                     f"{r['wind_m_s']:g} ({r['wind_gust_m_s']:.2g}) m/s | {r['verdict']}"
                     f"{' (' + r['failed_checks'] + ')' if r['failed_checks'] else ''} | "
                     f"{f3(r['worst_follower_link_reliability'])} | {conv} | {f3(r['settling_time_s_p50'])} / "
                     f"{f3(r['settling_time_s_p95'])} / {f3(r['settling_time_s_p99'])} s |")
    lines += ["", f"{th['points']} points × {rep.rows[0]['monte_carlo_runs'] if rep.rows else 0} Monte Carlo runs in "
                  f"{th['wall_s']:.1f} s on {rep.executor}"
                  + (f" ({th['point_runs_per_s']:.1f} point-runs/s)" if th["point_runs_per_s"] else "") + "."]
    if written:
        lines += ["", "![sweep](sweep.png)"]
    if skipped:
        lines += ["", "Figures skipped: " + "; ".join(skipped)]
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    return {"dir": str(out), "figures": written, "skipped": skipped}


def run_sweep_cli(args: Any, scenario: Scenario, settings: Any) -> int:
    """``mavswarm plan SWEEP.yaml``: exit 0 when some point is GO, 1 when none is (the CLI turns errors into 2)."""
    sweep = parse_sweep_section(Node(scenario.raw_sections.get("sweep"), scenario.source, "sweep"))
    if args.resume:
        out = Path(args.resume)
        if not any(out.glob("point-*.checkpoint")):
            raise ValueError(f"--resume {out}: no sweep checkpoints there (point-NNN.checkpoint)")
    else:
        out = Path(args.out) if args.out else Path("runs") / time.strftime(f"sweep-{scenario.name}-%Y%m%d-%H%M%S")
        if out.is_dir():  # a fresh sweep into an old folder starts afresh
            for old in out.glob("point-*.checkpoint"):
                old.unlink()
    t0 = time.perf_counter()
    rep = run_sweep(scenario, settings, sweep, progress=lambda m: print(f"[{time.perf_counter() - t0:6.1f} s] {m}",
                                                                        file=sys.stderr, flush=True),
                    checkpoint_dir=out)
    written = write_sweep(rep, out, figures=not args.no_figures)
    if args.json:
        print((out / "sweep.json").read_text())
    else:
        for line in _rule_lines(rep):
            print(line)
        th = rep.throughput()
        print(f"  {th['points']} points, {th['runs']} Monte Carlo runs in {th['wall_s']:.1f} s; table: {out / 'sweep.csv'}"
              + (f"; figure: {out / 'sweep.png'}" if written["figures"] else ""))
    return 0 if any(r["verdict"] == "GO" for r in rep.rows) else 1
