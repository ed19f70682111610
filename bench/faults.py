"""Fault runs against the in-memory fleet (virtual clock); prints one JSON line per run.

    python bench/faults.py [--seeds 1 2 3]

Gilbert–Elliott burst loss of 0.3–2.0 s bursts (mean good 4 s, mean bad
0.8 s) on follower3's link, both ways, for the first 30 s of a 40 s formation, per seed: the
outcome, the bursts (and how many outlast the 1 s lost-link timeout), the
lost-link and stale-information holds, and the smallest *true* separation of
the mock vehicles. Reuses the test-suite's in-memory set-up (tests/test_bridge.py,
tests/test_bridge_faults.py) so the bench and the tests fly the same thing.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_bridge import in_memory, mock_scenario  # noqa: E402
from test_bridge_faults import track_true_separation  # noqa: E402

from sitl_mock.faults import BurstLoss  # noqa: E402


def burst_run(seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        sc = mock_scenario(lost_link_abort_s=5.0)
        fleet, clock, bridge, tlog = in_memory("ardupilot", sc, Path(tmp))
        bridge.setup()
        true_sep = track_true_separation(fleet, clock)
        # from about the engagement on (20 s run-up), for 30 s; the last ~10 s clean (convergence is judged at the end)
        channel = BurstLoss(mean_good_s=4.0, mean_bad_s=0.8, min_bad_s=0.3, max_bad_s=2.0, seed=seed,
                            start_s=clock.now() + 25.0, end_s=clock.now() + 55.0)
        fleet.set_link_loss(2, channel)
        s = bridge.run(40.0)
        tlog.close()
    spells = [(a, b) for a, b in channel.spells if a < clock.now()]
    return {"seed": seed, "outcome": s.outcome, "bursts": len(spells),
            "bursts_over_lost_link_timeout": sum(1 for a, b in spells if b - a > sc.bridge.lost_link_timeout_s),
            "longest_burst_s": round(max(b - a for a, b in spells), 2),
            "lost_link_holds": sum(1 for _, e in s.events if "no telemetry" in e), "stale_holds": s.stale_holds,
            "frames_lost": fleet.vehicles[2].counters["link_lost_frames"],
            "true_min_separation_m": round(true_sep["min_m"], 3), "guard_m": sc.bridge.min_separation_m}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    a = ap.parse_args()
    print(json.dumps({"machine": {"python": platform.python_version(), "cpu": platform.machine()}}))
    ok = True
    for seed in a.seeds:
        r = burst_run(seed)
        ok &= r["outcome"] == "converged" and r["true_min_separation_m"] > r["guard_m"]
        print(json.dumps(r))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
