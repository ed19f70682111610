"""Meta-tests that keep the project honest: CI runs the README's command; the API is documented."""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _readme_test_command() -> str:
    text = (REPO / "README.md").read_text()
    m = re.search(r"Run the tests:\s*```sh\n(.+?)\n```", text, re.S)
    assert m, "README.md must have a 'Run the tests:' block"
    cmd = m.group(1).strip()
    return cmd.split("&&")[-1].strip()


def test_ci_runs_the_readme_test_command():
    cmd = _readme_test_command()
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert cmd in [line.strip() for line in ci], f"{cmd!r} not in .ci/run"


def test_readme_quick_start_installs_and_runs_the_main_job():
    text = (REPO / "README.md").read_text()
    m = re.search(r"Install and run.*?```sh\n(.+?)\n```", text, re.S)
    assert m and "pip install" in m.group(1) and "mavswarm " in m.group(1)


PURE_MODULES = ["mavswarm.control", "mavswarm.stability", "mavswarm.reliability", "mavswarm.config",
                "mavswarm.analysis", "mavswarm.clock", "mavswarm.vehicle", "mavswarm.bridge", "mavswarm.plan",
                "mavswarm.demo", "mavswarm.figures", "mavwire", "mavswarm.vehicle_model", "mavswarm.identify",
                "mavswarm.tune",
                # the plan at scale
                "mavswarm.dryrun", "mavswarm.montecarlo", "mavswarm.mcstats", "mavswarm.executors",
                "mavswarm.checkpoint", "mavswarm.sweep",
                # formations by shape (issue 21)
                "mavswarm.formations", "mavswarm.graph_stability"]


@pytest.mark.parametrize("modname", PURE_MODULES)
def test_every_public_function_is_documented(modname):
    mod = importlib.import_module(modname)
    assert mod.__doc__ and len(mod.__doc__) > 40
    for name in getattr(mod, "__all__", []):
        obj = getattr(mod, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert obj.__doc__, f"{modname}.{name} has no docstring"


@pytest.mark.parametrize("modname", ["mavswarm.control", "mavswarm.stability", "mavswarm.reliability",
                                     "mavswarm.vehicle_model", "mavswarm.formations",
                                     "mavswarm.graph_stability"])
def test_math_modules_are_pure(modname):
    """No sockets, files or clocks in the math (ARCHITECTURE.md: the math is pure)."""
    src = inspect.getsource(importlib.import_module(modname))
    for forbidden in ("import socket", "open(", "time.time", "time.sleep", "import os", "global "):
        assert forbidden not in src, f"{modname} uses {forbidden!r}"


def test_sitl_mock_never_imports_mavswarm():
    for py in (REPO / "sitl_mock").rglob("*.py"):
        src = py.read_text()
        assert not re.search(r"^\s*(from|import)\s+mavswarm", src, re.M), py


def test_mavwire_is_shared_and_imports_neither_side():
    """mavwire is the codec both sides use (sitl_mock must not import mavswarm, so it lives apart):
    it imports neither of them, and both import it."""
    src = (REPO / "mavwire" / "__init__.py").read_text()
    assert not re.search(r"^\s*(from|import)\s+(mavswarm|sitl_mock)", src, re.M)
    for side in ("mavswarm/vehicle.py", "sitl_mock/vehicle.py"):
        assert re.search(r"^import mavwire$", (REPO / side).read_text(), re.M), side


def test_no_sleeping_in_the_logic():
    """ARCHITECTURE.md: time is injected; only the clock module may really sleep."""
    for py in (REPO / "mavswarm").glob("*.py"):
        if py.name == "clock.py":
            continue
        assert "time.sleep(" not in py.read_text(), f"{py.name} sleeps: wait through the injected clock"
