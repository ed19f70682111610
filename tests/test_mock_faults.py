"""sitl_mock failure injection: GPS jumps (EKF3-like glitch handling), burst packet loss, the faults: config."""

from __future__ import annotations

import pytest

from mockutil import M, ready_vehicle

from sitl_mock import ConfigError, Fleet, MockConfig, VirtualClock
from sitl_mock.faults import BurstLoss, Outages


def _positions(c, mtype="GLOBAL_POSITION_INT"):
    return [(m.lat, m.lon) for _, m in c.log if m.get_type() == mtype]


def streaming(personality="ardupilot", **cfg):
    fleet, c = ready_vehicle(personality, **cfg)
    for msg_id in (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_EKF_STATUS_REPORT):
        c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 100_000)
    c.step(0.1, 3)
    c.log.clear()
    return fleet, c


def test_a_gps_jump_is_rejected_by_the_ekf_then_reset_to_like_ekf3():
    fleet, c = streaming(gps_glitch_reset_s=4.0)
    v = fleet.vehicles[0]
    fleet.gps_jump(0, (0.0, 3.0, 0.0))  # 3 m east
    c.step(0.1, 20)
    gpi, raw = _positions(c), _positions(c, "GPS_RAW_INT")
    # the fix jumped at once (about 3 m east: 3 / (111320 cos(lat)) deg), the EKF output did not move
    assert raw[-1][1] - gpi[-1][1] == pytest.approx(3.0 / (111320 * 0.8153) * 1e7, rel=0.02)
    assert len(set(gpi)) == 1
    ekf = c.of_type("EKF_STATUS_REPORT")
    assert ekf[0].flags & M.EKF_GPS_GLITCHING and ekf[0].pos_horiz_variance > 1.0
    assert "GPS Glitch or Compass error" in [m.text for m in c.of_type("STATUSTEXT")]
    c.log.clear()
    c.step(0.1, 25)  # past the 4 s reset: the EKF takes the fix, its output steps 3 m, the flag clears
    gpi = _positions(c)
    assert gpi[-1][1] - gpi[0][1] == pytest.approx(3.0 / (111320 * 0.8153) * 1e7, rel=0.02)
    assert not c.of_type("EKF_STATUS_REPORT")[-1].flags & M.EKF_GPS_GLITCHING
    assert "Glitch cleared" in [m.text for m in c.of_type("STATUSTEXT")]
    assert v.counters["ekf_position_resets"] == 1 and v.position_ned_m == (0.0, 0.0, 0.0)  # it never moved


def test_a_glitch_that_comes_back_before_the_reset_leaves_no_step():
    fleet, c = streaming()
    fleet.gps_jump(0, (5.0, 0.0, 0.0))
    c.step(0.1, 10)
    assert fleet.vehicles[0].gps_glitching
    fleet.gps_jump(0, (-5.0, 0.0, 0.0))
    c.step(0.1, 10)
    assert not fleet.vehicles[0].gps_glitching and len(set(_positions(c))) == 1
    assert fleet.vehicles[0].counters["ekf_position_resets"] == 0
    with pytest.raises(ValueError, match="offset_ned_m"):
        fleet.gps_jump(0, (float("nan"), 0, 0))
    with pytest.raises(ValueError, match="reset_after_s"):
        fleet.gps_jump(0, (1, 0, 0), reset_after_s=-1)


def test_burst_loss_is_a_reproducible_gilbert_elliott_channel_with_bounded_spells():
    a = BurstLoss(2.0, 0.6, min_bad_s=0.3, max_bad_s=2.0, seed=5)
    b = BurstLoss(2.0, 0.6, min_bad_s=0.3, max_bad_s=2.0, seed=5)
    ts = [k * 0.01 for k in range(100_000)]
    la = [a.lost(t) for t in ts]
    assert la == [b.lost(t) for t in ts]
    d = [t1 - t0 for t0, t1 in a.spells]
    assert len(d) > 300 and min(d) >= 0.3 - 1e-9 and max(d) <= 2.0 + 1e-9
    lost_fraction = sum(la) / len(la)
    assert lost_fraction == pytest.approx(sum(d) / 1000.0, abs=0.01)  # lost exactly inside the spells
    assert 0.1 < lost_fraction < 0.35  # 0.6 s mean (clipped) bad against 2 s good
    c = BurstLoss(2.0, 0.6, seed=5, start_s=10.0, end_s=50.0)
    lc = [c.lost(t) for t in ts]
    assert not any(lc[:1000]) and any(lc[1000:5000]) and not any(lc[5000:])  # bad spells only in [10, 50)
    assert c.spells[-1][1] <= 50.0
    with pytest.raises(ValueError, match="mean_bad_s"):
        BurstLoss(1.0, 0.0)
    with pytest.raises(ValueError, match="max_bad_s"):
        BurstLoss(1.0, 1.0, min_bad_s=2.0, max_bad_s=1.0)


def test_link_loss_drops_telemetry_and_commands_on_the_vehicle_link():
    fleet, c = streaming()
    fleet.set_link_loss(0, Outages([(fleet.clock.now(), fleet.clock.now() + 1.0)]))
    c.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    c.step(0.1, 9)
    assert c.log == [] and fleet.vehicles[0].counters["link_lost_frames"] > 20
    assert fleet.vehicles[0].counters["link_lost_chunks"] == 1
    c.step(0.1, 5)
    assert c.of_type("GLOBAL_POSITION_INT") and not c.of_type("AUTOPILOT_VERSION")  # the request was lost
    fleet.set_link_loss(0, None)
    with pytest.raises(TypeError):
        fleet.set_link_loss(0, object())


def test_faults_in_the_config_are_validated_and_scheduled():
    cfg = MockConfig(faults=[{"kind": "gps_jump", "vehicle": 1, "at_s": 3.0, "offset_ned_m": [0, 2, 0],
                              "reset_after_s": 0},
                             {"kind": "outage", "vehicle": 0, "at_s": 1.0, "duration_s": 0.5, "period_s": 2.0,
                              "count": 3}])
    fleet = Fleet(2, "ardupilot", VirtualClock(), config=cfg)
    fleet.step(2.9)
    assert fleet.vehicles[1].ekf_offset_ned_m == (0.0, 0.0, 0.0)
    fleet.step(0.2)
    assert fleet.vehicles[1].ekf_offset_ned_m == (0.0, 2.0, 0.0)
    assert fleet._loss[0][0].spells == [(1.0, 1.5), (3.0, 3.5), (5.0, 5.5)]
    for bad, msg in [({"kind": "meteor", "vehicle": 0}, "faults[0].kind: expected one of"),
                     ({"kind": "gps_jump", "vehicle": 0, "at_s": 1}, "faults[0].offset_ned_m: required"),
                     ({"kind": "outage", "vehicle": 0, "at_s": 1, "duration_s": 0}, "faults[0].duration_s"),
                     ({"kind": "burst_loss", "vehicle": 0, "mean_good_s": 1, "mean_bad_s": 1, "colour": 1},
                      "faults[0].colour: unknown key")]:
        with pytest.raises(ConfigError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            MockConfig(faults=[bad])
    with pytest.raises(ValueError, match=r"faults\[0\].vehicle"):
        Fleet(1, config=MockConfig(faults=[{"kind": "outage", "vehicle": 3, "at_s": 1, "duration_s": 1}]))


# ------------------------------------------------------------------ reboots with the real re-arm time

def _arm(c):
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    return c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM)


@pytest.mark.parametrize("personality", ["ardupilot", "px4"])
def test_a_rebooted_autopilot_is_armable_only_after_its_real_re_arm_time(personality):
    """ArduCopter SITL needs ≈ 41 s from boot to armable (EKF3 on GPS), PX4 SIH ≈ 5.5 s: with
    reboot_ready_delay_s set to the personality's READY_AFTER_BOOT_S a reboot takes that long; the first boot
    keeps ekf_ready_delay_s (small for tests)."""
    from sitl_mock import ardupilot, px4
    from mockutil import ap_set_mode, px4_set_mode

    ready_s = (ardupilot if personality == "ardupilot" else px4).READY_AFTER_BOOT_S
    assert ready_s == (41.0 if personality == "ardupilot" else 5.5)
    fleet, c = ready_vehicle(personality, reboot_ready_delay_s=ready_s)
    v = fleet.vehicles[0]
    assert v.ready  # the first boot: ekf_ready_delay_s (2 s)
    fleet.add_fault({"kind": "reboot", "vehicle": 0, "at_s": 1.0})
    c.step(0.1, 15)
    assert v.counters["boots"] == 2 and not v.ready
    set_mode = ap_set_mode if personality == "ardupilot" else px4_set_mode
    mode = "GUIDED" if personality == "ardupilot" else "AUTO.LOITER"
    if personality == "ardupilot":
        assert set_mode(c, "STABILIZE") == M.MAV_RESULT_ACCEPTED
    assert _arm(c) != M.MAV_RESULT_ACCEPTED  # not yet
    t_boot = v.t_boot_s
    c.run_until(lambda: v.ready, ready_s + 1.0, dt_s=0.1)
    assert fleet.clock.now() - t_boot == pytest.approx(ready_s, abs=0.11)
    if personality == "ardupilot":
        assert set_mode(c, mode) == M.MAV_RESULT_ACCEPTED
    assert _arm(c) == M.MAV_RESULT_ACCEPTED


def test_the_ekfs_reset_to_a_rejected_gps_after_their_own_timeouts():
    """ArduPilot EKF3 resets to the GPS after posRetryTimeUseVel_ms (10 s), PX4 EKF2 after reset_timeout_max
    (7 s): the personalities' defaults of gps_glitch_reset_s."""
    for personality, wait_s in (("ardupilot", 10.0), ("px4", 7.0)):
        fleet, c = streaming(personality)
        v = fleet.vehicles[0]
        assert v.cfg.gps_glitch_reset_s == wait_s
        fleet.gps_jump(0, (0.0, 4.0, 0.0))
        t0 = fleet.clock.now()
        c.run_until(lambda: not v.gps_glitching, wait_s + 1.0, dt_s=0.05)
        assert fleet.clock.now() - t0 == pytest.approx(wait_s, abs=0.06)
        assert v.ekf_offset_ned_m == (0.0, 4.0, 0.0)


def test_a_reboot_fault_in_the_config_and_a_bad_one():
    cfg = MockConfig(faults=[{"kind": "reboot", "vehicle": 1, "at_s": 2.0}])
    fleet = Fleet(2, clock=VirtualClock(), config=cfg)
    fleet.step(1.9)
    assert fleet.vehicles[1].counters["boots"] == 1
    fleet.step(0.2)
    assert fleet.vehicles[1].counters["boots"] == 2 and fleet.vehicles[0].counters["boots"] == 1
    with pytest.raises(ConfigError, match=r"faults\[0\]\.at_s: required for reboot"):
        MockConfig(faults=[{"kind": "reboot", "vehicle": 1}])
    with pytest.raises(ValueError, match=r"faults\[0\]\.size_m: unknown key for reboot"):
        fleet.add_fault({"kind": "reboot", "vehicle": 1, "at_s": 1, "size_m": 3})
