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
from .formations import Shape
from .graph_stability import analyze_formation_axes
from .jsonable import json_ready
from .stability import (
    StabilityReport,
    VehicleLoopReport,
    analyze_axes,
    analyze_axes_with_vehicles,
    simulate_vehicle_loop,
    steady_spacing_error_m,
)

__all__ = ["ReliabilityRow", "LinkReliability", "AnalysisReport", "WithVehicle", "analyze_scenario",
           "link_reliabilities", "weakest_link", "format_links", "with_vehicle", "format_with_vehicle",
           "BindingLimit", "binding_limit"]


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
class LinkReliability:
    """Reliability at the delay requirement of one directed link, at its own target slot-to-slot distance.

    ``target_id`` listens to ``source_id`` (1 = the leader); ``approx`` (Lemma 1) and ``exact`` hold one
    value per interferer density, in the scenario's order.
    """

    source_id: int
    target_id: int
    distance_m: float
    approx: tuple[float, ...]
    exact: tuple[float, ...]

    @property
    def name(self) -> str:
        return f"{self.source_id}->{self.target_id}"

    @property
    def follower_link(self) -> bool:
        """A follower-to-follower link: its delay is the one in M2 (the leader's link carries the leader's
        velocity, which the error dynamics see as constant: z_1 = 0)."""
        return self.source_id != 1


def link_reliabilities(scenario: Scenario) -> tuple[LinkReliability, ...]:
    """Every directed link of the formation (:meth:`~mavswarm.config.Formation.links`: each follower's link
    from the leader, then from each neighbour), its Lemma 1 and exact reliability at the delay requirement
    per density, at the link's slot-to-slot distance (one vectorised call per formula)."""
    links = scenario.formation.links()
    if not links:
        return ()
    req = scenario.stability.delay_requirement_s
    lp = scenario.wireless.link
    d = np.array([lk.distance_m for lk in links], float)[:, None]
    lam = np.array(scenario.wireless.interferer_densities_per_m2, float)[None, :]
    approx = np.broadcast_to(rel.reliability_approx(d, lam, req, lp), (d.shape[0], lam.shape[1]))
    exact = np.broadcast_to(rel.reliability_exact(d, lam, req, lp), (d.shape[0], lam.shape[1]))
    return tuple(LinkReliability(lk.source_id, lk.target_id, lk.distance_m,
                                 tuple(float(x) for x in approx[i]), tuple(float(x) for x in exact[i]))
                 for i, lk in enumerate(links))


def _weakness(links: tuple[LinkReliability, ...], i: int) -> tuple[float, float, int]:
    lk = links[i]  # rounded: links equal up to floating point are ties, kept in listening order
    return (round(min(lk.exact), 12), -round(lk.distance_m, 9), i)


def weakest_link(links: tuple[LinkReliability, ...], follower_links: bool = True) -> int | None:
    """Index of the weakest link: the lowest exact reliability at the requirement (at the densest field,
    where every link is at its worst), ties to the longer link, then to the first listed.

    ``follower_links``: among the follower-to-follower links only (the default: their delay is the
    stability analysis's, as in ``mavswarm plan``'s reliability check); else among the leader's links.
    With one link model for every link, reliability falls with distance: the weakest link is the longest.
    """
    idx = [i for i, lk in enumerate(links) if lk.follower_link == follower_links]
    return min(idx, key=lambda i: _weakness(links, i)) if idx else None


@dataclass(frozen=True)
class WithVehicle:
    """The with-vehicle numbers of a scenario that has a ``vehicle_model:`` section.

    Attributes
    ----------
    loop : VehicleLoopReport
        Margins of the paper's law closed through the bridge's rule and each follower's vehicle.
    models : tuple of dict
        The vehicle models used, per follower.
    velocity_time_constant_s : float
        The bridge's T.
    steady_spacing_error_m : float
        Largest standing spacing error a gain shortfall leaves at the leader's velocity.
    peak_accel_m_s2 : float
        Largest horizontal acceleration the law asks for in the reference simulation of the
        scenario's initial conditions (with the vehicles, at the requirement).
    accel_limit_m_s2 : float
        The smaller of the bridge's clamp and the vehicles' identified limit.
    """

    loop: VehicleLoopReport
    models: tuple
    velocity_time_constant_s: float
    steady_spacing_error_m: float
    peak_accel_m_s2: float
    accel_limit_m_s2: float

    @property
    def accel_limited(self) -> bool:
        return self.peak_accel_m_s2 > self.accel_limit_m_s2

    def to_dict(self) -> dict:
        def num(x: float) -> float | str:
            return "inf" if math.isinf(x) else ("nan" if math.isnan(x) else x)

        lp = self.loop
        r, r0 = lp.rightmost_root_at_requirement, lp.rightmost_root_no_link_delay
        return json_ready({
            "vehicle_models": [{k: num(v) if isinstance(v, float) else v for k, v in m.items()} for m in self.models],
            "velocity_time_constant_s": self.velocity_time_constant_s,
            "constant_delay_margin_s": num(lp.constant_delay_margin_s),
            "stable_for_every_constant_delay": lp.delay_independent,
            "time_varying_bound_s": num(lp.time_varying_bound_s),
            "rightmost_root_at_requirement": [r.real, r.imag],
            "rightmost_root_no_link_delay": [r0.real, r0.imag],
            "stable_at_requirement": lp.stable_at_requirement,
            "lag_interval_s": [num(lp.lag_interval_s[0]), num(lp.lag_interval_s[1])],
            "max_vehicle_delay_s": num(lp.max_vehicle_delay_s),
            "steady_spacing_error_m": self.steady_spacing_error_m,
            "peak_accel_m_s2": self.peak_accel_m_s2,
            "accel_limit_m_s2": num(self.accel_limit_m_s2),
            "requirement_met": {
                "time_varying_bound": lp.requirement_s < lp.time_varying_bound_s,
                "constant_delay": lp.requirement_s < lp.constant_delay_margin_s,
            },
        })  # plain Python: the margins come from numpy (np.float64, and an np.bool_ compared with one)


def with_vehicle(scenario: Scenario, limits: bool = True) -> WithVehicle | None:
    """The with-vehicle analysis of a scenario (None without a ``vehicle_model:`` section)."""
    models = scenario.vehicle_model
    if models is None:
        return None
    req = scenario.stability.delay_requirement_s
    T = scenario.bridge.velocity_time_constant_s
    axes = scenario.axis_matrices()
    loop = analyze_axes_with_vehicles(axes, models, T, req, limits=limits)
    vbar = scenario.formation.leader_velocity_m_s
    steady = max(float(np.abs(steady_spacing_error_m(axes[a][0], models, T, vbar[k])).max())
                 for k, a in enumerate(("x", "y")))
    # the law's demand along the scenario's own transient (linear loop, both axes, at the requirement)
    n = len(models)
    us = []
    for a in ("x", "y"):
        m1, m2 = axes[a]
        t, e = simulate_vehicle_loop(m1, m2, models, T, scenario.initial_error_state(a),
                                     min(scenario.simulation.duration_s, 30.0), dt_s=0.01,
                                     delay_fn=lambda _t: req)
        lag = int(round(req / 0.01))
        ed = np.concatenate([np.repeat(e[:1], lag, axis=0), e[: e.shape[0] - lag]]) if lag else e
        us.append(e @ m1[n:].T + ed @ m2[n:].T)
    peak = float(np.hypot(us[0], us[1]).max()) if loop.stable_at_requirement else math.inf
    limit = min([scenario.bridge.accel_max_m_s2] + [m.accel_max_m_s2 for m in models])
    return WithVehicle(loop, tuple(m.to_dict() for m in models), T, steady, peak, limit)


def format_with_vehicle(w: WithVehicle, requirement_s: float) -> list[str]:
    """Lines for ``mavswarm analyze``: the with-vehicle numbers."""

    def ms(x: float) -> str:
        return "inf" if math.isinf(x) else ("n/a" if math.isnan(x) else f"{x * 1e3:.2f} ms")

    lp = w.loop
    r = lp.rightmost_root_at_requirement
    lo, hi = lp.lag_interval_s
    m = w.models[0]
    same = all(mm == m for mm in w.models)
    desc = (f"lag {m['lag_s']:.3f} s, delay {m['delay_s'] * 1e3:.0f} ms, gain {m['gain']:.3f}"
            + (f", slow part {m['slow_fraction']:.2f} at {m['slow_lag_s']:.2f} s" if "slow_fraction" in m else "")
            + (f", accel limit {m['accel_max_m_s2']:.2f} m/s^2" if m["accel_max_m_s2"] is not None else ""))
    margin = ("stable for every constant delay" if lp.delay_independent else ms(lp.constant_delay_margin_s))
    if math.isnan(lo):
        lag_range = "not even as identified"
    else:
        lag_range = (("any" if lo <= 1e-3 else f"{lo:.3g} s") + " .. "
                     + ("no upper limit" if math.isinf(hi) else f"{hi:.3g} s"))
    return [
        "",
        f"With the vehicles in the loop (bridge T = {w.velocity_time_constant_s:g} s; "
        + (desc if same else "heterogeneous: " + "; ".join(f"lag {x['lag_s']:.3f} s, delay {x['delay_s'] * 1e3:.0f} ms"
                                                            for x in w.models)) + ")",
        f"  Exact constant-delay margin          {margin}",
        f"  Certified bound, any time-varying delay in [0, h]: h < {ms(lp.time_varying_bound_s)}",
        f"  Rightmost root at {ms(requirement_s)}: {r.real:.4f} {r.imag:+.4f}j"
        f"   (without link delay: {lp.rightmost_root_no_link_delay.real:.4f})",
        f"  Vehicle lag stable at {ms(requirement_s)}: {lag_range}; largest vehicle delay"
        f" {ms(lp.max_vehicle_delay_s)}",
        f"  Peak acceleration asked {w.peak_accel_m_s2:.2f} m/s^2 (limit {w.accel_limit_m_s2:.2f});"
        f" standing spacing error from the gain {w.steady_spacing_error_m:.3f} m",
    ]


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
    vehicle: WithVehicle | None = None
    links: tuple[LinkReliability, ...] = ()  # every directed link at its own distance
    weakest_link: int | None = None  # index into links: the weakest follower-to-follower link
    weakest_leader_link: int | None = None  # ... and the weakest of the leader's links
    shape: Shape | None = None  # set when the formation was given by shape
    n_followers: int = 0

    def to_dict(self) -> dict:
        """JSON-ready dict (``inf`` becomes the string ``"inf"``)."""
        s = self.stability

        def num(x: float) -> float | str:
            return "inf" if math.isinf(x) else ("nan" if math.isnan(x) else x)

        root = s.rightmost_root_at_requirement
        out = {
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
        if self.links:
            out["formation"] = {
                "followers": self.n_followers,
                "shape": None if self.shape is None else {
                    "name": self.shape.name, "count": self.shape.count, "spacing_m": self.shape.spacing_m,
                    "heading_deg": self.shape.heading_deg, "forward_deg": self.shape.forward_deg,
                    "nearest_neighbours": self.shape.nearest,
                },
                "directed_links": len(self.links),
            }
            out["links"] = self._links_dict()
        if self.vehicle is not None:
            out["with_vehicle"] = self.vehicle.to_dict()
        return json_ready(out)

    def _links_dict(self) -> dict:
        dens = list(self.densities_per_m2)

        def weakest(i: int | None) -> dict | None:
            if i is None:
                return None
            w = self.links[i]
            k = int(np.argmin(w.exact))
            return {"link": w.name, "source_id": w.source_id, "target_id": w.target_id,
                    "distance_m": w.distance_m, "density_per_m2": dens[k], "exact": w.exact[k],
                    "approx": w.approx[k], "meets_target": w.exact[k] >= self.target}

        ff = [lk for lk in self.links if lk.follower_link]
        return {
            "delay_requirement_s": self.requirement_s,
            "target": self.target,
            "densities_per_m2": dens,
            "rows": [
                {"link": lk.name, "source_id": lk.source_id, "target_id": lk.target_id,
                 "follower_link": lk.follower_link, "distance_m": lk.distance_m, "approx": list(lk.approx),
                 "exact": list(lk.exact), "meets_target": [e >= self.target for e in lk.exact]}
                for lk in self.links
            ],
            "weakest": weakest(self.weakest_link),
            "weakest_leader_link": weakest(self.weakest_leader_link),
            "follower_links_below_target": [sum(lk.exact[j] < self.target for lk in ff) for j in range(len(dens))],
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
    stab = analyze_formation_axes(scenario.axis_matrices(), scenario.printed_axis_matrices(),
                                  scenario.stability.k, req)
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
    links = link_reliabilities(scenario)
    return AnalysisReport(scenario.name, req, stab, tuple(rows), tgt, smax_a, smax_e, dens, d0,
                          with_vehicle(scenario), links, weakest_link(links), weakest_link(links, False),
                          scenario.formation.shape, len(scenario.formation.followers))


def format_links(report: AnalysisReport) -> list[str]:
    """Lines for ``mavswarm analyze``: the formation, every directed link's reliability, the weakest link.

    The follower-to-follower links first, then the leader's, each weakest first (exact reliability at
    the requirement per density; Lemma 1 is in ``--json``).
    """
    if not report.links:
        return []
    lam = report.densities_per_m2
    sh = report.shape
    n = report.n_followers
    if sh is None:
        head = f"Formation: {n} followers (explicit slots), {len(report.links)} directed links"
    else:
        head = (f"Formation: {sh.name}, {sh.count} vehicles ({n} followers), spacing {sh.spacing_m:g} m, "
                f"forward {sh.forward_deg:.1f} deg (heading {sh.heading_deg:+g} deg from the leader's velocity); "
                f"each follower listens to the leader and its {sh.nearest} nearest follower"
                + ("s" if sh.nearest > 1 else "") + f": {len(report.links)} directed links")
    lines = ["", head,
             f"Reliability P[tau <= {report.requirement_s * 1e3:.2f} ms] of every directed link at its slot "
             "distance (exact; Lemma 1 in --json)",
             f"  {'link':>9}  {'from':>8}  {'distance':>9}" + "".join(f"  {x:>8.3g}" for x in lam)
             + "   (density /m^2)"]
    for ff in (True, False):
        idx = sorted((i for i, lk in enumerate(report.links) if lk.follower_link == ff),
                     key=lambda i: _weakness(report.links, i))
        for i in idx:
            lk = report.links[i]
            lines.append(f"  {lk.name:>9}  {'follower' if ff else 'leader':>8}  {lk.distance_m:>7.2f} m"
                         + "".join(f"  {e:>8.4f}" for e in lk.exact))

    def say(label: str, i: int | None, tail: str) -> None:
        if i is None:
            return
        w = report.links[i]
        k = int(np.argmin(w.exact))
        group = [lk for lk in report.links if lk.follower_link == w.follower_link]
        below = sum(lk.exact[k] < report.target for lk in group)
        met = "met" if w.exact[k] >= report.target else "NOT met"
        lines.append(f"  {label}: {w.name} at {w.distance_m:.2f} m, reliability {w.exact[k]:.4f} at density "
                     f"{lam[k]:g} /m^2 (target {report.target:g}: {met};"
                     f" {below} of {len(group)} {tail} below the target at that density)")

    say("Weakest link", report.weakest_link, "follower links")
    say("Weakest leader link", report.weakest_leader_link, "leader links")
    return lines


@dataclass(frozen=True)
class BindingLimit:
    """Which limit binds the formation: the radio delay or the vehicle's response.

    ``radio_factor``: the with-vehicle delay bound over the requirement (how
    many times the link delay could grow). ``vehicle_factor``: how many times
    the vehicles' pure delay could grow at the requirement (or, for a vehicle
    without pure delay, how far its lag is from the nearer end of the stable
    lag range). The smaller factor binds; ``ok`` is the GO/NO-GO of the
    with-vehicle check (the requirement within the bound, stable at it).
    """

    ok: bool
    bound_s: float
    ideal_bound_s: float
    radio_factor: float
    vehicle_factor: float
    binds: str  # "radio delay" | "vehicle response"
    detail: str


def binding_limit(scenario: Scenario, bound: str = "time_varying", ideal_bound_s: float | None = None,
                  w: WithVehicle | None = None) -> BindingLimit | None:
    """The with-vehicle margin check of a scenario with a ``vehicle_model:`` (None without one)."""
    if scenario.vehicle_model is None:
        return None
    w = with_vehicle(scenario) if w is None else w
    lp = w.loop
    req = scenario.stability.delay_requirement_s
    b = {"time_varying": lp.time_varying_bound_s, "constant": lp.constant_delay_margin_s}.get(
        bound, lp.time_varying_bound_s)
    if ideal_bound_s is None:
        st = analyze_axes(scenario.axis_matrices(), None, max(scenario.stability.k, 1.0 + 1e-9), req)
        ideal_bound_s = {"time_varying": st.time_varying_bound_s,
                         "constant": st.constant_delay_margin_s}.get(bound, st.time_varying_bound_s)
    radio = b / req if req > 0 else math.inf
    d = min(m["delay_s"] for m in w.models)
    lag = w.models[0]["lag_s"]
    if not lp.stable_at_requirement:
        veh = 0.0
    elif d > 0 and math.isfinite(lp.max_vehicle_delay_s):
        veh = lp.max_vehicle_delay_s / d
    else:
        lo, hi = lp.lag_interval_s
        veh = min(hi / lag if math.isfinite(hi) else math.inf, lag / lo if lo > 0 else math.inf)
    ok = lp.stable_at_requirement and req < b
    if not ok:
        # failing: the vehicle's fault when the ideal vehicle would have met the requirement
        binds = "vehicle response" if (req < ideal_bound_s or lp.rightmost_root_no_link_delay.real >= 0) \
            else "radio delay"
    else:
        binds = "vehicle response" if veh < radio else "radio delay"

    def ms(x: float) -> str:
        return "inf" if math.isinf(x) else f"{x * 1e3:.1f} ms"

    detail = (f"requirement {ms(req)} vs with-vehicle bound {ms(b)} (ideal vehicle: {ms(ideal_bound_s)}); "
              f"radio delay could grow {radio:.3g}x, vehicle delay {veh:.3g}x "
              f"(largest vehicle delay {ms(lp.max_vehicle_delay_s)}): the {binds} binds")
    return BindingLimit(ok, b, ideal_bound_s, radio, veh, binds, detail)
