"""Meta-test: the public API of sitl_mock is documented (numpydoc-style docstrings)."""

import inspect

import sitl_mock
from sitl_mock import ardupilot, cli, clock, config, dynamics, faults, fleet, geo, noise, personalities, px4, server, vehicle


def _public_members():
    for mod in (sitl_mock, ardupilot, cli, clock, config, dynamics, faults, fleet, geo, noise, personalities, px4, server, vehicle):
        names = getattr(mod, "__all__", [n for n in dir(mod) if not n.startswith("_")])
        for name in names:
            obj = getattr(mod, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                yield f"{mod.__name__}.{name}", obj
                if inspect.isclass(obj):
                    for mname, m in vars(obj).items():
                        if mname.startswith("_") or not (inspect.isfunction(m) or isinstance(m, property)):
                            continue
                        yield f"{mod.__name__}.{name}.{mname}", m


def test_every_public_function_class_and_method_has_a_docstring():
    missing = [name for name, obj in _public_members() if not (inspect.getdoc(obj) or "").strip()]
    assert not missing, missing


def test_module_docstrings():
    for mod in (sitl_mock, ardupilot, cli, clock, config, dynamics, faults, fleet, geo, noise, personalities, px4, server, vehicle):
        assert (mod.__doc__ or "").strip(), mod.__name__


def test_house_rules_no_mavswarm_import_and_time_only_from_clocks():
    """sitl_mock never imports mavswarm; only the clock and the server's socket loop read the wall clock."""
    import ast
    import pathlib
    pkg = pathlib.Path(sitl_mock.__file__).parent
    for path in sorted(pkg.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                names = []
            assert not any(n.split(".")[0] == "mavswarm" for n in names), path.name
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "time":
                assert node.attr != "sleep", f"time.sleep in {path.name}"
                if path.name not in ("clock.py", "server.py"):
                    raise AssertionError(f"{path.name} reads time.{node.attr}: time must come from a clock")
