"""Telemetry content (units, frames, signs) and the remaining commands, on the virtual clock."""

import math

import pymap3d
import pytest

from mockutil import M, ap_airborne, ap_set_mode, ready_vehicle


def _latest(c, t):
    msgs = c.of_type(t)
    assert msgs, t
    return msgs[-1]


def test_telemetry_fields_while_accelerating_north():
    # ideal vehicle: exact kinematics, no overshoot or telemetry noise (the calibrated response is tested in test_mock_response.py)
    fleet, c = ap_airborne(10.0, ideal=True)
    v = fleet.vehicles[0]
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1))
    c.step(0.1, 5)
    bat0 = _latest(c, "BATTERY_STATUS")
    for _ in range(10):  # 1 s of acceleration towards 4 m/s north
        c.velocity(4.0, 0.0, 0.0)
        c.step(0.1)
    att = _latest(c, "ATTITUDE")
    assert att.pitch < -0.05 and abs(att.roll) < 0.01  # nose down to accelerate forward
    assert att.time_boot_ms == pytest.approx(fleet.clock.now() * 1000, abs=110)
    for _ in range(40):
        c.velocity(4.0, 0.0, 0.0)
        c.step(0.1)
    gpi = _latest(c, "GLOBAL_POSITION_INT")
    assert gpi.vx == pytest.approx(400, abs=5) and abs(gpi.vy) <= 1 and abs(gpi.vz) <= 2  # cm/s
    assert gpi.relative_alt == pytest.approx(10000, abs=150)  # mm
    assert gpi.alt == pytest.approx((v.home.alt_m + 10.0) * 1000, abs=150)
    lat, lon, alt = v.home.to_geodetic(*v.position_ned_m)
    assert gpi.lat == pytest.approx(lat * 1e7, abs=30) and gpi.lon == pytest.approx(lon * 1e7, abs=30)
    n, e, _ = pymap3d.geodetic2ned(gpi.lat * 1e-7, gpi.lon * 1e-7, gpi.alt * 1e-3,
                                   v.home.lat_deg, v.home.lon_deg, v.home.alt_m)
    lpn = _latest(c, "LOCAL_POSITION_NED")
    assert lpn.x == pytest.approx(n, abs=0.5) and lpn.y == pytest.approx(e, abs=0.1)
    assert lpn.vx == pytest.approx(4.0, abs=0.05) and lpn.z == pytest.approx(-10.0, abs=0.15)
    hud = _latest(c, "VFR_HUD")
    assert hud.groundspeed == pytest.approx(4.0, abs=0.05) and hud.alt == pytest.approx(v.home.alt_m + 10, abs=0.2)
    assert hud.throttle > 0 and abs(hud.climb) < 0.05
    gps = _latest(c, "GPS_RAW_INT")
    assert gps.fix_type == 3 and gps.satellites_visible >= 6
    assert gps.vel == pytest.approx(400, abs=5)
    assert min(gps.cog, 36000 - gps.cog) < 100  # course over ground: north, cdeg
    sys_status = _latest(c, "SYS_STATUS")
    assert 10000 < sys_status.voltage_battery < 12700 and sys_status.current_battery > 0
    bat = _latest(c, "BATTERY_STATUS")
    assert bat.current_consumed > bat0.current_consumed  # mAh while armed
    assert bat.voltages[0] == sys_status.voltage_battery
    hb = _latest(c, "HEARTBEAT")
    assert hb.system_status == M.MAV_STATE_ACTIVE and hb.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    ess = _latest(c, "EXTENDED_SYS_STATE")
    assert ess.landed_state == M.MAV_LANDED_STATE_IN_AIR


def test_condition_yaw_and_heading_fields():
    fleet, c = ap_airborne(5.0)
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 5, 1))
    c.command_long(M.MAV_CMD_CONDITION_YAW, 90, 30, 1, 0)
    assert c.ack(M.MAV_CMD_CONDITION_YAW) == M.MAV_RESULT_ACCEPTED
    c.step(0.1, 30)
    assert _latest(c, "ATTITUDE").yaw == pytest.approx(math.pi / 2, abs=0.01)
    assert _latest(c, "GLOBAL_POSITION_INT").hdg == pytest.approx(9000, abs=50)
    assert _latest(c, "VFR_HUD").heading == pytest.approx(90, abs=1)
    ap_set_mode(c, "LOITER")
    c.command_long(M.MAV_CMD_CONDITION_YAW, 0, 30, 1, 0)
    assert c.ack(M.MAV_CMD_CONDITION_YAW) == M.MAV_RESULT_FAILED  # only in GUIDED


def test_do_change_speed_limits_velocity():
    # ideal vehicle: exact kinematics, no overshoot or telemetry noise (the calibrated response is tested in test_mock_response.py)
    fleet, c = ap_airborne(5.0, ideal=True)
    v = fleet.vehicles[0]
    c.command_long(M.MAV_CMD_DO_CHANGE_SPEED, 1, 2.0, -1)
    assert c.ack(M.MAV_CMD_DO_CHANGE_SPEED) == M.MAV_RESULT_ACCEPTED
    for _ in range(50):
        c.velocity(6.0, 0.0, 0.0)
        c.step(0.1)
    assert v.vn == pytest.approx(2.0, abs=0.02)


def test_ardupilot_reposition_and_rtl_command():
    fleet, c = ap_airborne(5.0)
    v = fleet.vehicles[0]
    lat, lon, _ = v.home.to_geodetic(-12.0, 7.0, 0.0)
    c.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 0, 0, float("nan"),
                  int(round(lat * 1e7)), int(round(lon * 1e7)), 6.0)
    assert c.ack(M.MAV_CMD_DO_REPOSITION) == M.MAV_RESULT_ACCEPTED
    c.step(0.1, 250)
    assert v.pn == pytest.approx(-12.0, abs=0.3) and v.pe == pytest.approx(7.0, abs=0.3)
    c.command_long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    assert c.ack(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    assert v.mode == "RTL"
    c.run_until(lambda: not v.armed, 120.0, 0.1)
    assert math.hypot(v.pn, v.pe) < 0.6


def test_px4_rtl_command_and_system_status_critical_on_failsafe():
    fleet, c = ready_vehicle("px4")
    v = fleet.vehicles[0]
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7)
    c.run_until(lambda: v.mode == "AUTO.LOITER" and not v.landed, 20.0)
    for _ in range(10):
        c.velocity(2.0, 0.0, 0.0)
        c.step(0.05)
    c.command_long(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    assert c.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
    c.step(0.05, 10)
    c.run_until(lambda: v.counters["offboard_failsafes"] == 1, 3.0)  # stream stopped
    c.step(0.1, 12)
    assert _latest(c, "HEARTBEAT").system_status == M.MAV_STATE_CRITICAL
    c.command_long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    assert c.ack(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    assert v.mode == "AUTO.RTL"
    c.run_until(lambda: not v.armed, 120.0, 0.1)
    assert math.hypot(v.pn, v.pe) < 0.6
