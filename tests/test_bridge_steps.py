"""The bridge's steps on their own: the separation guard's numpy path against a brute-force loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavswarm.bridge import FormationAborted, SeparationGuard


def _brute(p3):
    best, pair = math.inf, (0, 0)
    for a in range(len(p3)):
        for b in range(a + 1, len(p3)):
            d = math.dist(p3[a], p3[b])
            if d < best:
                best, pair = d, (a, b)
    return best, pair


@pytest.mark.parametrize("count", [16, 40, 101])
def test_the_separation_guard_over_every_pair_at_once_finds_the_closest_pair(count):
    rng = np.random.default_rng(count)
    names = [f"v{k}" for k in range(count)]
    guard = SeparationGuard(names, 0.5)
    assert count >= SeparationGuard.NUMPY_FROM
    for _ in range(20):
        p3 = rng.uniform(-60.0, 60.0, (count, 3))
        p3[rng.integers(0, count, 3)] = np.nan  # no position yet (rebooting): never counts
        want, pair = _brute(p3.tolist())
        if want < 0.5:
            with pytest.raises(FormationAborted, match=f"{names[pair[0]]}-{names[pair[1]]}"):
                guard.check(p3.tolist(), "formation")
            continue
        assert guard.check(p3.tolist(), "formation") == pytest.approx(want, rel=1e-12)
    # two vehicles 0.3 m apart: the abort names them
    p3 = [[10.0 * k, 0.0, -10.0] for k in range(count)]
    p3[7] = [p3[3][0] + 0.3, 0.0, -10.0]
    with pytest.raises(FormationAborted, match=r"minimum separation 0.30 m < 0.5 m \(v3-v7, formation\)"):
        guard.check(p3, "formation")
    assert guard.min_seen_m == pytest.approx(0.3)


def test_no_positions_at_all_is_no_separation():
    guard = SeparationGuard([f"v{k}" for k in range(20)], 1.0)
    assert guard.check([[math.nan] * 3] * 20, "assembly") == math.inf
