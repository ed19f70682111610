"""The dry run against the real flight: a SITL campaign's draws flown again on the mock; prints JSON.

    python bench/predict.py CAMPAIGN.json [CAMPAIGN.json ...] [--autopilot ardupilot px4] [--seed S]

For every draw of a real-SITL campaign (``bench/sitl.py``'s JSON: per autopilot, the take-off spots of
each draw and what the real vehicles flew), the same profile (configs/ardupilot-sitl.yaml,
configs/px4-sitl.yaml) is flown as a dry run (:func:`mavswarm.dryrun.dry_run`, the bridge that flew the
real vehicles, on in-process sitl_mock vehicles of that autopilot's personality on the virtual clock)
from the same take-off spots, with the same initial conditions, run-up and formation time, and without
the delay shim (the campaign flies without it). Printed per autopilot, predicted beside flown:
convergence rate, settling median and p90, worst spacing error (median over the draws) and the minimum
separation (the smallest of any draw), with each draw's pair.

This is what a plan's GO rests on (docs/sitl-mock.md, "Predicted against flown"): a dry run is only as good
as the vehicles it flies.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mavswarm.config import load_scenario  # noqa: E402
from mavswarm.dryrun import dry_run  # noqa: E402

CONFIGS = {"ardupilot": REPO / "configs" / "ardupilot-sitl.yaml", "px4": REPO / "configs" / "px4-sitl.yaml"}


def _stats(rows: list[dict]) -> dict:
    """Convergence rate, settling median / p90 (converged draws), worst spacing error median, min separation."""
    conv = [r for r in rows if r.get("outcome") == "converged"]
    st = [r["settling_time_s"] for r in conv if r.get("settling_time_s") is not None]
    worst = [r["worst_spacing_error_m"] for r in rows if r.get("worst_spacing_error_m") is not None]
    sep = [r["min_separation_m"] for r in rows if r.get("min_separation_m") is not None]
    return {"draws": len(rows), "converged": len(conv),
            "convergence_rate": len(conv) / len(rows) if rows else math.nan,
            "settling_s_median": float(np.median(st)) if st else None,
            "settling_s_p90": float(np.percentile(st, 90)) if st else None,
            "worst_spacing_error_m_median": float(np.median(worst)) if worst else None,
            "min_separation_m": float(min(sep)) if sep else None}


def predict_row(autopilot: str, row: dict, duration_s: float, seed: int) -> dict:
    """One campaign draw flown as a dry run from its take-off spots: the bridge's summary figures."""
    sc = load_scenario(CONFIGS[autopilot])
    homes = [(float(n), float(e), 0.0) for n, e in row["spots_ne_m"]]
    r = dry_run(sc, seed=seed, duration_s=duration_s, runup_s=sc.bridge.runup_s, personality=autopilot,
                shim_mode="none", homes_ned_m=homes, link_model_figures=False)
    s = r.summary
    return {"outcome": s["outcome"], "settling_time_s": s["settling_time_s"],
            "worst_spacing_error_m": s["worst_spacing_error_m"], "min_separation_m": s["min_separation_m"],
            "sim_s": r.sim_s, "wall_s": r.wall_s}


def compare(campaign: dict, autopilot: str, seed: int = 0) -> dict:
    """Predicted against flown for one autopilot's draws of a campaign JSON."""
    flown = [r for r in campaign[autopilot]["rows"] if "spots_ne_m" in r and not str(r.get("outcome", "")).startswith("not flown")]
    duration = float(campaign.get("duration_s", 60.0))
    predicted = [predict_row(autopilot, r, duration, seed + k) for k, r in enumerate(flown)]
    pairs = [{"spots_ne_m": f["spots_ne_m"],
              "flown": {k: f.get(k) for k in ("outcome", "settling_time_s", "worst_spacing_error_m", "min_separation_m")},
              "predicted": {k: p[k] for k in ("outcome", "settling_time_s", "worst_spacing_error_m", "min_separation_m")}}
             for f, p in zip(flown, predicted)]
    fs, ps = _stats(flown), _stats(predicted)
    ratio = (ps["settling_s_median"] / fs["settling_s_median"]
             if ps["settling_s_median"] and fs["settling_s_median"] else None)
    sep_diff = (ps["min_separation_m"] - fs["min_separation_m"]
                if ps["min_separation_m"] is not None and fs["min_separation_m"] is not None else None)
    return {"config": str(CONFIGS[autopilot].relative_to(REPO)), "personality": autopilot,
            "flown": fs, "predicted": ps, "settling_median_ratio": ratio, "min_separation_diff_m": sep_diff,
            "draws": pairs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaigns", nargs="+", help="bench/sitl.py JSON output(s)")
    ap.add_argument("--autopilot", nargs="+", choices=sorted(CONFIGS), default=None,
                    help="which autopilots of the campaign (default: every one it has)")
    ap.add_argument("--seed", type=int, default=0, help="the dry runs' seeds start here (draw k: seed + k)")
    args = ap.parse_args(argv)
    out = {"machine": {"cpus": __import__("os").cpu_count(), "processor": platform.machine(),
                       "python": platform.python_version()}, "autopilots": {}}
    t0 = time.perf_counter()
    for path in args.campaigns:
        try:
            campaign = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            print(f"bench/predict.py: cannot read {path}: {exc}", file=sys.stderr)
            return 2
        for autopilot in args.autopilot or [a for a in CONFIGS if a in campaign]:
            if autopilot not in campaign:
                continue
            print(f"bench/predict.py: {path}: {autopilot}: {len(campaign[autopilot]['rows'])} draws",
                  file=sys.stderr, flush=True)
            out["autopilots"][autopilot] = {"campaign": Path(path).name, **compare(campaign, autopilot, args.seed)}
    out["wall_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
