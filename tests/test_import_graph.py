"""Data flows one way (ARCHITECTURE.md): no import circles among mavswarm's modules, lazy imports included."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _imports(py: Path) -> set[str]:
    """mavswarm modules a file imports, at the top or inside a function."""
    out: set[str] = set()
    pkg = "mavswarm"
    for node in ast.walk(ast.parse(py.read_text(), str(py))):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:  # from .x import y / from . import x
                if node.module:
                    out.add(f"{pkg}.{node.module.split('.')[0]}")
                else:
                    out.update(f"{pkg}.{a.name}" for a in node.names)
            elif node.module and node.module.startswith(pkg + "."):
                out.add(".".join(node.module.split(".")[:2]))
        elif isinstance(node, ast.Import):
            out.update(".".join(a.name.split(".")[:2]) for a in node.names if a.name.startswith(pkg + "."))
    return out


def _graph() -> dict[str, set[str]]:
    mods = {f"mavswarm.{p.stem}": p for p in (REPO / "mavswarm").glob("*.py") if p.stem != "__init__"}
    for p in (REPO / "mavswarm").glob("*/__init__.py"):  # sub-packages, if any
        mods[f"mavswarm.{p.parent.name}"] = p
    return {m: {d for d in _imports(p) if d in mods and d != m} for m, p in mods.items()}


def test_no_import_circles():
    g = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(g[m]):
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)


def test_config_parses_the_shim_section_without_the_shim():
    """The shim: section is validated with the rest of the config; loading one imports no shim code."""
    code = ("import sys; from mavswarm.config import load_scenario_text; "
            "sc = load_scenario_text('extends: paper-triangle.yaml\\nshim: {mode: uniform, seed: 3}\\n', 'x.yaml'); "
            "assert sc.shim.mode == 'uniform' and sc.shim.uniform_max_s == sc.stability.delay_requirement_s; "
            "print('mavswarm.shim' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_the_cli_and_a_config_load_import_no_scipy():
    """scipy is imported where it is used (a fit, an assignment, a stability margin): `mavswarm --help`, a bad
    option and a config load -- the paper's triangle, a 10-vehicle V, a 100-vehicle grid -- start in a fifth of
    a second of CPU instead of two thirds (every CLI process the test suite starts paid the difference)."""
    code = ("import sys; import mavswarm.cli; from mavswarm.config import load_scenario, load_scenario_text; "
            "load_scenario(); load_scenario(sys.argv[1]); "
            "load_scenario_text('extends: paper-triangle.yaml\\nformation: {shape: grid, count: 100, spacing_m: 6, "
            "gains: {a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}\\n', 'x.yaml'); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'matplotlib', 'dask', 'pandas'}))")
    r = subprocess.run([sys.executable, "-c", code, str(REPO / "configs" / "v-10.yaml")], capture_output=True,
                       text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_the_shim_builds_the_same_delay_lines_from_the_parsed_section():
    from mavswarm.clock import VirtualClock
    from mavswarm.config import Node, ShimSection, load_scenario_text
    from mavswarm.shim import ShimConfig, formation_delay_lines, parse_shim_section, shim_config

    sc = load_scenario_text("extends: paper-triangle.yaml\nshim: {seed: 4, density_per_m2: 0.05}\n", "x.yaml")
    assert isinstance(sc.shim, ShimSection)
    direct = parse_shim_section(Node({"seed": 4, "density_per_m2": 0.05}, "x.yaml", "shim"), sc)
    assert isinstance(direct, ShimConfig) and shim_config(direct) is direct
    built = shim_config(sc.shim)
    assert built == direct  # every field (the model is not compared)
    a = formation_delay_lines(sc.shim, sc, VirtualClock())
    b = formation_delay_lines(direct, sc, VirtualClock())
    assert [a[k].push(None, 0.0, 2.0) for k in sorted(a)] == [b[k].push(None, 0.0, 2.0) for k in sorted(b)]
