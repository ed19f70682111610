"""The velocity the law uses: consistent with each vehicle's position track (mavswarm/bridge/estimate.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mavswarm.bridge.estimate import VelocityFusion

DT = 0.05  # the bridge's 20 Hz tick


def _track(seconds=120.0, bias_sd=0.25, bias_tau_s=3.0, pos_noise_m=0.02, seed=0):
    """One vehicle in cruise: true velocity (5, 5) m/s plus a 0.5-Hz wobble (true motion, so in the positions
    too); the reported velocity drifts from it by a Gauss-Markov bias (PX4 SIH's EKF2), the reported
    position is the truth plus white noise. Exact integration of the truth."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds / DT)) * DT
    w = 2 * math.pi * 0.5
    v_true = np.stack([5.0 + 0.2 * np.sin(w * t), 5.0 + 0.2 * np.cos(1.3 * w * t)], axis=1)
    p_true = np.stack([5.0 * t - 0.2 / w * (np.cos(w * t) - 1.0), 5.0 * t + 0.2 / (1.3 * w) * np.sin(1.3 * w * t)],
                      axis=1)
    r = math.exp(-DT / bias_tau_s)
    b = np.zeros((len(t), 2))
    b[0] = rng.normal(0.0, bias_sd, 2)
    for k in range(1, len(t)):
        b[k] = r * b[k - 1] + math.sqrt(1 - r * r) * rng.normal(0.0, bias_sd, 2)
    return t, p_true + rng.normal(0.0, pos_noise_m, (len(t), 2)), v_true + b, v_true


def _fuse(t, p, v, tau_s):
    f = VelocityFusion(1, tau_s)
    return np.array([f.update(tk, pk[None, :], vk[None, :])[0] for tk, pk, vk in zip(t, p, v)])


def test_a_drifting_velocity_estimate_is_pulled_onto_the_position_track():
    """PX4 SIH's reported velocity drifts 0.1-0.3 m/s from its position track over seconds; fused with the
    positions at the PX4 profile's 0.5 s, the error against the true velocity falls to well under half,
    while the wobble (true motion, in both) is kept."""
    t, p, v, v_true = _track()
    fused = _fuse(t, p, v, 0.5)
    late = t > 10.0

    def means_5s(x):  # what the law's spacing terms balance: the slow part
        c = np.cumsum(np.vstack([np.zeros((1, 2)), x[late]]), axis=0)
        return (c[100:] - c[:-100]) / 100

    raw_err, err = (v - v_true)[late].std(), (fused - v_true)[late].std()
    assert means_5s(v - v_true).std() > 0.15  # the drift this is about
    assert means_5s(fused - v_true).std() < 0.35 * means_5s(v - v_true).std()
    # the bias's fast part (a Gauss-Markov process is rough) stays: above 1/0.5 s the reported velocity rules
    assert err < 0.65 * raw_err, (err, raw_err)
    # the 0.5-Hz wobble survives: the fused velocity still follows the true one's swings
    wob = v_true[late] - v_true[late].mean(axis=0)
    kept = ((fused[late] - fused[late].mean(axis=0)) * wob).sum() / (wob * wob).sum()
    assert 0.8 < kept < 1.2, kept


def test_a_consistent_track_comes_out_unchanged():
    """ArduCopter SITL's velocity agrees with its positions to 0.01 m/s: the filter must not change it
    (an accelerating track included)."""
    t = np.arange(400) * DT
    a = np.array([0.8, -0.5])
    v = np.stack([2.0 + a[0] * t, -1.0 + a[1] * t], axis=1)
    p = np.stack([2.0 * t + a[0] * t * t / 2, -1.0 * t + a[1] * t * t / 2], axis=1)
    fused = _fuse(t, p, v, 0.5)
    assert np.abs(fused - v).max() < 0.01


def test_a_gap_restarts_the_filter_and_a_lost_sample_passes_through():
    f = VelocityFusion(2, 0.5)
    p = np.array([[0.0, 0.0], [10.0, 0.0]])
    v = np.array([[1.0, 0.0], [0.0, 1.0]])
    for k in range(40):  # the first vehicle's reported velocity is 1 m/s off its (still) position: a bias
        f.update(k * DT, p, v)
    assert f.bias[0, 0] < -0.5
    out = f.update(40 * DT + 2.0, p, v)  # 2 s later: restarted at the reported state
    assert np.array_equal(out, v) and not f.bias.any()
    bad = p.copy()
    bad[1] = np.nan  # one vehicle's sample lost: its reported velocity, the other's filter runs on
    f.update(40 * DT + 2.0 + DT, p, v)
    out = f.update(40 * DT + 2.0 + 2 * DT, bad, v)
    assert np.array_equal(out[1], v[1]) and f.bias[0, 0] < 0.0


@pytest.mark.parametrize("tau_s, every", [(0.1, 2), (0.05, 2), (0.1, 5), (0.02, 1)])
def test_the_filter_is_stable_for_any_time_constant_and_tick(tau_s, every):
    """A time constant at or below the tick (0.1 s at 10 Hz, 0.05 s at 10 Hz, 0.1 s at 4 Hz, 0.02 s at 20 Hz):
    the filter then follows the positions' rate, noisy but bounded, and still removes the drift (the
    small-step gains 2ω·dt, ω²·dt made it diverge past ω·dt = 1: 1e79 m/s on the recorded track at 10 Hz)."""
    t, p, v, v_true = _track(pos_noise_m=0.01)
    t, p, v, v_true = t[::every], p[::every], v[::every], v_true[::every]
    fused = _fuse(t, p, v, tau_s)
    late = t > 10.0
    assert np.isfinite(fused).all()
    dt = DT * every
    # differencing white position noise: about sqrt(2)·0.01/dt m/s at the tick, far less averaged
    assert (fused - v_true)[late].std() < 0.3, (fused - v_true)[late].std()
    w = int(round(5.0 / dt))

    def means_5s(x):
        c = np.cumsum(np.vstack([np.zeros((1, 2)), x[late]]), axis=0)
        return (c[w:] - c[:-w]) / w

    assert means_5s(fused - v_true).std() < 0.2 * means_5s(v - v_true).std()


def _recorded_tracks():
    import csv

    path = Path(__file__).parent / "data" / "px4-velocity-track.csv"
    with open(path) as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    for key in sorted({(r["draw"], r["vehicle"]) for r in rows}):
        tr = [r for r in rows if (r["draw"], r["vehicle"]) == key]
        yield (np.array([float(r["t_s"]) for r in tr]), np.array([(float(r["n_m"]), float(r["e_m"])) for r in tr]),
               np.array([(float(r["vn_m_s"]), float(r["ve_m_s"])) for r in tr]))


def test_the_px4_profiles_fusion_time_is_the_recorded_trade():
    """configs/px4-sitl.yaml's ``velocity_fusion_s`` against the recorded PX4 SIH tracks (10 Hz, as the bridge
    logged them): it takes out more than 80 % of EKF2's drift from the position track for less than 20 % more
    tick-to-tick noise; twice the time (the previous profile's 0.5 s) leaves more than a fifth of the drift."""
    from mavswarm.config import load_scenario
    from test_mock_response import _track_drift

    tau = load_scenario(Path(__file__).parents[1] / "configs" / "px4-sitl.yaml").bridge.velocity_fusion_s

    def figures(tau_s):
        drift, noise = [], []
        for t, p, v in _recorded_tracks():
            f = _fuse(t, p, v, tau_s) if tau_s > 0 else v
            drift.append(_track_drift(t, p, f))
            noise.append(np.sqrt((np.diff(f, axis=0).std(axis=0) ** 2).mean() / 2))
        return np.mean(drift), np.mean(noise)

    raw_drift, raw_noise = figures(0.0)
    drift, noise = figures(tau)
    assert raw_drift > 0.12  # the drift this is about (0.15 m/s)
    assert drift < 0.2 * raw_drift and noise < 1.2 * raw_noise, (drift, noise, raw_drift, raw_noise)
    assert figures(2 * tau)[0] > 0.2 * raw_drift


def test_time_constant_must_be_positive():
    with pytest.raises(ValueError, match="time_constant_s"):
        VelocityFusion(3, 0.0)


# ---------------------------------------------------------------------------- in the bridge, on the PX4 mock
def _slow_sd(t, E, cols, window_s=5.0, after_s=20.0):
    """sd of the 5-s means of some logged error columns late in the formation (20 Hz rows)."""
    x = E[t >= after_s][:, cols]
    w = int(window_s * 20)
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    return float(((c[w:] - c[:-w]) / w).std())


def test_on_the_px4_mock_the_fused_velocity_removes_the_slow_spacing_errors():
    """The mock's PX4 flies its drifting velocity estimate (calibrated to the recorded flights,
    tests/test_mock_response.py): with the velocities as reported, the law balances the drift with standing
    spacing errors; on the position-consistent velocity their slow part (5-s means) falls by more than a
    third, and the errors as a whole shrink."""
    from test_bridge_setpoint import _fly_px4_mock

    sd = {}
    for fuse in (0.0, 0.5):
        runs = [_fly_px4_mock(seed, duration_s=60.0, velocity_fusion_s=fuse, leader_velocity_gain=0.0)
                for seed in (0, 1)]
        assert all(not s.outcome.startswith("aborted") for s, _, _ in runs)
        sd[fuse] = (np.mean([_slow_sd(t, E, [0, 1, 4, 5]) for _, t, E in runs]),
                    np.mean([E[t >= 20.0][:, [0, 1, 4, 5]].std() for _, t, E in runs]))
    assert sd[0.5][0] < 0.65 * sd[0.0][0], sd
    assert sd[0.5][1] < 0.9 * sd[0.0][1], sd


def test_the_leader_held_at_its_target_velocity_in_the_formation_only():
    """``leader_velocity_gain``: the leader's set-point v̄ + k·(v̄ − v) holds its true velocity (the 5-s rate
    of its positions) nearer v̄ than v̄ alone does, against the drift its own loop flies; the run-up, where
    the settle rule measures what a constant set-point leaves, is flown without it (the same band)."""
    from test_bridge_setpoint import _fly_px4_mock_track

    dev, bands = {}, {}
    for gain in (0.0, 1.0):
        devs = []
        for seed in (0, 1):
            s, t, P, _ = _fly_px4_mock_track(seed, duration_s=60.0, leader_velocity_gain=gain)
            bands[(gain, seed)] = s.settle_tolerance_m
            p, tt = P[t >= 10.0, 0], t[t >= 10.0]
            v5 = (p[100:] - p[:-100]) / (tt[100:] - tt[:-100])[:, None]
            devs.append(float((v5 - 5.0).std()))
        dev[gain] = np.mean(devs)
    assert dev[1.0] < 0.8 * dev[0.0], dev
    assert bands[(0.0, 0)] == bands[(1.0, 0)] and bands[(0.0, 1)] == bands[(1.0, 1)]


def test_set_points_less_the_drift_let_the_vehicles_fly_what_the_bridge_asks():
    """``drift_feedforward``: PX4 holds its velocity *estimate* on the set-point, so it truly flies the set-point
    plus the estimate's error, which the fused velocity measures (fused − reported). Set-points less that
    error: the followers' slow spacing errors (5-s means) and the leader's true 5-s velocity deviation from
    v̄ both fall by more than a quarter on the mock's drifting PX4 (by 45 % and 43 % as flown here)."""
    from test_bridge_setpoint import _fly_px4_mock_track

    slow, lead = {}, {}
    for ff in (0.0, 1.0):
        sl, ld = [], []
        for seed in (0, 1):
            s, t, P, E = _fly_px4_mock_track(seed, duration_s=60.0, drift_feedforward=ff)
            assert s.outcome == "converged", (ff, seed, s.outcome)
            sl.append(_slow_sd(t, E, [0, 1, 4, 5]))
            p, tt = P[t >= 10.0, 0], t[t >= 10.0]
            ld.append(float(((p[100:] - p[:-100]) / (tt[100:] - tt[:-100])[:, None] - 5.0).std()))
        slow[ff], lead[ff] = np.mean(sl), np.mean(ld)
    assert slow[1.0] < 0.75 * slow[0.0], slow
    assert lead[1.0] < 0.75 * lead[0.0], lead


def test_on_consistent_estimates_the_fusion_changes_nothing_that_matters():
    """The ideal vehicle's velocity agrees with its positions: fused (and its drift subtracted from the set-points)
    or not, the formation flies the same (the logged errors within 2 % of the initial error of each other)."""
    from test_bridge_setpoint import _fly_px4_mock

    nominal = dict(velocity_time_constant_s=0.6, velocity_gain=1.0, shortfall_gain_1_s=0.0, leader_velocity_gain=0.0)
    _, t0, E0 = _fly_px4_mock(0, ideal=True, velocity_fusion_s=0.0, **nominal)
    _, t1, E1 = _fly_px4_mock(0, ideal=True, velocity_fusion_s=0.5, drift_feedforward=1.0, **nominal)
    n = min(len(E0), len(E1))
    rel = np.sqrt(((E1[:n] - E0[:n]) ** 2).sum(axis=1).mean()) / np.linalg.norm(E0[0])
    assert rel < 0.02, rel


def test_on_a_drifting_estimate_the_vehicles_climb_and_the_leader_assembles_over_their_spots():
    """A loop that flies its drifting velocity estimate to a zero set-point drifts with it: PX4 SITL's
    take-off ended with two vehicles 0.91 m apart that had taken off 2.7 m apart, and the assembly refused
    to start. The bridge holds each take-off spot while climbing, and the leader's spot while the followers
    assemble (true positions of the mock's PX4: 0.5-2.4 m of drift without the hold)."""
    import tempfile
    from pathlib import Path

    from mavswarm.config import load_scenario
    from test_bridge import in_memory

    sc = load_scenario(Path(__file__).resolve().parents[1] / "configs" / "px4-sitl.yaml")
    for seed in (0, 2):
        with tempfile.TemporaryDirectory() as d:
            fleet, clock, bridge, tlog = in_memory("px4", sc, Path(d), seed=seed,
                                                   homes_ned_m=[(0, 0, 0), (-6, -2, 0), (-2, -7, 0)])
            spots = [np.array(v.position_ned_m[:2]) for v in fleet.vehicles]
            bridge.setup()
            top = [np.array(v.position_ned_m[:2]) for v in fleet.vehicles]
            assert max(np.hypot(*(a - b)) for a, b in zip(spots, top)) < 0.6
            lead = []
            clock.on_advance(lambda _dt: lead.append((clock.now(), *fleet.vehicles[0].position_ned_m[:2])))
            summary = bridge.run(0.05)  # the assembly, the run-up, one tick of formation
            tlog.close()
        assert summary.outcome in ("converged", "not converged"), summary.outcome
        [t_assembled] = [t for t, e in summary.events if e.startswith("assembled at hover")]
        track = np.array([p[1:] for p in lead if p[0] <= t_assembled])
        assert len(track) > 100  # the followers took a while to join
        assert np.hypot(*(track - track[0]).T).max() < 0.6
