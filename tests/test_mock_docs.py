"""Meta-test: the public API of sitl_mock is documented (numpydoc-style docstrings)."""

import inspect

import sitl_mock
from sitl_mock import cli, clock, config, fleet, geo, server, vehicle


def _public_members():
    for mod in (sitl_mock, cli, clock, config, fleet, geo, server, vehicle):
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
    for mod in (sitl_mock, cli, clock, config, fleet, geo, server, vehicle):
        assert (mod.__doc__ or "").strip(), mod.__name__
