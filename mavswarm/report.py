"""The HTML run report: ``mavswarm report RUN_DIR`` (and at the end of ``fly``, ``demo`` and ``plan``).

One self-contained ``report.html`` from the run's own records — ``ticks.csv``
and ``summary.json`` of a ``fly``/``demo`` run, ``report.json`` of a ``plan``
— with the live view's panels (:mod:`mavswarm.view`: the formation frame with
the target slots and the tracks, spacing and velocity errors per follower,
per-link delay statistics and observed reliability beside Lemma 1, the
phase), interactive (plotly.js, inlined: the file works offline and can be
mailed), plus the summary and the events. The header's minimum separation is
the run's true minimum (the summary's, 3-D over every tick); the separation
at the last tick stands beside it, labelled as such. A run without the delay
shim (no link statistics) gets one line saying so instead of an empty chart.

The target slots are recovered from the records themselves: a follower's
spacing error is leader − follower − offset, so offset = leader − follower −
error on any row.
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from typing import Any

from .linkstats import headline
from .view import meta_of, page_html

__all__ = ["ReportError", "run_data", "write_report", "plan_data", "write_dry_run", "MAX_ROWS"]

MAX_ROWS = 5000  # ticks kept in the report (evenly thinned beyond)


class ReportError(Exception):
    """The directory holds no run records (the message says what is missing)."""


def _f(x: str) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _follower_id(name: str, k: int) -> int:
    m = re.search(r"(\d+)$", name)
    return int(m.group(1)) if m else k + 2


def run_data(run_dir: str | Path) -> dict:
    """The page's data (:func:`mavswarm.view.page_html`) from a fly/demo run's ``ticks.csv`` and ``summary.json``."""
    d = Path(run_dir)
    summary: dict = {}
    if (d / "summary.json").is_file():
        try:
            summary = json.loads((d / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            raise ReportError(f"{d / 'summary.json'}: unreadable: {exc}") from None
    if not (d / "ticks.csv").is_file():
        raise ReportError(f"{d}: no ticks.csv (not a fly or demo run directory)")
    with open(d / "ticks.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ReportError(f"{d / 'ticks.csv'}: empty")
    cols, body = rows[0], rows[1:]
    idx = {c: i for i, c in enumerate(cols)}
    names = [c[: -len("_n_m")] for c in cols if c.endswith("_n_m")]
    followers = [c[: -len("_dx_m")] for c in cols if c.endswith("_dx_m")]
    if not names or "t_s" not in idx:
        raise ReportError(f"{d / 'ticks.csv'}: not a mavswarm ticks.csv (columns {', '.join(cols[:4])}...)")
    stride = max(1, math.ceil(len(body) / MAX_ROWS))
    kept = body[::stride]
    if body and kept[-1] is not body[-1]:
        kept.append(body[-1])  # the last tick always (the final errors)

    def pos_of(r):
        return [[_f(r[idx[f"{n}_n_m"]]), _f(r[idx[f"{n}_e_m"]])] for n in names]

    def err_of(r):
        return [[_f(r[idx[f"{f}_{k}"]]) for k in ("dx_m", "dy_m", "zx_m_s", "zy_m_s")] for f in followers]

    offsets = [[0.0, 0.0] for _ in followers]
    form = [r for r in body if r[idx["phase"]] == "formation"]
    t_engage = _f(form[0][idx["t_s"]]) if form else None
    for r in form[:1] or body[-1:]:
        p, e = pos_of(r), err_of(r)
        offsets = [[p[0][a] - p[i + 1][a] - e[i][a] for a in (0, 1)] for i in range(len(followers))]
    pos = [pos_of(r) for r in kept]
    if "min_separation_m" in idx:  # the bridge's own per-tick figure (3-D, what its guard saw)
        minsep = [_f(r[idx["min_separation_m"]]) for r in kept]
        tick_kind = "3-D"
    else:  # an older or a plan's dry-run ticks.csv: horizontal, from the positions
        minsep = []
        for p in pos:
            ds = [math.dist(p[a], p[b]) for a in range(len(p)) for b in range(a + 1, len(p))]
            minsep.append(min(ds) if ds else math.nan)
        tick_kind = "horizontal"
    links = {name: headline(s) for name, s in (summary.get("links") or {}).items()
             if isinstance(s, dict) and s.get("count")}
    tau = next((h["tau_max_s"] for h in links.values() if h.get("tau_max_s") is not None), None)
    title = f"mavswarm run {d.resolve().name}: {summary.get('outcome', 'no summary')}"
    return {
        "live": False,
        "meta": meta_of(names, [_follower_id(f, k) for k, f in enumerate(followers)], offsets, tau, title),
        "ticks": {"t": [_f(r[idx["t_s"]]) for r in kept], "phase": [r[idx["phase"]] for r in kept],
                  "t_engage_s": t_engage, "pos": pos, "err": [err_of(r) for r in kept], "min_sep": minsep},
        "events": [[e.get("t_s"), e.get("event")] for e in summary.get("events", [])],
        "links": links,
        "summary": {k: v for k, v in summary.items() if k not in ("events", "links", "counters")} or None,
        "separation": _separation(summary, body, idx, minsep, tick_kind),
    }


def _separation(summary: dict, body: list, idx: dict, minsep_kept: list, tick_kind: str) -> dict:
    """The header's separation: the run's true minimum — the summary's ``min_separation_m`` (3-D, every tick) when
    there is one, else the lowest of ticks.csv's column over every row (not only the kept ones), else of the kept
    rows' horizontal figures — with what it is the minimum of; ``tick_kind``: what the per-tick figures are."""
    v = summary.get("min_separation_m")
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return {"min_m": float(v), "of": "whole run, 3-D, from summary.json", "tick_kind": tick_kind}
    if "min_separation_m" in idx:
        col = [x for x in (_f(r[idx["min_separation_m"]]) for r in body) if math.isfinite(x)]
        if col:
            return {"min_m": min(col), "of": "whole run, 3-D, lowest in ticks.csv", "tick_kind": tick_kind}
    col = [x for x in minsep_kept if math.isfinite(x)]
    return {"min_m": min(col) if col else None, "of": f"lowest of the ticks shown, {tick_kind}",
            "tick_kind": tick_kind}


def plan_data(plan_dir: str | Path) -> dict:
    """The page's data for a plan's folder: its dry run's ``ticks.csv``/``summary.json`` when recorded
    (``dry-run/``), with the plan's verdict and checks (``report.json``) in the summary."""
    d = Path(plan_dir)
    try:
        rep = json.loads((d / "report.json").read_text())
    except (OSError, ValueError) as exc:
        raise ReportError(f"{d / 'report.json'}: unreadable: {exc}") from None
    data = run_data(d / "dry-run") if (d / "dry-run" / "ticks.csv").is_file() else {
        "live": False, "meta": meta_of(["leader"], [], [], None, ""),
        "ticks": {"t": [], "phase": [], "t_engage_s": None, "pos": [], "err": [], "min_sep": []},
        "events": [], "links": {}, "summary": {}, "separation": None}
    summ = dict(data.get("summary") or {})
    summ["verdict"] = rep.get("verdict")
    for c in rep.get("checks", []):
        if isinstance(c, dict):
            summ[f"check: {c.get('check')}"] = ("pass" if c.get("passed") else "FAIL") + f" ({c.get('detail')})"
        elif isinstance(c, (list, tuple)) and len(c) == 3:
            summ[f"check: {c[0]}"] = ("pass" if c[1] else "FAIL") + f" ({c[2]})"
    _weather_lines(summ, rep.get("settings") or {})
    data["summary"] = summ
    data["meta"]["title"] = f"mavswarm plan {d.resolve().name}: {rep.get('verdict')}"
    return data


def _weather_lines(summ: dict, settings: dict) -> None:
    """The plan's wind and faults (report.json's settings.wind / .faults) as summary lines."""
    w, f = settings.get("wind"), settings.get("faults")
    if isinstance(w, dict):
        d = w.get("direction_deg")
        summ["wind"] = (f"{w.get('mean_m_s')} m/s mean, {w.get('gust_m_s')} m/s gusts ({w.get('model')}), "
                        + (f"from {d}°" if d is not None else f"random direction ({w.get('direction_sets')} sets)"))
    if isinstance(f, dict):
        summ["faults"] = ", ".join(f"{k} {v}" for k, v in f.items() if v not in (None, 0, 0.0))


def write_dry_run(plan_report: Any, out_dir: str | Path) -> Path | None:
    """Record a plan's dry run (:attr:`mavswarm.plan.PlanReport.dry`, its formation ticks) as ``dry-run/ticks.csv``
    and ``dry-run/summary.json`` in the plan's folder, for the report; None when the plan flew none."""
    dry = getattr(plan_report, "dry", None)
    tr = getattr(dry, "trajectory", None)
    if dry is None or not tr or not len(tr["t_s"]):
        return None
    sc = plan_report.scenario
    ids = [f.id for f in sc.formation.followers]
    names = ["leader"] + [f"follower{i}" for i in ids]
    # the trajectory's time is since engagement; the summary's events are on the dry run's clock
    t0 = next((e[0] for e in dry.summary.get("events", []) if isinstance(e, (list, tuple)) and e[1] == "formation engaged"),
              next((e["t_s"] for e in dry.summary.get("events", []) if isinstance(e, dict)
                    and e.get("event") == "formation engaged"), 0.0))
    d = Path(out_dir) / "dry-run"
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "ticks.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "phase"] + [f"{n}_{k}" for n in names for k in ("n_m", "e_m")]
                   + [f"{n}_{k}" for n in names[1:] for k in ("dx_m", "dy_m", "zx_m_s", "zy_m_s")])
        for t, pos, err in zip(tr["t_s"], tr["pos"], tr["err"]):
            w.writerow([f"{t + t0:.4f}", "formation"] + [f"{x:.4f}" for p in pos for x in p[:2]]
                       + [f"{x:.4f}" for e in err for x in e[:4]])
    (d / "summary.json").write_text(json.dumps(dry.summary, indent=2, default=lambda o: None))
    return d


def write_report(run_dir: str | Path) -> Path:
    """Write ``RUN_DIR/report.html`` (a run's or a plan's folder); return its path.

    Raises
    ------
    ReportError
        No records there.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise ReportError(f"{d}: no such directory")
    data = plan_data(d) if (d / "report.json").is_file() else run_data(d)
    out = d / "report.html"
    out.write_text(page_html(data["meta"]["title"], data, inline_plotly=True), encoding="utf-8")
    return out

