"""The set-point rule's shortfall compensation against independent vehicle models."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavswarm.bridge import ShortfallCompensator

DT = 0.05  # the bridge's 20 Hz tick


def short_vehicle(kp=1.2, drag=0.18, ki=0.02, accel_max=3.0):
    """A PX4-SIH-like velocity loop: P + a weak I against linear drag (holds 87 % of a step, creeps)."""
    state = {"v": 0.0, "i": 0.0}

    def step(v_cmd: float) -> float:
        v = state["v"]
        a = kp * (v_cmd - v) + state["i"] - drag * v
        a = max(-accel_max, min(accel_max, a))
        state["i"] += ki * (v_cmd - v) * DT
        state["v"] = v + a * DT
        return state["v"]

    return step


def lag_vehicle(tau=0.6, accel_max=1.6):
    """The bridge's nominal vehicle: a first-order lag with an acceleration limit (exact over a tick)."""
    state = {"v": 0.0}
    f = (1.0 - math.exp(-DT / tau)) / DT

    def step(v_cmd: float) -> float:
        a = (v_cmd - state["v"]) * f
        a = max(-accel_max, min(accel_max, a))
        state["v"] += a * DT
        return state["v"]

    return step


def fly_step(vehicle, comp, want=5.0, seconds=20.0):
    v, out, t = 0.0, [], 0.0
    for _ in range(int(seconds / DT)):
        cmd = comp.command(t, want, 0.0, v, 0.0)[0] if comp else want
        v = vehicle(cmd)
        out.append(v)
        t += DT
    return np.array(out)


def test_without_compensation_the_short_vehicle_holds_87_percent():
    v = fly_step(short_vehicle(), None)
    assert 4.3 < v[int(8 / DT)] < 4.6  # the shortfall the compensation is for (PX4 SIH: 4.36 m/s)


def test_compensation_closes_the_shortfall_within_a_few_time_constants():
    comp = ShortfallCompensator(0.6, 1.6, gain_1_s=0.5, bias_max_m_s=2.0)
    v = fly_step(short_vehicle(), comp)
    after = v[int(10 / DT):]
    assert abs(after.mean() - 5.0) < 0.05 and after.max() < 5.3  # holds 5 m/s, no large overshoot
    assert 0.5 < comp.bias[0] < 1.5


def test_on_the_nominal_vehicle_the_bias_stays_near_zero():
    comp = ShortfallCompensator(0.6, 1.6, gain_1_s=0.5, bias_max_m_s=2.0)
    v = fly_step(lag_vehicle(), comp)
    assert abs(comp.bias[0]) < 0.02
    ref = fly_step(lag_vehicle(), None)
    assert np.abs(v - ref).max() < 0.03  # the same response as without it


def test_bias_is_bounded_and_holds_while_clamped():
    comp = ShortfallCompensator(0.6, 1.6, gain_1_s=5.0, bias_max_m_s=1.0)
    t = 0.0
    for _ in range(400):  # a vehicle that never moves
        comp.command(t, 5.0, 0.0, 0.0, 0.0)
        t += DT
    assert math.hypot(*comp.bias) == pytest.approx(1.0)
    b = comp.bias
    comp.command(t, 5.0, 0.0, 0.0, 0.0, clamped=True)
    assert comp.bias == b


def test_a_gap_in_the_set_points_restarts_the_nominal_response():
    comp = ShortfallCompensator(0.6, 1.6, gain_1_s=0.5, bias_max_m_s=2.0)
    comp.command(0.0, 5.0, 0.0, 0.0, 0.0)
    comp.command(0.05, 5.0, 0.0, 0.0, 0.0)
    comp.command(3.0, 5.0, 0.0, 2.0, 0.0)  # 2.95 s later (the vehicle held meanwhile)
    assert comp.nom == (2.0, 0.0)


def test_gain_zero_is_the_plain_rule():
    comp = ShortfallCompensator(0.6, 1.6, gain_1_s=0.0, bias_max_m_s=2.0)
    assert comp.command(0.0, 3.0, -1.0, 0.0, 0.0) == (3.0, -1.0)


# ---------------------------------------------------------------------------- the set-point's base velocity
def _fly_px4_mock(seed, ideal=False, duration_s=40.0, **bridge):
    """configs/px4-sitl.yaml's bridge on three mock PX4 vehicles in memory (calibrated: with PX4 SIH's cruise
    wobble; or ideal), from crossing take-off spots: the summary, and the formation's logged errors (columns
    follower 2 dx, dy, zx, zy, then follower 3's)."""
    summary, t, _, E = _fly_px4_mock_track(seed, ideal, duration_s, **bridge)
    return summary, t, E


def _fly_px4_mock_track(seed, ideal=False, duration_s=40.0, **bridge):
    """:func:`_fly_px4_mock`, with the logged positions (time, vehicle, n/e) before the errors."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from mavswarm.config import load_scenario
    from test_bridge import in_memory, read_formation

    sc = load_scenario(Path(__file__).resolve().parents[1] / "configs" / "px4-sitl.yaml")
    sc = dataclasses.replace(sc, bridge=dataclasses.replace(sc.bridge, **bridge))
    with tempfile.TemporaryDirectory() as d:
        _, _, bridge, tlog = in_memory("px4", sc, Path(d), ideal=ideal, seed=seed,
                                       homes_ned_m=[(0, 0, 0), (-6, -2, 0), (-2, -7, 0)])
        bridge.setup()
        summary = bridge.run(duration_s)
        tlog.close()
        t, P, _, E = read_formation(Path(d) / "ticks.csv")
    return summary, t, P, E.reshape(len(E), -1)


def test_a_reference_base_lets_the_autopilot_reject_its_own_wobble():
    """PX4 SIH wobbles ±0.18 m/s in cruise (true motion). ``v + T·u`` on the measured velocity hands the wobble
    back to the autopilot as its set-point; a base that integrates the law's acceleration and follows the
    measurement over 2 s does not, and the spacing errors late in the formation shrink."""
    sd = {}
    for base in (0.0, 2.0):
        runs = [_fly_px4_mock(seed, velocity_base_s=base) for seed in (0, 1)]
        assert all(s.outcome != "aborted" and not s.outcome.startswith("aborted") for s, _, _ in runs)
        sd[base] = np.mean([E[t >= 20.0][:, [0, 1, 4, 5]].std() for _, t, E in runs])
    assert sd[2.0] < 0.85 * sd[0.0], sd


def test_on_a_vehicle_without_wobble_the_base_changes_little():
    """The ideal vehicle flies the nominal lag (T = its 0.6 s, its full gain, no bias): the base stays on the
    measured velocity and the formation flies as with ``v + T·u`` (the logged errors within 2 % of the
    initial error)."""
    nominal = dict(velocity_time_constant_s=0.6, velocity_gain=1.0, shortfall_gain_1_s=0.0)
    _, t0, E0 = _fly_px4_mock(0, ideal=True, velocity_base_s=0.0, **nominal)
    _, t1, E1 = _fly_px4_mock(0, ideal=True, velocity_base_s=2.0, **nominal)
    n = min(len(E0), len(E1))
    rel = np.sqrt(((E1[:n] - E0[:n]) ** 2).sum(axis=1).mean()) / np.linalg.norm(E0[0])
    assert rel < 0.02, rel
