"""What a plan's verdict rests on: the mock personality it flew, and what that personality is held to.

A plan's GO is a statement about dry runs on sitl_mock vehicles, not about the
real autopilot: it is as good as the personality is calibrated. This module is
the one place that says against which recordings each personality is
calibrated (:data:`PERSONALITIES`), and :func:`verdict_basis` composes what a
report says about its verdict's basis: the personality and its recordings, how
the dry runs were flown (shim, take-off spots, initial errors) and, with a
campaign to compare against (:mod:`mavswarm.campaign_compare`), how well the
plan predicted it.

The recordings are in ``tests/data`` (described in ``tests/data/README.md``);
the mock's tests hold each personality to them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["PersonalityBasis", "PERSONALITIES", "verdict_basis", "basis_markdown", "basis_line"]


@dataclass(frozen=True)
class PersonalityBasis:
    """What one sitl_mock personality reproduces, and from which recordings."""

    autopilot: str  # the real autopilot the personality stands for
    build: str  # the build its recordings were flown on
    step_response: str  # the recorded velocity step
    identified_model: str  # `mavswarm identify`'s fit of the real autopilot's velocity response
    closed_loop: tuple[str, ...]  # recorded real formations (and other closed-loop traces)
    held_by: str  # the tests that hold the personality to them


PERSONALITIES: dict[str, PersonalityBasis] = {
    "ardupilot": PersonalityBasis(
        autopilot="ArduCopter SITL 4.7-dev",
        build="ArduPilot upstream 90700977c5 (./waf configure --board sitl && ./waf copter)",
        step_response="tests/data/step-ardupilot.csv",
        identified_model="tests/data/identify-arducopter.fit.json",
        closed_loop=("tests/data/formation-ardupilot-*.csv",),
        held_by="the mock's tests (tests/test_mock_*.py)",
    ),
    "px4": PersonalityBasis(
        autopilot="PX4 SITL, SIH quadrotor (airframe 10040)",
        build="PX4-Autopilot 752ecd3d (make px4_sitl_default)",
        step_response="tests/data/step-px4.csv",
        identified_model="tests/data/identify-px4-sih.fit.json",
        closed_loop=("tests/data/px4-cruise-leader.csv", "tests/data/px4-velocity-track.csv",
                     "tests/data/formation-px4-*.csv"),
        held_by="the mock's tests (tests/test_mock_*.py)",
    ),
}


def _shim_text(shim: str) -> str:
    return {"auto": "the delay shim between the vehicles (the scenario's shim: section, else the wireless model "
                    "at the planned densities)",
            "none": "no delay shim: the neighbours' states as the bridge has them (as a flight without "
                    "`mavswarm shim` flies, e.g. a SITL campaign)"}.get(shim, shim)


def verdict_basis(settings: Any, comparison: dict | None = None) -> dict:
    """What the verdict of a plan with these :class:`~mavswarm.plan.PlanSettings` rests on (the report's
    ``basis`` block); ``comparison``: the report's ``compare`` block, when a campaign was given."""
    p = PERSONALITIES.get(settings.personality)
    take = settings.takeoff
    errors_about = getattr(settings, "initial_errors_about", "zero")
    out: dict[str, Any] = {
        "personality": settings.personality,
        "mock": f"sitl_mock's {settings.personality} personality",
        "calibrated_against": None if p is None else asdict(p),
        "shim": _shim_text(getattr(settings, "shim", "auto")),
        "takeoff": (take.describe() if take is not None else
                    "the mock's instance offsets (5 m apart east): one take-off and assembly shared by every run"),
        "initial_errors": (f"uniform in ±{settings.initial_spacing_error_m:g} m and ±"
                           f"{settings.initial_velocity_error_m_s:g} m/s per axis about "
                           + ("the scenario's own initial conditions (what `mavswarm fly` flies)"
                              if errors_about == "scenario" else "zero")),
        "predicted_campaign": None,
    }
    if comparison is not None:
        out["predicted_campaign"] = {k: comparison.get(k) for k in (
            "campaign", "autopilot", "flown", "settling_median_ratio", "min_separation_difference_m",
            "convergence_rate_difference", "flown_settling_within_predicted_5_95")}
    out["statement"] = basis_line(out)
    return out


def _num(x: Any, fmt: str) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def basis_line(basis: dict) -> str:
    """One sentence: the personality, its recordings and (with a campaign) how well it was predicted."""
    c = basis.get("calibrated_against")
    text = f"dry runs on {basis['mock']}"
    if c:
        text += (f", calibrated against {c['autopilot']} ({c['build'].split(' (')[0]}): step response "
                 f"{c['step_response']}, identified response {c['identified_model']}, closed loop "
                 + ", ".join(c["closed_loop"]))
    pc = basis.get("predicted_campaign")
    if pc:
        text += (f"; against the campaign {pc['campaign']} ({pc['flown']} draws flown): settling median "
                 f"predicted/flown {_num(pc['settling_median_ratio'], '.2f')}, minimum separation predicted - "
                 f"flown {_num(pc['min_separation_difference_m'], '+.2f')} m")
    return text


def basis_markdown(basis: dict) -> list[str]:
    """The report's "What the verdict rests on" section (Markdown lines)."""
    c = basis.get("calibrated_against")
    lines = ["## What the verdict rests on", "",
             f"* **{basis['mock']}**" + (f", standing for {c['autopilot']}" if c else
                                         " (no recorded reference known for it)")]
    if c:
        lines += [f"  * build: {c['build']}",
                  f"  * step response: `{c['step_response']}`",
                  f"  * identified velocity response: `{c['identified_model']}`",
                  "  * closed loop: " + ", ".join(f"`{x}`" for x in c["closed_loop"]),
                  f"  * held to them by {c['held_by']}; tests/data/README.md says how each was recorded"]
    lines += [f"* links: {basis['shim']}", f"* take-off: {basis['takeoff']}",
              f"* initial errors: {basis['initial_errors']}"]
    pc = basis.get("predicted_campaign")
    if pc:
        lines += [f"* against the campaign `{pc['campaign']}` ({pc['autopilot']}, {pc['flown']} draws flown): "
                  f"settling median predicted / flown **{_num(pc['settling_median_ratio'], '.2f')}**, minimum "
                  f"separation predicted − flown **{_num(pc['min_separation_difference_m'], '+.2f')} m**, "
                  f"convergence rate predicted − flown {_num(pc['convergence_rate_difference'], '+.1%')}"
                  + (f", flown settling times inside the predicted 5–95 % range: "
                     f"{pc['flown_settling_within_predicted_5_95']}"
                     if pc.get("flown_settling_within_predicted_5_95") is not None else "")]
    lines += ["", "The verdict is about these dry runs: it carries over to the real autopilot as far as the "
                  "personality reproduces it (the recordings above), and no further."]
    return lines
