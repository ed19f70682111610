"""The calibrated personalities in closed loop (issue 20): `identify` on the mock against the identified real
autopilots, the recorded identify flight flown again on the mock, and PX4's cruise wobble against how the
recordings show it growing with speed.

The step response (tests/test_mock_response.py) is one manoeuvre; what a dry run predicts depends on how the
vehicle answers a stream of set-points. `mavswarm identify` on real ArduCopter SITL and PX4 SIH found a model
with 95 % intervals (tests/data/identify-*.fit.json); flown in memory on a virtual clock, the same excitation
on the mock's default personality must land inside them.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path

import numpy as np
import pytest

from mavswarm import vehicle_model as vm
from mavswarm.clock import VirtualClock
from mavswarm.identify import IdentifySettings, fit_recording, fly_excitation, read_recording
from mavswarm.vehicle import MemoryTransport, Vehicle
from sitl_mock import Fleet, MockConfig
from sitl_mock import VirtualClock as MockClock
from sitl_mock.dynamics import VelocityResponse

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"

#: how each recording was flown (docs/vehicle-response.md): ArduCopter the default 58 s excitation, PX4 SIH
#: `--hold 8 --step 3 --box 60` (the short one cannot pin PX4's slow pole down)
SETTINGS = {"ardupilot": IdentifySettings(),
            "px4": IdentifySettings(hold_s=8.0, large_step_m_s=3.0, box_half_m=60.0)}
SITL = {"ardupilot": "arducopter", "px4": "px4-sih"}


def calibrated_world(personality, seed=0):
    """One default (calibrated) mock vehicle and a client on one virtual clock; physics at 10 ms as in
    tests/test_identify.py (the telemetry samples then come evenly spaced)."""
    fleet = Fleet(count=1, personality=personality, clock=MockClock(), config=MockConfig(physics_dt_s=0.01),
                  seed=seed)
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    return fleet, clock, Vehicle("probe", MemoryTransport(fleet.memory_link(0), "mem0"), clock, 1)


@pytest.fixture(scope="module", params=["ardupilot", "px4"])
def identified(request):
    personality = request.param
    _, clock, v = calibrated_world(personality)
    res = fit_recording(fly_excitation(v, clock, SETTINGS[personality]))
    ref = json.loads((DATA / f"identify-{SITL[personality]}.fit.json").read_text())
    return personality, res, ref


def _outside(res, ref, names):
    return {k: (round(res.fit.params.get(k, math.nan), 4), ref["params"][k], ref["ci95"][k]) for k in names
            if not abs(res.fit.params.get(k, math.inf) - ref["params"][k]) <= ref["ci95"][k]}


def test_identify_on_the_mock_finds_the_real_autopilots_structure(identified):
    personality, res, ref = identified
    assert res.fit.structure == ref["structure"], (res.fit.structure, res.fit.params)
    assert res.heldout_rms_fraction < 0.15


def test_identify_on_the_mock_lands_in_the_real_autopilots_intervals(identified):
    """Lag, pure delay, gain and acceleration limit (and PX4's slow part) inside the SITL fit's 95 % intervals.
    The pure delay above all: the mock's ArduPilot had none (17 ms fitted), ArduCopter SITL 0.29 ± 0.14 s."""
    personality, res, ref = identified
    names = [k for k in ref["params"] if not (personality == "px4" and k == "gain")]
    assert not _outside(res, ref, names), _outside(res, ref, names)


@pytest.mark.xfail(strict=False, reason="PX4 SIH's identified gain 0.963 ± 0.036 is the fit's extrapolation of a "
                                       "final approach slower than one exponential (at a constant (5, 5) m/s it "
                                       "holds 0.998 of it); the mock's creep ends at 1: fitted 1.01-1.10 by seed")
def test_identify_on_the_px4_personality_finds_px4_sihs_gain():
    _, clock, v = calibrated_world("px4")
    res = fit_recording(fly_excitation(v, clock, SETTINGS["px4"]))
    ref = json.loads((DATA / "identify-px4-sih.fit.json").read_text())
    assert not _outside(res, ref, ["gain"])


def _replay(personality, rec):
    """The recorded identify flight's set-points, as recorded, sent to the mock (after its own take-off); the
    mock's velocity telemetry on the recording's clock."""
    fleet, clock, v = calibrated_world(personality)
    v.wait_heartbeat(10.0)
    v.request_streams(40.0)
    while v.readiness():
        v.poll()
        v.send_heartbeat()
        clock.sleep(0.1)
    v.set_mode("GUIDED")
    v.arm()
    v.takeoff(10.0)
    while v.state.relative_alt_m < 9.8:
        v.poll()
        clock.sleep(0.05)
    for _ in range(40):  # 2 s of hover on velocity set-points
        v.poll()
        v.send_velocity_ned(0.0, 0.0, 0.0)
        clock.sleep(0.05)
    cmd, _ = rec.arrays()
    got = []
    v.listeners.append(lambda m: got.append((m.time_boot_ms * 1e-3, m.vx * 0.01, m.vy * 0.01))
                       if m.get_type() == "GLOBAL_POSITION_INT" else None)
    t0 = clock.now()
    for k in range(cmd.shape[0]):
        clock.sleep(max(t0 + cmd[k, 0] - cmd[0, 0] - clock.now(), 0.0))
        v.poll()
        v.send_velocity_ned(float(cmd[k, 1]), float(cmd[k, 2]), 0.0)
    clock.sleep(0.5)
    v.poll()
    g = np.array(got)
    g[:, 0] += cmd[0, 0] - t0  # the mock boots at 0 on the shared virtual clock
    return g


def test_the_mock_flies_arducopters_recorded_identify_flight_as_closely_as_its_identified_model():
    """An independent check of the whole response: ArduCopter SITL's recorded excitation (58 s of set-points)
    flown again on the mock tracks the recorded velocity as closely as the model identify fitted to that very
    recording does (RMS over both axes, every sample; within 10 %)."""
    rec = read_recording(DATA / "identify-arducopter.csv")
    cmd, vel = rec.arrays()
    g = _replay("ardupilot", rec)
    inside = (vel[:, 0] >= cmd[0, 0]) & (vel[:, 0] <= g[-1, 0])
    mock = np.stack([np.interp(vel[inside, 0], g[:, 0], g[:, j]) for j in (1, 2)], axis=1)
    ref = json.loads((DATA / "identify-arducopter.fit.json").read_text())
    model = vm.VehicleModel(**{k: x for k, x in ref["model"].items() if x is not None})
    tg, cg = vm._grid(cmd[:, 0], cmd[:, 1:3], 0.01)
    pv = vm.simulate_velocity(model, tg, cg, vel[0, 1:3])
    fitted = np.stack([np.interp(vel[inside, 0], tg, pv[:, j]) for j in (0, 1)], axis=1)
    rms_mock = float(np.sqrt(((mock - vel[inside, 1:3]) ** 2).mean()))
    rms_model = float(np.sqrt(((fitted - vel[inside, 1:3]) ** 2).mean()))
    assert inside.sum() > 0.95 * len(vel)
    # as flown here: 0.056 m/s against the model's 0.057 (the mock before issue 20: 0.24)
    assert rms_mock <= 1.1 * rms_model, (rms_mock, rms_model)


def test_the_catch_up_ends_on_the_targets_track():
    """ArduPilot's shape: the vehicle falls behind the shaped target in a step, overshoots while it catches the
    target's track up, and ends on it at the set-point (no standing error in velocity or position)."""
    cfg = Fleet(1, "ardupilot", clock=MockClock()).vehicles[0].cfg
    r = VelocityResponse(cfg)
    dt, v, trail, peak = 0.01, 0.0, 0.0, 0.0
    for k in range(3000):
        dv, _, _ = r.step(3.0, 0.0, 0.0, v, 0.0, 0.0, dt)
        v += dv
        peak = max(peak, v)
        trail += (r.tn - v) * dt  # the target's track minus the vehicle's
    assert 1.005 * 3.0 < peak < 1.05 * 3.0  # ArduCopter SITL: 2.8 % at 5 m/s
    assert v == pytest.approx(3.0, abs=1e-3) and abs(trail) < 1e-3 and abs(r.en) < 1e-3


# ---------------------------------------------------------------------------- PX4's wobble against speed
def _rows(name):
    with open(DATA / name) as fh:
        return list(csv.DictReader(line for line in fh if not line.startswith("#")))


def _along_across_sd(vel):
    """sd along and across the mean velocity's direction of a cruise trace (rows vn, ve)."""
    v = np.asarray(vel, float)
    u = v.mean(axis=0) / np.linalg.norm(v.mean(axis=0))
    d = v - v.mean(axis=0)
    return float((d @ u).std()), float((d @ np.array([-u[1], u[0]])).std())


def _held_along_sd(t, vn, lo=6.0, hi=10.0):
    """sd of the along-track velocity about its linear trend while a step is held (the creep's trend out)."""
    t, vn = np.asarray(t, float), np.asarray(vn, float)
    m = (t >= lo) & (t <= hi)
    return float((vn[m] - np.polyval(np.polyfit(t[m], vn[m], 1), t[m])).std(ddof=1))


def test_the_recordings_show_the_wobble_along_the_track_and_only_at_speed():
    """What the model below reproduces: at (5, 5) m/s (7.1 m/s, tilt 35°) PX4 SIH's velocity wobbles along its
    track, 2-4x more than across; while it holds a 5 m/s step (4.4 m/s) its along-track velocity about the
    creep's trend varies by 0.025 m/s, telemetry noise included: no wobble there."""
    rows = _rows("px4-cruise-leader.csv")
    for d in sorted({r["draw"] for r in rows}):
        along, across = _along_across_sd([(float(r["vn_m_s"]), float(r["ve_m_s"])) for r in rows if r["draw"] == d])
        assert along > 1.9 * across and along > 0.13, (d, along, across)
    step = _rows("step-px4.csv")
    assert _held_along_sd([float(r["t_s"]) for r in step], [float(r["vn_m_s"]) for r in step]) < 0.03


def _probe():
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("probe", REPO / "bench" / "probe.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("probe", mod)
    spec.loader.exec_module(mod)
    return mod


def test_px4_holds_a_5_m_s_step_with_px4_sihs_spread():
    """At 4.4 m/s PX4 SIH holds 4.43 ± 0.099 m/s (tests/data/step-px4.csv: the creep's trend and the telemetry's
    noise, no wobble); the mock's wobble, fitted at 7.1 m/s, made it ± 0.14 when it scaled with the speed."""
    probe = _probe()
    ref = probe.analyse(probe.read_csv(DATA / "step-px4.csv"))
    # the first six seeds the probe flies: its hover wait (horizontal speed < 0.1 m/s within 20 s) can outlast
    # PX4's 0.18 m/s velocity drift (seed 15 of 1-24; with relative_alt's steps, which move the climb's end
    # and so the rest of the timeline, seeds 4 and 15)
    got = []
    for s in range(1, 12):
        try:
            got.append(probe.analyse(probe.probe("mock:px4", seed=s)[1]))
        except probe.ProbeError as exc:
            assert "hover" in str(exc), exc
        if len(got) == 6:
            break
    assert len(got) == 6
    sd = statistics.median(g["held_sd_m_s"] for g in got)
    assert sd == pytest.approx(ref["held_sd_m_s"], rel=0.2), ([g["held_sd_m_s"] for g in got], ref["held_sd_m_s"])
    assert statistics.median(g["held_mean_m_s"] for g in got) == pytest.approx(ref["held_mean_m_s"], rel=0.05)


def test_px4_wobble_is_true_motion_along_the_track_above_the_onset():
    """The mock's truth (telemetry noise and the estimate's drift off): no wobble at 4.4 m/s, at 7.1 m/s a
    wobble along the track and not across it; with its telemetry, the cruise's along-track sd inside the
    recorded draws' range (0.14-0.31 m/s)."""
    import test_mock_response as T

    quiet = MockConfig(velocity_noise_m_s=0.0, gps_noise_m=0.0, velocity_bias_m_s=0.0)
    vel, _ = T._mock_cruise("px4", "px4-sitl.yaml", 1, quiet)
    along, across = _along_across_sd(vel)
    assert along > 0.1 and across < 0.25 * along, (along, across)
    # a 5 m/s step's hold: below the onset the truth holds its creep's trend
    clock = MockClock()
    f = Fleet(1, "px4", clock=clock, config=quiet)
    v = f.vehicles[0]
    v.armed, v.landed, v.pd = True, False, -10.0
    t, vn = [], []
    for k in range(500):
        v._ctl = ("vel", 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, clock.now())
        f.step(0.02)
        t.append(clock.now())
        vn.append(v.vn)
    assert 4.2 < vn[-1] < 4.7
    assert _held_along_sd(t, vn) < 0.01
    # with the telemetry: inside what the four recorded draws span
    rows = _rows("px4-cruise-leader.csv")
    rec = [_along_across_sd([(float(r["vn_m_s"]), float(r["ve_m_s"])) for r in rows if r["draw"] == d])[0]
           for d in sorted({r["draw"] for r in rows})]
    got = statistics.median(_along_across_sd(T._mock_cruise("px4", "px4-sitl.yaml", s)[0])[0] for s in range(4))
    assert min(rec) <= got <= max(rec), (got, rec)


# ---------------------------------------------------------------------------- the recorded formations
def test_the_ardupilot_mock_flies_the_recorded_arducopter_formations():
    """The closed loop itself: `mavswarm fly configs/ardupilot-sitl.yaml` dry-run on the mock (the plan's dry
    run, seed 0) against the two recorded ArduCopter SITL formations (tests/data/formation-ardupilot-*.csv,
    errors from the engagement on): the spacing and velocity errors within 12 % RMS of the initial error
    (10.1 % and 9.1 % with the identified 0.29 s dead time, which settles the campaign's draws in 12.0 s as
    ArduCopter did in 12.1 s; 6.6 % and 5.0 % at 0.26 s, which settled them in 9.75 s: its tail was better
    damped than ArduCopter's; the mock before issue 20, without the dead time: 19 %, settling in 4.8 s; the
    issue's bar is 20 %), and the closest approach no more than 0.05 m above the recorded one and within
    0.15 m below it (1.70 m against 1.84 and 1.83 m)."""
    from mavswarm.config import load_scenario
    from mavswarm.dryrun import dry_run

    r = dry_run(load_scenario(REPO / "configs" / "ardupilot-sitl.yaml"), seed=0, duration_s=60.0, runup_s=25.0,
                personality="ardupilot", record=True)
    t = np.asarray(r.trajectory["t_s"], float)
    t -= t[0]
    E = np.asarray(r.trajectory["err"], float)  # (ticks, followers, dx dy zx zy)
    for k in (0, 1):
        rows = _rows(f"formation-ardupilot-{k}.csv")
        tr = np.array([float(x["t_s"]) for x in rows])
        R = np.array([[[float(x[f"{n}_{c}"]) for c in ("dx_m", "dy_m", "zx_m_s", "zy_m_s")]
                       for n in ("follower2", "follower3")] for x in rows])
        M = np.stack([np.stack([np.interp(tr, t, E[:, i, j]) for j in range(4)], axis=-1) for i in range(2)], axis=1)
        rel = float(np.sqrt(((M - R) ** 2).sum(axis=(1, 2)).mean()) / np.linalg.norm(R[0]))
        assert rel < 0.12, (k, rel)
        rec_min = min(float(x["min_separation_m"]) for x in rows)
        # a dry run may be conservative about the closest approach, never flattering
        assert -0.15 < r.summary["min_separation_m"] - rec_min < 0.05, (k, r.summary["min_separation_m"], rec_min)
