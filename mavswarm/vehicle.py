"""One MAVLink vehicle endpoint: connect, identify, command, cache telemetry, send set-points.

A :class:`Vehicle` owns a byte transport (a pymavlink ``mavutil`` connection
for ``udpin:``/``udpout:``/``tcp:``/serial strings, or an in-memory link to an
in-process sitl_mock) and its own pymavlink ``MAVLink`` parser, so UDP and
in-memory runs take the same encode/decode path. It never blocks on its own:
waits go through the injected clock (``clock.sleep``), which on a virtual
clock steps the simulation.

Positions are reported in one common local NED frame: GLOBAL_POSITION_INT is
converted (WGS-84, :class:`mavswarm.geo.NedFrame`) relative to a shared reference (the leader's first
fix, or a configured origin). LOCAL_POSITION_NED is *not* used for that —
every autopilot has its own local origin.

Typed errors: :class:`EndpointError` (cannot open), :class:`LinkLost` (no
heartbeat in time), :class:`CommandDenied`, :class:`CommandTimeout`,
:class:`NotReady`.
"""

from __future__ import annotations

import errno
import math
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, BinaryIO, Callable, Sequence

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import mavwire

from .clock import Clock
from .geo import NedFrame

__all__ = [
    "VehicleError",
    "EndpointError",
    "LinkLost",
    "CommandDenied",
    "CommandTimeout",
    "NotReady",
    "Transport",
    "MavutilTransport",
    "TcpTransport",
    "MemoryTransport",
    "open_transport",
    "wait_reading",
    "TlogWriter",
    "VehicleState",
    "Vehicle",
    "COPTER_MODES",
    "PX4_MODES",
    "VELOCITY_TYPE_MASK",
    "load_signing_key",
]


def load_signing_key(path: str | None = None, env: str | None = None) -> bytes | None:
    """A MAVLink 2 signing key from a file or an environment variable (never the command line).

    The text is 64 hexadecimal digits (the key itself) or a passphrase, hashed
    with SHA-256 (MAVProxy's ``signing setup`` convention).

    Raises
    ------
    ValueError
        The file cannot be read, or the key is empty (the message never contains the key).
    """
    import hashlib
    import os

    text = None
    if path is not None:
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as exc:
            raise ValueError(f"signing key file {path}: {exc.strerror or exc}") from None
    elif env is not None:
        text = os.environ.get(env)
        if text is None:
            raise ValueError(f"signing key environment variable {env} is not set")
    if text is None:
        return None
    t = text.strip()
    if not t:
        raise ValueError("the signing key is empty")
    if len(t) == 64:
        try:
            return bytes.fromhex(t)
        except ValueError:
            pass
    return hashlib.sha256(t.encode("utf-8")).digest()

#: Acceleration a position step may be explained by, beyond the velocity (m/s²), when telemetry has gaps.
JUMP_ACCEL_MARGIN_M_S2 = 5.0

#: SET_POSITION_TARGET_* type_mask: velocity only (ignore position, acceleration, yaw, yaw rate).
VELOCITY_TYPE_MASK = 0x0DC7
#: horizontal velocity and a z position (PX4 holds the altitude itself; ArduPilot does not take this mix)
VELOCITY_XY_Z_TYPE_MASK = 0x0DE3
_SET_POSITION_TARGET_LOCAL_NED = mavlink.MAVLink_set_position_target_local_ned_message

COPTER_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
#: PX4 (main mode, sub mode) as packed into custom_mode bytes 2 and 3.
PX4_MODES = {
    "POSCTL": (3, 0),
    "OFFBOARD": (6, 0),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6),
}


class VehicleError(Exception):
    """Base class of the vehicle link's errors; the message names the endpoint."""


class EndpointError(VehicleError):
    """The endpoint could not be opened (bad string, port in use, unreachable)."""


class LinkLost(VehicleError):
    """No heartbeat from the vehicle within the timeout."""


class CommandDenied(VehicleError):
    """The autopilot answered a command with a refusal (result code in ``.result``)."""

    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result


class CommandTimeout(VehicleError):
    """No COMMAND_ACK (or no mode change) after all retries."""


class NotReady(VehicleError):
    """The vehicle did not become ready (GPS/EKF) in time; the message says what was missing."""


# --------------------------------------------------------------------------- #
# Transports
# --------------------------------------------------------------------------- #


class Transport:
    """Bytes in and out. ``recv`` never blocks; it returns ``b""`` when nothing is waiting."""

    name = "?"
    #: times the link was re-established after the peer dropped it (:class:`TcpTransport`)
    reconnects = 0
    #: writes dropped because the link was down (:class:`TcpTransport`)
    tx_dropped = 0

    def recv(self) -> bytes:  # pragma: no cover - interface
        raise NotImplementedError

    def write(self, data: bytes) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        """Release the endpoint."""

    def fileno(self) -> int | None:
        """A selectable file descriptor, if any."""
        return None


class MavutilTransport(Transport):
    """A pymavlink ``mavutil`` connection (udpin/udpout/tcpin/serial) used as a byte pipe (``tcp:``: :class:`TcpTransport`)."""

    def __init__(self, conn: Any, name: str):
        self.conn = conn
        self.name = name

    def recv(self) -> bytes:
        out = bytearray()
        for _ in range(64):  # drain, bounded
            try:
                data = self.conn.recv()
            except OSError:  # ECONNREFUSED on udpout before the peer exists, resets on tcp
                break
            if not data:
                break
            out += data if isinstance(data, (bytes, bytearray)) else data.encode("latin-1")
        return bytes(out)

    def write(self, data: bytes) -> None:
        try:
            self.conn.write(data)
        except OSError:
            pass  # a vanished peer shows up as a lost link, not a crash

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass

    def fileno(self) -> int | None:
        try:
            return self.conn.fd if self.conn.fd is not None else self.conn.port.fileno()
        except AttributeError:
            return None


_CONNECTING = (errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK, errno.EINTR)


class TcpTransport(Transport):
    """A ``tcp:HOST:PORT`` client link that comes back by itself when the peer drops it.

    ArduPilot SITL closes its TCP ports when the vehicle reboots (its process restarts) and listens
    again on the same port. Coming back never blocks the caller: on EOF or a reset the socket is
    closed, and each later :meth:`recv` advances one non-blocking connect -- the first attempt at once,
    then ``BACKOFF_MIN_S`` doubling to ``BACKOFF_MAX_S`` between failed ones -- on the injected clock
    (the :class:`Vehicle`'s, through :meth:`bind_clock`; the monotonic clock until one is bound).
    Writes while the link is down are dropped and counted (:attr:`tx_dropped`): a set-point stream
    replays nothing stale. :meth:`fileno` is the current socket's, None while down. :attr:`reconnects`
    counts the links re-established, :attr:`last_outage_s` is how long the last one was down.

    The first connect is one blocking attempt of up to ``connect_timeout_s``: nothing listening is an
    :class:`EndpointError` naming the endpoint and the reason. Reconnection is driven by :meth:`recv`
    alone (every user polls), so a writer thread never races it.
    """

    BACKOFF_MIN_S = 0.2
    BACKOFF_MAX_S = 2.0
    #: a non-blocking connect that has not completed by then is abandoned (and retried after the backoff)
    PENDING_TIMEOUT_S = 3.0

    def __init__(self, connection: str, host: str, port: int, connect_timeout_s: float = 5.0):
        self.name = connection
        try:
            infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_STREAM)
        except OSError as exc:
            raise EndpointError(f"{connection}: cannot open: cannot resolve {host!r} "
                                f"({exc.strerror or exc})") from None
        self._addr = infos[0][4]
        self._now: Callable[[], float] = time.monotonic
        self.reconnects = 0
        self.tx_dropped = 0
        self.last_outage_s = 0.0
        self._sock: socket.socket | None = None  # connected
        self._pending: socket.socket | None = None  # a non-blocking connect under way
        self._pending_since_s = 0.0
        self._down_since_s = 0.0
        self._next_try_s = 0.0
        self._backoff_s = self.BACKOFF_MIN_S
        self._tail = b""  # the end of a frame a full socket cut short: sent before anything new
        self._tail_sock: socket.socket | None = None
        self._closed = False
        try:
            s = socket.create_connection(self._addr, timeout=connect_timeout_s)
        except OSError as exc:
            raise EndpointError(f"{connection}: cannot open: {exc.strerror or exc}") from None
        self._use(s)

    def bind_clock(self, clock: Clock) -> None:
        """Pace reconnection on ``clock`` (the :class:`Vehicle` binds its own)."""
        self._now = clock.now

    @property
    def connected(self) -> bool:
        """Whether a connection is up now."""
        return self._sock is not None

    def _use(self, s: socket.socket) -> None:
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = s

    def recv(self) -> bytes:
        s = self._sock
        if s is None:
            s = self._reconnect()
            if s is None:
                return b""
        out = bytearray()
        for _ in range(64):  # drain, bounded
            try:
                data = s.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # reset by the peer (or closed under us)
                data = b""
            if not data:
                self._lost()
                break
            out += data
        return bytes(out)

    def _lost(self) -> None:
        """The peer closed or reset the connection: close it, try again at once."""
        s, self._sock = self._sock, None
        if s is not None:
            s.close()
        now = self._now()
        self._down_since_s = self._next_try_s = now
        self._backoff_s = self.BACKOFF_MIN_S

    def _reconnect(self) -> socket.socket | None:
        """One non-blocking step of coming back: start an attempt when due, or see whether it completed."""
        if self._closed:
            return None
        now = self._now()
        p = self._pending
        if p is None:
            if now < self._next_try_s:
                return None
            p = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            p.setblocking(False)
            self._pending, self._pending_since_s = p, now
            err = p.connect_ex(self._addr)
            if err in _CONNECTING:  # started; a loopback handshake is done by now: see at once
                err = p.connect_ex(self._addr)
        else:
            err = p.connect_ex(self._addr)  # how it is going: EALREADY, EISCONN, or the error
        if err in _CONNECTING:
            if now - self._pending_since_s < self.PENDING_TIMEOUT_S:
                return None
            err = errno.ETIMEDOUT
        self._pending = None
        if err not in (0, errno.EISCONN):  # refused (nothing listens yet), unreachable, timed out
            p.close()
            self._next_try_s = now + self._backoff_s
            self._backoff_s = min(2.0 * self._backoff_s, self.BACKOFF_MAX_S)
            return None
        self._use(p)
        self.reconnects += 1
        self.last_outage_s = now - self._down_since_s
        return p

    def write(self, data: bytes) -> None:
        s = self._sock
        if s is None:
            self.tx_dropped += 1
            return
        try:
            if self._tail:
                if self._tail_sock is s:
                    self._tail = self._tail[s.send(self._tail):]
                    if self._tail:
                        self.tx_dropped += 1
                        return
                else:  # the cut frame belonged to a connection that is gone
                    self._tail = b""
            n = s.send(data)
            if n < len(data):
                self._tail, self._tail_sock = bytes(data[n:]), s
        except OSError:  # full (BlockingIOError), or reset/closed: recv finds out and reconnects
            self.tx_dropped += 1

    def close(self) -> None:
        self._closed = True
        for s in (self._sock, self._pending):
            if s is not None:
                s.close()
        self._sock = self._pending = None

    def fileno(self) -> int | None:
        s = self._sock
        if s is None:
            return None
        fd = s.fileno()
        return fd if fd >= 0 else None


class MemoryTransport(Transport):
    """An in-memory link (``sitl_mock.Fleet.memory_link(i)``: ``write(bytes)``, ``read() -> bytes``)."""

    def __init__(self, link: Any, name: str = "memory"):
        self.link = link
        self.name = name

    def recv(self) -> bytes:
        return self.link.read()

    def write(self, data: bytes) -> None:
        self.link.write(bytes(data))


def exposed_address(connection: str) -> str | None:
    """The address a connection string *listens* on when that is not loopback (reachable from other
    machines), else None. ``udpin:``/``udp:`` and ``tcpin:`` listen; ``udpout:``/``tcp:`` connect out."""
    import ipaddress

    kind, sep, rest = connection.strip().partition(":")
    if not sep or kind.lower() not in ("udpin", "udp", "tcpin"):
        return None
    host = rest.rpartition(":")[0].strip("[]")
    try:
        return None if ipaddress.ip_address(host).is_loopback else host
    except ValueError:
        return None if host.lower() == "localhost" else (host or "0.0.0.0")


def open_transport(connection: str, source_system: int = 255) -> Transport:
    """Open a pymavlink connection string as a :class:`Transport`.

    ``tcp:HOST:PORT`` gives a :class:`TcpTransport` (reconnects when the peer drops the connection, as
    ArduPilot SITL does on a reboot); every other string a pymavlink connection.

    Raises
    ------
    EndpointError
        With the endpoint and the reason (e.g. the port is in use).
    """
    if not isinstance(connection, str) or not connection.strip():
        raise EndpointError(f"bad connection string {connection!r}")
    if connection.startswith("tcp:"):  # a client link that reconnects when the peer drops it (TcpTransport)
        host, sep, port = connection[4:].rpartition(":")
        if not sep or not host or ":" in host or not port.isdigit() or not 0 < int(port) < 65536:
            raise EndpointError(f"{connection}: cannot open: expected tcp:HOST:PORT")
        return TcpTransport(connection, host, int(port))
    try:
        conn = mavutil.mavlink_connection(
            connection, source_system=source_system, source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER,
            autoreconnect=False,
        )
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise EndpointError(f"{connection}: cannot open: {reason}") from None
    except Exception as exc:  # pymavlink raises plain Exceptions for bad strings
        raise EndpointError(f"{connection}: cannot open: {exc}") from None
    return MavutilTransport(conn, connection)


def wait_reading(clock, vehicles: Sequence["Vehicle"], until_s: float) -> None:
    """Wait on ``clock`` until ``until_s``, reading each vehicle's telemetry as it arrives.

    A message's receive time is when :meth:`Vehicle.poll` read it. Polled once per tick, every
    message that arrived since the last tick gets the tick's time: a 40 Hz GLOBAL_POSITION_INT
    (ArduCopter and PX4 SITL stream it at 40-42 Hz, twice the tick rate, as asked) is then up to a stream
    period older than its stamp says, which at 7 m/s is up to 0.17 m of position, changing from
    tick to tick as the stream's phase slides against the ticks'. Waiting on the sockets instead
    stamps each message within the process's wake-up (1-2 ms on this 2-core machine with three PX4
    SITLs flying: the per-message error against the velocities fell from 0.12 to 0.02 m). Vehicles whose
    transport has no descriptor (in memory, or a TCP link that is down) and clocks without
    ``wait_readable`` (virtual time) are read at the next tick as before; a descriptor that changes in a
    read (the link went down) leaves the wait at once.
    """
    wait = getattr(clock, "wait_readable", None)
    by_fd = {}
    for v in vehicles:
        fd = v.transport.fileno()
        if fd is not None:
            by_fd[fd] = v
    if wait is None or not by_fd:
        clock.sleep(until_s - clock.now())
        return
    while True:
        remaining = until_s - clock.now()
        if remaining <= 0.0:
            return
        ready = wait(list(by_fd), remaining)
        read = 0
        moved = False
        for fd in ready:
            v = by_fd.get(fd)
            if v is not None:
                read += v.poll()
                moved = moved or v.transport.fileno() != fd
        if moved:  # a link went down (or came back) in that read: never wait on a dead descriptor
            by_fd = {fd: v for v in vehicles if (fd := v.transport.fileno()) is not None}
            if not by_fd:
                clock.sleep(until_s - clock.now())
                return
        if ready and not read:  # readable but nothing for us (another system, an error): do not spin
            clock.sleep(min(remaining, 0.002))


class TlogWriter:
    """A MAVLink telemetry log (.tlog): each packet prefixed by its big-endian µs timestamp.

    The format mavlogdump and MAVProxy read. Both directions go into one file.
    Flushed on every :meth:`flush` and on :meth:`close`.
    """

    def __init__(self, path: str, epoch_s: float = 0.0):
        self._f: BinaryIO = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.path = path
        self.epoch_s = epoch_s
        self.packets = 0

    def write(self, t_s: float, packet: bytes) -> None:
        usec = int((self.epoch_s + t_s) * 1e6) & ~3
        self._f.write(struct.pack(">Q", usec) + packet)
        self.packets += 1

    def flush(self) -> None:
        if not self._f.closed:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()


class _LoggingFile:
    """File-like sink for pymavlink's encoder: writes to the transport and to the tlog."""

    def __init__(self, vehicle: "Vehicle"):
        self.v = vehicle

    def write(self, data: bytes) -> None:
        self.v.transport.write(data)
        self.v.counters["tx_packets"] += 1
        if self.v.tlog is not None:
            self.v.tlog.write(self.v.clock.now(), bytes(data))


# --------------------------------------------------------------------------- #
# State
# --------------------------------------------------------------------------- #


@dataclass
class VehicleState:
    """The latest telemetry of one vehicle (SI units, common NED frame).

    ``t_rx_s`` is the receive time on the bridge's clock; ``time_boot_ms`` the
    autopilot's own stamp of the same GLOBAL_POSITION_INT.
    """

    t_rx_s: float = math.nan
    time_boot_ms: int = 0
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_m: float = math.nan
    relative_alt_m: float = math.nan
    pos_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    vel_ned_m_s: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    have_position: bool = False


@dataclass
class _Ack:
    result: int
    t_s: float


class Vehicle:
    """One vehicle endpoint.

    Parameters
    ----------
    name : str
        For messages and logs (e.g. ``"leader"``, ``"follower2"``).
    transport : Transport
    clock : Clock
    target_system : int, optional
        System id to talk to; default: the first heartbeat's.
    dialect : {"auto", "ardupilot", "px4"}
        ``auto`` decides from the heartbeat's autopilot field.
    tlog : TlogWriter, optional
        Shared log of every packet in and out.
    signing_key : bytes, optional
        32-byte MAVLink 2 signing secret: every outgoing frame is signed, and
        incoming frames that are unsigned, wrongly signed or replayed (an old
        timestamp) are rejected and counted (``rx_bad_signature``).
    """

    def __init__(
        self,
        name: str,
        transport: Transport,
        clock: Clock,
        target_system: int | None = None,
        dialect: str = "auto",
        tlog: TlogWriter | None = None,
        signing_key: bytes | None = None,
    ):
        if dialect not in ("auto", "ardupilot", "px4"):
            raise ValueError(f"dialect must be auto, ardupilot or px4, got {dialect!r}")
        self.name = name
        self.transport = transport
        self.clock = clock
        bind_clock = getattr(transport, "bind_clock", None)
        if bind_clock is not None:  # a reconnecting link paces its attempts on our clock
            bind_clock(clock)
        self.link_reconnects = 0  # times the transport re-established the link (counters: link_reconnects)
        #: (reconnect number, seconds down, writes dropped so far) per re-established link, until a reader (the
        #: bridge's events) takes them; the last few only
        self.link_events: deque = deque(maxlen=8)
        self.tlog = tlog
        self.target_system = target_system
        self.target_component = 1
        self.dialect = dialect
        self.mav = mavwire.MAVLink(_LoggingFile(self), srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        self.mav.robust_parsing = True
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("signing_key must be 32 bytes")
            sg = self.mav.signing
            sg.secret_key = bytes(signing_key)
            sg.sign_outgoing = True
            sg.link_id = 0
            # 10 us units since 2015-01-01 UTC; must only grow, so start from the wall time
            sg.timestamp = max(0, int((time.time() - 1420070400.0) * 1e5))
            sg.allow_unsigned_callback = lambda _mav, msg_id: msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS
        self.state = VehicleState()
        self._frame: NedFrame | None = None
        self.counters: dict[str, int] = {
            "rx_packets": 0, "rx_bad": 0, "rx_bad_signature": 0, "rx_other_system": 0, "tx_packets": 0,
        }
        self.last_heartbeat_s = -math.inf
        self.custom_mode = -1
        self.base_mode = 0
        self.system_status = 0
        self.autopilot = -1
        self.armed = False
        self.gps_fix_type = 0
        self.ekf_flags = 0
        self.ekf_seen = False
        self.sensors_present = 0
        self.sensors_enabled = 0
        self.sensors_health = 0
        self.statustext: list[tuple[float, str]] = []
        self._acks: dict[int, _Ack] = {}
        self.listeners: list[Callable[[Any], None]] = []
        self.extended_landed_state = 0
        #: Called on every iteration of a wait (e.g. to keep other vehicles' set-points streaming).
        self.idle_hook: Callable[[], None] | None = None
        self.reboots = 0  # autopilot reboots seen (time_boot_ms went back)
        self._boot_ms: int | None = None  # time_boot_ms of the last GLOBAL_POSITION_INT, position or not
        self.ekf_gps_glitching = False  # EKF_STATUS_REPORT says the EKF rejects the GPS (ArduPilot)
        #: Position steps beyond this (m) that the velocity cannot explain are recorded (None: not checked).
        self.jump_threshold_m: float | None = None
        #: (receive time, step NED m, autopilot time step s) of every position jump seen
        self.position_jumps: list[tuple[float, tuple[float, float, float], float]] = []
        self.last_setpoint: tuple[float, float, float] | None = None
        self.last_setpoint_z_m: float | None = None  # the z position of the last set-point, when it had one
        self.last_setpoint_s = -math.inf

    # ------------------------------------------------------------ receive
    @property
    def origin(self) -> tuple[float, float, float] | None:
        """The shared local frame's origin (lat_deg, lon_deg, alt_m); positions are NED metres from it."""
        return None if self._frame is None else self._frame.origin

    @origin.setter
    def origin(self, value: tuple[float, float, float] | None) -> None:
        self._frame = None if value is None else NedFrame(*value)

    def poll(self) -> int:
        """Read and handle everything waiting; return the number of messages handled."""
        data = self.transport.recv()
        if getattr(self.transport, "reconnects", 0) != self.link_reconnects:
            self._reconnected()
        if not data:
            return 0
        now = self.clock.now()
        n = 0
        counters, tlog, listeners = self.counters, self.tlog, self.listeners
        for m in self._parse(data):
            t = m.get_type()
            if t == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                counters["rx_bad_signature" if "ignature" in reason else "rx_bad"] += 1
                continue
            if tlog is not None:
                tlog.write(now, bytes(m.get_msgbuf()))
            src = m.get_srcSystem()
            if self.target_system is None and t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.target_system = src
            if src != self.target_system:
                counters["rx_other_system"] += 1
                continue
            counters["rx_packets"] += 1
            self._handle(m, now, t)
            for cb in listeners:
                cb(m)
            n += 1
        return n

    def _reconnected(self) -> None:
        """The transport re-established the link: count it, and drop the old stream's partial frame."""
        tr = self.transport
        self.link_reconnects = tr.reconnects
        self.counters["link_reconnects"] = tr.reconnects
        self.counters["link_tx_dropped"] = tr.tx_dropped
        self.link_events.append((tr.reconnects, getattr(tr, "last_outage_s", 0.0), tr.tx_dropped))
        self._reset_parser()

    def _reset_parser(self) -> None:
        """Forget what the parser holds (a partial frame of a stream that is gone, or input it choked on)."""
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _parse(self, data: bytes) -> list:
        """Parse bytes into messages, resynchronising the way the MAVLink C library does.

        pymavlink, on a frame whose CRC fails, drops the whole declared length:
        a false start byte (0xFD/0xFE inside garbage or a damaged frame) can
        then swallow up to 280 bytes of good frames, and on a periodic stream
        it can lock onto the same false start again and again. Here a rejected
        frame is rescanned from the byte after its start marker, and a header
        that cannot be real (unknown incompatibility flags, a message id the
        dialect does not have — it could not be decoded anyway) is rejected at
        once instead of waiting for its length.
        """
        mav = self.mav
        out = []
        try:
            mav.buf.extend(data)
            while True:
                if not mav.buf:  # all read: what pymavlink's parser does on an empty buffer, and all it does
                    mav.have_prefix_error = False
                    break
                m = mav.parse_fast()  # a good frame the fast path covers (most of them): no checks needed
                if m is not None:
                    out.append(m)
                    continue
                idx = mav.buf_index
                buf = mav.buf
                avail = len(buf) - idx
                if avail >= 1 and buf[idx] in (0xFD, 0xFE):
                    # A start marker inside garbage looks like a frame whose length may be up to 280
                    # bytes; reject impossible headers at once instead of waiting for that length.
                    why = None
                    if buf[idx] == 0xFD and avail >= 3 and buf[idx + 2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                        why = "invalid incompat_flags"
                    elif buf[idx] == 0xFD and avail >= 10 and (
                            buf[idx + 7] | buf[idx + 8] << 8 | buf[idx + 9] << 16) not in mavlink.mavlink_map:
                        why = "unknown message id"
                    elif buf[idx] == 0xFE and avail >= 6 and buf[idx + 5] not in mavlink.mavlink_map:
                        why = "unknown message id"
                    if why is not None:
                        mav.buf_index = idx + 1
                        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
                        out.append(mavlink.MAVLink_bad_data(bytearray(buf[idx:idx + 1]), why))
                        continue
                m = mav.parse_char(b"")
                if m is None:
                    break
                if (m.get_type() == "BAD_DATA" and len(m.data) > 1 and m.data[0] in (0xFD, 0xFE)
                        and "ignature" not in str(getattr(m, "reason", ""))):
                    # rescan what the rejected frame covered, minus its false start
                    mav.buf = bytearray(m.data[1:]) + mav.buf[mav.buf_index:]
                    mav.buf_index = 0
                    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
                out.append(m)
        except Exception:  # noqa: BLE001 - pymavlink can raise on some malformed input even in robust mode
            out.append(mavlink.MAVLink_bad_data(bytearray(), "parser error"))
            self._reset_parser()
        return out

    def _handle(self, m: Any, now: float, t: str | None = None) -> None:
        if t is None:
            t = m.get_type()
        if t == "GLOBAL_POSITION_INT":
            s = self.state
            if self._boot_ms is not None and m.time_boot_ms + 2000 < self._boot_ms:
                # the autopilot's clock went back: it rebooted (same system id, new boot)
                self.reboots += 1
                self.counters["reboots"] = self.reboots
                self._forget_boot()
            self._boot_ms = m.time_boot_ms
            if m.lat == 0 and m.lon == 0:
                return  # ArduPilot before its EKF has an origin: no position (not the Gulf of Guinea)
            prev = (s.time_boot_ms, s.pos_ned_m, s.vel_ned_m_s) if s.have_position else None
            s.t_rx_s = now
            s.time_boot_ms = m.time_boot_ms
            s.lat_deg = m.lat * 1e-7
            s.lon_deg = m.lon * 1e-7
            s.alt_m = m.alt * 1e-3
            s.relative_alt_m = m.relative_alt * 1e-3
            s.vel_ned_m_s = (m.vx * 1e-2, m.vy * 1e-2, m.vz * 1e-2)
            if self._frame is not None:
                s.pos_ned_m = self._frame.ned_m(s.lat_deg, s.lon_deg, s.alt_m)
                if prev is not None and self.jump_threshold_m is not None:
                    self._check_jump(now, prev)
            s.have_position = True
        elif t == "HEARTBEAT":
            if m.get_srcComponent() != 1 and m.type == mavlink.MAV_TYPE_GCS:
                return
            self.last_heartbeat_s = now
            self.custom_mode = m.custom_mode
            self.base_mode = m.base_mode
            self.system_status = m.system_status
            self.autopilot = m.autopilot
            self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.dialect == "auto":
                if m.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                    self.dialect = "px4"
                elif m.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
                    self.dialect = "ardupilot"
        elif t == "COMMAND_ACK":
            self._acks[m.command] = _Ack(m.result, now)
        elif t == "GPS_RAW_INT":
            self.gps_fix_type = m.fix_type
        elif t == "SYS_STATUS":
            self.sensors_present = m.onboard_control_sensors_present
            self.sensors_enabled = m.onboard_control_sensors_enabled
            self.sensors_health = m.onboard_control_sensors_health
        elif t == "EKF_STATUS_REPORT":
            self.ekf_flags = m.flags
            self.ekf_seen = True
            self.ekf_gps_glitching = bool(m.flags & mavlink.EKF_GPS_GLITCHING)
        elif t == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
            self.statustext.append((now, text.rstrip("\x00")))
            del self.statustext[:-50]
        elif t == "EXTENDED_SYS_STATE":
            self.extended_landed_state = m.landed_state

    def _check_jump(self, now: float, prev: tuple) -> None:
        """A position step that the reported velocity cannot explain (GPS jump, EKF position reset).

        The new position is compared with the previous one moved by the mean of
        the two velocities over the autopilot's own time step (exact at
        constant acceleration); what is left beyond ``jump_threshold_m`` plus
        half of ``JUMP_ACCEL_MARGIN_M_S2`` × dt² is a jump.
        """
        t0_ms, p0, v0 = prev
        s = self.state
        dt = ((s.time_boot_ms - t0_ms) & 0xFFFFFFFF) * 1e-3
        if not 0.0 < dt <= 60.0 or any(map(math.isnan, p0)):
            return
        v1, p1 = s.vel_ned_m_s, s.pos_ned_m
        sn = p1[0] - p0[0] - 0.5 * (v0[0] + v1[0]) * dt
        se = p1[1] - p0[1] - 0.5 * (v0[1] + v1[1]) * dt
        sd = p1[2] - p0[2] - 0.5 * (v0[2] + v1[2]) * dt
        size = math.sqrt(sn * sn + se * se + sd * sd)
        if size > self.jump_threshold_m + 0.5 * JUMP_ACCEL_MARGIN_M_S2 * dt * dt:
            self.position_jumps.append((now, (sn, se, sd), dt))
            self.counters["position_jumps"] = len(self.position_jumps)

    def _forget_boot(self) -> None:
        """After a reboot nothing cached from the old boot holds: readiness and position start again."""
        self.state = VehicleState()
        self.gps_fix_type = 0
        self.ekf_flags = 0
        self.ekf_seen = False
        self.ekf_gps_glitching = False
        self.sensors_present = self.sensors_enabled = self.sensors_health = 0
        self.extended_landed_state = 0
        # nor does the old boot's set-point: resent by keep_setpoint_alive while a rejoin waits for GUIDED and
        # the arming, it cancels ArduCopter's GUIDED takeoff (the vehicle stays down, disarms 10 s later)
        self.last_setpoint = None
        self.last_setpoint_z_m = None

    # ------------------------------------------------------------ waits
    def wait_for(self, predicate: Callable[[], bool], timeout_s: float, step_s: float = 0.02) -> bool:
        """Poll until ``predicate()`` is true or ``timeout_s`` passes on the clock."""
        deadline = self.clock.now() + timeout_s
        while True:
            self.poll()
            if predicate():
                return True
            if self.clock.now() >= deadline:
                return False
            if self.idle_hook is not None:
                self.idle_hook()
            else:
                self.keep_setpoint_alive()
            self.clock.sleep(step_s)

    def keep_setpoint_alive(self, period_s: float = 0.1) -> None:
        """Resend the last velocity set-point if it is older than ``period_s``.

        PX4 leaves OFFBOARD when set-points drop below 2 Hz and ArduPilot stops
        after GUID_TIMEOUT; commands that wait for an ACK must not starve them.
        """
        if self.last_setpoint is not None and self.clock.now() - self.last_setpoint_s >= period_s:
            if self.last_setpoint_z_m is not None:
                self.send_velocity_xy_z(self.last_setpoint[0], self.last_setpoint[1], self.last_setpoint_z_m)
            else:
                self.send_velocity_ned(*self.last_setpoint)

    def wait_heartbeat(self, timeout_s: float = 10.0) -> None:
        """Wait for the first heartbeat from the vehicle (sends ours meanwhile, for udpout peers)."""
        deadline = self.clock.now() + timeout_s
        while self.clock.now() < deadline or self.last_heartbeat_s == -math.inf:
            self.send_heartbeat()
            if self.wait_for(lambda: self.last_heartbeat_s > -math.inf, min(1.0, max(deadline - self.clock.now(), 0.0))):
                return
            if self.clock.now() >= deadline:
                break
        raise LinkLost(f"{self.name} ({self.transport.name}): no heartbeat within {timeout_s:g} s")

    @property
    def mode(self) -> str:
        """The flight mode as a name (``GUIDED``, ``OFFBOARD`` …) or ``MODE(n)``."""
        if self.dialect == "px4":
            main, sub = (self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF
            for name, (mm, ss) in PX4_MODES.items():
                if mm == main and (ss == sub or ss == 0 and main != 4):
                    return name
            return f"MODE({main},{sub})"
        for name, num in COPTER_MODES.items():
            if num == self.custom_mode:
                return name
        return f"MODE({self.custom_mode})"

    def seconds_since_heartbeat(self) -> float:
        return self.clock.now() - self.last_heartbeat_s

    def seconds_since_position(self) -> float:
        t = self.state.t_rx_s
        return math.inf if math.isnan(t) else self.clock.now() - t

    # ------------------------------------------------------------ send
    def send_heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def request_streams(self, position_rate_hz: float = 20.0) -> None:
        """Ask for the telemetry the bridge needs (ArduPilot Copter streams nothing until asked).

        SET_MESSAGE_INTERVAL per message; the position interval waits for its
        COMMAND_ACK, and only when that is not ACCEPTED (older firmware, some
        routers) does it fall back to the legacy REQUEST_DATA_STREAM (which on
        ArduPilot also turns on LOCAL_POSITION_NED and more at the same rate).
        """
        us = int(1e6 / position_rate_hz)
        try:
            pos_ok = self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                       mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, us,
                                       timeout_s=1.0, retries=2) == mavlink.MAV_RESULT_ACCEPTED
        except (CommandDenied, CommandTimeout):
            pos_ok = False
        self.set_monitor_rates(gps_hz=5.0, status_hz=2.0)
        self.counters["legacy_stream_request"] = 0
        if not pos_ok and self.dialect == "ardupilot":
            self.counters["legacy_stream_request"] = 1
            self.mav.request_data_stream_send(self.target_system or 1, self.target_component,
                                              mavlink.MAV_DATA_STREAM_POSITION, int(position_rate_hz), 1)

    def set_monitor_rates(self, gps_hz: float, status_hz: float) -> None:
        """Rates of the monitoring telemetry (GPS_RAW_INT; SYS_STATUS, EXTENDED_SYS_STATE and,
        on ArduPilot, EKF_STATUS_REPORT), by SET_MESSAGE_INTERVAL without waiting for the ACKs.

        Readiness checks want them fast; in flight they only watch health, and a
        cellular link has better uses for the bandwidth.
        """
        wanted = [
            (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, gps_hz),
            (mavlink.MAVLINK_MSG_ID_SYS_STATUS, status_hz),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, status_hz),
        ]
        if self.dialect == "ardupilot":
            wanted.append((mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, status_hz))
        for msg_id, hz in wanted:
            self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, int(round(1e6 / hz)), wait=False)

    def command_long(
        self, command: int, p1: float = 0, p2: float = 0, p3: float = 0, p4: float = 0,
        p5: float = 0, p6: float = 0, p7: float = 0, wait: bool = True,
        timeout_s: float = 1.5, retries: int = 3,
    ) -> int:
        """Send COMMAND_LONG; with ``wait`` retry until a COMMAND_ACK arrives.

        Returns the MAV_RESULT. Raises :class:`CommandDenied` on DENIED/FAILED/
        UNSUPPORTED/TEMPORARILY_REJECTED after the last try, :class:`CommandTimeout`
        when no ACK arrives.
        """
        tgt = self.target_system or 1
        last = None
        for attempt in range(retries if wait else 1):
            self._acks.pop(command, None)
            self.mav.command_long_send(tgt, self.target_component, command, attempt, p1, p2, p3, p4, p5, p6, p7)
            if not wait:
                return -1
            if self.wait_for(lambda: command in self._acks and self._acks[command].result != mavlink.MAV_RESULT_IN_PROGRESS,
                             timeout_s):
                last = self._acks[command].result
                if last == mavlink.MAV_RESULT_ACCEPTED:
                    return last
                if last != mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
                    break
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] else str(command)
        if last is None:
            raise CommandTimeout(f"{self.name}: no COMMAND_ACK for {name} after {retries} tries")
        rname = mavlink.enums["MAV_RESULT"][last].name if last in mavlink.enums["MAV_RESULT"] else str(last)
        why = self.last_statustext()
        raise CommandDenied(f"{self.name}: {name} refused ({rname}){': ' + why if why else ''}", last)

    def last_statustext(self, within_s: float = 5.0) -> str:
        now = self.clock.now()
        recent = [t for ts, t in self.statustext if now - ts <= within_s]
        return recent[-1] if recent else ""

    def _mode_params(self, name: str) -> tuple[float, float]:
        if self.dialect == "px4":
            if name not in PX4_MODES:
                raise ValueError(f"unknown PX4 mode {name!r}")
            return PX4_MODES[name]
        if name not in COPTER_MODES:
            raise ValueError(f"unknown Copter mode {name!r}")
        return COPTER_MODES[name], 0

    def set_mode(self, name: str, timeout_s: float = 3.0) -> None:
        """Change flight mode by name and wait until the heartbeat reports it."""
        main, sub = self._mode_params(name)
        self.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        if not self.wait_for(lambda: self.mode == name, timeout_s):
            raise CommandTimeout(f"{self.name}: mode {name} acknowledged but heartbeat still says {self.mode}")

    def request_mode(self, name: str) -> None:
        """Send the mode change once, without waiting: :meth:`mode_request_result` and :attr:`mode`
        tell how it went (for commanding several vehicles at the same moment)."""
        main, sub = self._mode_params(name)
        self.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                          wait=False)

    def mode_request_result(self) -> int | None:
        """MAV_RESULT of the last DO_SET_MODE sent (None: no final COMMAND_ACK yet)."""
        ack = self._acks.get(mavlink.MAV_CMD_DO_SET_MODE)
        return None if ack is None or ack.result == mavlink.MAV_RESULT_IN_PROGRESS else ack.result

    def arm(self, timeout_s: float = 3.0) -> None:
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if not self.wait_for(lambda: self.armed, timeout_s):
            raise CommandTimeout(f"{self.name}: arm acknowledged but the vehicle reports disarmed")

    def takeoff(self, altitude_m: float) -> None:
        self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, altitude_m)

    def land_mode(self) -> str:
        return "AUTO.LAND" if self.dialect == "px4" else "LAND"

    def hold_mode(self) -> str:
        """Brake and hold position: Copter BRAKE, PX4 AUTO.LOITER."""
        return "AUTO.LOITER" if self.dialect == "px4" else "BRAKE"

    def land(self) -> None:
        self.set_mode(self.land_mode())

    def hold(self) -> None:
        """Brake and hold position (Copter BRAKE; PX4 AUTO.LOITER)."""
        self.set_mode(self.hold_mode())

    def send_velocity_ned(self, vn_m_s: float, ve_m_s: float, vd_m_s: float) -> None:
        """A velocity-only set-point in LOCAL_NED (type_mask 0x0DC7), the same for both dialects."""
        now = self.clock.now()
        t_ms = int(now * 1000) & 0xFFFFFFFF
        self.last_setpoint = (vn_m_s, ve_m_s, vd_m_s)
        self.last_setpoint_z_m = None
        self.last_setpoint_s = now
        # what set_position_target_local_ned_send sends, without the message object nobody reads
        self.mav.send_fields(
            _SET_POSITION_TARGET_LOCAL_NED, t_ms, self.target_system or 1, self.target_component,
            mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_TYPE_MASK, 0, 0, 0, vn_m_s, ve_m_s, vd_m_s, 0, 0, 0, 0, 0,
        )

    def send_velocity_xy_z(self, vn_m_s: float, ve_m_s: float, z_m: float) -> None:
        """Horizontal velocity with a z position in the vehicle's own LOCAL_NED frame (type_mask 0x0DE3):
        the autopilot holds the altitude with its own controller. PX4 takes the mix per axis (unused
        fields NaN); ArduPilot does not, so the bridge uses it on PX4 only (``bridge.altitude_hold``)."""
        now = self.clock.now()
        t_ms = int(now * 1000) & 0xFFFFFFFF
        self.last_setpoint = (vn_m_s, ve_m_s, 0.0)
        self.last_setpoint_z_m = z_m
        self.last_setpoint_s = now
        self.mav.send_fields(
            _SET_POSITION_TARGET_LOCAL_NED, t_ms, self.target_system or 1, self.target_component,
            mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_XY_Z_TYPE_MASK, 0, 0, z_m, vn_m_s, ve_m_s, 0, 0, 0, 0, 0, 0,
        )

    def readiness(self) -> str:
        """What the vehicle still lacks before it can arm ('' when ready)."""
        if self.gps_fix_type < 3:
            return f"GPS fix type {self.gps_fix_type} (< 3D)"
        if self.dialect == "ardupilot" and self.ekf_seen:
            need = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_ABS)
            if self.ekf_flags & need != need:
                return f"EKF flags 0x{self.ekf_flags:x} lack horizontal position"
        if not self.state.have_position:
            return "no GLOBAL_POSITION_INT yet"
        pre = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        if self.sensors_present & pre and self.sensors_enabled & pre and not self.sensors_health & pre:
            # ArduPilot: EKF and GPS can be fine while other pre-arm checks still fail
            why = next((t for _, t in reversed(self.statustext) if t.startswith("PreArm")), "")
            return "pre-arm checks not passed" + (f" ({why})" if why else "")
        return ""

    def close(self) -> None:
        self.transport.close()
