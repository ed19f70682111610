"""Figures that reproduce the paper and show a plan (needs the ``plot`` extra: matplotlib).

* :func:`fig2` — spacing and velocity errors over time, x and y, both
  followers (the paper's Fig. 2), from a dry run with delays uniform in
  (0, requirement).
* :func:`fig3` — reliability versus follower spacing for each density:
  Lemma 1, the exact form and Monte Carlo points (the paper's Fig. 3).
* :func:`trajectories` — a top-down plot of the formation's tracks.
* :func:`compare` — a plan's predicted distributions (its Monte Carlo) beside
  a real campaign's flown ones: settling time, worst spacing error, minimum
  separation (``mavswarm plan PLAN --compare CAMPAIGN.json``).

Importing this module raises ImportError when matplotlib is missing; callers
report which figures they skipped.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import reliability as rel  # noqa: E402

__all__ = ["fig2", "fig3", "trajectories", "compare", "plan_figures", "vehicle_colors", "LEGEND_MAX"]


#: vehicles named one by one in a legend; a larger swarm gets a colour bar of its ids instead
LEGEND_MAX = 12


def vehicle_colors(n: int) -> list:
    """``n`` distinct colours: matplotlib's cycle for up to 10, else evenly spaced along matplotlib's turbo map."""
    if n <= 10:
        return [f"C{k}" for k in range(n)]
    cmap = matplotlib.colormaps["turbo"]
    return [cmap(0.05 + 0.9 * k / (n - 1)) for k in range(n)]


def _id_colorbar(fig: Any, axes: Any, ids: list[int], colors: list, label: str) -> None:
    """A colour bar naming which colour is which vehicle id (for more than :data:`LEGEND_MAX` vehicles)."""
    from matplotlib.colors import BoundaryNorm, ListedColormap

    cmap = ListedColormap(colors)
    norm = BoundaryNorm(np.arange(len(ids) + 1) - 0.5, len(ids))
    cb = fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, pad=0.01, fraction=0.04)
    step = max(1, len(ids) // 15)
    cb.set_ticks(list(range(0, len(ids), step)))
    cb.set_ticklabels([str(ids[k]) for k in range(0, len(ids), step)])
    cb.set_label(label)


def fig2(t_s: np.ndarray, err: np.ndarray, follower_ids: list[int], path: Path, title: str = "") -> Path:
    """Spacing errors (top) and velocity errors (bottom) on x and y for every follower.

    Two followers (the paper's): each axis of each follower in the legend. More: one colour per follower
    (x solid, y dashed), named in the legend up to :data:`LEGEND_MAX` followers, by a colour bar beyond."""
    n = len(follower_ids)
    swarm = n > 2
    fig, axes = plt.subplots(2, 1, figsize=(7, 6) if not swarm else (8, 6.5), sharex=True)
    colors = vehicle_colors(n) if swarm else [None] * n
    lw = 1.5 if n <= LEGEND_MAX else 0.9
    for i, fid in enumerate(follower_ids):
        for ax_i, (axis, style) in enumerate((("x", "-"), ("y", "--"))):
            if swarm:
                lab = (f"δ1{fid}", f"z{fid}") if ax_i == 0 and n <= LEGEND_MAX else (None, None)
                axes[0].plot(t_s, err[:, i, ax_i], style, color=colors[i], lw=lw, label=lab[0])
                axes[1].plot(t_s, err[:, i, 2 + ax_i], style, color=colors[i], lw=lw, label=lab[1])
            else:
                axes[0].plot(t_s, err[:, i, ax_i], style, label=f"δ1{fid} {axis}")
                axes[1].plot(t_s, err[:, i, 2 + ax_i], style, label=f"z{fid} {axis}")
    axes[0].set_ylabel("spacing error (m)" + (" (x solid, y dashed)" if swarm else ""))
    axes[1].set_ylabel("velocity error (m/s)")
    axes[1].set_xlabel("time since the formation engaged (s)")
    for a in axes:
        a.grid(True, alpha=0.3)
        if n <= LEGEND_MAX:
            a.legend(ncol=4 if not swarm else min(6, n), fontsize=8 if n <= 6 else 7)
        a.axhline(0, color="k", lw=0.5)
    if n > LEGEND_MAX:
        _id_colorbar(fig, list(axes), list(follower_ids), colors, "follower id")
    fig.suptitle(title or "Fig. 2: errors under delays uniform in (0, requirement)")
    if n <= LEGEND_MAX:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: a run's links named in Fig. 3 (the weakest); more are drawn unnamed
OBSERVED_NAMED = 6


def fig3(link: rel.LinkParams, densities: list[float], requirement_s: float, path: Path,
         mc_points: dict[float, list[tuple[float, float, float]]] | None = None, spacing_max_m: float = 20.0,
         target: float | None = None, observed: list[tuple[str, float, float, float]] | None = None) -> Path:
    """Reliability versus spacing per density; ``mc_points[λ] = [(d, p, stderr), ...]`` (Monte Carlo of
    the Poisson field), ``observed = [(label, d, p, stderr), ...]`` (a run's links at their mean distance).
    The title names only what is drawn."""
    d = np.linspace(0.25, spacing_max_m, 300)
    fig, ax = plt.subplots(figsize=(7, 5))
    for lam in densities:
        (line,) = ax.plot(d, rel.reliability_exact(d, lam, requirement_s, link), label=f"exact, λ={lam:g}")
        ax.plot(d, rel.reliability_approx(d, lam, requirement_s, link), "--", color=line.get_color(),
                label=f"Lemma 1, λ={lam:g}")
        for dd, p, se in (mc_points or {}).get(lam, []):
            ax.errorbar(dd, p, yerr=3 * se, fmt="o", color=line.get_color(), ms=4)
    observed = list(observed or [])
    # a swarm's many links: every one drawn, only the weakest few named (the report's table has them all)
    named = {lab for lab, *_ in sorted(observed, key=lambda o: (o[2] if o[2] == o[2] else -1.0, o[0]))
             [:OBSERVED_NAMED]}
    for k, (label, dd, p, se) in enumerate(observed):
        ax.errorbar(dd, p, yerr=3 * se, fmt="s", color="k", mfc="none", ms=6 if len(observed) <= 6 else 4,
                    capsize=3, label="this run's links (± 3σ)" if k == 0 else None)
        if label in named:
            ax.annotate(label, (dd, p), textcoords="offset points", xytext=(5, -12), fontsize=7)
    if target is not None:
        ax.axhline(target, color="k", lw=0.8, ls=":", label=f"target {target:g}")
    ax.set_xlabel("follower spacing (m)")
    ax.set_ylabel(f"P[τ ≤ {requirement_s * 1e3:.1f} ms]")
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    shown = ["lines: analysis"]
    if any((mc_points or {}).get(lam) for lam in densities):
        shown.append("dots: Monte Carlo ± 3σ")
    if observed:
        shown.append("squares: this run's links ± 3σ" +
                     (f", the weakest {OBSERVED_NAMED} named" if len(observed) > OBSERVED_NAMED else ""))
    ax.set_title(f"Fig. 3: reliability vs spacing ({'; '.join(shown)})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectories(pos: np.ndarray, names: list[str], path: Path) -> Path:
    """Top-down tracks (east right, north up), and the same relative to the leader.

    Three vehicles: the triangle they form at six instants. More: the formation's vehicles as dots at those
    instants; a colour per vehicle, named in the legend up to :data:`LEGEND_MAX`, by a colour bar beyond."""
    n = len(names)
    fig, (ax, axr) = plt.subplots(1, 2, figsize=(11, 5.5) if n <= LEGEND_MAX else (12, 5.5))
    colors = vehicle_colors(n)
    lw = 1.5 if n <= LEGEND_MAX else 0.9
    for i, nm in enumerate(names):
        ax.plot(pos[:, i, 1], pos[:, i, 0], label=nm, color=colors[i], lw=lw)
        rel_ne = pos[:, i, :] - pos[:, 0, :]
        axr.plot(rel_ne[:, 1], rel_ne[:, 0], label=nm, color=colors[i], lw=lw)
        axr.plot(rel_ne[-1, 1], rel_ne[-1, 0], "o", color=colors[i], ms=6 if n <= LEGEND_MAX else 4)
    for k in np.linspace(0, len(pos) - 1, 6).astype(int):
        if n == 3:  # the paper's triangle
            tri = np.vstack([pos[k, :, :], pos[k, :1, :]])
            ax.plot(tri[:, 1], tri[:, 0], "k-", lw=0.6, alpha=0.6)
        else:
            ax.plot(pos[k, :, 1], pos[k, :, 0], "k.", ms=3, alpha=0.6)
    for a, title in ((ax, "tracks (common NED frame)" + ("" if n == 3 else "; dots: the formation at 6 instants")),
                     (axr, "relative to the leader (dots: end)")):
        a.set_xlabel("east (m)")
        a.set_ylabel("north (m)")
        a.set_aspect("equal", adjustable="datalim")
        a.grid(True, alpha=0.3)
        if n <= LEGEND_MAX:
            a.legend(fontsize=8 if n <= 6 else 7, ncol=1 if n <= 6 else 2)
        a.set_title(title, fontsize=10 if n != 3 else None)
    if n > LEGEND_MAX:
        ids = [1] + [int(m.group(1)) if (m := re.search(r"(\d+)$", nm)) else k + 1 for k, nm in enumerate(names)][1:]
        _id_colorbar(fig, [ax, axr], ids, colors, "vehicle (1: the leader)")
    else:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _ecdf(ax: Any, values: np.ndarray, label: str, flown: bool) -> None:
    v = np.sort(np.asarray(values, float))
    if not len(v):
        return
    y = np.arange(1, len(v) + 1) / len(v)
    if flown:
        ax.step(np.concatenate([[v[0]], v]), np.concatenate([[0.0], y]), where="post", color="C3", lw=1.8,
                label=label)
        ax.plot(v, y, "o", color="C3", ms=5)
    else:
        ax.step(np.concatenate([[v[0]], v]), np.concatenate([[0.0], y]), where="post", color="C0", lw=1.4,
                label=label)


def compare(predicted: dict[str, np.ndarray], flown: dict[str, list[float]], path: Path, title: str = "",
            guard_m: float | None = None) -> Path:
    """ECDFs, predicted (the Monte Carlo's runs) against flown (a campaign's draws), of the settling time
    (converged runs), the worst spacing error and the minimum separation; ``guard_m`` marks the guard."""
    panels = (("settling_time_s", "settling time (s), converged runs"),
              ("worst_spacing_error_m", "worst spacing error (m)"),
              ("min_separation_m", "minimum separation (m)"))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    for ax, (key, xlabel) in zip(axes, panels):
        p, f = np.asarray(predicted.get(key, []), float), np.asarray(flown.get(key, []), float)
        _ecdf(ax, p, f"predicted ({len(p)} runs)" if len(p) else "predicted (none)", flown=False)
        _ecdf(ax, f, f"flown ({len(f)} draws)" if len(f) else "flown (none)", flown=True)
        if key == "min_separation_m" and guard_m is not None:
            ax.axvline(guard_m, color="k", ls=":", lw=1.0, label=f"guard {guard_m:g} m")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("fraction of runs ≤ x")
        ax.set_ylim(0, 1.05)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or "predicted (Monte Carlo of dry runs) vs flown (campaign)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plan_figures(rep: Any, out: Path) -> list[str]:
    """Every figure of a :class:`~mavswarm.plan.PlanReport`; returns the file names written."""
    sc = rep.scenario
    ids = [f.id for f in sc.formation.followers]
    names = ["leader"] + [f"follower{i}" for i in ids]
    written = []
    if rep.fig2_run is not None and rep.fig2_run.trajectory is not None:
        tr = rep.fig2_run.trajectory
        fig2(tr["t_s"], tr["err"], ids, out / "fig2_errors.png")
        written.append("fig2_errors.png")
    if rep.analysis is not None:
        mc: dict[float, list] = {}
        for lam in sc.wireless.interferer_densities_per_m2:
            pts = []
            for dd in (2.0, 4.0, 6.0, 8.0, 10.0, 14.0):
                r = rel.monte_carlo_reliability(dd, lam, sc.stability.delay_requirement_s, sc.wireless.link,
                                                n=20_000, seed=int(lam * 1e6) + int(dd))
                pts.append((dd, r.p, r.stderr))
            mc[lam] = pts
        far_m = max((lk.distance_m for lk in sc.formation.links()), default=0.0)  # a swarm's longest link
        fig3(sc.wireless.link, list(sc.wireless.interferer_densities_per_m2), sc.stability.delay_requirement_s,
             out / "fig3_reliability.png", mc, target=sc.reliability.target, spacing_max_m=max(20.0, 1.1 * far_m))
        written.append("fig3_reliability.png")
    if rep.dry is not None and rep.dry.trajectory is not None:
        trajectories(rep.dry.trajectory["pos"], names, out / "trajectories.png")
        written.append("trajectories.png")
    if getattr(rep, "comparison", None) is not None:
        written.append(compare_figure(rep, out).name)
    return written


def compare_figure(rep: Any, out: Path) -> Path:
    """``compare.png`` of a :class:`~mavswarm.plan.PlanReport` compared with a campaign."""
    c, mc = rep.comparison, rep.monte_carlo
    predicted: dict[str, np.ndarray] = {}
    if mc is not None and mc.runs:
        predicted = {"settling_time_s": mc.settling().values(), "worst_spacing_error_m": mc.spacing_error.values(),
                     "min_separation_m": mc.separation.values()}
    r = c.get("settling_median_ratio")
    pr = c["predicted"]["convergence_rate"]
    title = (f"{rep.scenario.name}: mock {rep.settings.personality} personality (predicted) vs "
             f"{Path(c['campaign']).name} (flown); converged {'n/a' if pr is None else f'{pr:.0%}'} vs "
             f"{c['flown_figures']['convergence_rate']:.0%}" + ("" if r is None else f", settling median ratio {r:.2f}"))
    return compare(predicted, c["flown_values"], out / "compare.png", title, rep.scenario.bridge.min_separation_m)
