"""`mavswarm demo`: the README's main job exits 0 in bounded time and leaves nothing running."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path


def _children_of(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out.append(int(d.name))
    return out


def test_demo_converges_and_writes_logs_and_figures(tmp_path):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "demo", "--log-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=180)
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("t=")]
    assert len(lines) >= 29  # one live line per simulated second of the formation
    assert "delay median/p95/within τ" in lines[0]  # issue 16: what a reader can trust leads
    assert "mavswarm demo: converged" in r.stdout
    run = next(tmp_path.iterdir())
    for f in ("flight.tlog", "ticks.csv", "summary.json", "fig2_errors.png", "fig3_reliability.png",
              "trajectories.png", "report.html"):
        assert (run / f).stat().st_size > 1000, f
    s = json.loads((run / "summary.json").read_text())
    assert s["converged"] and set(s["links"]) == {"1->2", "1->3", "2->3", "3->2"}
    assert 0.5 < s["links"]["2->3"]["observed_reliability"] <= 1.0
    assert wall < 120


def test_demo_sigint_stops_everything(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "mavswarm.cli", "demo", "--log-dir", str(tmp_path), "--no-figures"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    mock_pids = []
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        mock_pids = mock_pids or _children_of(p.pid)
        if line.startswith("t=  3"):
            break
    assert mock_pids, "the demo should have started sitl-mock"
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 128 + signal.SIGINT, err
    assert "Traceback" not in err
    for pid in mock_pids:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    run = next(tmp_path.iterdir())
    assert json.loads((run / "summary.json").read_text())["outcome"] == "interrupted"


def test_demo_exit_1_when_the_formation_has_no_time_to_converge(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "demo", "--log-dir", str(tmp_path), "--no-figures",
                        "--duration", "1", "--speedup", "20"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert "mavswarm demo: not converged" in r.stdout and "Traceback" not in r.stderr
    run = next(tmp_path.iterdir())
    assert json.loads((run / "summary.json").read_text())["outcome"] == "not converged"
