"""`mavswarm demo`: the README's main job exits 0 in bounded time and leaves nothing running."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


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


def test_demo_count_10_shape_v_converges_every_link_at_its_own_distance(tmp_path):
    """Issue 21's done-criterion on the mock: ``mavswarm demo --count 10 --shape v`` converges, never closer than
    the guard; the shim carried every directed link the derived graph uses (the leader's and each follower's
    neighbour's), each drawn at its own live distance: a link's mean drawn distance is the mean of the distance
    between its two vehicles in ticks.csv over the ticks (the bridge publishes every tick).

    Its time: 100-150 simulated seconds (the mock's wait from boot to armable, take-off, the assembly of nine
    followers, the 20-s run-up, 30 s of formation) at 5x, half the demo's default speed-up, because ten vehicles'
    ticks at 10x leave a loaded machine little room (at 20x the bridge falls behind on an idle one): 20-30 s of
    wall time, ~8-10 s of CPU."""
    import csv
    import math

    from mavswarm.demo import _demo_scenario, demo_formation

    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "demo", "--count", "10", "--shape", "v",
                        "--speedup", "5", "--no-figures", "--log-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "10 ardupilot vehicles, a v 6 m apart" in r.stdout and "weakest 4 of 18 links" in r.stdout
    run = next(tmp_path.iterdir())
    s = json.loads((run / "summary.json").read_text())
    sc = _demo_scenario(["udpout:127.0.0.1:1"] * 10, 0.05, demo_formation("v", 10, None))
    assert s["converged"] and s["outcome"] == "converged"
    assert s["min_separation_m"] >= sc.bridge.min_separation_m  # the guard (1 m), 3-D over every tick
    want = {lk.name for lk in sc.formation.links()}  # 9 leader links + 9 nearest-neighbour links
    assert len(want) == 18 and set(s["links"]) == want
    with open(run / "ticks.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))

    def name(i: int) -> str:
        return "leader" if i == 1 else f"follower{i}"

    for link, st in s["links"].items():
        a, b = (name(int(x)) for x in link.split("->"))
        d = [math.hypot(float(q[f"{a}_n_m"]) - float(q[f"{b}_n_m"]), float(q[f"{a}_e_m"]) - float(q[f"{b}_e_m"]))
             for q in rows]
        assert st["count"] == len(rows), link
        assert abs(st["mean_distance_m"] - sum(d) / len(d)) < 0.01, link  # ticks.csv rounds to the millimetre
    # the far end of the V (24 and 30 m from the leader) is far beyond the 90 % spacing at 0.05/m^2 (3.94 m):
    # its leader links are the weakest, the followers' 6-m neighbour links stronger
    assert s["links"]["1->10"]["observed_reliability"] < s["links"]["8->10"]["observed_reliability"]


@pytest.mark.parametrize("args, fragment", [
    (["--count", "2"], "--count: expected an integer from 3"),
    (["--count", "251", "--shape", "grid"], "to 250 (sitl-mock's fleet"),
    (["--count", "ten"], "--count: expected an integer, got 'ten'"),
    (["--shape", "hexagon"], "--shape: unknown shape 'hexagon': expected one of triangle, line, v, grid, ring"),
    (["--shape", "v", "--spacing", "0"], "--spacing: expected metres > 0"),
    (["--spacing", "4"], "--spacing needs --shape or --count"),
])
def test_demo_bad_count_shape_or_spacing_is_one_line_and_exit_2(args, fragment, capsys, tmp_path):
    from mavswarm.cli import main

    assert main(["demo", "--log-dir", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.iterdir())  # refused before anything started (no run directory, no sitl-mock)


def test_demo_formation_by_shape_and_the_default():
    """The default demo is the paper's triangle (its slots do not move); a shape is formations' layout with the
    paper's gains and the derived graph."""
    from mavswarm.config import load_scenario
    from mavswarm.demo import demo_formation
    from mavswarm.formations import slot_offsets_m

    paper = load_scenario()
    assert demo_formation(None, None, None) == paper
    sc = demo_formation("v", 10, None)
    fm = sc.formation
    assert fm.shape.name == "v" and fm.shape.count == 10 and fm.shape.spacing_m == 6.0
    assert [f.id for f in fm.followers] == list(range(2, 11))
    for f, o in zip(fm.followers, slot_offsets_m("v", 10, 6.0, 45.0)):  # the V points along (5, 5) m/s
        assert f.offset_m == pytest.approx(tuple(o)) and f.gains_x == paper.formation.followers[0].gains_x
        assert len(f.neighbours) == 1
    assert demo_formation(None, 4, None).formation.shape.name == "triangle"
    assert len(demo_formation("ring", None, 3.0).formation.followers) == 2
