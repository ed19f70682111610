"""The scenario analysis behind ``mavswarm analyze`` (and, later, ``mavswarm plan``).

Composes :mod:`mavswarm.stability` and :mod:`mavswarm.reliability` on a
:class:`~mavswarm.config.Scenario` into one plain, JSON-ready report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import reliability as rel
from .config import Scenario
from .stability import StabilityReport, analyze_axes

__all__ = ["ReliabilityRow", "AnalysisReport", "analyze_scenario"]


@dataclass(frozen=True)
class ReliabilityRow:
    """Reliability of the follower link at one spacing and density."""

    density_per_m2: float
    spacing_m: float
    approx: float
    exact: float
    monte_carlo: float | None = None
    monte_carlo_stderr: float | None = None


@dataclass(frozen=True)
class AnalysisReport:
    scenario: str
    requirement_s: float
    stability: StabilityReport
    reliability: tuple[ReliabilityRow, ...]
    target: float
    max_spacing_approx_m: tuple[float, ...]  # per density, same order as densities
    max_spacing_exact_m: tuple[float, ...]
    densities_per_m2: tuple[float, ...]
    follower_spacing_m: float

    def to_dict(self) -> dict:
        """JSON-ready dict (``inf`` becomes the string ``"inf"``)."""
        s = self.stability

        def num(x: float) -> float | str:
            return "inf" if math.isinf(x) else ("nan" if math.isnan(x) else x)

        root = s.rightmost_root_at_requirement
        return {
            "scenario": self.scenario,
            "delay_requirement_s": self.requirement_s,
            "stability": {
                "corollary1_s": {"x": s.corollary1_x_s, "y": s.corollary1_y_s, "min": s.corollary1_s},
                "corollary1_printed_m1_s": {
                    "x": num(s.corollary1_printed_x_s),
                    "y": num(s.corollary1_printed_y_s),
                    "min": num(s.corollary1_printed_s),
                },
                "constant_delay_margin_s": num(s.constant_delay_margin_s),
                "stable_for_every_constant_delay": s.delay_independent,
                "min_generalized_eigenvalue_modulus": num(s.min_z_modulus),
                "crossing_omega_rad_s": num(s.crossing_omega_rad_s),
                "time_varying_bound_s": s.time_varying_bound_s,
                "time_varying_bound_printed_m1_s": num(s.time_varying_bound_printed_s),
                "rightmost_root_at_requirement": [root.real, root.imag],
                "requirement_met": {
                    "corollary1": self.requirement_s <= s.corollary1_s,
                    "time_varying_bound": self.requirement_s < s.time_varying_bound_s,
                    "constant_delay": self.requirement_s < s.constant_delay_margin_s,
                },
            },
            "reliability": {
                "follower_spacing_m": self.follower_spacing_m,
                "target": self.target,
                "rows": [
                    {
                        "density_per_m2": r.density_per_m2,
                        "spacing_m": r.spacing_m,
                        "approx": r.approx,
                        "exact": r.exact,
                        **(
                            {"monte_carlo": r.monte_carlo, "monte_carlo_stderr": r.monte_carlo_stderr}
                            if r.monte_carlo is not None
                            else {}
                        ),
                    }
                    for r in self.reliability
                ],
                "max_spacing_m": [
                    {"density_per_m2": d, "approx": num(a), "exact": num(e)}
                    for d, a, e in zip(self.densities_per_m2, self.max_spacing_approx_m, self.max_spacing_exact_m)
                ],
            },
        }


def analyze_scenario(
    scenario: Scenario,
    target: float | None = None,
    monte_carlo_n: int = 0,
    seed: int = 0,
) -> AnalysisReport:
    """Stability and reliability of a scenario at its configured delay requirement.

    Parameters
    ----------
    scenario : Scenario
    target : float, optional
        Reliability target for the spacing rule (default: the scenario's).
    monte_carlo_n : int
        Network draws per (density, spacing) for a Monte Carlo check; 0 skips it.
    seed : int
        Seed of the Monte Carlo generator.
    """
    req = scenario.stability.delay_requirement_s
    stab = analyze_axes(scenario.axis_matrices(), scenario.printed_axis_matrices(), scenario.stability.k, req)
    link = scenario.wireless.link
    dens = scenario.wireless.interferer_densities_per_m2
    d0 = scenario.formation.follower_spacing_m()
    spacings = [d0] + [d for d in scenario.reliability.spacings_m if not math.isclose(d, d0)]
    rng = np.random.default_rng(seed)
    rows = []
    for lam in dens:
        for d in spacings:
            mc = None
            if monte_carlo_n > 0:
                mc = rel.monte_carlo_reliability(d, lam, req, link, n=monte_carlo_n, rng=rng)
            rows.append(
                ReliabilityRow(
                    lam,
                    d,
                    float(rel.reliability_approx(d, lam, req, link)),
                    float(rel.reliability_exact(d, lam, req, link)),
                    None if mc is None else mc.p,
                    None if mc is None else mc.stderr,
                )
            )
    tgt = scenario.reliability.target if target is None else target
    smax_a = tuple(rel.max_spacing_m(tgt, lam, req, link, exact=False) for lam in dens)
    smax_e = tuple(rel.max_spacing_m(tgt, lam, req, link, exact=True) for lam in dens)
    return AnalysisReport(scenario.name, req, stab, tuple(rows), tgt, smax_a, smax_e, dens, d0)
