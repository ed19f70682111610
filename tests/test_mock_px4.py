"""PX4 personality: mode packing, default streams, offboard rules and failsafes, takeoff/land, params."""

import struct

import pytest

from mockutil import M, MemClient, make_fleet, px4_set_mode, ready_vehicle

from sitl_mock import px4_custom_mode, px4_mode_name


def test_custom_mode_packing_matches_px4_union():
    # px4_custom_mode: reserved(16) | main_mode(8) | sub_mode(8)
    assert px4_custom_mode("OFFBOARD") == 6 << 16
    assert px4_custom_mode("POSCTL") == 3 << 16
    assert px4_custom_mode("AUTO.TAKEOFF") == (4 << 16) | (2 << 24)
    assert px4_custom_mode("AUTO.LOITER") == (4 << 16) | (3 << 24)
    assert px4_custom_mode("AUTO.LAND") == (4 << 16) | (6 << 24)
    assert px4_mode_name(4, 3) == "AUTO.LOITER" and px4_mode_name(6, 0) == "OFFBOARD"
    assert px4_mode_name(4, 99) is None and px4_mode_name(42, 0) is None


def test_heartbeat_and_default_streams():
    fleet, clock = make_fleet(1, "px4")
    c = MemClient(fleet)
    c.step(0.1, 40)
    hb = c.of_type("HEARTBEAT")[-1]
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == px4_custom_mode("AUTO.LOITER")
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    # PX4 streams by default (no request)
    c.log.clear()
    c.step(0.1, 20)
    for t, lo in (("GLOBAL_POSITION_INT", 9), ("ATTITUDE", 19), ("SYS_STATUS", 2), ("EXTENDED_SYS_STATE", 2),
                  ("GPS_RAW_INT", 2), ("HOME_POSITION", 1), ("VFR_HUD", 7), ("LOCAL_POSITION_NED", 9)):
        assert len(c.of_type(t)) >= lo, t
    ess = c.of_type("EXTENDED_SYS_STATE")[-1]
    assert ess.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    # REQUEST_DATA_STREAM is not a PX4 mechanism: ignored
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0))
    c.step(0.1, 1)
    c.log.clear()
    c.step(0.1, 20)
    assert len(c.of_type("GLOBAL_POSITION_INT")) >= 9


def test_no_global_position_before_ready_and_arming_rejected():
    fleet, clock = make_fleet(1, "px4", ekf_ready_delay_s=5.0)
    c = MemClient(fleet)
    c.step(0.1, 30)
    assert not c.of_type("GLOBAL_POSITION_INT") and not c.of_type("HOME_POSITION")
    assert c.of_type("GPS_RAW_INT")[-1].fix_type < 3
    assert not c.of_type("SYS_STATUS")[-1].onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_TEMPORARILY_REJECTED
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7)
    assert c.ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_TEMPORARILY_REJECTED
    c.run_until(lambda: fleet.vehicles[0].ready, 5.0)
    c.step(0.1, 15)
    assert c.of_type("SYS_STATUS")[-1].onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert c.of_type("GLOBAL_POSITION_INT") and c.of_type("HOME_POSITION")


def _px4_hover(alt_m=None, **cfg):
    fleet, c = ready_vehicle("px4", **cfg)
    v = fleet.vehicles[0]
    if alt_m is not None:
        c.send(c.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", alt_m, M.MAV_PARAM_TYPE_REAL32))
        c.step(0.02)
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7)  # MAVSDK sends NaN: use MIS_TAKEOFF_ALT
    assert c.ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    assert v.mode == "AUTO.TAKEOFF"
    c.run_until(lambda: v.mode == "AUTO.LOITER", 20.0)
    return fleet, c, v


def test_takeoff_to_mis_takeoff_alt_then_hold():
    fleet, c, v = _px4_hover(5.0)
    assert v.pd == pytest.approx(-5.0, abs=0.15)
    c.step(0.1, 20)
    assert c.of_type("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert c.of_type("HEARTBEAT")[-1].custom_mode == px4_custom_mode("AUTO.LOITER")


def test_offboard_requires_setpoint_stream():
    # without the velocity estimate's drift (its loop flies it: a hovering vehicle moves by it)
    fleet, c, v = _px4_hover(velocity_bias_m_s=0.0)
    assert px4_set_mode(c, "OFFBOARD") == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Offboard" in m.text for m in c.of_type("STATUSTEXT"))
    # one second of 20 Hz set-points, then the switch is accepted
    for _ in range(20):
        c.velocity(1.0, 0.0, 0.0)
        c.step(0.05)
    assert v.mode == "AUTO.LOITER" and abs(v.vn) < 0.05  # set-points are not flown outside OFFBOARD
    assert px4_set_mode(c, "OFFBOARD") == M.MAV_RESULT_ACCEPTED
    # the SET_MODE message works too (acked as DO_SET_MODE by commander)
    c.send(c.mav.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode("OFFBOARD")))
    assert c.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
    for _ in range(80):
        c.velocity(1.0, 0.0, 0.0)
        c.step(0.05)
    # flown, with PX4's calibrated shortfall: ~0.7 after its 0.22 s dead time and lag, then a slow creep
    assert 0.65 <= v.vn <= 0.9, v.vn
    # a stale stream (last set-point older than 0.5 s = 2 Hz) no longer allows entering OFFBOARD
    assert px4_set_mode(c, "AUTO.LOITER") == M.MAV_RESULT_ACCEPTED
    c.step(0.05, 12)
    assert px4_set_mode(c, "OFFBOARD") == M.MAV_RESULT_TEMPORARILY_REJECTED


@pytest.mark.parametrize("action,expect_mode,descends", [(0, "POSCTL", True), (4, "AUTO.LAND", True),
                                                          (5, "AUTO.LOITER", False)])
def test_offboard_loss_failsafe_timing_and_action(action, expect_mode, descends):
    fleet, c, v = _px4_hover(5.0)
    c.send(c.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", action))[0],
                                  M.MAV_PARAM_TYPE_INT32))
    c.step(0.02)
    for _ in range(20):
        c.velocity(0.0, 1.0, 0.0)
        c.step(0.05)
    assert px4_set_mode(c, "OFFBOARD") == M.MAV_RESULT_ACCEPTED
    for _ in range(20):
        c.velocity(0.0, 1.0, 0.0)
        c.step(0.05)
    t_last = fleet.clock.now()
    c.run_until(lambda: v.counters["offboard_failsafes"] == 1, 3.0, 0.01)
    # measured on PX4 SIH: failsafe about 1.05 s after the last set-point (COM_OF_LOSS_T = 1 s)
    assert fleet.clock.now() - t_last == pytest.approx(1.0, abs=0.06)
    assert v.mode == expect_mode
    c.step(0.1, 40)
    assert (v.vd > 0.3) == descends
    if not descends:
        assert abs(v.vd) < 0.05 and abs(v.ve) < 0.1


def test_com_of_loss_t_parameter_changes_timeout():
    fleet, c, v = _px4_hover(5.0)
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 3.0, M.MAV_PARAM_TYPE_REAL32))
    for _ in range(10):
        c.velocity(0.0, 0.0, 0.0)
        c.step(0.05)
    assert px4_set_mode(c, "OFFBOARD") == M.MAV_RESULT_ACCEPTED
    c.velocity(0.0, 0.0, 0.0)
    c.step(0.02)
    t_last = fleet.clock.now()
    c.run_until(lambda: v.counters["offboard_failsafes"] == 1, 5.0, 0.02)
    assert fleet.clock.now() - t_last == pytest.approx(3.0, abs=0.06)


def test_arming_in_offboard_without_stream_is_rejected_until_mode_change():
    fleet, c, v = _px4_hover(3.0)
    for _ in range(10):
        c.velocity(0.0, 0.0, 0.5)
        c.step(0.05)
    assert px4_set_mode(c, "OFFBOARD") == M.MAV_RESULT_ACCEPTED
    # descend to the ground in offboard, land, disarm
    for _ in range(400):
        c.velocity(0.0, 0.0, 0.5)
        c.step(0.05)
        if not v.armed:
            break
    assert v.landed and not v.armed and v.mode == "OFFBOARD"
    assert fleet.clock.now() - v._landed_since_s == pytest.approx(2.0, abs=0.1)  # COM_DISARM_LAND
    c.step(0.1, 20)  # stream stopped
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert px4_set_mode(c, "AUTO.LOITER") == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED


def test_land_then_disarm_after_com_disarm_land():
    fleet, c, v = _px4_hover(3.0)
    c.command_long(M.MAV_CMD_NAV_LAND, *[float("nan")] * 7)
    assert c.ack(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    seen_landing = False
    while not v.landed:
        c.step(0.1)
        seen_landing |= any(m.landed_state == M.MAV_LANDED_STATE_LANDING for m in c.of_type("EXTENDED_SYS_STATE"))
        assert fleet.clock.now() < 60
    assert seen_landing
    t_touch = fleet.clock.now()
    c.run_until(lambda: not v.armed, 5.0, 0.05)
    assert fleet.clock.now() - t_touch == pytest.approx(2.0, abs=0.15)  # COM_DISARM_LAND


def test_px4_int_params_are_bytewise():
    fleet, c = ready_vehicle("px4")
    c.send(c.mav.param_request_read_encode(1, 1, b"MAV_SYS_ID", -1))
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "MAV_SYS_ID")
    assert pv.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1
    c.send(c.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T")
    assert pv.param_type == M.MAV_PARAM_TYPE_REAL32 and pv.param_value == pytest.approx(1.0)
    c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                     0, 0, 0, 0, 0, 0))
    av = c.wait("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert (av.flight_sw_version >> 24) == 1


def test_reposition_goes_to_location_in_hold():
    fleet, c, v = _px4_hover(5.0)
    lat, lon, alt = v.home.to_geodetic(15.0, 5.0, -8.0)
    c.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_INT, -1, 0, 0, float("nan"),
                  int(round(lat * 1e7)), int(round(lon * 1e7)), alt)
    assert c.ack(M.MAV_CMD_DO_REPOSITION) == M.MAV_RESULT_ACCEPTED
    c.step(0.1, 300)
    assert v.pn == pytest.approx(15.0, abs=0.3) and v.pe == pytest.approx(5.0, abs=0.3)
    assert v.pd == pytest.approx(-8.0, abs=0.2) and v.mode == "AUTO.LOITER"
