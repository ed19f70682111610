"""A ``tcp:`` link comes back when the peer drops it, as ArduCopter SITL does when the vehicle reboots.

Found in the real fault campaign (issue 22): SITL restarts its process on MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, the
TCP connection ends, and the new process listens on the same port again; the bridge's link never came back, so
the rebooted follower was lost for good. The transport reconnects without ever blocking its caller (the bridge's
fixed-rate loop), drops what is written while it is down, and counts the reconnects; sitl_mock's TCP side drops
a rebooting vehicle's connections the same way.
"""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavswarm.clock import WallClock
from mavswarm.vehicle import EndpointError, TcpTransport, Vehicle, open_transport, wait_reading
from mockutil import free_tcp_port, wait_for
from sitl_mock import Fleet, MockConfig, UdpFleetServer
from sitl_mock import WallClock as MockWallClock

# "never blocks": 99 % of the calls within a few ms, and none near the 1 s a sleeping reconnect (pymavlink's) takes;
# measured 0.2-0.6 ms for the longest call; the spread allows for this shared 2-core machine's scheduling
P99_CALL_S = 0.005
MAX_CALL_S = 0.1


def _listen(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", port))
    s.listen(4)
    return s


class Timed:
    """Calls the transport's recv/write, keeping the longest call's wall time."""

    def __init__(self, t):
        self.t = t
        self.calls_s: list[float] = []

    @property
    def max_s(self) -> float:
        return max(self.calls_s)

    @property
    def p99_s(self) -> float:
        c = sorted(self.calls_s)
        return c[int(0.99 * (len(c) - 1))]

    def recv(self) -> bytes:
        t0 = time.perf_counter()
        try:
            return self.t.recv()
        finally:
            self.calls_s.append(time.perf_counter() - t0)

    def write(self, data: bytes) -> None:
        t0 = time.perf_counter()
        try:
            self.t.write(data)
        finally:
            self.calls_s.append(time.perf_counter() - t0)


def _read_all(c: socket.socket, until: bytes, timeout_s: float = 3.0) -> bytes:
    c.settimeout(timeout_s)
    got = b""
    while until not in got:
        chunk = c.recv(4096)
        assert chunk, f"closed after {got!r}"
        got += chunk
    return got


# ------------------------------------------------------------------ the transport against a plain TCP server

def test_a_dropped_connection_comes_back_without_blocking_and_drops_what_was_written_meanwhile():
    srv = _listen()
    port = srv.getsockname()[1]
    t = open_transport(f"tcp:127.0.0.1:{port}")
    assert isinstance(t, TcpTransport)
    timed = Timed(t)
    c1, _ = srv.accept()
    c1.sendall(b"boot-1")
    assert wait_for(lambda: timed.recv() == b"boot-1", 3.0, "the first bytes")
    fd1 = t.fileno()
    # the peer goes away (SITL's process restarts): the connection closes and nothing listens for a while
    c1.close()
    srv.close()
    wait_for(lambda: (timed.recv(), t.fileno() is None)[1], 3.0, "the close seen (the dead socket let go)")
    assert t.reconnects == 0
    for _ in range(3):
        timed.write(b"STALE")
    assert t.tx_dropped == 3
    t_end = time.monotonic() + 0.5  # attempts refused meanwhile (at once, then 0.2 s later): no call waits
    while time.monotonic() < t_end:
        timed.recv()
        timed.write(b"STALE")
        time.sleep(0.005)
    assert t.reconnects == 0 and t.fileno() is None
    srv = _listen(port)  # the new process listens on the same port
    t_up = time.monotonic()
    try:
        wait_for(lambda: (timed.recv(), t.reconnects)[1] == 1, TcpTransport.BACKOFF_MAX_S + 1.0, "the reconnect",
                 poll_s=0.005)
        took_s = time.monotonic() - t_up
        c2, _ = srv.accept()
        timed.write(b"FRESH")
        got = _read_all(c2, b"FRESH")
        assert got == b"FRESH", got  # nothing written while it was down reached the new connection
        c2.sendall(b"boot-2")
        assert wait_for(lambda: timed.recv() == b"boot-2", 3.0, "bytes on the new connection")
        assert t.fileno() is not None and t.connected
        assert 0.5 <= t.last_outage_s < 0.5 + TcpTransport.BACKOFF_MAX_S + 1.0
        assert took_s < TcpTransport.BACKOFF_MAX_S + 0.5, took_s
        assert timed.p99_s < P99_CALL_S and timed.max_s < MAX_CALL_S, (timed.p99_s, timed.max_s)
        print(f"reconnected {took_s * 1e3:.0f} ms after the port listened again; {len(timed.calls_s)} calls, "
              f"99 % within {timed.p99_s * 1e3:.2f} ms, longest {timed.max_s * 1e3:.2f} ms; fd {fd1} -> {t.fileno()}")
        c2.close()
    finally:
        t.close()
        srv.close()


def test_a_reset_connection_comes_back_too():
    srv = _listen()
    try:
        t = open_transport(f"tcp:127.0.0.1:{srv.getsockname()[1]}")
        c1, _ = srv.accept()
        c1.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # RST on close
        c1.close()
        wait_for(lambda: (t.recv(), t.reconnects)[1] == 1, 3.0, "the reconnect after a reset")
        c2, _ = srv.accept()
        c2.sendall(b"x")
        assert wait_for(lambda: t.recv() == b"x", 3.0, "bytes after the reset")
        c2.close()
        t.close()
    finally:
        srv.close()


def test_the_backoff_doubles_to_its_bound():
    """Refused attempts at once, then 0.2, 0.4, 0.8, 1.6, 2, 2 s apart (on the clock the Vehicle binds)."""
    srv = _listen()
    t = open_transport(f"tcp:127.0.0.1:{srv.getsockname()[1]}")
    c1, _ = srv.accept()
    c1.close()
    srv.close()

    class Clock:
        now_s = 0.0

        def now(self):
            return self.now_s

    clock = Clock()
    t.bind_clock(clock)
    attempts = []
    real = t._reconnect

    def counting():
        before = t._next_try_s
        out = real()
        if t._next_try_s != before:
            attempts.append(round(clock.now_s, 3))
        return out

    t._reconnect = counting
    wait_for(lambda: (t.recv(), not t.connected)[1], 3.0, "the close seen")
    while clock.now_s < 9.0:
        t.recv()
        clock.now_s += 0.01
    gaps = [round(b - a, 1) for a, b in zip(attempts, attempts[1:])]
    assert attempts[0] < 0.05 and gaps[:6] == [0.2, 0.4, 0.8, 1.6, 2.0, 2.0], (attempts, gaps)
    t.close()


def test_nothing_listening_at_the_first_connect_is_an_endpoint_error():
    port = free_tcp_port()
    t0 = time.monotonic()
    try:
        open_transport(f"tcp:127.0.0.1:{port}")
    except EndpointError as exc:
        assert str(port) in str(exc) and "refused" in str(exc).lower(), exc
    else:
        raise AssertionError("no EndpointError with nothing listening")
    assert time.monotonic() - t0 < 1.0
    for bad in ("tcp:5760", "tcp:127.0.0.1:", "tcp:127.0.0.1:99999"):
        try:
            open_transport(bad)
        except EndpointError as exc:
            assert "expected tcp:HOST:PORT" in str(exc) and bad in str(exc), exc
        else:
            raise AssertionError(f"no EndpointError for {bad!r}")


def test_waiting_on_the_sockets_lets_go_of_a_dead_descriptor():
    """wait_reading must not keep selecting a socket that closed under it (it would spin until the tick ends)."""
    srv = _listen()
    clock = WallClock()
    v = Vehicle("v", open_transport(f"tcp:127.0.0.1:{srv.getsockname()[1]}"), clock, target_system=1)
    c1, _ = srv.accept()
    polls = [0]
    real = v.poll

    def counting():
        polls[0] += 1
        return real()

    v.poll = counting
    c1.close()
    srv.close()  # and nothing to reconnect to
    t0 = clock.now()
    wait_reading(clock, [v], t0 + 0.3)
    assert clock.now() - t0 >= 0.3 - 1e-3
    assert polls[0] <= 3, polls[0]  # the EOF is read once, then the wait sleeps out the tick
    assert v.transport.fileno() is None
    v.close()


# ------------------------------------------------------------------ sitl_mock over TCP, as ArduCopter SITL

def _tcp_fleet(count):
    fleet = Fleet(count, "ardupilot", clock=MockWallClock(), config=MockConfig(ekf_ready_delay_s=0.5))
    return fleet, UdpFleetServer(fleet, base_port=0, tcp_base_port=0).start()


def _streaming(v, clock, boot_ms_over=5000):
    """Ask for telemetry and wait for positions well into the boot: a reboot is seen by time_boot_ms going back
    by more than 2 s, and the new boot's first position comes a second or so after it (asked for again)."""
    v.request_streams(20.0)
    assert v.wait_for(lambda: v.state.have_position and v.state.time_boot_ms > boot_ms_over, 10.0)


def _rejoined(v, clock, timeout_s=10.0):
    """After the reboot: the link back, a new heartbeat, telemetry asked for again (ArduPilot streams nothing
    on a new boot until asked) and flowing on the same Vehicle."""
    assert v.wait_for(lambda: v.link_reconnects >= 1, timeout_s), "the link did not come back"
    t_back = clock.now()
    assert v.wait_for(lambda: v.last_heartbeat_s > t_back, 5.0), "no heartbeat on the new connection"
    v.request_streams(20.0)
    assert v.wait_for(lambda: v.reboots == 1 and v.state.have_position and v.seconds_since_position() < 0.2, 5.0)


def test_a_vehicle_rebooted_by_command_comes_back_on_the_same_vehicle_object():
    fleet, srv = _tcp_fleet(1)
    clock = WallClock()
    try:
        v = Vehicle("follower1", open_transport(srv.connection_strings(0)[1]), clock)
        tr = v.transport
        v.wait_heartbeat(5.0)
        _streaming(v, clock)
        assert v.command_long(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == mavlink.MAV_RESULT_ACCEPTED
        _rejoined(v, clock)
        assert srv.counters["tcp_closed_on_reboot"] == 1  # the mock closed it, as SITL's restart does
        assert v.transport is tr and v.counters["link_reconnects"] == 1 and fleet.vehicles[0].counters["boots"] == 2
        assert tr.last_outage_s < 1.0
        v.close()
    finally:
        srv.stop()


def test_a_reboot_fault_drops_only_that_vehicles_tcp_clients():
    fleet, srv = _tcp_fleet(2)
    clock = WallClock()
    try:
        vs = [Vehicle(f"v{i}", open_transport(srv.connection_strings(i)[1]), clock) for i in range(2)]
        for v in vs:
            v.wait_heartbeat(5.0)
            _streaming(v, clock)
        fleet.add_fault({"kind": "reboot", "vehicle": 1, "at_s": 0.2})
        _rejoined(vs[1], clock)
        assert vs[0].wait_for(lambda: vs[0].seconds_since_position() < 0.2, 2.0)  # read what it kept sending
        assert vs[0].link_reconnects == 0 and vs[0].reboots == 0 and fleet.vehicles[0].counters["boots"] == 1
        assert srv.counters["tcp_closed_on_reboot"] == 1
        for v in vs:
            v.close()
    finally:
        srv.stop()


# ------------------------------------------------------------------ the bridge over TCP: a rebooted follower rejoins

def test_the_bridge_flies_a_follower_rebooted_behind_its_tcp_link_back_into_the_formation(tmp_path):
    """test_bridge_faults' rejoin, flown over the mock's TCP ports as over ArduCopter SITL's: the reboot closes the
    follower's connection, the bridge's link comes back on its own and the rejoin brings the vehicle back.

    One virtual clock drives both sides (the server's sockets are read on each advance, then the fleet steps),
    so the flight takes seconds, not minutes, and is the same on a loaded machine."""
    from mavswarm.bridge import Bridge
    from mavswarm.clock import VirtualClock
    from sitl_mock import VirtualClock as MockClock
    from test_bridge import NAMES, at_formation_time, mock_scenario

    sc = mock_scenario(on_reboot="rejoin", rejoin_timeout_s=90.0, lost_link_abort_s=10.0)
    fleet = Fleet(count=3, personality="ardupilot", clock=MockClock(), config=MockConfig(ideal=True))
    srv = UdpFleetServer(fleet, base_port=0, tcp_base_port=0)
    srv.open()
    clock = VirtualClock()

    def pump(dt_s):  # one iteration of the server's loop, on the virtual clock
        for key, _ in srv._sel.select(0):
            kind, i = key.data
            if kind == "listen":
                srv._accept(i)
            elif kind == "tcp":
                srv._read_tcp(i, key.fileobj)
        fleet.step(dt_s)

    clock.on_advance(pump)
    vs = []
    try:
        vs += [Vehicle(NAMES[i], open_transport(srv.connection_strings(i)[1]), clock, i + 1) for i in range(3)]
        bridge = Bridge(sc, vs, clock, log_dir=tmp_path)
        bridge.setup()
        at_formation_time(clock, bridge, 5.0, lambda: fleet.restart(1))
        summary = bridge.run(30.0)
        texts = [e for _, e in summary.events]
        assert summary.outcome == "converged", texts
        assert srv.counters["tcp_closed_on_reboot"] == 1
        k_back = next(k for k, e in enumerate(texts) if e.startswith("follower2: link re-established (tcp:"))
        k_reboot = next(k for k, e in enumerate(texts) if e.startswith("follower2 rebooted mid-flight"))
        assert k_back < k_reboot and "follower2 rejoined its slot" in texts[k_reboot:]
        assert summary.counters["follower2"]["link_reconnects"] == 1 and summary.counters["follower2"]["reboots"] == 1
        assert "link_reconnects" not in summary.counters["leader"] and "link_reconnects" not in summary.counters[
            "follower3"]
        assert fleet.vehicles[1].counters["boots"] == 2 and fleet.vehicles[1].armed
    finally:
        for v in vs:
            v.close()
        srv.close()
