"""Interop with real clients from PyPI: MAVProxy (ArduPilot personality) and MAVSDK 4.x (both personalities).

These are hard requirements, not optional checks: if MAVProxy or mavsdk is
missing the tests fail (install the ``test`` extra).
"""

import subprocess
import sys
import time

import pytest

from mockutil import OutputLines, free_udp_port, stop_process, wait_for

from sitl_mock import Fleet, MockConfig, UdpFleetServer, WallClock

pytestmark = [pytest.mark.interop, pytest.mark.slow]


class _Lines(OutputLines):
    """MAVProxy's output lines; wait for one containing a text, with a timeout."""

    def seen(self, pattern, timeout_s):
        """Whether a line containing ``pattern`` came (so far, or within ``timeout_s``)."""
        try:
            self.wait(pattern, timeout_s, anywhere=True)
            return True
        except AssertionError:
            return False

    def wait(self, pattern, timeout_s=15.0, anywhere=False):
        """Wait for a line containing ``pattern`` after the previous match (or anywhere so far)."""
        if anywhere and any(pattern in line for line in self.all):
            return next(line for line in self.all if pattern in line)
        for line in self.new_lines(timeout_s):
            if pattern in line:
                return line
        raise AssertionError(f"MAVProxy never printed {pattern!r}; output:\n{''.join(self.all[-40:])}")


def test_mavproxy_connects_changes_mode_arms_and_takes_off(tmp_path):
    """MAVProxy driven line by line through its stdin (a pipe, no terminal)."""
    fleet = Fleet(1, "ardupilot", clock=WallClock(speedup=4.0),
                  # at 4x, DISARM_DELAY (10 s) would be 2.5 s of wall time between "ARMED" and "takeoff":
                  # too tight for a loaded CI machine
                  config=MockConfig(ekf_ready_delay_s=2.0, disarm_delay_s=60.0))
    srv = UdpFleetServer(fleet, base_port=0).start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{srv.udp_ports[0]}",
         "--state-basedir", str(tmp_path), "--default-modules=mode,arm,param,wp,cmdlong,misc,rally,fence"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
        cwd=str(tmp_path))
    out = _Lines(proc.stdout)
    v = fleet.vehicles[0]

    def cmd(line):
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
    try:
        out.wait("Detected vehicle 1:1", 20)
        out.wait("online system 1")
        # Copter announces estimator readiness once, by STATUSTEXT ("AP: ..." in MAVProxy). A MAVProxy slower
        # to start than the 0.5 s the mock takes to get ready misses it: then reboot the vehicle, now that
        # MAVProxy is online, and watch it come up again
        if not out.seen("EKF3 IMU0 is using GPS", timeout_s=3.0):
            fleet.restart(0)
            out.wait("EKF3 IMU0 is using GPS")
        cmd("mode guided")
        out.wait("DO_SET_MODE: ACCEPTED")
        out.wait("Received", 15, anywhere=True)  # "Received 13 parameters": MAVProxy downloaded the parameter list
        cmd("arm throttle")
        out.wait("ARMED")
        cmd("takeoff 5")
        out.wait("NAV_TAKEOFF: ACCEPTED")
        wait_for(lambda: v.pd <= -4.8, 15, "vehicle to climb to 5 m")
        assert v.mode == "GUIDED" and v.armed
        # MAVProxy asked for telemetry (REQUEST_DATA_STREAM), which Copter only streams on request
        # Copter streams nothing until asked; MAVProxy asks (REQUEST_DATA_STREAM, all streams) every 15 s
        # or at once when its stream rate setting changes
        cmd("set streamrate 5")
        wait_for(lambda: v.message_rates_hz().get("GLOBAL_POSITION_INT", 0) == 5.0, 5, "streams requested")
        assert v.message_rates_hz()["ATTITUDE"] == 5.0
        assert v.counters["commands"] >= 3 and v.counters["handler_errors"] == 0
        # mission download (MAVProxy's wp module): Copter's mission holds home as item 0
        cmd("wp list")
        out.wait("Saved 1 waypoints", 10)
        assert v.counters["mission_downloads"] >= 1
        cmd("mode land")
        out.wait("DO_SET_MODE: ACCEPTED")
        wait_for(lambda: v.mode == "LAND", 5, "LAND")
    finally:
        stop_process(proc)  # MAVProxy's own "exit" takes many seconds to tear its threads down
        srv.stop()


def test_mavproxy_non_interactive_flies_from_command_line(tmp_path):
    """``mavproxy.py --non-interactive`` with only ``--cmd``: MAVProxy's ``repeat`` re-issues the commands
    until each succeeds (a repeated ``mode guided`` is a no-op, ``arm throttle`` when armed is ACCEPTED,
    ``takeoff`` once airborne FAILED, all as on Copter)."""
    fleet = Fleet(1, "ardupilot", clock=WallClock(speedup=4.0),
                  # at 4x, DISARM_DELAY (10 s) would be 2.5 s of wall time between "ARMED" and "takeoff":
                  # too tight for a loaded CI machine
                  config=MockConfig(ekf_ready_delay_s=2.0, disarm_delay_s=60.0))
    srv = UdpFleetServer(fleet, base_port=0).start()
    cmds = "repeat add 1 mode guided; repeat add 1 arm throttle; repeat add 1 takeoff 5"
    proc = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{srv.udp_ports[0]}",
         "--non-interactive", "--state-basedir", str(tmp_path), "--default-modules=mode,arm,param,misc,cmdlong",
         f"--cmd={cmds}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
        cwd=str(tmp_path))
    out = _Lines(proc.stdout)
    v = fleet.vehicles[0]
    try:
        out.wait("Detected vehicle 1:1", 20)
        # MAVProxy prints ACKs and heartbeat-derived state ("ARMED") in no fixed order
        out.wait("DO_SET_MODE: ACCEPTED", 15, anywhere=True)
        out.wait("ARMED", 15, anywhere=True)
        out.wait("NAV_TAKEOFF: ACCEPTED", 15, anywhere=True)
        wait_for(lambda: v.pd <= -4.8, 15, "vehicle to climb to 5 m")
        assert v.mode == "GUIDED" and v.armed and v.counters["handler_errors"] == 0
        assert v.counters["commands"] >= 3
    finally:
        stop_process(proc)
        srv.stop()


def test_mavsdk_px4_arm_takeoff_offboard_velocity():
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission_raw import MissionRaw
    from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    port = free_udp_port()
    fleet = Fleet(1, "px4", clock=WallClock(speedup=2.0), config=MockConfig(ekf_ready_delay_s=2.0))
    # PX4 SITL pushes to the GCS port (14540 + i); MAVSDK listens with udpin
    srv = UdpFleetServer(fleet, base_port=0, outs=[("127.0.0.1", port)]).start()
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    v = fleet.vehicles[0]
    try:
        assert int(m.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0
        system = m.first_autopilot(10.0)
        assert system is not None
        tel, act, off = Telemetry(system), Action(system), Offboard(system)
        wait_for(lambda: (h := tel.health()).is_global_position_ok and h.is_home_position_ok and h.is_armable,
                 10, "MAVSDK health ok")
        assert tel.flight_mode() == FlightMode.HOLD
        # mission download on connect must not hang: PX4 answers an empty mission
        t0 = time.monotonic()
        assert MissionRaw(system).download_mission() == []
        assert time.monotonic() - t0 < 5.0 and v.counters["mission_downloads"] >= 1
        act.arm()
        wait_for(lambda: tel.armed(), 5, "armed in telemetry")
        act.takeoff()
        wait_for(lambda: tel.position().relative_altitude_m > 2.0, 15, "takeoff")
        wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 10, "HOLD after takeoff")
        off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        off.start()  # MAVSDK keeps streaming the set-point at 20 Hz
        wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 5, "OFFBOARD")
        # PX4's calibrated response: 40 % at once, then a slow creep towards the set-point
        wait_for(lambda: tel.velocity_ned().north_m_s > 1.5, 10, "north velocity towards 2 m/s")
        # ... reported: PX4's velocity estimate drifts from the truth (the personality's velocity_bias_m_s),
        # and its loop flies the estimate, so the truth is within a few drifts of what MAVSDK saw
        drift = 3.0 * v.cfg.velocity_bias_m_s
        assert v.mode == "OFFBOARD" and 1.5 - drift <= v.vn <= 2.05 + drift
        off.stop()  # back to Hold
        wait_for(lambda: v.mode == "AUTO.LOITER", 5, "hold after offboard stop")
        wait_for(lambda: abs(tel.velocity_ned().north_m_s) < 0.3, 10, "stopped")
        act.land()
        wait_for(lambda: not tel.armed(), 30, "landed and disarmed")
        assert v.counters["handler_errors"] == 0 and v.counters["bad_data"] == 0
    finally:
        m.destroy()
        srv.stop()


def test_mavsdk_ardupilot_health_arm_takeoff_offboard_velocity_and_a_parameter():
    """MAVSDK 4.1 on the ArduPilot personality, as on ArduCopter SITL 4.7-dev (measured over its TCP port).

    MAVSDK derives is_global_position_ok from SYS_STATUS (GPS present and healthy; GPS_RAW_INT only
    as a fallback) and is_home_position_ok from any HOME_POSITION, which it requests itself.  Copter
    streams nothing unasked (SRx / MAVx_ rates 0) and MAVSDK asks only for HOME_POSITION, so on real
    SITL as on the mock the global flag stays false until the script asks for the health stream
    (``set_rate_health``: SYS_STATUS); then both flags come within 2 s.
    """
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
    from mavsdk.plugins.param import Param
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    fleet = Fleet(1, "ardupilot", clock=WallClock(speedup=2.0), config=MockConfig(ekf_ready_delay_s=2.0))
    srv = UdpFleetServer(fleet, base_port=0).start()
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    v = fleet.vehicles[0]
    try:
        assert int(m.add_any_connection(f"udpout://127.0.0.1:{srv.udp_ports[0]}")) == 0
        system = m.first_autopilot(10.0)
        assert system is not None
        tel, act, off, par = Telemetry(system), Action(system), Offboard(system), Param(system)
        # home comes unasked (MAVSDK requests HOME_POSITION); the global flag needs SYS_STATUS
        wait_for(lambda: tel.health().is_home_position_ok, 10, "MAVSDK home position ok")
        assert not tel.health().is_global_position_ok
        tel.set_rate_health(2.0)
        tel.set_rate_position(10.0)  # GLOBAL_POSITION_INT: position and velocity_ned (Copter streams nothing unasked)
        wait_for(lambda: (h := tel.health()).is_global_position_ok and h.is_home_position_ok and h.is_armable,
                 10, "MAVSDK health ok after set_rate_health")
        assert par.get_param_float("WPNAV_SPEED") == pytest.approx(v.get_param("WPNAV_SPEED"))
        assert par.get_param_float("GUID_TIMEOUT") == pytest.approx(3.0)
        act.set_takeoff_altitude(5.0)
        act.arm()
        wait_for(lambda: tel.armed(), 10, "armed in telemetry")
        act.takeoff()
        wait_for(lambda: tel.position().relative_altitude_m > 4.0, 20,
                 f"takeoff to 5 m (mock: {v.mode}, armed {v.armed}, alt {-v.pd:.1f} m)")
        off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        off.start()  # GUIDED velocity set-points, streamed by MAVSDK
        wait_for(lambda: tel.velocity_ned().north_m_s > 1.9, 10, "north velocity 2 m/s")
        assert v.mode == "GUIDED" and v.vn == pytest.approx(2.0, abs=0.1)
        off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        wait_for(lambda: abs(tel.velocity_ned().north_m_s) < 0.3, 10, "stopped")
        off.stop()
        act.land()
        wait_for(lambda: not tel.armed(), 40, "landed and disarmed")
        assert tel.flight_mode() in (FlightMode.LAND, FlightMode.HOLD, FlightMode.UNKNOWN) or not tel.armed()
        assert v.counters["handler_errors"] == 0 and v.counters["bad_data"] == 0
    finally:
        m.destroy()
        srv.stop()
