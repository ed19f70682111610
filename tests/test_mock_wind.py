"""sitl_mock's wind: the Dryden spectra, ArduPilot SITL's SIM_WIND_* parameters, and the vehicle's response to it."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import welch

from mockutil import M, MemClient, ap_airborne

from sitl_mock import ConfigError, MockConfig
from sitl_mock.wind import DrydenTurbulence, SitlTurbulence, dryden_psd, dryden_scales, mean_wind_ned

# --------------------------------------------------------------------------- the turbulence models


def _realisation(sigma=1.0, height_m=10.0, airspeed_m_s=6.0, dt_s=0.05, n=2 ** 18, seed=1):
    d = DrydenTurbulence(sigma, height_m, airspeed_m_s, random.Random(seed))
    return d, np.array([d.step(dt_s) for _ in range(n)]), dt_s


def test_the_dryden_scales_are_mil_f_8785c_low_altitude():
    (lu, lv, lw), (su, sv, sw) = dryden_scales(10.0, 1.0)
    h_ft = 10.0 / 0.3048
    assert lw == pytest.approx(10.0)
    assert lu == lv == pytest.approx(h_ft / (0.177 + 0.000823 * h_ft) ** 1.2 * 0.3048)  # 67.4 m
    assert su == sv == 1.0 and sw == pytest.approx((0.177 + 0.000823 * h_ft) ** 0.4)  # 0.53
    # the spectra integrate to the variances (one-sided, rad/s)
    w = np.linspace(0.0, 2000.0, 2_000_001)
    for ax, L, s in (("u", lu, su), ("v", lv, sv), ("w", lw, sw)):
        assert np.trapezoid(dryden_psd(w, ax, s, L, 6.0), w) == pytest.approx(s * s, rel=0.01)


def test_a_long_dryden_realisation_has_the_dryden_spectrum():
    """Welch's PSD of 3.6 h at 20 Hz (seeded) against the analytic one, in octave bands 0.01-2.5 Hz (the u and v
    spectra fall by 25x and 10x over it): within 3 standard errors of a band's mean (64 independent segments,
    its bins), at least 6 %."""
    d, x, dt = _realisation()
    f, p = welch(x.T, fs=1.0 / dt, nperseg=4096)
    for i, ax in enumerate("uvw"):
        assert x[:, i].std() == pytest.approx(d.sigmas_m_s[i], rel=0.06)
        analytic = dryden_psd(2 * np.pi * f, ax, d.sigmas_m_s[i], d.lengths_m[i], d.airspeed_m_s) * 2 * np.pi  # /Hz
        lo = 0.01
        while lo < 2.5:
            band = (f >= lo) & (f < 2 * lo)
            ratio = p[i][band].mean() / analytic[band].mean()
            tol = max(0.06, 3.0 / math.sqrt(64 * band.sum()))
            assert ratio == pytest.approx(1.0, abs=tol), (ax, lo, ratio, tol)
            lo *= 2


def test_the_dryden_process_is_seeded_and_exact_whatever_the_step():
    _, a, _ = _realisation(n=1000, seed=3)
    _, b, _ = _realisation(n=1000, seed=3)
    _, c, _ = _realisation(n=1000, seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # a coarse step keeps the variance (exact discretisation, no Euler loss)
    _, x, _ = _realisation(dt_s=0.5, n=2 ** 16, height_m=3.0, airspeed_m_s=10.0)
    (_, _, _), (su, sv, sw) = dryden_scales(3.0, 1.0)
    assert x.std(axis=0) == pytest.approx([su, sv, sw], rel=0.06)


def test_sitl_turbulence_is_sim_aircraft_cpp_s():
    """x <- 0.98 x + 10 turb N 0.02 at 1200 Hz: sd 1.005 turb, 42 ms correlation, a new azimuth every step."""
    t = SitlTurbulence(1.0, random.Random(2))
    assert t.sd == pytest.approx(1.005, abs=0.001) and t.tau_s == pytest.approx(0.0412, abs=0.001)
    x = np.array([t.step(0.02) for _ in range(100_000)])
    assert x[:, 0].std() == pytest.approx(1.005 / math.sqrt(2), rel=0.03)  # a random direction: half per axis
    assert x[:, 2].std() == pytest.approx(1.005, rel=0.03)
    r = np.corrcoef(x[:-1, 2], x[1:, 2])[0, 1]
    assert r == pytest.approx(math.exp(-0.02 / t.tau_s), abs=0.02)


def test_the_mean_wind_is_sitl_s_from_direction_and_height_profile():
    n, e = mean_wind_ned(6.0, 180.0, 100.0)  # from the south: the air moves north
    assert (n, e) == pytest.approx((6.0, 0.0), abs=1e-9)
    n, e = mean_wind_ned(6.0, 90.0, 10.0)  # from the east, square-root law below 60 m
    assert (n, e) == pytest.approx((0.0, -6.0 * math.sqrt(10.0 / 60.0)), abs=1e-9)  # 2.45 m/s
    assert mean_wind_ned(6.0, 90.0, 10.0, "none") == pytest.approx((0.0, -6.0), abs=1e-9)


@pytest.mark.parametrize("cfg,msg", [({"wind_profile": "log"}, "wind_profile: expected one of sqrt, none"),
                                     ({"wind_turbulence_model": "vk"}, "wind_turbulence_model: expected one of"),
                                     ({"wind_speed_m_s": -1}, "wind_speed_m_s: expected >= 0"),
                                     ({"wind_direction_deg": "north"}, "wind_direction_deg: expected a finite"),
                                     ({"wind_speed_m_s": 300}, "at most 100")])
def test_bad_wind_settings_are_one_line_errors(cfg, msg):
    with pytest.raises(ConfigError, match=msg):
        MockConfig(**cfg)


# --------------------------------------------------------------------------- on the vehicle

def _param_set(c: MemClient, name: str, value: float) -> float:
    c.send(c.mav.param_set_encode(c.target, 1, name.encode(), float(value), M.MAV_PARAM_TYPE_REAL32))
    return c.wait("PARAM_VALUE", lambda m: m.param_id == name).param_value


def station_keeping(speed_m_s: float, turbulence_m_s: float, direction_deg: float = 45.0, calm_s: float = 10.0,
                    wind_s: float = 60.0, onset_s: float = 20.0, seed: int = 0, **cfg) -> dict:
    """bench/wind_sitl.py's station flight on the mock: GUIDED at 10 m, zero horizontal velocity set-points at
    20 Hz (vertical a P loop on the altitude), the wind switched on by PARAM_SET as on SITL (SIM_WIND_T 1);
    rows every 0.1 s; the figures of its ``station_figures`` per phase (calm, onset, wind)."""
    fleet, c = ap_airborne(10.0, **cfg)
    fleet.reseed(seed)
    v = fleet.vehicles[0]
    _param_set(c, "SIM_WIND_T", 1)
    _param_set(c, "SIM_WIND_DIR", direction_deg)
    rows: list = []

    def hold(seconds: float, phase) -> None:
        t0 = fleet.clock.now()
        while fleet.clock.now() - t0 < seconds - 1e-9:
            c.velocity(0.0, 0.0, float(np.clip(0.8 * (-10.0 - v.pd), -1.0, 1.0)))
            for _ in range(2):
                c.step(0.05)
                if round(fleet.clock.now() * 20) % 2 == 0:
                    rows.append((phase(fleet.clock.now() - t0),) + v.position_ned_m[:2] + v.velocity_ned_m_s[:2])
        c.log.clear()

    hold(3.0, lambda t: "settle")
    hold_ne = rows[-1][1:3]
    rows.clear()
    hold(calm_s, lambda t: "calm")
    assert _param_set(c, "SIM_WIND_TURB", turbulence_m_s) == pytest.approx(turbulence_m_s)
    assert _param_set(c, "SIM_WIND_SPD", speed_m_s) == pytest.approx(speed_m_s)
    hold(onset_s + wind_s, lambda t: "onset" if t < onset_s else "wind")
    out = station_figures(rows, hold_ne)
    out["vehicle"] = v
    return out


def station_figures(rows: list, hold_ne) -> dict:
    """Rows (phase, n, e, vn, ve): per phase, the distance from the hold point (RMS, max, mean offset) and the
    horizontal speed's RMS (the set-point is zero: the velocity error)."""
    out = {}
    for phase in dict.fromkeys(r[0] for r in rows):
        a = np.array([r[1:] for r in rows if r[0] == phase], float)
        dn, de = a[:, 0] - hold_ne[0], a[:, 1] - hold_ne[1]
        out[phase] = {"position_error_rms_m": float(np.sqrt((dn ** 2 + de ** 2).mean())),
                      "position_error_max_m": float(np.hypot(dn, de).max()),
                      "mean_offset_ne_m": (float(dn.mean()), float(de.mean())),
                      "farthest_offset_ne_m": (float(dn[np.argmax(np.hypot(dn, de))]),
                                               float(de[np.argmax(np.hypot(dn, de))])),
                      "velocity_error_rms_m_s": float(np.sqrt((a[:, 2] ** 2 + a[:, 3] ** 2).mean()))}
    return out


def recorded_station(name: str = "wind-arducopter-station-6.csv") -> dict:
    """bench/wind_sitl.py's recording: its station figures, from the rows."""
    path = Path(__file__).parent / "data" / name
    lines = path.read_text().splitlines()
    hold = next(ln for ln in lines if ln.startswith("# hold_n_m="))
    hold_ne = tuple(float(x.split("=")[1]) for x in hold[2:].split())
    body = [ln.split(",") for ln in lines if not ln.startswith("#")][1:]
    rows = [(r[1], float(r[2]), float(r[3]), float(r[5]), float(r[6])) for r in body]
    return station_figures(rows, hold_ne)


def test_sim_wind_parameters_set_the_mock_s_wind_as_on_sitl():
    fleet, c = ap_airborne(10.0)
    v = fleet.vehicles[0]
    assert _param_set(c, "SIM_WIND_SPD", 6.0) == 6.0 and v.cfg.wind_speed_m_s == 6.0
    assert _param_set(c, "SIM_WIND_DIR", 270.0) == 270.0 and v.cfg.wind_direction_deg == 270.0
    assert _param_set(c, "SIM_WIND_TURB", 1.0) == 1.0 and v.cfg.wind_turbulence_m_s == 1.0
    assert _param_set(c, "SIM_WIND_T", 1) == 1.0 and v.cfg.wind_profile == "none"
    assert v.wind.active


def test_a_steady_wind_is_taken_up_by_the_velocity_loop():
    """A 6 m/s step of wind pushes the vehicle downwind, its integrators learn the force, the error decays."""
    r = station_keeping(6.0, 0.0, direction_deg=270.0)  # from the west: pushed east
    assert r["calm"]["position_error_rms_m"] < 0.01
    assert 0.1 < r["onset"]["position_error_max_m"] < 3.0
    assert r["wind"]["velocity_error_rms_m_s"] < 0.02 and r["wind"]["position_error_max_m"] < 0.1
    wr = r["vehicle"].wind_response
    # what the loop learnt is the drag of 6 m/s of air: (0.25 + 0.033 * 6) * 6 = 2.69 m/s^2, pushing east
    assert wr.ze == pytest.approx((0.25 + 0.033 * 6.0) * 6.0, rel=0.02) and abs(wr.zn) < 0.01


def test_the_drag_is_sim_frame_s_per_body_axis_and_arducopter_faces_its_course():
    """SIM_Frame's drag acts per body axis: along a body axis it is (c1 + c2 |V|) V, off it less; a wind
    across the heading leaves the drag along it as in calm air (so in a crosswind the followers' velocity
    changes along their course meet the calm-air drag the fitted response has)."""
    from sitl_mock import ardupilot
    from sitl_mock.dynamics import WindResponse

    wr = WindResponse(MockConfig().resolved(ardupilot.CALIBRATED))
    c1, c2 = 0.25, 0.033
    assert wr.drag(6.0, 0.0, 0.0) == pytest.approx((-(c1 + c2 * 6.0) * 6.0, 0.0))
    assert wr.drag(0.0, 6.0, math.pi / 2) == pytest.approx((0.0, -(c1 + c2 * 6.0) * 6.0), abs=1e-12)
    d = wr.drag(6.0 / math.sqrt(2), 6.0 / math.sqrt(2), 0.0)  # 45 deg off the heading: each axis its own
    assert d[0] == d[1] == pytest.approx(-(c1 + c2 * 6.0 / math.sqrt(2)) * 6.0 / math.sqrt(2))
    # heading 45 deg at 7.07 m/s, the air from 135 deg at 6 m/s: the drag along the course is unchanged
    h = math.radians(45.0)
    air = mean_wind_ned(6.0, 135.0, 10.0, "none")
    v = (5.0, 5.0)
    calm, windy = wr.drag(*v, h), wr.drag(v[0] - air[0], v[1] - air[1], h)
    along = lambda f: f[0] * math.cos(h) + f[1] * math.sin(h)  # noqa: E731
    assert along(windy) == pytest.approx(along(calm), abs=1e-9)
    # flying the course, ArduCopter's drag heading is its target velocity's direction
    fleet, c = ap_airborne(10.0, wind_speed_m_s=6.0, wind_direction_deg=135.0, wind_profile="none")
    for _ in range(100):
        c.velocity(5.0, 5.0, 0.0)
        c.step(0.05)
    assert math.degrees(fleet.vehicles[0].wind_response.heading_rad) == pytest.approx(45.0, abs=1.0)


def test_station_keeping_error_grows_with_the_wind():
    rms = [station_keeping(s, 1.0 if s else 0.0, wind_s=40.0, wind_turbulence_model="dryden")["wind"]
           ["position_error_rms_m"] for s in (0.0, 3.0, 9.0)]
    assert rms[0] < 1e-3 < rms[1] < rms[2]


# --------------------------------------------------------------------------- against real ArduCopter SITL

def test_the_mock_keeps_station_in_6_m_s_wind_as_real_arducopter_does():
    """tests/data/wind-arducopter-station-6.csv (bench/wind_sitl.py: ArduCopter SITL at 10 m, zero velocity
    set-points, SIM_WIND_SPD 6 from 45 deg, SIM_WIND_TURB 1, SIM_WIND_T 1) flown again on the mock with the
    same parameters set the same way: the station-keeping error (RMS and largest distance from the hold point)
    within 20 % in the onset (the first 20 s, the wind slewing in with SIM_WIND_TC 5 and the integrators taking
    it up) and in the steady wind; blown the same way. The velocity error: onset 0.146 against 0.117 m/s, steady
    0.029 against 0.029 (before the velocity loop's D term, 0.17 and 0.038): within 30 %. The mock's defaults are
    ArduPilot's own numbers (SIM_Frame's drag per body axis, PSC_VELXY_P 2, _I 1, _D 0.5), not a fit."""
    real = recorded_station()
    mock = station_keeping(6.0, 1.0, direction_deg=45.0, calm_s=10.0, wind_s=60.0, wind_turbulence_model="sitl")
    for phase in ("onset", "wind"):
        r, m = real[phase], mock[phase]
        for key in ("position_error_rms_m", "position_error_max_m"):
            assert m[key] == pytest.approx(r[key], rel=0.20), (phase, key, m[key], r[key])
        assert m["velocity_error_rms_m_s"] == pytest.approx(r["velocity_error_rms_m_s"], rel=0.30), phase
    # the wind from the north-east blew both farthest to the south-west during the onset (ArduCopter then comes
    # back and stays a little downwind, mean offset 0.14 m; the mock overshoots upwind, mean offset 0.005 m)
    for fig in (real, mock):
        n, e = fig["onset"]["farthest_offset_ne_m"]
        assert math.degrees(math.atan2(e, n)) % 360.0 == pytest.approx(225.0, abs=10.0)


def _formation_errors(rows: list) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([float(x["t_s"]) for x in rows])
    e = np.array([[[float(x[f"{n}_{c}"]) for c in ("dx_m", "dy_m", "zx_m_s", "zy_m_s")]
                   for n in ("follower2", "follower3")] for x in rows])
    return t, e


def _spacing_rms_m(t: np.ndarray, e: np.ndarray, last_s: float | None = None) -> float:
    keep = np.ones(len(t), bool) if last_s is None else t > t[-1] - last_s
    return float(np.sqrt((e[keep][..., :2] ** 2).sum(-1).mean()))


def test_the_mock_flies_arducopter_s_recorded_formations_in_6_m_s_wind():
    """tests/data/wind-arducopter-formation-6*.csv: `mavswarm fly configs/ardupilot-sitl.yaml` on three ArduCopter
    SITL instances in 6 m/s wind with SIM_WIND_TURB 1 from boot (the course 45 deg at 7.07 m/s), the same take-off
    spots, dry-run on the mock with the same wind (`sitl` gusts). From 135 deg (crosswind, 9.3 m/s of airspeed
    needed) both converge; their spacing errors' RMS over the formation 0.62 m against 0.55 m (+11.7 %; the mock
    flies this draw's calm air at +14 % already, 0.616 against 0.54 m: the wind adds 0.5 % on the mock, 3 % on
    ArduCopter), over the last 30 s 0.070 against 0.062 m; within 20 %. The mock flew it at 0.79 m (+43 %) while
    its drag was isotropic, (c1 + c2 |V|) V: that drag's change with the velocity is larger in a crosswind than
    in calm air, and the followers' velocity changes while they close on their slots turned it into a disturbance
    that doubled the wind's share; SIM_Frame's drag is per body axis and ArduCopter faces its course, so a wind
    across the course leaves the drag along it as in calm air. From 45 deg (headwind: 13.1 m/s of airspeed needed,
    beyond the 10.4 m/s ArduCopter can fly at its lean limit) neither can hold the formation: the leader falls
    short of its course speed and the spacing errors grow to metres (mock 3.9 m, ArduCopter 8.7 m)."""
    from mavswarm.config import load_scenario
    from mavswarm.dryrun import dry_run
    from mavswarm.takeoff import homes_ned_m

    spots = [(0.0, 0.0), (-5.88, -0.03), (-3.2, -8.43)]  # bench/sitl.py's draw 0 of seed 1, as flown
    sc = load_scenario(Path(__file__).parents[1] / "configs" / "ardupilot-sitl.yaml")
    out = {}
    for name, direction in (("wind-arducopter-formation-6.csv", 135.0), ("wind-arducopter-formation-6-headwind.csv", 45.0)):
        import csv

        lines = [ln for ln in (Path(__file__).parent / "data" / name).read_text().splitlines() if not ln.startswith("#")]
        tr, er = _formation_errors(list(csv.DictReader(lines)))
        r = dry_run(sc, seed=0, duration_s=60.0, runup_s=25.0, personality="ardupilot", record=True,
                    homes_ned_m=homes_ned_m(spots), wind=(6.0, 1.0, direction, "sitl"))
        tm = np.asarray(r.trajectory["t_s"], float)
        out[direction] = (r, (_spacing_rms_m(tr, er), _spacing_rms_m(tr, er, 30.0)),
                          (_spacing_rms_m(tm - tm[0], np.asarray(r.trajectory["err"], float)),
                           _spacing_rms_m(tm - tm[0], np.asarray(r.trajectory["err"], float), 30.0)))
    r, (real_all, real_late), (mock_all, mock_late) = out[135.0]
    assert r.converged and real_late < 0.1 and mock_late < 0.15
    assert mock_all == pytest.approx(real_all, rel=0.20), (mock_all, real_all)
    r, (real_all, real_late), (mock_all, mock_late) = out[45.0]
    assert not r.converged and real_late > 2.0 and mock_late > 2.0, (real_late, mock_late)


def test_px4_s_velocity_loop_takes_up_a_steady_wind_but_not_the_position_it_lost():
    """PX4 in OFFBOARD velocity control has no position loop: its velocity loop's I learns the drag (the
    velocity error goes back to zero) and the vehicle stays where the onset blew it. (PX4 SIH has no wind: the
    PX4 personality's wind response is PX4's own gains, not a calibration.)"""
    from sitl_mock import Fleet, VirtualClock

    clock = VirtualClock()
    f = Fleet(1, "px4", clock=clock, config=MockConfig(wind_speed_m_s=5.0, wind_direction_deg=0.0,
                                                       wind_profile="none", velocity_noise_m_s=0.0,
                                                       velocity_bias_m_s=0.0, velocity_wobble=0.0))
    v = f.vehicles[0]
    v.armed, v.landed, v.pd = True, False, -10.0
    south = []
    for _ in range(1500):
        v._ctl = ("vel", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, clock.now())
        f.step(0.02)
        south.append(-v.pn)
    # blown south (MPC_XY_VEL_I_ACC 0.4 learns slowly: 5 m), then held there
    assert max(south) > 2.0 and abs(south[-1] - south[-250]) < 0.05
    assert math.hypot(v.vn, v.ve) < 0.01
    assert v.wind_response.zn == pytest.approx(-(0.25 + 0.033 * 5.0) * 5.0, rel=0.03)  # the drag, pushing north
