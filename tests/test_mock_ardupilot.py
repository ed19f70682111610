"""ArduPilot personality: heartbeat, streams on request, readiness, modes, arming, GUIDED flight."""

import math

import pytest

from mockutil import M, MemClient, ap_airborne, ap_set_mode, make_fleet, ready_vehicle

from sitl_mock import ArduPilotVehicle


def test_heartbeat_identity_and_no_streams_until_requested():
    fleet, clock = make_fleet(1, "ardupilot")
    c = MemClient(fleet)
    msgs = c.step(0.1, 30)  # 3 s
    types = {m.get_type() for m in msgs}
    # Copter with SRx_ at 0 sends HEARTBEAT (and STATUSTEXT) only
    assert types <= {"HEARTBEAT", "STATUSTEXT"}, types
    hbs = c.of_type("HEARTBEAT")
    assert 3 <= len(hbs) <= 4  # 1 Hz
    hb = hbs[-1]
    assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == 0  # STABILIZE
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert hbs[0].system_status == M.MAV_STATE_UNINIT  # before the EKF is ready


def test_request_data_stream_starts_and_stops_groups():
    fleet, clock = make_fleet(1, "ardupilot")
    c = MemClient(fleet)
    c.step(0.1, 25)
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1))
    c.step(0.1, 1)
    c.log.clear()
    c.step(0.1, 20)  # 2 s
    n = len(c.of_type("GLOBAL_POSITION_INT"))
    assert 19 <= n <= 21
    assert 19 <= len(c.of_type("LOCAL_POSITION_NED")) <= 21
    assert not c.of_type("ATTITUDE")
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 4, 1))
    c.step(0.1, 1)
    c.log.clear()
    c.step(0.1, 20)
    for t in ("SYS_STATUS", "GPS_RAW_INT", "ATTITUDE", "VFR_HUD", "GLOBAL_POSITION_INT", "BATTERY_STATUS",
              "SYSTEM_TIME", "EKF_STATUS_REPORT"):
        assert 7 <= len(c.of_type(t)) <= 9, t  # 4 Hz for 2 s
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0))
    c.step(0.1, 1)
    c.log.clear()
    c.step(0.1, 20)
    assert {m.get_type() for _, m in c.log} <= {"HEARTBEAT", "STATUSTEXT"}


def test_readiness_delay_refuses_arming_and_guided():
    fleet, clock = make_fleet(1, "ardupilot", ekf_ready_delay_s=43.0)
    c = MemClient(fleet)
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 2, 1))
    c.step(0.5, 20)  # 10 s
    gps = c.of_type("GPS_RAW_INT")[-1]
    assert gps.fix_type < 3
    ekf = c.of_type("EKF_STATUS_REPORT")[-1]
    assert not ekf.flags & M.EKF_POS_HORIZ_ABS and ekf.flags & M.EKF_CONST_POS_MODE
    gpi = c.of_type("GLOBAL_POSITION_INT")[-1]
    assert gpi.lat == 0 and gpi.lon == 0
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_FAILED
    assert any(m.text.startswith("PreArm:") for m in c.of_type("STATUSTEXT"))
    assert ap_set_mode(c, "GUIDED") == M.MAV_RESULT_FAILED
    assert fleet.vehicles[0].mode == "STABILIZE" and not fleet.vehicles[0].armed
    # becomes ready at 43 s (simulated)
    c.run_until(lambda: fleet.vehicles[0].ready, 40.0, 0.5)
    assert 42.9 <= clock.now() <= 43.6
    c.step(0.5, 2)
    assert c.of_type("GPS_RAW_INT")[-1].fix_type == 3
    assert c.of_type("EKF_STATUS_REPORT")[-1].flags & M.EKF_POS_HORIZ_ABS
    assert c.of_type("GLOBAL_POSITION_INT")[-1].lat != 0
    assert ap_set_mode(c, "GUIDED") == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    c.step(0.02, 60)
    assert c.of_type("HEARTBEAT")[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.parametrize("mode", ["LAND", "RTL", "BRAKE"])
def test_modes_that_copter_cannot_arm_in(mode):
    fleet, c = ready_vehicle("ardupilot")
    assert ap_set_mode(c, mode) == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_FAILED
    assert not fleet.vehicles[0].armed


def test_unknown_mode_fails_and_heartbeat_reports_each_mode_number():
    fleet, c = ready_vehicle("ardupilot")
    c.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
    assert c.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_FAILED
    for name, number in ArduPilotVehicle.MODES.items():
        assert ap_set_mode(c, name) == M.MAV_RESULT_ACCEPTED
        hb = c.wait("HEARTBEAT", timeout_s=1.5)
        assert hb.custom_mode == number, name
    # SET_MODE message (older clients) works too, acked as Copter does with command = 11 (SET_MODE's id)
    c.send(c.mav.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
    assert c.ack(M.MAVLINK_MSG_ID_SET_MODE) == M.MAV_RESULT_ACCEPTED
    assert fleet.vehicles[0].mode == "GUIDED"
    c.send(c.mav.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 77))
    assert c.ack(M.MAVLINK_MSG_ID_SET_MODE) == M.MAV_RESULT_FAILED


def test_takeoff_only_in_guided_and_armed():
    fleet, c = ready_vehicle("ardupilot")
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10)
    assert c.ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_FAILED  # STABILIZE, disarmed
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10)
    assert c.ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_FAILED  # armed but STABILIZE
    assert ap_set_mode(c, "GUIDED") == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10)
    assert c.ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    v = fleet.vehicles[0]
    t = c.run_until(lambda: v.pd <= -9.9, 20.0)
    # climb at WPNAV_SPEED_UP 2.5 m/s, then a smooth arrival: ArduCopter SITL takes 7-9 s to 10 m
    assert 6.0 <= t <= 10.0, t
    c.step(0.1, 20)
    assert abs(v.pd + 10.0) < 0.2 and abs(v.vd) < 0.1 and not v.landed


def test_guided_velocity_step_response_and_guid_timeout():
    fleet, c = ap_airborne(10.0)
    v = fleet.vehicles[0]
    t0 = fleet.clock.now()
    reach = None
    while fleet.clock.now() - t0 < 8.0:
        c.velocity(5.0, 0.0, 0.0)
        c.step(0.05, 2)  # set-points at 10 Hz
        if reach is None and v.vn >= 4.9:
            reach = fleet.clock.now() - t0
    # calibrated to ArduCopter SITL (bench/probe.py): after 0.26 s of dead time an acceleration-limited ramp,
    # 90 % after 2.3 s, then the position controller's slow catch-up: 98 % (4.9 m/s) after 3.3 s in
    # tests/data/step-ardupilot.csv (within 15 %)
    assert reach is not None and 2.8 <= reach <= 3.8, reach
    assert 4.95 <= v.vn <= 5.2  # ArduCopter overshoots its set-point by ~2 % and settles slowly
    # set-points stop: velocity held for GUID_TIMEOUT (3 s), then brake
    t_stop = fleet.clock.now()
    c.run_until(lambda: fleet.clock.now() - t_stop >= 2.9, 5.0, 0.05)
    assert v.vn > 4.9  # still flying the last target
    t_slow = c.run_until(lambda: v.vn < 0.3, 10.0, 0.05) + 2.9
    # GUID_TIMEOUT (3 s) then the calibrated brake (below 0.3 m/s 2.5 s after a zero set-point)
    assert 5.0 <= t_slow <= 6.2, t_slow
    assert v.counters["guided_timeouts"] == 1
    c.step(0.1, 50)
    assert math.hypot(v.vn, v.ve) < 0.05 and v.mode == "GUIDED" and v.armed


def test_guid_timeout_parameter_changes_behaviour():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    c.send(c.mav.param_set_encode(1, 1, b"GUID_TIMEOUT", 1.0, M.MAV_PARAM_TYPE_REAL32))
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_TIMEOUT")
    assert pv.param_value == pytest.approx(1.0)
    c.velocity(2.0, 0.0, 0.0)
    c.step(0.02)
    t0 = fleet.clock.now()
    c.run_until(lambda: v.counters["guided_timeouts"] == 1, 3.0)
    assert fleet.clock.now() - t0 == pytest.approx(1.0, abs=0.05)


def test_speed_limit_parameter():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    c.send(c.mav.param_set_encode(1, 1, b"WPNAV_SPEED", 300.0, M.MAV_PARAM_TYPE_REAL32))  # cm/s
    c.step(0.02)
    for _ in range(150):  # 15 s: the limit holds once ArduCopter's ~2 % overshoot of a step has settled
        c.velocity(8.0, 0.0, 0.0)
        c.step(0.1)
    assert v.vn == pytest.approx(3.0, abs=0.01)


def test_body_frame_velocity_rotates_with_yaw_and_offset_position():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    # yaw to east (90 deg) via a position-hold set-point with yaw
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8 & ~0x400, v.pn, v.pe, v.pd,
                                                      0, 0, 0, 0, 0, 0, math.pi / 2, 0))
    c.step(0.1, 30)
    assert v.yaw_rad == pytest.approx(math.pi / 2, abs=0.01)
    for _ in range(60):
        c.velocity(2.0, 0.0, 0.0, frame=M.MAV_FRAME_BODY_NED)  # forward
        c.step(0.1)
    assert v.ve == pytest.approx(2.0, abs=0.05) and abs(v.vn) < 0.05
    # LOCAL_OFFSET_NED position: 10 m north of the current position
    n0 = v.pn
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_OFFSET_NED, 0x0DF8, 10, 0, 0,
                                                      0, 0, 0, 0, 0, 0, 0, 0))
    c.step(0.1, 200)
    assert v.pn == pytest.approx(n0 + 10.0, abs=0.3)
    # BODY_OFFSET_NED at yaw 90: 5 m forward is 5 m east
    n1, e1 = v.pn, v.pe
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_BODY_OFFSET_NED, 0x0DF8, 5, 0, 0,
                                                      0, 0, 0, 0, 0, 0, 0, 0))
    c.step(0.1, 200)
    assert v.pe == pytest.approx(e1 + 5.0, abs=0.3) and v.pn == pytest.approx(n1, abs=0.3)


def test_position_target_does_not_time_out_and_accel_target_does():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8, 20, 0, -5,
                                                      0, 0, 0, 0, 0, 0, 0, 0))
    c.step(0.1, 300)  # 30 s, well past GUID_TIMEOUT
    assert v.pn == pytest.approx(20.0, abs=0.2)
    assert v.counters["guided_timeouts"] == 0
    # acceleration-only target (0x0C3F): speeds up, then times out and brakes
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0C3F, 0, 0, 0,
                                                      0, 0, 0, 0.5, 0, 0, 0, 0))
    c.step(0.1, 25)
    assert v.vn > 0.5
    c.step(0.1, 100)
    assert v.counters["guided_timeouts"] == 1 and abs(v.vn) < 0.1


def test_global_int_target_flies_to_latlon():
    # ideal vehicle: exact kinematics, no overshoot or telemetry noise (the calibrated response is tested in test_mock_response.py)
    fleet, c = ap_airborne(5.0, ideal=True)
    v = fleet.vehicles[0]
    lat, lon, _ = v.home.to_geodetic(30.0, -20.0, 0.0)
    c.send(c.mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DF8,
                                                       int(round(lat * 1e7)), int(round(lon * 1e7)), 8.0,
                                                       0, 0, 0, 0, 0, 0, 0, 0))
    c.step(0.1, 300)
    assert v.pn == pytest.approx(30.0, abs=0.3) and v.pe == pytest.approx(-20.0, abs=0.3)
    assert v.pd == pytest.approx(-8.0, abs=0.2)
    # velocity via GLOBAL_INT (frame global, position ignored)
    c.send(c.mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_INT, 0x0DC7, 0, 0, 0,
                                                       0, 1.5, 0, 0, 0, 0, 0, 0))
    c.step(0.1, 28)  # < GUID_TIMEOUT
    assert v.ve == pytest.approx(1.5, abs=0.05)


def test_setpoints_ignored_outside_guided():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    assert ap_set_mode(c, "LOITER") == M.MAV_RESULT_ACCEPTED
    for _ in range(30):
        c.velocity(3.0, 0.0, 0.0)
        c.step(0.1)
    assert abs(v.vn) < 0.05
    assert v.counters["setpoint_ignored"] >= 30


def test_land_then_disarm_and_no_disarm_in_air():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_FAILED
    assert v.armed
    c.command_long(M.MAV_CMD_NAV_LAND)
    assert c.ack(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    assert v.mode == "LAND"
    t = c.run_until(lambda: v.landed, 30.0, 0.1)
    assert 8.0 <= t <= 14.0  # 5 m at LAND_SPEED 0.5 m/s
    c.run_until(lambda: not v.armed, 5.0, 0.1)
    assert v.mode == "LAND"


def test_rtl_returns_home_and_lands():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8, 30, 10, -5,
                                                      0, 0, 0, 0, 0, 0, 0, 0))
    c.step(0.1, 200)
    assert ap_set_mode(c, "RTL") == M.MAV_RESULT_ACCEPTED
    c.run_until(lambda: v.pd <= -14.5, 20.0, 0.1)  # climbs to RTL_ALT 15 m first
    c.run_until(lambda: not v.armed, 120.0, 0.1)
    assert math.hypot(v.pn, v.pe) < 0.6 and v.landed


def test_auto_disarm_when_not_taking_off():
    fleet, c = ready_vehicle("ardupilot")
    v = fleet.vehicles[0]
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    t = c.run_until(lambda: not v.armed, 15.0, 0.1)
    assert t == pytest.approx(10.0, abs=0.2)  # DISARM_DELAY


def test_setting_the_current_mode_again_keeps_the_target():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    for _ in range(20):
        c.velocity(2.0, 0.0, 0.0)
        c.step(0.1)
    assert ap_set_mode(c, "GUIDED") == M.MAV_RESULT_ACCEPTED  # MAVProxy re-sends modes freely
    c.step(0.1, 5)
    assert v._ctl[0] == "vel" and v.vn > 1.8


def test_takeoff_just_before_disarm_delay_is_not_cut_short():
    fleet, c = ready_vehicle("ardupilot")
    v = fleet.vehicles[0]
    assert ap_set_mode(c, "GUIDED") == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    c.step(0.02, int(9.96 / 0.02))  # DISARM_DELAY is 10 s
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3)
    assert c.ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    c.step(0.1, 30)
    assert v.armed and v.pd < -1.0


def test_sr0_parameters_follow_and_set_stream_rates():
    fleet, c = ready_vehicle("ardupilot")
    c.send(c.mav.param_request_read_encode(1, 1, b"SR0_POSITION", -1))
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "SR0_POSITION").param_value == 0
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 4, 1))
    c.send(c.mav.param_request_read_encode(1, 1, b"SR0_POSITION", -1))
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "SR0_POSITION").param_value == 4
    c.send(c.mav.param_set_encode(1, 1, b"SR0_EXTRA1", 10, M.MAV_PARAM_TYPE_INT16))
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "SR0_EXTRA1").param_value == 10
    c.log.clear()
    c.step(0.1, 10)
    assert 9 <= len(c.of_type("ATTITUDE")) <= 11 and 3 <= len(c.of_type("GLOBAL_POSITION_INT")) <= 5
