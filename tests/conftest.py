"""Shared fixtures for the mavswarm test-suite."""

from __future__ import annotations

import numpy as np
import pytest

from mavswarm.config import load_scenario
from mavswarm.control import error_matrices, printed_error_matrices
from paperdata import PAPER_GAINS



@pytest.fixture(scope="session")
def paper():
    """The embedded paper scenario."""
    return load_scenario()


@pytest.fixture(scope="session")
def paper_matrices():
    """(M1 from eq. 9, M2, printed M1)."""
    m1, m2 = error_matrices(PAPER_GAINS)
    p1, _ = printed_error_matrices(PAPER_GAINS)
    return m1, m2, p1


@pytest.fixture(scope="session")
def link(paper):
    return paper.wireless.link


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``--dist loadgroup``, pyproject's addopts), the tests that share a module-scoped
    fixture (a Dask cluster, a browser, a flown run) go to one worker, so it is made once, not once per worker."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        if any(defs and defs[-1].scope == "module" for defs in info.name2fixturedefs.values()):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
