"""UDP (and optional TCP) server exposing a :class:`~sitl_mock.fleet.Fleet` on 127.0.0.1.

Vehicle ``i`` listens on UDP ``base_port + 10*i`` (ArduPilot SITL numbering),
answers every peer that has sent it a datagram (until it is silent for
``peer_timeout_s``), optionally listens on TCP ``tcp_base_port + 10*i`` and
pushes to ``--out HOST:PORT`` (+ ``i``) destinations the way PX4 SITL pushes to
14540 + i.  A vehicle's reboot closes its accepted TCP connections, as
ArduPilot SITL's process restart does, and its listening socket keeps
accepting (clients connect again); UDP peers are kept.  The server is
single-threaded: one selector loop reads sockets, feeds the vehicles, steps
the fleet and sends what they produce.
"""

from __future__ import annotations

import errno
import os
import selectors
import socket
import threading
import time
from typing import Any, Sequence

__all__ = ["UdpFleetServer", "PortInUseError"]

_MAX_DATAGRAMS_PER_READ = 256
_MAX_PEERS = 32  # per vehicle: the oldest is forgotten when a new address appears (spoofed-source floods)
_MAX_TCP_CONNECTIONS = 8  # per vehicle


class PortInUseError(OSError):
    """A port the server needs is already taken (message names it)."""


class UdpFleetServer:
    """Serve a fleet over UDP/TCP.

    Parameters
    ----------
    fleet : Fleet
        The vehicles.  With a :class:`~sitl_mock.clock.WallClock` the server
        calls ``fleet.update()``; with a :class:`~sitl_mock.clock.VirtualClock`
        it advances the clock by ``speedup`` times the wall time elapsed.
    base_port : int
        UDP port of vehicle 0; vehicle ``i`` uses ``base_port + port_step*i``.
        0 picks free ports (see :attr:`udp_ports`).
    host : str
        Address to bind (default 127.0.0.1).
    tcp_base_port : int or None
        If given, also listen on TCP ``tcp_base_port + port_step*i`` (0 = free ports).
    outs : sequence of (host, port)
        Destinations pushed to by every vehicle: vehicle ``i`` sends to ``port + i``.
    speedup : float
        Only with a VirtualClock: simulated seconds per wall second.
    port_step : int
        Port spacing between instances (10 like ArduPilot SITL).
    """

    def __init__(self, fleet: Any, base_port: int = 5760, host: str = "127.0.0.1",
                 tcp_base_port: int | None = None, outs: Sequence[tuple[str, int]] = (),
                 speedup: float = 1.0, port_step: int = 10) -> None:
        self.fleet = fleet
        self.host = host
        self.base_port = int(base_port)
        self.tcp_base_port = tcp_base_port
        self.outs = [(h, int(p)) for h, p in outs]
        self.speedup = float(speedup)
        self.port_step = int(port_step)
        self._parent_pid: int | None = None
        #: the parent's pid once :meth:`stop_when_parent_exits` stopped the loop because it had gone, else 0
        self.parent_exited = 0
        self.udp_ports: list[int] = []
        self.tcp_ports: list[int] = []
        self._udp: list[socket.socket] = []
        self._tcp_listen: list[socket.socket] = []
        self._tcp_conns: list[dict[socket.socket, Any]] = []
        self._peers: list[dict[Any, float]] = []
        self._fixed_peers: list[list[Any]] = []
        self._sinks: list[Any] = []
        self._sel: selectors.BaseSelector | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters = {"tx_datagrams": 0, "tx_errors": 0, "rx_datagrams": 0, "flood_dropped_bytes": 0,
                         "tcp_tx_dropped": 0, "peers_evicted": 0, "tcp_refused": 0, "tcp_closed_on_reboot": 0}
        self._boots: list[int] = []  # each vehicle's boot count when its TCP connections were made

    # ------------------------------------------------------------ setup
    def open(self) -> None:
        """Bind every socket; raise :class:`PortInUseError` naming a busy port."""
        self._sel = selectors.DefaultSelector()
        try:
            for i in range(self.fleet.count):
                port = self.base_port + self.port_step * i if self.base_port else 0
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    s.bind((self.host, port))
                except OSError as e:
                    s.close()
                    if e.errno == errno.EADDRINUSE:
                        raise PortInUseError(e.errno, f"UDP port {port} on {self.host} is already in use") from None
                    raise OSError(e.errno, f"cannot bind UDP {self.host}:{port}: {e.strerror}") from None
                s.setblocking(False)
                self._udp.append(s)
                self.udp_ports.append(s.getsockname()[1])
                self._sel.register(s, selectors.EVENT_READ, ("udp", i))
                self._peers.append({})
                self._tcp_conns.append({})
                self._boots.append(self.fleet.vehicles[i].counters["boots"])
                fixed = [(h, p + i) for h, p in self.outs]
                self._fixed_peers.append(fixed)
                if self.tcp_base_port is not None:
                    tport = self.tcp_base_port + self.port_step * i if self.tcp_base_port else 0
                    t = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                    t.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    try:
                        t.bind((self.host, tport))
                    except OSError as e:
                        t.close()
                        if e.errno == errno.EADDRINUSE:
                            raise PortInUseError(e.errno, f"TCP port {tport} on {self.host} is already in use") from None
                        raise OSError(e.errno, f"cannot bind TCP {self.host}:{tport}: {e.strerror}") from None
                    t.listen(4)
                    t.setblocking(False)
                    self._tcp_listen.append(t)
                    self.tcp_ports.append(t.getsockname()[1])
                    self._sel.register(t, selectors.EVENT_READ, ("listen", i))
                sink = self._make_sink(i)
                self._sinks.append(sink)
                self.fleet.add_sink(i, sink)
        except BaseException:
            self.close()
            raise

    def connection_strings(self, i: int) -> list[str]:
        """Connection strings a client should use for vehicle ``i`` (pymavlink/MAVProxy syntax)."""
        out = [f"udpout:{self.host}:{self.udp_ports[i]}"]
        if self.tcp_ports:
            out.append(f"tcp:{self.host}:{self.tcp_ports[i]}")
        for h, p in self._fixed_peers[i]:
            out.append(f"udpin:{h}:{p}")
        return out

    def _make_sink(self, i: int) -> Any:
        sock = self._udp[i]
        peers = self._peers[i]
        fixed = self._fixed_peers[i]
        conns = self._tcp_conns[i]
        counters = self.counters

        def sink(frames: Sequence[bytes]) -> None:
            if conns:
                self._close_tcp_if_rebooted(i)  # before the new boot's first frames
            for addr in list(peers) + fixed:
                for f in frames:
                    try:
                        sock.sendto(f, addr)
                        counters["tx_datagrams"] += 1
                    except OSError:
                        counters["tx_errors"] += 1
            if conns:
                data = b"".join(frames)
                for c in list(conns):
                    try:
                        c.send(data)
                    except BlockingIOError:
                        counters["tcp_tx_dropped"] += 1
                    except OSError:
                        self._drop_tcp(i, c)
        return sink

    def _close_tcp_if_rebooted(self, i: int) -> None:
        """Vehicle ``i`` rebooted since its TCP clients connected: close their connections.

        ArduPilot SITL restarts its process on a reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN): every TCP
        connection ends, and the new process listens on the same port again.  A client learns of the
        reboot by losing its connection, and must connect again (PX4 SITL speaks MAVLink over UDP only).
        """
        boots = self.fleet.vehicles[i].counters["boots"]
        if boots != self._boots[i]:
            self._boots[i] = boots
            for c in list(self._tcp_conns[i]):
                self._drop_tcp(i, c)
                self.counters["tcp_closed_on_reboot"] += 1

    def _drop_tcp(self, i: int, c: socket.socket) -> None:
        self._tcp_conns[i].pop(c, None)
        try:
            assert self._sel is not None
            self._sel.unregister(c)
        except Exception:
            pass
        c.close()

    def close(self) -> None:
        """Close every socket and detach from the fleet."""
        for i, sink in enumerate(self._sinks):
            self.fleet.remove_sink(i, sink)
        self._sinks = []
        for conns in self._tcp_conns:
            for c in list(conns):
                c.close()
            conns.clear()
        for s in self._udp + self._tcp_listen:
            s.close()
        self._udp, self._tcp_listen = [], []
        if self._sel is not None:
            self._sel.close()
            self._sel = None

    # ------------------------------------------------------------ loop
    def _read_udp(self, i: int, now_wall: float) -> None:
        s = self._udp[i]
        v = self.fleet.vehicles[i]
        budget = v.cfg.rx_queue_limit_bytes
        peers = self._peers[i]
        for _ in range(_MAX_DATAGRAMS_PER_READ):
            try:
                data, addr = s.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # e.g. ECONNREFUSED reported for an earlier send to a closed peer
                self.counters["tx_errors"] += 1
                continue
            self.counters["rx_datagrams"] += 1
            if not v.alive:
                continue
            if budget <= 0:
                self.counters["flood_dropped_bytes"] += len(data)
                v.counters["flood_dropped_bytes"] += len(data)
                continue
            budget -= len(data)
            if addr not in peers and len(peers) >= _MAX_PEERS:
                oldest = min(peers, key=peers.__getitem__)
                del peers[oldest]
                self.counters["peers_evicted"] += 1
            peers[addr] = now_wall
            self.fleet.feed(i, data, ("udp", addr))

    def _accept(self, i: int) -> None:
        try:
            c, _addr = self._tcp_listen[i].accept()
        except OSError:
            return
        self._close_tcp_if_rebooted(i)  # (the older connections belong to a boot that has gone)
        if len(self._tcp_conns[i]) >= _MAX_TCP_CONNECTIONS:
            c.close()
            self.counters["tcp_refused"] += 1
            return
        c.setblocking(False)
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._tcp_conns[i][c] = None
        assert self._sel is not None
        self._sel.register(c, selectors.EVENT_READ, ("tcp", i))

    def _read_tcp(self, i: int, c: socket.socket) -> None:
        self._close_tcp_if_rebooted(i)
        if c not in self._tcp_conns[i]:  # closed by the vehicle's reboot: what it carried is lost
            return
        try:
            data = c.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop_tcp(i, c)
            return
        v = self.fleet.vehicles[i]
        if v.alive:
            self.fleet.feed(i, data, ("tcp", id(c)))

    def serve_forever(self) -> None:
        """Run the loop until :meth:`stop` is called (opens sockets first if needed)."""
        if self._sel is None:
            self.open()
        fleet = self.fleet
        virtual = hasattr(fleet.clock, "advance")
        speed = self.speedup if virtual else getattr(fleet.clock, "speedup", 1.0)
        tick_wall_s = fleet.config.physics_dt_s / speed
        last_wall = time.monotonic()
        next_tick = last_wall
        peer_timeout = fleet.config.peer_timeout_s
        next_expiry = last_wall + 1.0
        sel = self._sel
        assert sel is not None
        while not self._stop.is_set():
            now_wall = time.monotonic()
            timeout = max(0.0, next_tick - now_wall)
            events = sel.select(timeout)
            if events:
                # the vehicles live up to the instant the bytes are read before they read them: a set-point that
                # arrives mid-tick, or after this process was kept off the CPU, acts from then on, never from the
                # last tick before it (which made the response look faster than it is: identify under load)
                now_wall = time.monotonic()
                if virtual:
                    fleet.step((now_wall - last_wall) * speed)
                else:
                    fleet.update()
                last_wall = now_wall
            for key, _ in events:
                kind, i = key.data
                if kind == "udp":
                    self._read_udp(i, now_wall)
                elif kind == "listen":
                    self._accept(i)
                else:
                    self._read_tcp(i, key.fileobj)
            fleet.flush()
            now_wall = time.monotonic()
            if now_wall >= next_tick:
                if virtual:
                    fleet.step((now_wall - last_wall) * speed)
                else:
                    fleet.update()
                last_wall = now_wall
                next_tick += tick_wall_s
                if next_tick < now_wall:
                    next_tick = now_wall + tick_wall_s
            if now_wall >= next_expiry:
                next_expiry = now_wall + 1.0
                if self._parent_pid is not None and os.getppid() != self._parent_pid:
                    self.parent_exited = self._parent_pid
                    self._stop.set()
                for peers in self._peers:
                    for addr, seen in list(peers.items()):
                        if now_wall - seen > peer_timeout:
                            del peers[addr]

    def start(self) -> "UdpFleetServer":
        """Open sockets and run :meth:`serve_forever` in a daemon thread; return self."""
        if self._sel is None:
            self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve_forever, name="sitl-mock-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop (and its thread, if started with :meth:`start`) and close sockets."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
            self._thread = None
        self.close()

    def stop_when_parent_exits(self) -> None:
        """Stop the loop (as :meth:`request_stop`) within a second of this process's parent exiting, however
        it ended: the process is then re-parented and its parent pid changes (``sitl-mock --exit-with-parent``)."""
        self._parent_pid = os.getppid()

    def request_stop(self) -> None:
        """Ask the loop to stop at its next iteration (safe from a signal handler)."""
        self._stop.set()

    def __enter__(self) -> "UdpFleetServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
