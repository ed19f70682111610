"""`mavswarm identify` on in-process sitl_mock vehicles with known response parameters; prints JSON.

    python bench/identify_mock.py

The default excitation (58 s flown, 48 s fitted) on the virtual clock, telemetry noise 0.03 m/s, for
both personalities; the recovered lag and acceleration limit beside the mock's (issue 14: lag within
5 %, acceleration limit within 10 %, from at most 60 s of flight).
"""

from __future__ import annotations

import json
import time

from sitl_mock import Fleet, MockConfig
from sitl_mock import VirtualClock as MockClock

from mavswarm.clock import VirtualClock
from mavswarm.identify import IdentifySettings, fit_recording, fly_excitation
from mavswarm.vehicle import MemoryTransport, Vehicle


def one(personality: str, tau: float, amax: float, noise: float = 0.03) -> dict:
    fleet = Fleet(count=1, personality=personality, clock=MockClock(),
                  config=MockConfig(physics_dt_s=0.01, ideal=True, velocity_tau_s=tau, accel_max_m_s2=amax,
                                    velocity_noise_m_s=noise))
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    v = Vehicle("probe", MemoryTransport(fleet.memory_link(0), "mem0"), clock, 1)
    t0 = time.perf_counter()
    rec = fly_excitation(v, clock, IdentifySettings())
    res = fit_recording(rec)
    m = res.fit.model
    return {"personality": personality, "mock": {"lag_s": tau, "accel_max_m_s2": amax, "noise_m_s": noise},
            "fitted": {"structure": res.fit.structure, **res.fit.params, "noise_m_s": m.noise_m_s},
            "ci95": res.fit.ci95, "lag_error": m.lag_s / tau - 1.0, "accel_error": m.accel_max_m_s2 / amax - 1.0,
            "flight_s": res.duration_s, "fitted_s": res.fitted_duration_s,
            "heldout_rms_fraction": res.heldout_rms_fraction, "wall_s": time.perf_counter() - t0}


if __name__ == "__main__":
    print(json.dumps([one("ardupilot", 0.45, 2.2), one("px4", 0.8, 1.2), one("ardupilot", 0.6, 1.6)], indent=2))
