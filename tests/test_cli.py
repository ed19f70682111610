"""`mavswarm analyze`: the table, the JSON, the options and bad input; `fly` and `demo` exit statuses; the exit table."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from mavswarm.cli import main
from mockutil import free_udp_port

REPO = Path(__file__).resolve().parents[1]


def run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "mavswarm.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_analyze_default_table_shows_the_paper_numbers(capsys):
    assert main(["analyze"]) == 0
    out = capsys.readouterr().out
    for frag in ("34.80 ms", "40.17 ms", "stable for every constant delay", "454.17 ms",
                 "0.9010", "0.8967", "0.3544", "0.3281", "2.84 m", "4.02 m", "8.98 m",
                 "2.79 m", "3.94 m", "8.81 m", "18.20 ms"):
        assert frag in out, frag


def test_analyze_json_with_a_vehicle_model_is_json(capsys):
    """The with-vehicle figures come from numpy (np.float64 margins, an np.bool_ from comparing one): the
    document is plain JSON all the same (it raised TypeError before)."""
    assert main(["analyze", str(REPO / "configs" / "vehicle-arducopter.yaml"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    met = d["with_vehicle"]["requirement_met"]
    assert met and all(isinstance(v, bool) for v in met.values())
    assert d["with_vehicle"]["vehicle_models"][0]["lag_s"] == pytest.approx(0.497)


def test_analyze_json_and_monte_carlo(capsys):
    assert main(["analyze", "--json", "--monte-carlo", "40000", "--seed", "3",
                 "--reliability-target", "0.95"]) == 0
    d = json.loads(capsys.readouterr().out)
    st = d["stability"]
    assert st["corollary1_s"]["min"] == pytest.approx(0.034796, abs=1e-6)
    assert st["stable_for_every_constant_delay"] is True and st["constant_delay_margin_s"] == "inf"
    rel = d["reliability"]
    assert rel["target"] == 0.95
    rows = {(r["density_per_m2"], round(r["spacing_m"], 2)): r for r in rel["rows"]}
    r = rows[(0.05, 4.0)]
    assert abs(r["monte_carlo"] - r["exact"]) < 4 * r["monte_carlo_stderr"]
    # a stricter target gives smaller spacings than the 90 % rule
    spac = {x["density_per_m2"]: x["approx"] for x in rel["max_spacing_m"]}
    assert spac[0.05] < 4.02


def test_seed_makes_monte_carlo_reproducible(capsys):
    main(["analyze", "--json", "--monte-carlo", "5000", "--seed", "11"])
    a = capsys.readouterr().out
    main(["analyze", "--json", "--monte-carlo", "5000", "--seed", "11"])
    assert capsys.readouterr().out == a


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["analyze", "--reliability-target", "1.5"], "--reliability-target must be in (0, 1)"),
        (["analyze", "--monte-carlo", "-3"], "--monte-carlo must be >= 0"),
        (["analyze", "/no/such/file.yaml"], "no such file"),
        (["analyze", "--monte-carlo", "lots"], "invalid int value"),
        (["fly-to-the-moon"], "invalid choice"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_2(args, fragment):
    r = run(*args)
    assert r.returncode == 2, r.stderr
    assert fragment in r.stderr
    assert "Traceback" not in r.stderr


def test_console_script_is_installed():
    # the script of the environment that runs the tests (its bin directory need not be on PATH)
    script = Path(sysconfig.get_path("scripts")) / "mavswarm"
    assert script.is_file(), f"{script} is not installed"
    r = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("mavswarm ")


def _fly_config(tmp_path, leader_connection, heartbeat_timeout_s=10):
    """configs/mock.yaml with the leader at ``leader_connection`` and a short heartbeat timeout."""
    text = (REPO / "configs" / "mock.yaml").read_text()
    text = text.replace("udpout:127.0.0.1:5760", leader_connection)
    text = text.replace("heartbeat_timeout_s: 10", f"heartbeat_timeout_s: {heartbeat_timeout_s}")
    text = text.replace("extends: paper-triangle.yaml", f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}")
    cfg = tmp_path / "fly.yaml"
    cfg.write_text(text)
    return cfg


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["fly", str(REPO / "configs" / "paper-triangle.yaml")], "vehicles: required to fly"),
        (["fly", str(REPO / "configs" / "mock.yaml"), "--duration", "0"], "--duration must be > 0"),
        (["fly", "BAD-ENDPOINT"], "vehicles.leader.connection: udpfoo:"),
        (["demo", "--speedup", "0"], "--speedup must be > 0"),
        (["demo", "--personality", "inav"], "invalid choice"),
    ],
)
def test_fly_and_demo_bad_input_exit_2(args, fragment, tmp_path):
    if args[1] == "BAD-ENDPOINT":
        args = ["fly", str(_fly_config(tmp_path, "udpfoo:127.0.0.1:1"))]
    r = run(*args, "--log-dir", str(tmp_path / "runs")) if args[0] == "fly" else run(*args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert fragment in r.stderr and "Traceback" not in r.stderr


def test_fly_exit_1_when_no_vehicle_answers(tmp_path):
    cfg = _fly_config(tmp_path, f"udpout:127.0.0.1:{free_udp_port()}", heartbeat_timeout_s=0.5)
    r = run("fly", str(cfg), "--log-dir", str(tmp_path / "runs"))
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "leader" in r.stderr and "no heartbeat within 0.5 s" in r.stderr and "Traceback" not in r.stderr
    summary = json.loads(next((tmp_path / "runs").iterdir()).joinpath("summary.json").read_text())
    assert summary["outcome"].startswith("aborted: leader")


def test_the_exit_status_table_names_tests_that_exist():
    """docs/user-guide.md's exit table: every command, and every test it cites is a real test."""
    text = (REPO / "docs" / "user-guide.md").read_text()
    table = text.split("### Exit status", 1)[1].split("\n\n|", 1)[1].split("\n\n", 1)[0]
    rows = {ln.split("|")[1].strip(" `"): ln for ln in table.splitlines()[2:]}
    assert set(rows) == {"fly", "plan", "demo", "analyze", "shim", "sitl-mock", "identify", "tune", "sitl"}
    sources = "".join(p.read_text() for p in (REPO / "tests").glob("test_*.py"))
    cited = set(re.findall(r"`(test_\w+)`", table))
    assert len(cited) >= 12
    for name in cited:
        assert f"def {name}(" in sources, name
