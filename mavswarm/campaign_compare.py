"""A plan's predictions beside a real campaign's flights: ``mavswarm plan PLAN --compare CAMPAIGN.json``.

A campaign (``bench/sitl.py``: real SITL instances, ``mavswarm fly``, one row
per draw) says how the autopilot flew the formation; a plan's Monte Carlo says
how its mock personality predicts it would. :func:`load_campaign` reads the
campaign's JSON (the block of the plan's personality: its ``rows``, each with
``outcome``, ``settling_time_s``, ``worst_spacing_error_m``,
``min_separation_m``, ``spots_ne_m``); :func:`compare` puts the two side by
side: convergence rate, settling median and 90th percentile, worst spacing
error, minimum separation, and the two figures the verdict's basis quotes
(:mod:`mavswarm.plan_basis`): the settling median ratio (predicted / flown) and
the minimum separation difference (predicted − flown).

Rows that did not fly (``not flown: ...``, ``error: ...``, ``no summary ...``)
are counted but left out of the flown distributions.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CampaignError", "FlownCampaign", "load_campaign", "compare", "compare_markdown", "compare_line",
           "QUANTITIES"]

NOT_FLOWN = ("not flown", "error", "no summary")

#: The rows of the comparison: (key, label, unit).
QUANTITIES = (
    ("convergence_rate", "convergence rate", ""),
    ("settling_time_s_median", "settling time, median", "s"),
    ("settling_time_s_p90", "settling time, 90th percentile", "s"),
    ("worst_spacing_error_m_max", "worst spacing error, largest", "m"),
    ("worst_spacing_error_m_median", "worst spacing error, median", "m"),
    ("min_separation_m_min", "minimum separation, smallest", "m"),
    ("min_separation_m_median", "minimum separation, median", "m"),
)


class CampaignError(ValueError):
    """The campaign file cannot be read or has no flown draws of the plan's autopilot (bad input)."""


@dataclass(frozen=True)
class FlownCampaign:
    """One autopilot's draws of a campaign, as flown."""

    path: str
    autopilot: str
    binary: str | None
    draws: int  # rows
    flown: int  # rows that flew (whatever their outcome)
    converged: int
    outcomes: dict
    settling_s: tuple[float, ...]  # of the converged draws
    worst_spacing_error_m: tuple[float, ...]
    min_separation_m: tuple[float, ...]
    duration_s: float | None
    square_m: float | None
    min_apart_m: float | None
    seed: int | None

    @property
    def convergence_rate(self) -> float:
        return self.converged / self.flown if self.flown else math.nan


def _number(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def load_campaign(path: str | Path, autopilot: str) -> FlownCampaign:
    """The ``autopilot`` block of a ``bench/sitl.py`` campaign JSON; :class:`CampaignError` (one line)
    when the file cannot be read, is not such a JSON, or has no flown draw of that autopilot."""
    p = Path(path)
    where = f"--compare {p}"
    try:
        doc = json.loads(p.read_text())
    except OSError as exc:
        raise CampaignError(f"{where}: cannot read it ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise CampaignError(f"{where}: not a JSON file ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise CampaignError(f"{where}: expected a bench/sitl.py campaign (a JSON object), found {type(doc).__name__}")
    block = doc.get(autopilot)
    if not isinstance(block, dict):
        have = [k for k, v in doc.items() if isinstance(v, dict) and isinstance(v.get("rows"), list)]
        raise CampaignError(f"{where}: no {autopilot} campaign in it (the plan flies the {autopilot} personality; "
                            f"the file has {', '.join(have) if have else 'no campaign rows'})")
    rows = block.get("rows")
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise CampaignError(f"{where}: {autopilot}.rows: expected a list of draws (objects)")
    flown = [r for r in rows if isinstance(r.get("outcome"), str) and not r["outcome"].startswith(NOT_FLOWN)]
    if not flown:
        raise CampaignError(f"{where}: none of its {len(rows)} {autopilot} draws flew (nothing to compare with)")
    outcomes: dict[str, int] = {}
    for r in flown:
        key = r["outcome"] if not r["outcome"].startswith("aborted") else r["outcome"].split(":")[0] + (
            " (minimum separation)" if "minimum separation" in r["outcome"] else "")
        outcomes[key] = outcomes.get(key, 0) + 1
    conv = [r for r in flown if r["outcome"] == "converged"]

    def values(rs: list[dict], key: str) -> tuple[float, ...]:
        return tuple(v for v in (_number(r.get(key)) for r in rs) if v is not None)

    seed = doc.get("seed")
    return FlownCampaign(
        path=str(p), autopilot=autopilot, binary=block.get("binary") if isinstance(block.get("binary"), str) else None,
        draws=len(rows), flown=len(flown), converged=len(conv), outcomes=dict(sorted(outcomes.items())),
        settling_s=values(conv, "settling_time_s"), worst_spacing_error_m=values(flown, "worst_spacing_error_m"),
        min_separation_m=values(flown, "min_separation_m"), duration_s=_number(doc.get("duration_s")),
        square_m=_number(doc.get("square_m")), min_apart_m=_number(doc.get("min_apart_m")),
        seed=seed if isinstance(seed, int) and not isinstance(seed, bool) else None)


def _q(xs: tuple[float, ...], q: float) -> float | None:
    return float(np.percentile(xs, 100.0 * q)) if xs else None


def _flown_figures(c: FlownCampaign) -> dict[str, float | None]:
    return {"convergence_rate": c.convergence_rate,
            "settling_time_s_median": _q(c.settling_s, 0.5), "settling_time_s_p90": _q(c.settling_s, 0.9),
            "worst_spacing_error_m_max": max(c.worst_spacing_error_m) if c.worst_spacing_error_m else None,
            "worst_spacing_error_m_median": _q(c.worst_spacing_error_m, 0.5),
            "min_separation_m_min": min(c.min_separation_m) if c.min_separation_m else None,
            "min_separation_m_median": _q(c.min_separation_m, 0.5)}


def _predicted_figures(mc: Any) -> dict[str, float | None]:
    if mc is None or not mc.runs:
        return {k: None for k, _, _ in QUANTITIES}
    return {"convergence_rate": mc.convergence_rate,
            "settling_time_s_median": mc.settling_quantile_s(0.5), "settling_time_s_p90": mc.settling_quantile_s(0.9),
            "worst_spacing_error_m_max": mc.worst_spacing_error_m_max,
            "worst_spacing_error_m_median": mc.spacing_error.quantile(0.5),
            "min_separation_m_min": mc.min_separation_m_min,
            "min_separation_m_median": mc.separation.quantile(0.5)}


def _wilson(k: int, n: int, z: float = 1.96) -> list[float] | None:
    if not n:
        return None
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return [max(0.0, c - h), min(1.0, c + h)]


def compare(mc: Any, campaign: FlownCampaign, settings: Any) -> dict:
    """The report's ``compare`` block: ``mc`` (the plan's :class:`~mavswarm.mcstats.MonteCarloStats`)
    beside ``campaign``, for a plan with these :class:`~mavswarm.plan.PlanSettings`."""
    pred, flown = _predicted_figures(mc), _flown_figures(campaign)

    def diff(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None or math.isnan(a) or math.isnan(b) else a - b

    ps, fs = pred["settling_time_s_median"], flown["settling_time_s_median"]
    within = None
    if mc is not None and mc.runs and campaign.settling_s and mc.settling_quantile_s(0.5) is not None:
        lo, hi = mc.settling_quantile_s(0.05), mc.settling_quantile_s(0.95)
        within = f"{sum(lo <= s <= hi for s in campaign.settling_s)} of {len(campaign.settling_s)}"
    notes = []
    horizon = settings.dry_run_s if settings.monte_carlo_s is None else settings.monte_carlo_s
    if campaign.duration_s is not None and abs(campaign.duration_s - horizon) > 1e-6:
        notes.append(f"the campaign flew {campaign.duration_s:g} s of formation, the plan's runs up to {horizon:g} s")
    if settings.monte_carlo_hold_s:
        notes.append(f"the plan's runs end {settings.monte_carlo_hold_s:g} s after settling; the campaign's fly on "
                     "(a settling time is final only if the errors stay in the band)")
    t = settings.takeoff
    if t is None:
        notes.append("the plan's runs share one take-off (no plan.takeoff); the campaign drew its spots")
    elif campaign.square_m is not None and campaign.min_apart_m is not None and (
            abs(campaign.square_m - t.square_m) > 1e-6 or abs(campaign.min_apart_m - t.min_apart_m) > 1e-6):
        notes.append(f"the campaign drew spots in a {campaign.square_m:g} m square ≥ {campaign.min_apart_m:g} m "
                     f"apart, the plan in a {t.square_m:g} m square ≥ {t.min_apart_m:g} m apart")
    if campaign.flown < 10:
        notes.append(f"{campaign.flown} flown draws: the flown figures are a small sample (convergence 95 % interval "
                     + "–".join(f"{x:.0%}" for x in _wilson(campaign.converged, campaign.flown)) + ")")
    return {
        "campaign": campaign.path,
        "autopilot": campaign.autopilot,
        "binary": campaign.binary,
        "draws": campaign.draws,
        "flown": campaign.flown,
        "flown_outcomes": campaign.outcomes,
        "predicted_runs": mc.runs if mc is not None else 0,
        "predicted": pred,
        "flown_figures": flown,
        "flown_convergence_rate_95ci": _wilson(campaign.converged, campaign.flown),
        "predicted_convergence_rate_95ci": (list(mc.convergence_interval()) if mc is not None and mc.runs else None),
        "settling_median_ratio": None if ps is None or fs is None or fs <= 0 else ps / fs,
        "min_separation_difference_m": diff(pred["min_separation_m_min"], flown["min_separation_m_min"]),
        "worst_spacing_error_difference_m": diff(pred["worst_spacing_error_m_max"], flown["worst_spacing_error_m_max"]),
        "convergence_rate_difference": diff(pred["convergence_rate"], flown["convergence_rate"]),
        "flown_settling_within_predicted_5_95": within,
        "flown_values": {"settling_time_s": list(campaign.settling_s),
                         "worst_spacing_error_m": list(campaign.worst_spacing_error_m),
                         "min_separation_m": list(campaign.min_separation_m)},
        "notes": notes,
    }


def _fmt(x: Any, unit: str) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if unit == "":
        return f"{x:.1%}"
    return f"{x:.2f} {unit}"


def compare_markdown(c: dict, figure: str | None = None) -> list[str]:
    """The report's "Predicted and flown" section (Markdown lines)."""
    lines = ["## Predicted and flown", "",
             f"The plan's {c['predicted_runs']} Monte Carlo runs beside the {c['flown']} flown draws of "
             f"`{c['campaign']}` ({c['autopilot']}" + (f", `{c['binary']}`" if c.get("binary") else "") + ").", "",
             "| quantity | predicted | flown | predicted − flown |", "|---|---|---|---|"]
    for key, label, unit in QUANTITIES:
        p, f = c["predicted"].get(key), c["flown_figures"].get(key)
        d = None if p is None or f is None or math.isnan(p) or math.isnan(f) else p - f
        ds = "n/a" if d is None else (f"{d:+.1%}" if unit == "" else f"{d:+.2f} {unit}")
        lines.append(f"| {label} | {_fmt(p, unit)} | {_fmt(f, unit)} | {ds} |")
    r = c["settling_median_ratio"]
    lines += ["", f"Settling median ratio (predicted / flown): **{'n/a' if r is None else f'{r:.2f}'}**; "
                  f"minimum separation difference (predicted − flown): **"
                  f"{_fmt(c['min_separation_difference_m'], 'm').replace('n/a m', 'n/a')}**"
                  + (f"; flown settling times inside the predicted 5–95 % range: "
                     f"{c['flown_settling_within_predicted_5_95']}" if c.get("flown_settling_within_predicted_5_95")
                     else "") + "."]
    if c["notes"]:
        lines += [""] + [f"* {n}" for n in c["notes"]]
    if figure:
        lines += ["", f"![{figure}]({figure})"]
    return lines


def compare_line(c: dict) -> str:
    """One line for the terminal."""
    p, f = c["predicted"], c["flown_figures"]

    def n(x: Any, fmt: str) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)

    r = c["settling_median_ratio"]
    return (f"compare with {c['campaign']} ({c['flown']} {c['autopilot']} draws flown): converged "
            f"{n(p['convergence_rate'], '.0%')} predicted / {n(f['convergence_rate'], '.0%')} flown; settling median "
            f"{n(p['settling_time_s_median'], '.2f')} / {n(f['settling_time_s_median'], '.2f')} s (ratio "
            f"{n(r, '.2f')}); min separation {n(p['min_separation_m_min'], '.2f')} / "
            f"{n(f['min_separation_m_min'], '.2f')} m; worst spacing error "
            f"{n(p['worst_spacing_error_m_max'], '.2f')} / "
            f"{n(f['worst_spacing_error_m_max'], '.2f')} m")
