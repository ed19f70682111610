"""bench/predict.py: a SITL campaign's draws flown again as dry runs from the same take-off spots."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavswarm.config import load_scenario
from mavswarm.dryrun import dry_run

REPO = Path(__file__).resolve().parents[1]


def test_a_dry_run_takes_off_from_the_spots_it_is_given():
    """The assembly plans from where the vehicles are: the climb keeps the spots' smallest distance apart."""
    sc = load_scenario(REPO / "configs" / "ardupilot-sitl.yaml")
    spots = [(0.0, 0.0, 0.0), (-5.88, -0.03, 0.0), (4.51, 11.49, 0.0)]
    r = dry_run(sc, duration_s=1.0, runup_s=2.0, personality="ardupilot", shim_mode="none", homes_ned_m=spots,
                link_model_figures=False)
    planned = next(e["event"] for e in r.summary["events"] if "planned separation" in e["event"])
    closest = min(np.hypot(a[0] - b[0], a[1] - b[1]) for k, a in enumerate(spots) for b in spots[k + 1:])
    assert float(re.search(r"climb (\d+\.\d+) m", planned).group(1)) == pytest.approx(closest, abs=0.05), planned
    assert r.summary["links"] == {"mode": "pass-through"}  # shim "none": no delay lines


def test_predict_prints_predicted_beside_flown_for_a_campaign(tmp_path):
    flown = {"spots_ne_m": [[0.0, 0.0], [-0.42, -5.36], [-3.13, -6.17]], "outcome": "converged",
             "settling_time_s": 12.05, "worst_spacing_error_m": 2.36, "min_separation_m": 1.82}
    camp = {"duration_s": 20.0, "ardupilot": {"rows": [flown, {"spots_ne_m": [[0, 0], [1, 1], [2, 2]],
                                                               "outcome": "not flown: port in use"}]}}
    f = tmp_path / "campaign.json"
    f.write_text(json.dumps(camp))
    r = subprocess.run([sys.executable, str(REPO / "bench" / "predict.py"), str(f)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)  # stdout is the document alone
    a = d["autopilots"]["ardupilot"]
    assert a["flown"]["draws"] == 1 and a["flown"]["settling_s_median"] == 12.05  # the unflown draw left out
    assert a["predicted"]["draws"] == 1 and a["draws"][0]["spots_ne_m"] == flown["spots_ne_m"]
    p = a["draws"][0]["predicted"]
    assert p["outcome"] in ("converged", "not converged") and p["min_separation_m"] > 1.0
    assert a["settling_median_ratio"] is None or a["settling_median_ratio"] > 0
    bad = subprocess.run([sys.executable, str(REPO / "bench" / "predict.py"), str(tmp_path / "nope.json")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "cannot read" in bad.stderr and "Traceback" not in bad.stderr
