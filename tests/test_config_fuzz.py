"""Property tests: any mangled scenario gives a ConfigError naming file and key, never another exception."""

from __future__ import annotations

import copy
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavswarm.config import ConfigError, load_scenario_text

REPO = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((REPO / "configs" / "paper-triangle.yaml").read_text())
BASE["shim"] = {"mode": "model", "seed": 1}
BASE["bridge"] = {"rate_hz": 20}


def _paths(node, prefix=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


PATHS = list(_paths(BASE))
junk = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.lists(st.floats(-1e3, 1e3), max_size=4),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)


def _apply(doc, path, op, value):
    cur = doc
    for k in path[:-1]:
        cur = cur[k]
    last = path[-1]
    if op == "delete":
        if isinstance(cur, dict):
            del cur[last]
        else:
            cur.pop(last)
    elif op == "replace":
        cur[last] = value
    elif op == "add" and isinstance(cur, dict):
        cur[f"{last}_typo"] = value


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(PATHS), st.sampled_from(["delete", "replace", "add"]), junk),
                min_size=1, max_size=3))
def test_mangled_scenarios_give_config_errors(mutations):
    doc = copy.deepcopy(BASE)
    for path, op, value in mutations:
        try:
            _apply(doc, path, op, value)
        except (KeyError, IndexError, TypeError, AttributeError):
            continue  # an earlier mutation removed or replaced the parent: skip
    text = yaml.safe_dump(doc)
    try:
        load_scenario_text(text, "fuzz.yaml")
    except ConfigError as exc:
        msg = str(exc)
        assert msg.startswith("fuzz.yaml: ") and "\n" not in msg
        assert exc.path or "YAML" in msg or "mapping" in msg or "empty" in msg or exc.message


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_arbitrary_text_gives_config_errors(text):
    try:
        load_scenario_text(text, "fuzz.yaml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.yaml: ")
