"""The settle rule for real telemetry (bridge.settle_floor_k; docs/bridge.md, "Settling on real telemetry").

PX4 SIH wobbles in cruise (true motion, ±0.18 m/s at the paper's (5, 5) m/s): no follower's velocity
error can stay inside 0.1 m/s on 1-s means, so the nominal band has no settling time at all. The
rule raises each tolerance to k times the floor that wobble sets: measured on the same flight
(``settle_floor_m_s: 0``), or identified once for the airframe (the PX4 profile: from the recorded leader).
"""

from __future__ import annotations

import csv
import math
import statistics

import numpy as np
import pytest

from mavswarm.bridge.formation import noise_floor_m_s
from test_bridge_setpoint import _fly_px4_mock
from test_mock_response import REPO, _recorded_cruise


def _floor_of_recorded_leader(window_s=1.0):
    """The floor as the bridge measures it (``window_s`` means at 20 Hz), on each recorded PX4 leader."""
    with open(REPO / "tests" / "data" / "px4-cruise-leader.csv") as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    return [noise_floor_m_s([(float(r["t_s"]), float(r["vn_m_s"]), float(r["ve_m_s"])) for r in rows if r["draw"] == d],
                            window_s, 20.0)
            for d in sorted({r["draw"] for r in rows})]


#: the settle rule measuring the floor on the flight, on 1-s means (the PX4 profile identifies it instead)
MEASURED = dict(settle_floor_m_s=0.0, settle_window_s=1.0)


def test_on_px4_the_floor_is_measured_and_raises_the_band():
    rec = statistics.median(_floor_of_recorded_leader())
    assert len(_recorded_cruise()) == 4 and 0.08 < rec < 0.25
    runs = [_fly_px4_mock(seed, **MEASURED) for seed in (0, 1, 2)]
    floors = [s.noise_floor_m_s for s, _, _ in runs]
    # the mock's leader wobbles as the recorded one: the floor the bridge measures matches the recording's
    assert statistics.median(floors) == pytest.approx(rec, rel=0.35), (floors, rec)
    for s, _, _ in runs:
        # 3 x sqrt(2) x floor, and the spacing band through b/a = 1 s (Table I gains)
        assert s.settle_tolerance_m_s == pytest.approx(3 * math.sqrt(2) * s.noise_floor_m_s)
        assert s.settle_tolerance_m == pytest.approx(s.settle_tolerance_m_s)
        assert any("settle rule: within" in e and "measured in the run-up" in e for _, e in s.events)


def test_the_px4_profile_identifies_the_floor_from_the_recorded_leader():
    """configs/px4-sitl.yaml's ``settle_floor_m_s`` is the recorded leader's (2-s means, the median of four
    boots), and the flight's band is 3·√2 times it, whatever its own run-up measured; by it the mock's PX4
    formation settles (the reference simulator from its engagement: 3-5 s)."""
    from mavswarm.config import load_scenario

    cfg = load_scenario(REPO / "configs" / "px4-sitl.yaml").bridge
    assert cfg.settle_window_s == 2.0
    assert cfg.settle_floor_m_s == pytest.approx(statistics.median(_floor_of_recorded_leader(2.0)), abs=5e-4)
    for seed in (0, 1):
        s, _, _ = _fly_px4_mock(seed, duration_s=60.0)
        assert s.noise_floor_m_s == cfg.settle_floor_m_s
        assert s.settle_tolerance_m_s == pytest.approx(3 * math.sqrt(2) * cfg.settle_floor_m_s)
        assert any("identified for this airframe" in e for _, e in s.events)
        assert s.outcome == "converged", (seed, s.settling_time_s)


def test_without_the_floor_the_nominal_band_never_settles_on_px4():
    """The reason for the rule: the same flights judged by 0.2 m / 0.1 m/s do not settle."""
    for seed in (0, 1):
        s, t, E = _fly_px4_mock(seed, settle_floor_k=0.0)
        assert s.outcome == "not converged"
        assert s.settle_tolerance_m == 0.2 and s.settle_tolerance_m_s == 0.1 and math.isnan(s.noise_floor_m_s)
        # not a slow convergence: the errors' 1-s means keep leaving the band to the end
        late = E[t >= 30.0]
        c = np.vstack([np.zeros((1, late.shape[1])), np.cumsum(late, axis=0)])
        means = np.abs((c[20:] - c[:-20]) / 20)
        assert means[:, [2, 3, 6, 7]].max() > 0.1


def test_on_a_vehicle_without_wobble_the_band_stays_nominal():
    """The ideal vehicle (and ArduCopter, < 0.01 m/s) has no floor to speak of: the nominal band is kept."""
    s, _, _ = _fly_px4_mock(0, ideal=True, **MEASURED)
    assert s.noise_floor_m_s < 0.01
    assert s.settle_tolerance_m == 0.2 and s.settle_tolerance_m_s == 0.1
    assert s.outcome == "converged"


def test_a_run_up_too_short_to_measure_keeps_the_nominal_band():
    s, _, _ = _fly_px4_mock(0, runup_s=1.0, **MEASURED)
    assert s.settle_tolerance_m == 0.2 and s.settle_tolerance_m_s == 0.1
    assert any("too short a run-up" in e for _, e in s.events)


def test_a_run_that_only_reaches_the_band_at_its_end_is_not_converged():
    """Converged means inside the band for the last 5 s (or a quarter of a shorter formation), not at the
    last tick: on PX4 SITL six of ten draws touched their band only in the last 8 s of the minute."""
    s, _, _ = _fly_px4_mock(0, ideal=True, **MEASURED)
    t_settle = s.settling_time_s
    assert s.outcome == "converged" and 2.0 < t_settle < 20.0
    just, _, _ = _fly_px4_mock(0, ideal=True, duration_s=t_settle + 0.3, **MEASURED)  # the same flight, cut short
    assert just.outcome == "not converged", (just.settling_time_s, t_settle)
    assert just.final_spacing_error_m < 0.2 and just.final_velocity_error_m_s < 0.1  # in the band at the end
    later, _, _ = _fly_px4_mock(0, ideal=True, duration_s=t_settle + 6.0, **MEASURED)
    assert later.outcome == "converged" and later.settling_time_s == pytest.approx(t_settle, abs=0.06)
