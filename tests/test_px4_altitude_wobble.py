"""PX4 SIH's reported altitude wobble, and the mock's PX4 personality flying it in closed loop (issue 20).

PX4 SIH's GLOBAL_POSITION_INT.relative_alt steps off the vehicle's altitude by 1.0-2.5 m for 0.1-0.5 s at a
time, up or down, about once a second, while LOCAL_POSITION_NED z stays smooth (tests/data/step-px4.csv
holds both). The bridge holds its altitude on relative_alt, so in a formation it chases the steps: the
recorded formations (tests/data/formation-px4-*.csv, the bridge's ticks at 10 Hz) show a wobble of
0.42-0.51 m sd about a 2-s running mean with a correlation time of 0.13-0.23 s, and between the steps the
vehicles climb and sink at 0.27-0.43 m/s sd. The mock's PX4 personality before this reported 0.035 m
(a smooth Gauss-Markov error, 1.5 x 0.035 m sd on the down axis) and flew the minimum separation 1.2 m
larger than PX4 SIH did.

The measure, the same on the recording and on the mock: the altitude at 10 Hz minus its centred 2-s running
mean (21 samples); its sd; its correlation time -0.1 s / ln(rho1), rho1 the residual's lag-one (0.1 s)
autocorrelation; the steps per second (|change| > 0.5 m in 0.1 s); and the sd of the altitude's rate of
change between the steps (0.1-s differences of no step: the vehicle's own climb and sink, telemetry
noise included).
"""

from __future__ import annotations

import csv
import random
import statistics
from pathlib import Path

import numpy as np
import pytest

from sitl_mock import Fleet, MockConfig, px4
from sitl_mock import VirtualClock as MockClock
from sitl_mock.noise import AltitudeNoise

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
NAMES = ("leader", "follower2", "follower3")
DT_S = 0.1  # the recordings' sample interval (every 2nd tick of the bridge's 20 Hz)
STEP_M = 0.5  # a change this large in 0.1 s is a step, not motion


def wobble(alt_m) -> dict:
    """The altitude wobble of one 10-Hz trace (see the module's docstring)."""
    a = np.asarray(alt_m, float)
    r = a[10:-10] - np.convolve(a, np.ones(21) / 21, mode="valid")
    rho1 = float(np.corrcoef(r[:-1], r[1:])[0, 1])
    da = np.diff(a)
    step = np.abs(da) > STEP_M
    return {"sd_m": float(r.std()), "tau_s": -DT_S / float(np.log(rho1)),
            "steps_per_s": float(step.sum() / (len(a) * DT_S)), "rate_sd_m_s": float(da[~step].std() / DT_S)}


def _median(ws: list[dict]) -> dict:
    return {k: statistics.median(w[k] for w in ws) for k in ws[0]}


def _recorded() -> list[dict]:
    out = []
    for k in (0, 1):
        with open(DATA / f"formation-px4-{k}.csv") as fh:
            rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
        t = np.array([float(r["t_s"]) for r in rows])
        assert abs(float(np.diff(t).mean()) - DT_S) < 0.002  # every 2nd tick (taken as evenly spaced)
        out += [wobble([float(r[f"{n}_alt_m"]) for r in rows]) for n in NAMES]
    return out


def _campaign_spots(draws: int) -> list:
    """The take-off spots of bench/sitl.py --seed 1, draws 0.. (the recorded formations are draws 0 and 1)."""
    from mavswarm.takeoff import draw_spots

    rng = np.random.default_rng(1)
    return [draw_spots(rng, 3, 16.0, 2.5) for _ in range(draws)]


@pytest.fixture
def fly_px4_formation(monkeypatch):
    """``fly(homes, seed)``: `mavswarm fly configs/px4-sitl.yaml --duration 60` dry-run on the mock's PX4
    personality from the take-off spots ``homes``, without the delay shim (as bench/predict.py flies a
    campaign's draw): the summary and each vehicle's relative_alt at every tick of the formation, as the
    bridge had it."""
    from mavswarm import dryrun
    from mavswarm.config import load_scenario

    record = dryrun._World._record

    def with_altitudes(self, t, pos, err):
        record(self, t, pos, err)
        self.trajectory.setdefault("alt", []).append([v.state.relative_alt_m for v in self.bridge.vehicles])

    monkeypatch.setattr(dryrun._World, "_record", with_altitudes)
    sc = load_scenario(REPO / "configs" / "px4-sitl.yaml")

    def fly(homes, seed: int) -> tuple[dict, np.ndarray]:
        r = dryrun.dry_run(sc, seed=seed, duration_s=60.0, runup_s=sc.bridge.runup_s, personality="px4",
                           shim_mode="none", homes_ned_m=[(n, e, 0.0) for n, e in homes],
                           link_model_figures=False, record=True)
        assert r.trajectory is not None and "alt" in r.trajectory, r.summary["outcome"]
        return r.summary, np.asarray(r.trajectory["alt"], float)

    return fly


def test_the_recorded_px4_formations_wobble_in_altitude():
    """What the personality is held to (the figures docs/sitl-mock.md quotes)."""
    rec = _recorded()
    for w in rec:
        assert 0.35 < w["sd_m"] < 0.6 and 0.09 < w["tau_s"] < 0.25, w
        assert 0.6 < w["steps_per_s"] < 1.6 and 0.2 < w["rate_sd_m_s"] < 0.5, w
    med = _median(rec)
    assert med["sd_m"] == pytest.approx(0.486, abs=0.005) and med["tau_s"] == pytest.approx(0.147, abs=0.005)


def test_px4_sih_s_steps_are_in_relative_alt_and_not_in_its_local_z():
    """tests/data/step-px4.csv (20 Hz, hover before the step): relative_alt minus -LOCAL_POSITION_NED.z steps
    by 1.0 m or more, never less (the mock's smallest step, altitude_noise_step_m), while the local z
    and vz change smoothly."""
    with open(DATA / "step-px4.csv") as fh:
        rows = [r for r in csv.DictReader(line for line in fh if not line.startswith("#")) if r["alt_m"]]
    off = np.array([float(r["alt_m"]) + float(r["d_m"]) for r in rows])
    d = np.array([float(r["d_m"]) for r in rows])
    vd = np.array([float(r["vd_m_s"]) for r in rows])
    steps = np.abs(np.diff(off))
    big = steps[steps > 0.3]
    assert len(big) > 30 and big.min() > 1.0 and 1.2 < big.mean() < 1.5, (len(big), big.min(), big.mean())
    assert np.abs(np.diff(d)).max() < 0.15 and np.abs(np.diff(vd)).max() < 0.2


def test_the_px4_personality_flies_the_recorded_altitude_wobble(fly_px4_formation):
    """The closed loop: the recorded formations' draws (their take-off spots, two seeds each) flown on the
    mock; per vehicle, the formation's 60 s at 10 Hz. The median wobble sd and correlation time within
    20 % of the recorded medians, the steps per second and the climb/sink between them within 25 %.
    As flown here: sd 0.496 against 0.486 m, tau 0.147 against 0.147 s, 1.18 against 1.19 steps/s,
    0.362 against 0.358 m/s. Without the steps (altitude_noise_m 0, the mock before): sd 0.036 m,
    tau 0.31 s, no steps."""
    spots = _campaign_spots(2)
    got, seps = [], []
    for k, homes in enumerate(spots):
        for seed in (k, k + 2):
            summary, alt = fly_px4_formation(homes, seed)
            assert summary["outcome"] == "converged", summary["outcome"]
            seps.append(summary["min_separation_m"])
            got += [wobble(alt[::2, i]) for i in range(3)]
    mock, rec = _median(got), _median(_recorded())
    assert mock["sd_m"] == pytest.approx(rec["sd_m"], rel=0.2), (mock, rec)
    assert mock["tau_s"] == pytest.approx(rec["tau_s"], rel=0.2), (mock, rec)
    assert mock["steps_per_s"] == pytest.approx(rec["steps_per_s"], rel=0.25), (mock, rec)
    assert mock["rate_sd_m_s"] == pytest.approx(rec["rate_sd_m_s"], rel=0.25), (mock, rec)
    # the steps do not trip the position-jump guard (relative_alt is not the position): all converged above;
    # the closest approaches 1.92-2.18 m (the recorded draws: 1.93 and 2.18 m; the mock before: 2.56-2.68)
    assert min(seps) < 2.3, seps


def _px4_vehicle(**cfg):
    clock = MockClock()
    f = Fleet(1, "px4", clock=clock, config=MockConfig(**cfg), seed=3)
    v = f.vehicles[0]
    v.armed, v.landed, v.pd = True, False, -10.0
    return f, v, clock


def _telemetry(f, v, clock, seconds=60.0):
    f.step(3.0)  # the estimator's position first
    out = []
    for _ in range(int(seconds / 0.05)):
        f.step(0.05)
        g = v._msg_global_position_int()
        loc = v._msg_local_position_ned()
        out.append((g.relative_alt * 1e-3, (g.alt - round(v.home.alt_m * 1000)) * 1e-3, g.vz * 1e-2, -loc.z, loc.vz))
    return np.array(out)


def test_the_steps_are_relative_alt_s_alone_and_draw_from_their_own_generator():
    """relative_alt steps; alt, LOCAL_POSITION_NED and the velocities are what they were without the steps,
    draw for draw (the steps have their own generator)."""
    f, v, clock = _px4_vehicle()
    with_steps = _telemetry(f, v, clock)
    f0, v0, clock0 = _px4_vehicle(altitude_noise_m=0.0)
    without = _telemetry(f0, v0, clock0)
    assert v.cfg.altitude_noise_m == px4.CALIBRATED["altitude_noise_m"] > 0.0
    np.testing.assert_array_equal(with_steps[:, 1:], without[:, 1:])
    err = with_steps[:, 0] - with_steps[:, 1]
    assert 0.4 < err.std() < 0.65 and np.abs(without[:, 0] - without[:, 1]).max() < 2e-3
    off = np.abs(err) > 0.5
    assert 0.05 < off.mean() < 0.3 and np.abs(err[off]).min() >= 0.999


def test_ardupilot_and_the_ideal_vehicle_have_no_steps():
    for personality, cfg in (("ardupilot", MockConfig()), ("px4", MockConfig(ideal=True))):
        v = Fleet(1, personality, clock=MockClock(), config=cfg).vehicles[0]
        assert v.cfg.altitude_noise_m == 0.0 and v.altitude_noise.sample(1.0) == 0.0


def test_the_step_process_has_the_sd_and_correlation_time_it_is_given():
    a = AltitudeNoise(random.Random(5), 0.5, 0.2, 1.0)
    t = np.arange(0.0, 4000.0, 0.05)
    x = np.array([a.sample(s) for s in t])
    assert x.std() == pytest.approx(0.5, rel=0.05)
    r = x - x.mean()
    rho = [float(np.mean(r[:-k] * r[k:]) / r.var()) for k in (1, 4)]
    assert rho == pytest.approx(list(np.exp(-np.array([1, 4]) * 0.05 / 0.2)), abs=0.03)
    assert np.abs(x[x != 0.0]).min() >= 1.0
    # sampled as often or as rarely: the same process (its switching times are drawn ahead)
    b = AltitudeNoise(random.Random(5), 0.5, 0.2, 1.0)
    assert [b.sample(s) for s in t[::7]] == list(x[::7])
    # step 0: a smooth Gauss-Markov error of that sd
    g = AltitudeNoise(random.Random(5), 0.5, 0.2, 0.0)
    y = np.array([g.sample(s) for s in t])
    assert y.std() == pytest.approx(0.5, rel=0.05)
    assert float(np.corrcoef(y[:-1], y[1:])[0, 1]) == pytest.approx(np.exp(-0.05 / 0.2), abs=0.02)
    with pytest.raises(ValueError, match="step_m"):
        AltitudeNoise(random.Random(5), 2.0, 0.2, 1.0)
