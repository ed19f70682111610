"""UDP/TCP server and the ``sitl-mock`` CLI, driven by real sockets and pymavlink."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from mockutil import M, UdpPeer, free_port_block, wait_for

from sitl_mock import Fleet, MockConfig, UdpFleetServer, VirtualClock, WallClock, signing_key_from_text

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args, env=None):
    e = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if env:
        e.update(env)
    return subprocess.Popen([sys.executable, "-m", "sitl_mock", "--exit-with-parent", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=e, cwd=REPO)


def _ready_lines(p, n, timeout_s=15.0):
    lines = []
    t_end = time.monotonic() + timeout_s
    while len(lines) < n:
        assert time.monotonic() < t_end, f"only {len(lines)} ready lines"
        line = p.stdout.readline()
        assert line, f"sitl-mock exited early: {p.stderr.read()}"
        if " ready: " in line:
            lines.append(line.strip())
    return lines


def _stop(p):
    p.send_signal(signal.SIGTERM)
    try:
        return p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()


@pytest.fixture
def server():
    servers = []

    def make(count=1, personality="ardupilot", clock=None, **kw):
        fleet = Fleet(count, personality, clock=clock or WallClock(), config=MockConfig(ekf_ready_delay_s=0.5))
        srv = UdpFleetServer(fleet, base_port=0, **kw).start()
        servers.append(srv)
        return fleet, srv
    yield make
    for s in servers:
        s.stop()


def test_every_peer_that_talked_gets_telemetry(server):
    fleet, srv = server(1)
    a, b = UdpPeer(srv.udp_ports[0]), UdpPeer(srv.udp_ports[0])
    try:
        assert a.wait("HEARTBEAT").get_srcSystem() == 1
        assert b.wait("HEARTBEAT").get_srcSystem() == 1
        a.send(a.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1))
        a.wait("GLOBAL_POSITION_INT")
        b.wait("GLOBAL_POSITION_INT")  # b never asked, but it is a peer: it sees the stream too
        # a command ACK reaches the peers as well (broadcast like SITL's serial0 + MAVProxy outputs)
        b.send(b.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        assert b.wait("COMMAND_ACK").result == M.MAV_RESULT_ACCEPTED
        assert a.wait("AUTOPILOT_VERSION")
    finally:
        a.close()
        b.close()


def test_peer_table_is_bounded(server):
    fleet, srv = server(1)
    peers = [UdpPeer(srv.udp_ports[0]) for _ in range(40)]
    try:
        for p in peers:
            p.send(p.mav.heartbeat_encode(6, 8, 0, 0, 0))
        wait_for(lambda: srv.counters["peers_evicted"] >= 8, 5, "8 evictions")
        assert len(srv._peers[0]) == 32 and srv.counters["peers_evicted"] == 8
        assert peers[-1].wait("HEARTBEAT").get_srcSystem() == 1  # the newest peers are served
    finally:
        for p in peers:
            p.close()


def test_tcp_and_out_push(server):
    out_sock = UdpPeer(bind_port=0)
    fleet, srv = server(2, "px4", tcp_base_port=0, outs=[("127.0.0.1", out_sock.port)])
    try:
        # vehicle 0 pushes to port, vehicle 1 to port + 1 (PX4 SITL style); nobody talked first
        hb = out_sock.wait("HEARTBEAT", heartbeat=False)
        assert hb.get_srcSystem() == 1 and hb.autopilot == M.MAV_AUTOPILOT_PX4
        t = mavutil.mavlink_connection(f"tcp:127.0.0.1:{srv.tcp_ports[1]}", source_system=255)
        try:
            hb = t.wait_heartbeat(timeout=5)
            assert hb is not None and hb.get_srcSystem() == 2
            t.mav.command_long_send(2, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
            ack = t.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        finally:
            t.close()
        assert srv.connection_strings(1)[1] == f"tcp:127.0.0.1:{srv.tcp_ports[1]}"
    finally:
        out_sock.close()


def test_server_with_virtual_clock_and_speedup(server):
    clock = VirtualClock()
    fleet, srv = server(1, clock=clock, speedup=20.0)
    p = UdpPeer(srv.udp_ports[0])
    try:
        p.wait("HEARTBEAT")
        t0w, t0s = time.monotonic(), clock.now()
        wait_for(lambda: clock.now() - t0s >= 4.0, 5.0, "4 simulated seconds")
        assert (clock.now() - t0s) / (time.monotonic() - t0w) > 10.0
    finally:
        p.close()


def test_udp_flood_and_garbage_do_not_stall(server):
    fleet, srv = server(1)
    p = UdpPeer(srv.udp_ports[0])
    try:
        p.wait("HEARTBEAT")
        junk = os.urandom(1400)
        for _ in range(3000):
            p.sock.sendto(junk, p.addr)
        # a command sent inside the flood may be dropped with it (like a saturated radio); clients retry,
        # and the vehicle answers within a couple of retries once the burst has been discarded
        t0 = time.monotonic()
        ack = None
        for _ in range(10):
            p.send(p.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
            try:
                ack = p.wait("COMMAND_ACK", timeout_s=0.5)
                break
            except AssertionError:
                continue
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert time.monotonic() - t0 < 5.0
        v = fleet.vehicles[0]
        assert v.counters["bad_data"] > 0 or v.counters["flood_dropped_bytes"] > 0
        assert p.wait("HEARTBEAT")
    finally:
        p.close()


def test_cli_three_vehicles_distinct_sysids_and_sigterm():
    base = free_port_block(3)
    p = _cli("--count", "3", "--base-port", str(base), "--speedup", "2")
    try:
        lines = _ready_lines(p, 3)
        for i, line in enumerate(lines):
            assert f"vehicle {i} sysid {i + 1}" in line and f"udpout:127.0.0.1:{base + 10 * i}" in line
        for i in range(3):
            peer = UdpPeer(base + 10 * i)
            try:
                hb = peer.wait("HEARTBEAT")
                assert hb.get_srcSystem() == i + 1 and hb.get_srcComponent() == 1
                assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
            finally:
                peer.close()
    finally:
        rc = _stop(p)
    assert rc == 0
    assert "Traceback" not in p.stderr.read()


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("watch", [True, False])
def test_cli_exit_with_parent_leaves_no_vehicle_behind_a_killed_parent(tmp_path, watch):
    """A parent killed without its clean-up (a test runner SIGKILLed, a script's crash): with --exit-with-parent
    its sitl-mock stops on its own, cleanly (a line saying why, no traceback); without it, the mock is orphaned and runs on."""
    base = free_port_block(1)
    err = tmp_path / "mock.err"
    code = ("import subprocess, sys\n"
            f"p = subprocess.Popen([sys.executable, '-m', 'sitl_mock', '--base-port', '{base}'"
            f"{', ' + repr('--exit-with-parent') if watch else ''}], stdout=subprocess.PIPE, text=True,"
            f" stderr=open({str(err)!r}, 'w'), cwd={REPO!r})\n"
            "print(p.pid, flush=True); print(p.stdout.readline(), end='', flush=True)\n"
            "import time; time.sleep(600)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    child = None
    try:
        child = int(parent.stdout.readline())
        assert " ready: " in parent.stdout.readline()
        parent.kill()
        parent.wait(10)
        if watch:
            wait_for(lambda: not _alive(child), 10, "the orphaned sitl-mock to stop")
            assert "parent process" in err.read_text() and "Traceback" not in err.read_text()
        else:  # the control: the same mock without the flag outlives its parent
            time_end = time.monotonic() + 1.0
            while time.monotonic() < time_end:
                assert _alive(child)
                time.sleep(0.1)
    finally:
        if parent.poll() is None:
            parent.kill()
        if child is not None and _alive(child):
            os.kill(child, signal.SIGKILL)


def test_a_set_point_acts_from_when_it_arrives_not_from_the_tick_before_it():
    """The server's loop steps the vehicles to the instant it reads a datagram before the vehicle reads it: a
    set-point that arrives late in a tick (or after the mock's process was kept off the CPU: the coarsest tick the
    mock allows, 0.1 s, stands for such a stall) acts from its arrival. Before, it acted from the previous tick,
    up to a stall earlier than it was sent: the response looked faster than the vehicle's, and `mavswarm identify`
    on a loaded machine fitted a lag 3-8 % short (bench/identify_load.py)."""
    from mockutil import ap_airborne

    accel = 1.8
    fleet, _ = ap_airborne(ideal=True, velocity_tau_s=0.5, accel_max_m_s2=accel, physics_dt_s=0.1)
    v = fleet.vehicles[0]
    srv = UdpFleetServer(fleet, base_port=0, speedup=1.0).start()
    peer = UdpPeer(srv.udp_ports[0])
    try:
        peer.wait("HEARTBEAT")
        t_prev = v.t_s
        wait_for(lambda: v.t_s > t_prev + 0.05, 5, "a tick", poll_s=0.001)  # just after it: the next is 0.1 s away
        tick_sim, tick_wall = v.t_s, time.monotonic()
        wait_for(lambda: time.monotonic() >= tick_wall + 0.08, 5, "late in the tick", poll_s=0.001)
        sent_sim = tick_sim + (time.monotonic() - tick_wall)  # it arrives at or after this (simulated) instant
        peer.send(peer.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0,
                                                                5.0, 0, 0, 0, 0, 0, 0, 0))
        wait_for(lambda: v.vn > 0.0, 5, "the set-point to act")
        # accelerating at most `accel` from its arrival on (the old loop: accel x 0.1 s from the tick before)
        assert v.vn <= accel * (v.t_s - sent_sim) + 0.05, (v.vn, v.t_s - sent_sim)
    finally:
        peer.close()
        srv.stop()


def test_cli_tcp_and_out_like_sitl():
    base = free_port_block(2, tcp=True)
    # PX4 SITL style: vehicle i pushes to port + i
    out_port = free_port_block(2, step=1)
    listener, second = UdpPeer(bind_port=out_port), UdpPeer(bind_port=out_port + 1)
    p = _cli("--count", "2", "--personality", "px4", "--base-port", str(base), "--tcp", "--tcp-base-port", str(base),
             "--out", f"127.0.0.1:{listener.port}", "--home", "47.397742,8.545594,488")
    try:
        lines = _ready_lines(p, 2)
        assert f"tcp:127.0.0.1:{base + 10}" in lines[1] and f"udpin:127.0.0.1:{listener.port + 1}" in lines[1]
        hb = listener.wait("HEARTBEAT", heartbeat=False)
        assert hb.get_srcSystem() == 1 and hb.autopilot == M.MAV_AUTOPILOT_PX4
        assert second.wait("HEARTBEAT", heartbeat=False).get_srcSystem() == 2
        t = mavutil.mavlink_connection(f"tcp:127.0.0.1:{base + 10}", source_system=255)
        try:
            assert t.wait_heartbeat(timeout=5).get_srcSystem() == 2
            gp = t.recv_match(type="HOME_POSITION", blocking=True, timeout=5)
            assert gp is not None and abs(gp.latitude * 1e-7 - 47.397742) < 1e-4
        finally:
            t.close()
    finally:
        listener.close()
        second.close()
        assert _stop(p) == 0


def _one_line_exit2(p):
    out, err = p.communicate(timeout=15)
    assert p.returncode == 2, (out, err)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("sitl-mock:"), err
    assert "Traceback" not in err
    return lines[0]


def test_cli_port_in_use_bad_option_bad_config(tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        port = busy.getsockname()[1]
        line = _one_line_exit2(_cli("--base-port", str(port)))
        assert str(port) in line and "in use" in line
    finally:
        busy.close()
    assert "--count" in _one_line_exit2(_cli("--count", "zero"))
    assert "--personality" in _one_line_exit2(_cli("--personality", "inav"))
    assert "unrecognized" in _one_line_exit2(_cli("--frobnicate"))
    assert "--home" in _one_line_exit2(_cli("--home", "91,8"))
    assert "--out" in _one_line_exit2(_cli("--out", "nohostport"))
    assert "--speedup" in _one_line_exit2(_cli("--speedup", "-3"))
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("velocity_tau_s: -1\n")
    line = _one_line_exit2(_cli("--config", str(cfg)))
    assert "bad.yaml" in line and "velocity_tau_s" in line
    cfg.write_text("faults:\n  - {kind: gps_jump, vehicle: 0, at_s: 1}\n")
    assert "faults[0].offset_ned_m: required for gps_jump" in _one_line_exit2(_cli("--config", str(cfg)))
    cfg.write_text("faults:\n  - {kind: outage, vehicle: 5, at_s: 1, duration_s: 1}\n")
    assert "faults[0].vehicle: expected 0..0" in _one_line_exit2(_cli("--config", str(cfg)))
    line = _one_line_exit2(_cli("--signing-key-file", str(tmp_path / "missing.key")))
    assert "missing.key" in line


def test_cli_signing_key_from_env_rejects_unsigned():
    base = free_port_block(1)
    passphrase = "mock-signing-passphrase"
    p = _cli("--base-port", str(base), env={"SITL_MOCK_SIGNING_KEY": passphrase})
    try:
        line = _ready_lines(p, 1)[0]
        assert passphrase not in line
        key = signing_key_from_text(passphrase)
        signed = UdpPeer(base, signing_key=key)
        plain = UdpPeer(base)
        try:
            hb = signed.wait("HEARTBEAT")
            assert hb._signed
            plain.send(plain.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
            with pytest.raises(AssertionError):
                plain.wait("COMMAND_ACK", timeout_s=1.0, heartbeat=False)
            signed.send(signed.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
            assert signed.wait("COMMAND_ACK").result == M.MAV_RESULT_ACCEPTED
        finally:
            signed.close()
            plain.close()
    finally:
        p.send_signal(signal.SIGINT)  # Ctrl-C is a clean shutdown too
        assert p.wait(10) == 0
        assert "Traceback" not in p.stderr.read()


def test_pymavlink_script_flies_ardupilot_guided_velocity():
    """A plain pymavlink client (mavutil) over UDP: GUIDED, arm, takeoff, velocity set-points, stop."""
    base = free_port_block(1)
    p = _cli("--base-port", str(base), "--speedup", "3")  # GUID_TIMEOUT 3 s = 1 s of wall time
    try:
        _ready_lines(p, 1)
        mav = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base}", source_system=255)
        try:
            mav.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert mav.wait_heartbeat(timeout=5) is not None
            assert mav.flightmode == "STABILIZE"
            mav.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)

            def ack(cmd):
                m = mav.recv_match(type="COMMAND_ACK", condition=f"COMMAND_ACK.command=={cmd}", blocking=True,
                                   timeout=5)
                assert m is not None, cmd
                return m.result
            # wait for the estimator (GPS 3-D fix), as a script for real SITL must
            wait_for(lambda: (m := mav.recv_match(type="GPS_RAW_INT", blocking=True, timeout=1)) and m.fix_type >= 3,
                     15, "GPS fix")
            mav.set_mode("GUIDED")
            assert ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
            mav.arducopter_arm()
            assert ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
            mav.mav.command_long_send(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5)
            assert ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
            wait_for(lambda: (m := mav.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1))
                     and m.relative_alt > 4800, 20, "takeoff to 5 m")
            start = mav.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=2)
            t_end = time.monotonic() + 10.0 / 3.0  # 10 s simulated
            while time.monotonic() < t_end:
                mav.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DC7,
                                                           0, 0, 0, 3.0, 0, 0, 0, 0, 0, 0, 0)
                mav.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.05)
            gp = mav.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=2)
            assert gp.vx == pytest.approx(300, abs=10)  # cm/s north
            import pymap3d
            n, e, _ = pymap3d.geodetic2ned(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt * 1e-3,
                                           start.lat * 1e-7, start.lon * 1e-7, start.alt * 1e-3)
            assert 15 < n < 32 and abs(e) < 1.0
            # stop sending: GUID_TIMEOUT then brake to a hover
            wait_for(lambda: (m := mav.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1))
                     and abs(m.vx) < 20, 5, "stop after GUID_TIMEOUT")
        finally:
            mav.close()
    finally:
        assert _stop(p) == 0
