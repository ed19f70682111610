"""The mock's calibrated response against the recorded real autopilots (bench/probe.py's manoeuvre).

The reference of each personality is its recorded SITL trace in tests/data
(re-analysed by the probe's own analysis), or issue 13's table until one is
recorded.  Every figure within 15 % (ArduPilot) / 20 % (PX4), noise within a
factor of 1.5.
"""

from __future__ import annotations

import importlib.util
import math
import random
import statistics
import sys
from pathlib import Path

import pytest

from sitl_mock import ConfigError, Fleet, MockConfig, VirtualClock
from sitl_mock.dynamics import IDEAL
from sitl_mock.noise import GaussMarkov3

_spec = importlib.util.spec_from_file_location("probe", Path(__file__).resolve().parents[1] / "bench" / "probe.py")
probe = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("probe", probe)
_spec.loader.exec_module(probe)


@pytest.fixture(scope="module", params=["ardupilot", "px4"])
def flown(request):
    personality = request.param
    got, rows = probe.probe(f"mock:{personality}", seed=1)
    assert got == personality
    return personality, probe.analyse(rows), probe.reference(personality)


def test_step_response_within_tolerance_of_the_recorded_autopilot(flown):
    personality, measured, ref = flown
    verdict = probe.compare(measured, ref, personality)
    failed = {k: (measured.get(k), ref.get(k)) for k, ok in verdict.items() if ok is False}
    assert not failed, f"{personality} outside tolerance of {ref['source']}: {failed}"
    # every figure the reference has was compared (none silently skipped)
    assert {"t50_s", "t90_s", "held_mean_m_s", "held_sd_m_s", "stop_s"} <= set(verdict)
    assert all(verdict[k] is True for k in ("t50_s", "t90_s", "held_mean_m_s", "stop_s"))


def test_the_personalities_move_differently(flown):
    """PX4 falls short and creeps (90 % only after seconds, slow stop); ArduPilot ramps and holds."""
    personality, m, _ = flown
    if personality == "px4":
        assert m["t50_s"] < 1.0 and m["t90_s"] > 6.0 and m["held_mean_m_s"] < 4.6
        assert m["stop_s"] is None or m["stop_s"] > 8.0
    else:
        assert 1.1 < m["t50_s"] < 1.6 and m["t90_s"] < 2.8 and abs(m["held_mean_m_s"] - 5.0) < 0.08
        assert m["stop_s"] < 3.0


def test_ideal_vehicle_is_the_old_kind_response():
    """MockConfig(ideal=True): first-order lag 0.6 s, 1.6 m/s², no shortfall, no noise, on both personalities."""
    for personality in ("ardupilot", "px4"):
        _, rows = probe.probe(f"mock:{personality}", ideal=True)
        m = probe.analyse(rows)
        assert m["t50_s"] == pytest.approx(1.55, abs=0.1) and m["t90_s"] == pytest.approx(2.9, abs=0.1)
        assert m["held_mean_m_s"] == pytest.approx(5.0, abs=1e-3) and m["held_sd_m_s"] < 1e-3
        assert m["stop_s"] == pytest.approx(3.2, abs=0.15)


def test_each_effect_switches_off_alone():
    """PX4 with the full fast loop holds 5 m/s; without noise the held speed has no spread."""
    clock = VirtualClock()
    f = Fleet(1, "px4", clock=clock, config=MockConfig(xy_fast_gain=1.0, velocity_noise_m_s=0.0))
    v = f.vehicles[0]
    assert v.cfg.xy_fast_gain == 1.0 and v.cfg.velocity_tau_s == probe_calibrated("px4")["velocity_tau_s"]
    assert v.response.cfg is v.cfg
    # the response step alone: 5 m/s held after 6 s with the integrator off
    vn = 0.0
    for _ in range(300):
        dvn, _, _ = v.response.step(5.0, 0.0, 0.0, vn, 0.0, 0.0, 0.02)
        vn += dvn
    assert vn == pytest.approx(5.0, abs=1e-6)
    # with the calibrated integrator: short of it
    g = Fleet(1, "px4", clock=VirtualClock()).vehicles[0]
    vn = 0.0
    for _ in range(250):
        dvn, _, _ = g.response.step(5.0, 0.0, 0.0, vn, 0.0, 0.0, 0.02)
        vn += dvn
    assert 3.5 < vn < 4.7


def probe_calibrated(personality):
    from sitl_mock import ardupilot, px4
    return (px4 if personality == "px4" else ardupilot).CALIBRATED


def test_explicit_fields_win_over_the_calibration_and_ideal():
    cfg = MockConfig(ideal=True, velocity_tau_s=0.3)
    v = Fleet(1, "ardupilot", clock=VirtualClock(), config=cfg).vehicles[0]
    assert v.cfg.velocity_tau_s == 0.3 and v.cfg.accel_max_m_s2 == IDEAL["accel_max_m_s2"]
    assert cfg.velocity_tau_s == 0.3 and cfg.accel_max_m_s2 is None  # the given config is not changed
    w = Fleet(1, "ardupilot", clock=VirtualClock()).vehicles[0]
    assert w.cfg.velocity_tau_s == probe_calibrated("ardupilot")["velocity_tau_s"]
    assert w.get_param("MOCK_VEL_TAU") == pytest.approx(w.cfg.velocity_tau_s)


@pytest.mark.parametrize("bad", [{"xy_fast_gain": 1.6}, {"xy_fast_gain": 0}, {"xy_creep_tau_s": -1},
                                 {"velocity_noise_tau_s": -0.1}, {"ideal": "yes"}, {"velocity_tau_z_s": math.nan},
                                 {"velocity_wobble": -0.01}, {"velocity_delay_s": -0.2},
                                 {"velocity_wobble_onset_m_s": -1.0}, {"xy_catchup_p_1_s": -0.1},
                                 {"xy_catchup_i_1_s2": math.inf}])
def test_bad_response_settings_are_refused(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        MockConfig(**bad)


def test_gauss_markov_noise_has_its_sd_and_correlation_time():
    gm = GaussMarkov3(random.Random(3), sd=0.2, tau_s=0.5, sd_d_factor=1.5)
    dt = 0.05
    xs = [gm.sample(k * dt) for k in range(40000)]
    n = [x[0] for x in xs]
    d = [x[2] for x in xs]
    assert statistics.pstdev(n) == pytest.approx(0.2, rel=0.08)
    assert statistics.pstdev(d) == pytest.approx(0.3, rel=0.08)
    # lag-one autocorrelation = exp(-dt / tau)
    mu = statistics.fmean(n)
    num = sum((a - mu) * (b - mu) for a, b in zip(n, n[1:]))
    den = sum((a - mu) ** 2 for a in n)
    assert num / den == pytest.approx(math.exp(-dt / 0.5), abs=0.01)
    # two messages at the same instant report the same estimate
    assert gm.sample(40000 * dt) == gm.sample(40000 * dt)
    assert GaussMarkov3(random.Random(1), 0.0, 1.0).sample(1.0) == (0.0, 0.0, 0.0)


def test_noise_is_seeded_and_only_in_the_telemetry():
    def run(seed):
        _, rows = probe.probe("mock:ardupilot", seed=seed)
        return [r[2] for r in rows[-200:]]
    a, b, c = run(5), run(5), run(6)
    assert a == b and a != c
    # the vehicle itself flies the truth: with noise off its telemetry is smooth
    _, rows = probe.probe("mock:ardupilot", ideal=True)
    held = [r[2] for r in rows if 6.0 <= r[0] <= 10.0]
    assert max(held) - min(held) < 5e-3  # the lag's tail only (the noise alone spans ~0.08)


def test_probe_reads_back_what_it_writes(tmp_path):
    _, rows = probe.probe("mock:px4", seed=2)
    p = tmp_path / "t.csv"
    with open(p, "w", newline="") as fh:
        probe.write_csv(rows, fh, "recorded by a test\nsecond line")
    back = probe.read_csv(p)
    assert len(back) == len(rows)
    m1, m2 = probe.analyse(rows), probe.analyse(back)
    for k in ("t50_s", "t90_s", "held_mean_m_s"):
        assert m1[k] == pytest.approx(m2[k], abs=0.01)  # t is rounded to 1 ms in the file
    assert p.read_text().startswith("# recorded by a test\n# second line\nt_s,")


# ---------------------------------------------------------------------------- cruise wobble (true motion)
REPO = Path(__file__).resolve().parents[1]


def _cruise_wobble(vel):
    """(sd, sd of 1-s means) of a velocity trace (rows of vn, ve at 20 Hz) about its mean: the median axis."""
    import numpy as np

    d = np.asarray(vel, float) - np.mean(vel, axis=0)
    c = np.cumsum(np.vstack([np.zeros((1, 2)), d]), axis=0)
    means = (c[20:] - c[:-20]) / 20.0
    return float(np.median(d.std(axis=0))), float(np.median(means.std(axis=0)))


def _recorded_cruise():
    import csv

    with open(REPO / "tests" / "data" / "px4-cruise-leader.csv") as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    draws = sorted({r["draw"] for r in rows})
    return [_cruise_wobble([(float(r["vn_m_s"]), float(r["ve_m_s"])) for r in rows if r["draw"] == d]) for d in draws]


def _mock_cruise(personality, config, seed, mock_config=None):
    """The leader's velocity over the last 10 s of the run-up of `mavswarm fly config` on the mock (in memory),
    as the recorded one was logged on PX4 SITL; and its true positions."""
    import csv
    import tempfile

    from mavswarm.bridge import Bridge
    from mavswarm.clock import VirtualClock as BridgeClock
    from mavswarm.config import load_scenario
    from mavswarm.vehicle import MemoryTransport, Vehicle

    fleet = Fleet(count=3, personality=personality, clock=VirtualClock(), config=mock_config, seed=seed)
    clock = BridgeClock()
    truth = []

    def step(dt_s):
        fleet.step(dt_s)
        truth.append((clock.now(), *fleet.vehicles[0].position_ned_m[:2]))

    clock.on_advance(step)
    vs = [Vehicle(n, MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1)
          for i, n in enumerate(("leader", "follower2", "follower3"))]
    with tempfile.TemporaryDirectory() as d:
        bridge = Bridge(load_scenario(REPO / "configs" / config), vs, clock, log_dir=Path(d))
        bridge.setup()
        bridge.run(0.5)
        rows = [r for r in csv.DictReader(open(Path(d) / "ticks.csv")) if r["phase"] == "runup"][-200:]
    t0, t1 = float(rows[0]["t_s"]), float(rows[-1]["t_s"])
    vel = [(float(r["leader_vn_m_s"]), float(r["leader_ve_m_s"])) for r in rows]
    return vel, [p for p in truth if p[0] >= t0 - 1e-9 and p[0] <= t1 + 1e-9]


def test_px4_wobbles_in_cruise_like_the_recorded_leader():
    """PX4 SIH at the paper's (5, 5) m/s wobbles ±0.18 m/s (tilt 35 ± 4°) with a constant set-point: the
    recorded leader of four real draws, against the mock's leader flown by the same bridge and config."""
    rec = _recorded_cruise()
    rec_sd, rec_mean_sd = statistics.median(r[0] for r in rec), statistics.median(r[1] for r in rec)
    assert 0.12 < rec_sd < 0.25  # the recording is what this test says it is
    got = [_cruise_wobble(_mock_cruise("px4", "px4-sitl.yaml", seed)[0]) for seed in range(4)]
    sd, mean_sd = statistics.median(g[0] for g in got), statistics.median(g[1] for g in got)
    assert sd == pytest.approx(rec_sd, rel=0.25), (got, rec)
    assert mean_sd == pytest.approx(rec_mean_sd, rel=0.25), (got, rec)


def test_the_wobble_is_true_motion_and_absent_on_ardupilot():
    import numpy as np

    # telemetry noise off: the truth itself wobbles (0.5-s differences of the true position)
    _, truth = _mock_cruise("px4", "px4-sitl.yaml", 1, MockConfig(velocity_noise_m_s=0.0, gps_noise_m=0.0))
    p = np.array(truth)
    k = np.searchsorted(p[:, 0], p[:, 0] + 0.5)
    ok = k < len(p)
    v = (p[k[ok], 1:] - p[ok, 1:]) / (p[k[ok], 0] - p[ok, 0])[:, None]
    assert v.std(axis=0).min() > 0.08
    # ... and without the wobble (and the estimate's drift, which its loop flies: see below) it does not
    _, truth = _mock_cruise("px4", "px4-sitl.yaml", 1, MockConfig(velocity_noise_m_s=0.0, gps_noise_m=0.0,
                                                                   velocity_wobble=0.0, velocity_bias_m_s=0.0))
    p = np.array(truth)
    v = (p[k[ok], 1:] - p[ok, 1:]) / (p[k[ok], 0] - p[ok, 0])[:, None]
    assert v.std(axis=0).max() < 0.03
    # ArduCopter SITL holds 5.02 ± 0.016 m/s: its personality does not wobble
    vel, _ = _mock_cruise("ardupilot", "ardupilot-sitl.yaml", 1)
    assert _cruise_wobble(vel)[0] < 0.03


# ---------------------------------------------------------------------------- the velocity estimate's drift
def _track_drift(t, pos, vel, window_s=5.0):
    """How far a velocity estimate drifts from its own position track: the sd (RMS over the two axes) of the
    difference between the velocity's mean over ``window_s`` and the position's change over it, divided by it."""
    import numpy as np

    t, pos, vel = (np.asarray(x, float) for x in (t, pos, vel))
    w = int(round(window_s / np.median(np.diff(t))))
    moved = np.concatenate([np.zeros((1, 2)), np.cumsum((vel[1:] + vel[:-1]) / 2 * np.diff(t)[:, None], axis=0)])
    d = ((moved[w:] - moved[:-w]) - (pos[w:] - pos[:-w])) / (t[w:] - t[:-w])[:, None]
    return float(np.sqrt((d.std(axis=0) ** 2).mean()))


def _recorded_drift():
    import csv

    with open(REPO / "tests" / "data" / "px4-velocity-track.csv") as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    out = []
    for key in sorted({(r["draw"], r["vehicle"]) for r in rows}):
        tr = [r for r in rows if (r["draw"], r["vehicle"]) == key]
        out.append(_track_drift([float(r["t_s"]) for r in tr], [(float(r["n_m"]), float(r["e_m"])) for r in tr],
                                [(float(r["vn_m_s"]), float(r["ve_m_s"])) for r in tr]))
    return out


def _mock_drift(personality, config, seed):
    """The drift of the leader's and follower 2's reported velocity from their reported positions over the last
    40 s of 60 s of `mavswarm fly config`'s formation on the mock (in memory), as the recording was made."""
    import dataclasses
    import tempfile

    from mavswarm.config import load_scenario
    from test_bridge import in_memory

    sc = load_scenario(REPO / "configs" / config)
    sc = dataclasses.replace(sc, bridge=dataclasses.replace(sc.bridge, velocity_fusion_s=0.0))
    with tempfile.TemporaryDirectory() as d:
        _, _, bridge, tlog = in_memory(personality, sc, Path(d), seed=seed)
        bridge.setup()
        bridge.run(60.0)
        tlog.close()
        import csv

        rows = [r for r in csv.DictReader(open(Path(d) / "ticks.csv")) if r["phase"] == "formation"]
    t_end = float(rows[-1]["t_s"])
    rows = [r for r in rows if float(r["t_s"]) >= t_end - 40.0]
    t = [float(r["t_s"]) for r in rows]
    return [_track_drift(t, [(float(r[f"{n}_n_m"]), float(r[f"{n}_e_m"])) for r in rows],
                         [(float(r[f"{n}_vn_m_s"]), float(r[f"{n}_ve_m_s"])) for r in rows])
            for n in ("leader", "follower2")]


def test_px4_velocity_estimate_drifts_from_its_position_track_like_the_recording():
    """PX4 SIH's EKF2 velocity drifts from its own position track (0.1-0.3 m/s over 5-s windows; its positions
    agree with the GPS fixes): the recorded formation flights against the mock's, flown by the same bridge
    and config; ArduCopter's estimates agree with their positions (its personality: no drift)."""
    rec = statistics.median(_recorded_drift())
    assert 0.12 < rec < 0.3  # the recording is what this test says it is
    got = statistics.median(x for seed in (0, 1) for x in _mock_drift("px4", "px4-sitl.yaml", seed))
    assert got == pytest.approx(rec, rel=0.3), (got, rec)
    assert max(_mock_drift("ardupilot", "ardupilot-sitl.yaml", 0)) < 0.03
