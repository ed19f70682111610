"""Link statistics a reader can trust: median and p95 delay, the fraction within τ, drops, late arrivals.

A mean delay is owned by its heaviest packet (the wireless model's tail at low
SINR: one packet of 18.5 s made a link's mean 511 ms while 78 % arrived within
18.2 ms). These helpers turn a link's summary (:meth:`mavswarm.shim.LinkStats.summary`,
as in ``summary.json``) into the figures that lead every display — the text
summary, the live view and the report — with the worst delay beside them.

Quantiles come from the constant-memory delay histogram (10 bins per decade,
geometric interpolation inside a bin: within ±13 % of the exact quantile).
Pure functions of numbers.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

__all__ = ["quantile_from_bins", "headline", "headline_line"]


def quantile_from_bins(bins: Sequence[dict], q: float) -> float:
    """The ``q`` quantile (0..1) of a histogram ``[{lo_s, hi_s, count}, ...]`` (NaN when empty; inf in the overflow)."""
    total = sum(int(b["count"]) for b in bins)
    if total == 0:
        return math.nan
    rank = q * total
    seen = 0.0
    for b in sorted(bins, key=lambda b: b["lo_s"]):
        c = int(b["count"])
        if c and seen + c >= rank:
            lo, hi = float(b["lo_s"]), float(b["hi_s"])
            f = min(max((rank - seen) / c, 0.0), 1.0)
            if math.isinf(hi):
                return math.inf if f > 0 else lo
            if lo <= 0.0:
                return f * hi
            return lo * (hi / lo) ** f
        seen += c
    return math.inf


def _num(x: Any) -> float:
    return math.nan if x is None else float(x)


def headline(s: dict) -> dict:
    """The leading figures of one link's summary: ``count``, ``median_delay_s``, ``p95_delay_s``,
    ``within_tau`` (observed P[τ ≤ τ_max]) and its ``within_tau_stderr``, ``tau_max_s``, ``dropped``,
    ``late`` (delivered after τ_max), ``worst_delay_s``, ``lemma1`` (or None)."""
    bins = (s.get("histogram") or {}).get("bins", [])
    delivered = int(s.get("delivered") or 0)
    frac_in = _num(s.get("delivered_within_tau_max"))
    late = int(round(delivered * (1.0 - frac_in))) if delivered and not math.isnan(frac_in) else 0
    return {
        "count": int(s.get("count") or 0),
        "median_delay_s": quantile_from_bins(bins, 0.5),
        "p95_delay_s": quantile_from_bins(bins, 0.95),
        "within_tau": _num(s.get("observed_reliability")),
        "within_tau_stderr": _num(s.get("observed_reliability_stderr")),
        "tau_max_s": _num(s.get("tau_max_s")),
        "dropped": int(s.get("dropped_total") or 0),
        "late": late,
        "worst_delay_s": _num(s.get("max_delay_s")),
        "lemma1": s.get("lemma1") or None,
    }


def _ms(x: float) -> str:
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "inf"
    return f"{x * 1e3:.1f} ms" if x < 1.0 else f"{x:.2f} s"


def headline_line(name: str, s: dict) -> str:
    """One text line: median, p95, within τ (± stderr, Lemma 1 beside it), drops, late, then the worst delay."""
    h = headline(s)
    line = (f"  link {name}: {h['count']} states, delay median {_ms(h['median_delay_s'])}, p95 "
            f"{_ms(h['p95_delay_s'])}; within {_ms(h['tau_max_s'])}: {h['within_tau']:.4f} ± "
            f"{h['within_tau_stderr']:.4f}")
    lem = h["lemma1"]
    if lem:
        line += f" (Lemma 1 at {lem['distance_m']:.2f} m: approx {lem['approx']:.4f}, exact {lem['exact']:.4f})"
    line += f"; dropped {h['dropped']}, late {h['late']}; worst {_ms(h['worst_delay_s'])}"
    return line
