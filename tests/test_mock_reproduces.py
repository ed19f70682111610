"""The real autopilots' failures with today's bridge (issue 12) show on the calibrated mock.

Each test asserts what a fixed bridge must do on the calibrated (default) mock,
and is a strict xfail while issue 12 is open: it fails today for the reason
the real autopilots fail, and once the bridge is fixed it passes, the xfail
turns into an error, and the marker comes off, so the mock keeps the fix
honest.
"""

from __future__ import annotations

import pytest

from mavswarm.clock import VirtualClock
from mavswarm.vehicle import MemoryTransport, Vehicle
from sitl_mock import Fleet
from sitl_mock import VirtualClock as MockClock

from test_bridge import NAMES, assert_converged_within_30_s, mock_scenario, rms_vs_reference


def _fly(personality, tmp_path, homes_ned_m=None, duration_s=40.0):
    from mavswarm.bridge import Bridge
    sc = mock_scenario()
    fleet = Fleet(count=3, personality=personality, clock=MockClock(), homes_ned_m=homes_ned_m)
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    vs = [Vehicle(NAMES[i], MemoryTransport(fleet.memory_link(i), f"mem{i}"), clock, i + 1) for i in range(3)]
    bridge = Bridge(sc, vs, clock, log_dir=tmp_path)
    bridge.setup()
    return fleet, bridge.run(duration_s)


@pytest.mark.xfail(strict=True, reason="issue 12: PX4's cruise wobble and dead time leave errors above the "
                                        "nominal 0.2 m / 0.1 m/s band (tests/test_bridge_settle.py)")
def test_the_formation_converges_on_calibrated_px4(tmp_path):
    # issue 12's bar: converged, settled by the 0.2 m / 0.1 m/s rule within 30 s, and the logged errors
    # within 25 % RMS of the reference simulator's. On the mock's PX4 (wobble and dead time calibrated to
    # PX4 SIH) no law settles by that band: see the settle rule for real telemetry (bridge.settle_floor_k)
    _, summary = _fly("px4", tmp_path)
    assert summary.outcome == "converged", summary.events
    rel, E = rms_vs_reference(mock_scenario(), tmp_path / "ticks.csv")
    assert rel < 0.25, rel
    assert_converged_within_30_s(E)


def test_assembly_from_crossing_take_off_spots_keeps_separation(tmp_path):
    # fixed in the bridge (mavswarm/bridge/assembly.py: climb, then transit, then descend in order); the
    # bridge of de74989 aborted here at 0.94 m (see tests/test_bridge_assembly.py)
    # issue 12's field: follower 2 took off ~6 m south and 2 m west of the leader, follower 3 ~2 m south and
    # 7 m west; their straight paths to the slots cross
    _, summary = _fly("ardupilot", tmp_path, homes_ned_m=[(0, 0, 0), (-6, -2, 0), (-2, -7, 0)])
    assert not any("minimum separation" in str(e) for e in summary.events), summary.events
    assert summary.outcome == "converged", summary.events
