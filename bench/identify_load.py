"""`mavswarm identify` over UDP against a sitl-mock of known response, alone and beside CPU-burning processes;
prints JSON.

    python bench/identify_load.py [--speedups 1 4] [--burners 0 2] [--lag 0.5] [--accel 1.8]

Issue 23: identify must fit the mock's true lag within 10 % at 1x and 4x real time, alone and under load (and
inside the full suite: tests/test_identify.py::test_cli_identifies_a_sitl_mock_over_udp flies the same at 4x).
Each case starts ``sitl-mock --ideal`` with the given lag and acceleration limit (its ideal vehicle: that response
and nothing else), N processes that spin on a core, then the ``mavswarm identify`` CLI as a user runs it, and
reports the fitted lag against the true one. A case at 1x flies the default excitation in real time (about 70 s).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BURN = "import time\nwhile True:\n    time.perf_counter()\n"


def _start_mock(cfg: Path, speedup: float) -> tuple[subprocess.Popen, str]:
    mock = subprocess.Popen([sys.executable, "-m", "sitl_mock", "--exit-with-parent", "--base-port", "0",
                             "--speedup", f"{speedup:g}", "--config", str(cfg), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    line = mock.stdout.readline()  # sitl-mock prints its ready line at once, or exits with one error line
    if " ready: " not in line:
        mock.kill()
        raise SystemExit(f"identify_load: sitl-mock did not start: {mock.stderr.read().strip()}")
    return mock, line.split(" ready: ", 1)[1].split()[0]


def case(speedup: float, burners: int, lag_s: float, accel_m_s2: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "mock.json"
        cfg.write_text(json.dumps({"velocity_tau_s": lag_s, "accel_max_m_s2": accel_m_s2, "ideal": True}))
        burn = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(burners)]
        mock, conn = _start_mock(cfg, speedup)
        t0 = time.perf_counter()
        load0 = os.getloadavg()[0]
        try:
            r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "identify", conn, "--speedup", f"{speedup:g}",
                                "--out", str(Path(tmp) / "id"), "--no-figures", "--json"],
                               capture_output=True, text=True, timeout=600, cwd=REPO)
        finally:
            mock.terminate()
            mock.wait(10)
            for b in burn:
                b.kill()
                b.wait()
        wall_s = time.perf_counter() - t0
        if r.returncode != 0:
            return {"speedup": speedup, "burners": burners, "error": r.stderr.strip().splitlines()[-1:]}
        fit = json.loads(r.stdout)["model"]
        return {"speedup": speedup, "burners": burners, "load_1min_before": round(load0, 2),
                "true_lag_s": lag_s, "fitted_lag_s": fit["lag_s"], "lag_error": fit["lag_s"] / lag_s - 1.0,
                "true_accel_m_s2": accel_m_s2, "fitted_accel_m_s2": fit["accel_max_m_s2"],
                "fitted_delay_s": fit.get("delay_s"), "within_10_percent": abs(fit["lag_s"] / lag_s - 1.0) <= 0.10,
                "wall_s": round(wall_s, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speedups", type=float, nargs="+", default=[1.0, 4.0])
    ap.add_argument("--burners", type=int, nargs="+", default=[0, 2], help="CPU-burning processes beside it")
    ap.add_argument("--lag", type=float, default=0.5)
    ap.add_argument("--accel", type=float, default=1.8)
    a = ap.parse_args()
    if any(s <= 0 or s > 50 for s in a.speedups) or any(n < 0 or n > 16 for n in a.burners):
        print("identify_load: speedups in (0, 50], burners in 0..16", file=sys.stderr)
        return 2
    rows = []
    for s in a.speedups:
        for n in a.burners:
            rows.append(case(s, n, a.lag, a.accel))
            print(f"identify_load: {rows[-1]}", file=sys.stderr, flush=True)
    print(json.dumps({"machine": {"cpus": os.cpu_count()}, "cases": rows}, indent=2))
    return 0 if all(r.get("within_10_percent") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
