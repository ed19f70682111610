"""Streaming statistics of a Monte Carlo of dry runs: bounded memory whatever the run count.

:class:`MonteCarloStats` is what a Monte Carlo keeps of its runs: counts, sums,
extremes, the settling-time quantiles and the worst runs with what replays them
(:func:`mavswarm.montecarlo.replay_run`). Two of them merge (:meth:`merge`): a
chunk of runs reduces into one where it ran, and the plan merges the chunks in
their order (so the floating-point sums, and with them the report, are the same
bit for bit whatever order the chunks finished in).

Settling-time quantiles are exact while the values are few (up to
:data:`EXACT_CAP`, about 300 kB of floats) and come from a DDSketch beyond (the
``ddsketch`` package: a mergeable sketch with relative accuracy 0.5 %,
a few kB whatever the count). The runs' worst spacing errors and minimum
separations are kept the same way (:class:`Distribution`), so that a report
can set the predicted distributions beside a campaign's flown ones
(:mod:`mavswarm.campaign_compare`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from ddsketch import DDSketch

from .bridge.settle import LEADER_SHORT_FRACTION

__all__ = ["MonteCarloStats", "Distribution", "EXACT_CAP", "SKETCH_RELATIVE_ACCURACY", "WORST_KEPT",
           "outcome_class"]

EXACT_CAP = 10_000
SKETCH_RELATIVE_ACCURACY = 0.005
WORST_KEPT = 10
_OUTCOME_KINDS_CAP = 64  # outcome classes are few; past this many they count as "other"
QUANTILES = (0.5, 0.9, 0.95, 0.99, 0.999)


def outcome_class(outcome: str) -> str:
    """'aborted: minimum separation 0.8 m < 1 m' -> 'aborted (minimum separation)'."""
    if not outcome.startswith("aborted"):
        return outcome
    why = outcome.split(":", 1)[1].strip() if ":" in outcome else ""
    for k in ("minimum separation", "lost link", "geofence", "interrupted", "takeoff", "not ready"):
        if k in why:
            return f"aborted ({k})"
    return "aborted (" + " ".join(why.split()[:3]) + ")"


def _badness(row: dict) -> tuple:
    """Sort key of a run, worst first: not converged, then the largest spacing error, then the closest pass;
    ties by run index (so the kept list does not depend on merge order)."""
    worst = row["worst_spacing_error_m"]
    sep = row["min_separation_m"]
    return (row["converged"], -(worst if worst is not None else math.inf),
            sep if sep is not None else -math.inf, row["run"])


@dataclass
class Distribution:
    """One quantity over the runs, in bounded memory: exact values while there are at most
    :data:`EXACT_CAP`, a DDSketch (relative accuracy :data:`SKETCH_RELATIVE_ACCURACY`) throughout.
    Merged in chunk order, like the rest of the statistics."""

    exact: list[float] | None = field(default_factory=list)  # None once past EXACT_CAP
    sketch: DDSketch = field(default_factory=lambda: DDSketch(SKETCH_RELATIVE_ACCURACY))

    @property
    def count(self) -> int:
        return int(self.sketch.count)

    def add(self, x: float) -> None:
        self.sketch.add(float(x))
        if self.exact is not None:
            self.exact.append(float(x))
            if len(self.exact) > EXACT_CAP:
                self.exact = None

    def merge(self, other: "Distribution") -> None:
        self.sketch.merge(other.sketch)
        if self.exact is None or other.exact is None or len(self.exact) + len(other.exact) > EXACT_CAP:
            self.exact = None
        else:
            self.exact.extend(other.exact)

    def quantile(self, q: float) -> float | None:
        if self.exact is not None:
            return float(np.percentile(self.exact, 100.0 * q)) if self.exact else None
        v = self.sketch.get_quantile_value(q) if self.sketch.count else None
        return None if v is None else float(v)

    def values(self, points: int = 200) -> np.ndarray:
        """The values, sorted (exact), or ``points`` quantiles of the sketch (for an ECDF)."""
        if self.exact is not None:
            return np.sort(np.array(self.exact, float))
        if not self.sketch.count:
            return np.zeros(0)
        qs = (np.arange(points) + 0.5) / points
        return np.array([self.sketch.get_quantile_value(q) for q in qs], float)

    @property
    def method(self) -> str:
        return "exact" if self.exact is not None else f"ddsketch (relative accuracy {SKETCH_RELATIVE_ACCURACY:g})"


@dataclass
class MonteCarloStats:
    """Everything the report needs of any number of runs, in bounded memory."""

    runs: int = 0
    converged: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)
    settle_exact: list[float] | None = field(default_factory=list)  # None once past EXACT_CAP
    settle_sketch: DDSketch = field(default_factory=lambda: DDSketch(SKETCH_RELATIVE_ACCURACY))
    worst_spacing_error_m_max: float | None = None
    min_separation_m_min: float | None = None
    within_tau: int = 0
    messages: int = 0
    wall_s_total: float = 0.0
    sim_s_total: float = 0.0
    formation_s_total: float = 0.0
    worst: list[dict] = field(default_factory=list)  # the WORST_KEPT worst runs, worst first
    spacing_error: Distribution = field(default_factory=Distribution)  # each run's worst spacing error (m)
    separation: Distribution = field(default_factory=Distribution)  # each run's minimum separation (m)
    #: runs whose leader made less than LEADER_SHORT_FRACTION of its target speed (the summary's
    #: leader_speed_fraction: a wind past its airspeed ceiling, or a speed limit)
    leader_short: int = 0

    def __setstate__(self, state: dict) -> None:  # a checkpoint written before the distributions were kept
        state.setdefault("spacing_error", Distribution())
        state.setdefault("separation", Distribution())
        state.setdefault("leader_short", 0)
        self.__dict__.update(state)

    # ---- reducing ------------------------------------------------------- #

    def add(self, run: int, result: Any, initial_conditions: Any = None, spots_ne_m: Any = None) -> None:
        """Count one dry run (a :class:`~mavswarm.dryrun.DryRunResult`), run index ``run`` of its Monte Carlo
        (``spots_ne_m``: where its vehicles took off, when the Monte Carlo draws that)."""
        s = result.summary
        self.runs += 1
        conv = bool(s["converged"])
        self.converged += conv
        key = outcome_class(s["outcome"])
        if key not in self.outcomes and len(self.outcomes) >= _OUTCOME_KINDS_CAP:
            key = "other"
        self.outcomes[key] = self.outcomes.get(key, 0) + 1
        st = s["settling_time_s"]
        if conv and st is not None:
            self.settle_sketch.add(float(st))
            if self.settle_exact is not None:
                self.settle_exact.append(float(st))
                if len(self.settle_exact) > EXACT_CAP:
                    self.settle_exact = None
        w, sep = s["worst_spacing_error_m"], s["min_separation_m"]
        if w is not None:
            self.spacing_error.add(w)
            self.worst_spacing_error_m_max = w if self.worst_spacing_error_m_max is None else max(
                self.worst_spacing_error_m_max, w)
        if sep is not None:
            self.separation.add(sep)
            self.min_separation_m_min = sep if self.min_separation_m_min is None else min(self.min_separation_m_min,
                                                                                         sep)
        lead = s.get("leader_speed_fraction")
        if lead is not None and lead < LEADER_SHORT_FRACTION:
            self.leader_short += 1
        ok, n = result.within_tau()
        self.within_tau += ok
        self.messages += n
        self.wall_s_total += result.wall_s
        self.sim_s_total += result.sim_s
        self.formation_s_total += float(s.get("formation_duration_s") or 0.0)
        row = {"run": int(run), "seed": int(result.seed), "density_per_m2": float(result.density_per_m2),
               "outcome": s["outcome"], "converged": conv, "settling_time_s": st, "worst_spacing_error_m": w,
               "min_separation_m": sep}
        if initial_conditions is not None:
            row["initial_conditions"] = [{"id": c.follower_id, "spacing_error_m": list(c.spacing_error_m),
                                          "velocity_error_m_s": list(c.velocity_error_m_s)}
                                         for c in initial_conditions]
        if spots_ne_m is not None:
            row["spots_ne_m"] = [[float(a), float(b)] for a, b in spots_ne_m]
        self._keep_worst([row])

    def _keep_worst(self, rows: list[dict]) -> None:
        self.worst = sorted(self.worst + rows, key=_badness)[:WORST_KEPT]

    def merge(self, other: "MonteCarloStats") -> "MonteCarloStats":
        """Add ``other``'s runs to these (in place; returns self)."""
        self.runs += other.runs
        self.converged += other.converged
        for k, v in other.outcomes.items():
            if k not in self.outcomes and len(self.outcomes) >= _OUTCOME_KINDS_CAP:
                k = "other"
            self.outcomes[k] = self.outcomes.get(k, 0) + v
        self.settle_sketch.merge(other.settle_sketch)
        if self.settle_exact is None or other.settle_exact is None or \
                len(self.settle_exact) + len(other.settle_exact) > EXACT_CAP:
            self.settle_exact = None
        else:
            self.settle_exact.extend(other.settle_exact)
        for name, pick in (("worst_spacing_error_m_max", max), ("min_separation_m_min", min)):
            a, b = getattr(self, name), getattr(other, name)
            setattr(self, name, b if a is None else a if b is None else pick(a, b))
        self.leader_short += other.leader_short
        self.within_tau += other.within_tau
        self.messages += other.messages
        self.wall_s_total += other.wall_s_total
        self.sim_s_total += other.sim_s_total
        self.formation_s_total += other.formation_s_total
        self.spacing_error.merge(other.spacing_error)
        self.separation.merge(other.separation)
        self._keep_worst(other.worst)
        return self

    # ---- reading -------------------------------------------------------- #

    @property
    def convergence_rate(self) -> float:
        return self.converged / self.runs if self.runs else math.nan

    def settling_quantile_s(self, q: float) -> float | None:
        """The q-quantile of the converged runs' settling times (exact when kept, else the sketch's)."""
        if self.settle_exact is not None:
            return float(np.percentile(self.settle_exact, 100.0 * q)) if self.settle_exact else None
        v = self.settle_sketch.get_quantile_value(q) if self.settle_sketch.count else None
        return None if v is None else float(v)

    def settling(self) -> Distribution:
        """The converged runs' settling times as a :class:`Distribution` (a view: not to be added to)."""
        return Distribution(self.settle_exact, self.settle_sketch)

    def convergence_interval(self, z: float = 1.96) -> tuple[float, float] | None:
        """Wilson score interval of the convergence rate (95 % by default)."""
        n = self.runs
        if not n:
            return None
        p = self.converged / n
        d = 1 + z * z / n
        c = (p + z * z / (2 * n)) / d
        h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
        return (max(0.0, c - h), min(1.0, c + h))

    def to_dict(self, wall_s: float = math.nan) -> dict:
        if not self.runs:
            return {"runs": 0}
        ci = self.convergence_interval()
        return {
            "runs": self.runs,
            "convergence_rate": self.convergence_rate,
            "convergence_rate_95ci": list(ci) if ci else None,
            "outcomes": dict(sorted(self.outcomes.items())),
            "settling_time_s_median": self.settling_quantile_s(0.5),
            "settling_time_s_p95": self.settling_quantile_s(0.95),
            "settling_time_s_quantiles": {f"p{100 * q:g}": self.settling_quantile_s(q) for q in QUANTILES},
            "settling_time_quantiles_method": ("exact" if self.settle_exact is not None else
                                               f"ddsketch (relative accuracy {SKETCH_RELATIVE_ACCURACY:g})"),
            "worst_spacing_error_m_max": self.worst_spacing_error_m_max,
            "min_separation_m_min": self.min_separation_m_min,
            "worst_spacing_error_m_quantiles": {f"p{100 * q:g}": self.spacing_error.quantile(q)
                                                for q in (0.05, 0.5, 0.9)},
            "min_separation_m_quantiles": {f"p{100 * q:g}": self.separation.quantile(q) for q in (0.05, 0.1, 0.5)},
            "leader_short_of_target_runs": self.leader_short,
            "fraction_within_tau_max": self.within_tau / self.messages if self.messages else None,
            "messages": self.messages,
            "sim_s_per_run_mean": self.sim_s_total / self.runs,
            "formation_s_per_run_mean": self.formation_s_total / self.runs,
            "worst_runs": self.worst,
            "wall_s_total": self.wall_s_total,
            "wall_s": wall_s,
        }
