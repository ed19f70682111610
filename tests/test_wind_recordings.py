"""The real ArduCopter SITL recordings in wind (tests/data/wind-arducopter-*.csv, bench/wind_sitl.py) say what
docs/reliability.md and the mock's calibration take from them: a steady wind costs station-keeping almost nothing
once the autopilot's integrator has it, the onset does; in a formation the wind leaves no steady offset, it caps the
airspeed (a headwind makes the formation's velocity unreachable) and makes the velocity errors wobble more."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"


@pytest.fixture(scope="module")
def ws():
    sys.path.insert(0, str(REPO / "bench"))
    spec = importlib.util.spec_from_file_location("bench_wind_sitl", REPO / "bench" / "wind_sitl.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_station_keeping_in_steady_wind_is_nearly_calm_but_the_onset_pushes(ws):
    rows, hold = ws.read_station_csv(DATA / "wind-arducopter-station-6.csv")
    f = ws.station_figures(rows, hold)
    assert f["calm"]["samples"] >= 350 and f["wind"]["samples"] >= 550  # 10 Hz, 40 s and 60 s
    assert f["calm"]["position_error_rms_m"] < 0.02 and f["calm"]["velocity_error_rms_m_s"] < 0.04
    # 6 m/s + 1 m/s turbulence, steady: a few cm (GUIDED keeps a position target; the velocity PI holds the wind)
    assert 0.01 < f["wind"]["position_error_rms_m"] < 0.05
    assert f["wind"]["velocity_error_rms_m_s"] < 0.05
    # the onset (SIM_WIND_TC 5 s) pushes it downwind: wind from 45 deg -> to the south-west, up to ~0.6 m
    assert 0.3 < f["onset"]["position_error_max_m"] < 1.0
    n, e = f["onset"]["mean_offset_ne_m"]
    assert n < 0 and e < 0


@pytest.mark.parametrize("name, direction_deg", [("wind-arducopter-formation-6.csv", 135.0),
                                                 ("wind-arducopter-formation-6-headwind.csv", 45.0)])
def test_the_formation_in_wind_is_capped_by_airspeed_not_offset(ws, name, direction_deg):
    ticks = ws.read_formation_csv(DATA / name)
    a = ws.airspeed_figures(ticks, 6.0, direction_deg)
    f = ws.formation_figures(ticks)
    ceiling = max(a[n]["airspeed_max_m_s"] for n in ("leader", "follower2", "follower3"))
    assert 10.0 < ceiling < 11.0  # ANGLE_MAX 30 deg: ~10.4-10.7 m/s through the air, whatever the wind
    if direction_deg == 45.0:  # headwind: 13.1 m/s would be needed; the leader gets 4.2 of its 7.1 m/s
        assert a["target_airspeed_m_s"] > 13.0
        assert a["leader"]["ground_speed_mean_m_s"] == pytest.approx(4.24, abs=0.1)
        assert f["spacing_error_rms_last_30s_m"] > 5.0  # the followers, saturated too, fall behind
    else:  # crosswind: 9.3 m/s, feasible: it converges, no steady offset left
        assert a["leader"]["ground_speed_mean_m_s"] == pytest.approx(7.07, abs=0.05)
        assert f["spacing_error_rms_last_30s_m"] < 0.1
        mean = np.array(list(f["spacing_mean_last_m"].values()))
        assert np.abs(mean).max() < 0.02
        # ... but its velocity errors wobble at ~0.07 m/s RMS, against a 0.1 m/s settle band
        assert 0.05 < f["velocity_error_rms_last_30s_m_s"] < 0.1
