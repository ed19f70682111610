"""Standalone MAVLink-aware UDP delay proxy (``mavswarm shim``).

::

    GCS / companion ──► 127.0.0.1:P (listen)  [proxy]  ──► 127.0.0.1:Q (forward: SITL / vehicle)
                    ◄──                                ◄──

Datagrams from the listen side (the "up" direction) go to the forward
address; datagrams from the forward side ("down") go back to every client
seen on the listen side. Each direction and MAVLink source system has its own
:class:`~mavswarm.shim.DelayLine` (named ``up/<sysid>`` or ``down/<sysid>``),
driven by the same :class:`~mavswarm.shim.ShimConfig` as the bridge.

The distance of a link is taken from the GLOBAL_POSITION_INT messages seen on
the two sides (the sender's latest position against the latest position seen
on the other side); until both are known, the fixed ``distance_m`` is used.

Framing is done here, cheaply: MAVLink v1 (0xFE) and v2 (0xFD, with the
13-byte signature when incompat flag 0x01 is set) headers give the length,
sequence, system id and message id; only GLOBAL_POSITION_INT (msgid 33) is
decoded (with pymavlink, which checks its CRC). Other frames are forwarded
byte for byte and their CRC is left to the endpoint. Bytes that do not frame
(garbage, truncated frames) are counted and, per ``garbage`` policy, either
forwarded with the datagram or stripped from it (a datagram with nothing
left is dropped).

Scheduling: one thread, a ``select`` with a timeout up to ``spin_s`` before
the next due time, then a busy wait on ``time.perf_counter`` to the due time
(asyncio timers miss by about a millisecond; this does not). The proxy
records, per packet, how late it actually sent against the due time.

Stopping (:meth:`ShimProxy.stop`, a signal): :func:`main_loop` then
:meth:`ShimProxy.drain` empties the lines — messages already taken are delivered
at their due times if that is within ``DRAIN_GRACE_S``; later ones are counted
``in_flight`` in the summary.
"""

from __future__ import annotations

import errno
import math
import select
import socket
import struct
import sys
import time
from dataclasses import dataclass
from typing import Callable, TextIO

import numpy as np

from .shim import DelayLine, ShimConfig, WallClock, format_link_summary

__all__ = ["split_frames", "FrameInfo", "ProxyError", "ShimProxy", "parse_hostport", "format_live", "format_summary",
           "main_loop", "set_realtime"]

MSG_GLOBAL_POSITION_INT = 33
DRAIN_GRACE_S = 1.0  # on stop: messages already taken are delivered if due within this
_V1, _V2 = 0xFE, 0xFD
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("@qq")


class ProxyError(Exception):
    """A problem that stops the proxy with a clear message (e.g. port in use)."""


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """``"127.0.0.1:14550"`` → ``("127.0.0.1", 14550)``; :class:`ProxyError` otherwise."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host:
        raise ProxyError(f"{what}: expected HOST:PORT, found {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise ProxyError(f"{what}: expected a port number, found {port!r}") from None
    if not 0 <= p <= 65535:
        raise ProxyError(f"{what}: port must be in 0..65535, found {p}")
    try:
        socket.inet_aton(host)
    except OSError:
        try:
            host = socket.gethostbyname(host)
        except OSError:
            raise ProxyError(f"{what}: cannot resolve host {host!r}") from None
    return host, p


@dataclass
class FrameInfo:
    """A MAVLink frame found in a datagram: ``[start, end)``, version, seq, sysid, compid, msgid."""

    start: int
    end: int
    version: int
    seq: int
    sysid: int
    compid: int
    msgid: int


def split_frames(data: bytes) -> tuple[list[FrameInfo], int]:
    """Frame a datagram: the MAVLink v1/v2 frames in it and the number of garbage bytes.

    Only headers and lengths are checked (no CRC). A truncated frame at the end
    counts as garbage.
    """
    frames: list[FrameInfo] = []
    n = len(data)
    i = 0
    garbage = 0
    while i < n:
        b = data[i]
        if b == _V2:
            if i + 10 > n:
                garbage += n - i
                break
            ln = data[i + 1]
            end = i + 12 + ln + (13 if data[i + 2] & 0x01 else 0)
            if end > n:
                garbage += 1
                i += 1
                continue
            frames.append(FrameInfo(i, end, 2, data[i + 4], data[i + 5], data[i + 6],
                                    data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)))
            i = end
        elif b == _V1:
            if i + 6 > n:
                garbage += n - i
                break
            end = i + 8 + data[i + 1]
            if end > n:
                garbage += 1
                i += 1
                continue
            frames.append(FrameInfo(i, end, 1, data[i + 2], data[i + 3], data[i + 4], data[i + 5]))
            i = end
        else:
            garbage += 1
            i += 1
    return frames, garbage


def _split_fast(data: bytes) -> tuple[list[FrameInfo], int]:
    """:func:`split_frames`, with a fast path for the usual datagram: exactly one frame."""
    n = len(data)
    if n >= 12 and data[0] == _V2 and n == 12 + data[1] + (13 if data[2] & 0x01 else 0):
        return [FrameInfo(0, n, 2, data[4], data[5], data[6], data[7] | (data[8] << 8) | (data[9] << 16))], 0
    if n >= 8 and data[0] == _V1 and n == 8 + data[1]:
        return [FrameInfo(0, n, 1, data[2], data[3], data[4], data[5])], 0
    return split_frames(data)


class _GpiDecoder:
    """Decode GLOBAL_POSITION_INT frames (CRC-checked) to (lat_deg, lon_deg, alt_m)."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common

        self._mav = common.MAVLink(None)
        self._err = common.MAVError

    def decode(self, frame: bytes) -> tuple[float, float, float] | None:
        try:
            msg = self._mav.decode(bytearray(frame))
        except (self._err, Exception):  # noqa: BLE001 - any malformed frame is just counted
            return None
        if msg.get_msgId() != MSG_GLOBAL_POSITION_INT:
            return None
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1e5 < alt < 1e6):
            return None  # CRC-valid but absurd (e.g. INT32_MAX "unknown"): not a position
        return lat, lon, alt


def _distance_m(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    from .geo import NedFrame

    n, e, d = NedFrame(*a).ned_m(*b)
    return math.sqrt(n * n + e * e + d * d)


class ShimProxy:
    """Bidirectional MAVLink UDP proxy applying a :class:`~mavswarm.shim.ShimConfig`.

    Parameters
    ----------
    listen : (host, port)
        Where ground stations / companions send to (port 0: pick a free one; see :attr:`listen_addr`).
    forward : (host, port)
        The vehicle / SITL.
    config : ShimConfig
        The delay model, policy, deadline and fixed distance.
    fixed_distance_m : float, optional
        Always use this distance (ignore positions). Default: positions when
        known, else ``config.distance_m``.
    garbage : {"forward", "drop"}
        What to do with bytes that do not frame as MAVLink.
    spin_s : float
        Busy-wait window before a due time.
    log : text stream, optional
        Per delivered packet CSV: ``link,sysid,seq,msgid,arrival_s,requested_delay_s,sent_s,distance_m``
        (``perf_counter`` seconds; sysid/seq/msgid of the datagram's first frame, -1 if none).
    clock : object with ``now()``
        Must be the wall clock in real use (the scheduler waits in real time).

    Raises
    ------
    ProxyError
        If a socket cannot be bound (port in use, bad address).
    """

    def __init__(
        self,
        listen: tuple[str, int],
        forward: tuple[str, int],
        config: ShimConfig,
        fixed_distance_m: float | None = None,
        garbage: str = "forward",
        spin_s: float = 0.001,
        log: TextIO | None = None,
        clock=None,
        max_clients: int = 8,
    ):
        if garbage not in ("forward", "drop"):
            raise ProxyError(f"garbage policy must be forward or drop, found {garbage!r}")
        if fixed_distance_m is not None and not (fixed_distance_m > 0 and math.isfinite(fixed_distance_m)):
            raise ProxyError(f"fixed distance must be > 0, found {fixed_distance_m}")
        self.config = config
        self.forward_addr = forward
        self.fixed_distance_m = fixed_distance_m
        self.garbage = garbage
        self.spin_s = float(spin_s)
        self.log = log
        self.clock = clock or WallClock()
        self.max_clients = max_clients
        self.a = self._bind(listen, "listen")
        try:
            # loopback vehicle: stay on loopback; a remote one (the user said so): any local address
            local = "127.0.0.1" if forward[0].startswith("127.") else "0.0.0.0"
            self.b = self._bind((local, 0), "forward-side")
        except ProxyError:
            self.a.close()
            raise
        self.listen_addr = self.a.getsockname()
        # time-stamp arrivals in the kernel (so time spent in the socket buffer counts as delay)
        self._kernel_stamps = False
        self._rt_offset_ns = 0
        if isinstance(self.clock, WallClock) and _SO_TIMESTAMPNS is not None:
            try:
                for s in (self.a, self.b):
                    s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._kernel_stamps = True
            except OSError:
                pass
        self._sync_realtime()
        self.clients: dict[tuple[str, int], float] = {}
        self.lines: dict[str, DelayLine] = {}
        self._dest: dict[str, str] = {}
        self._ready: list[DelayLine] = []
        self.positions: dict[str, dict[int, tuple[float, float, float]]] = {"up": {}, "down": {}}
        self._last_pos: dict[str, tuple[float, float, float] | None] = {"up": None, "down": None}
        self._gpi = _GpiDecoder()
        self.counters = {
            "datagrams_in": 0, "datagrams_out": 0, "frames": 0, "garbage_bytes": 0,
            "garbage_datagrams": 0, "garbage_datagrams_dropped": 0, "gpi_decoded": 0,
            "gpi_bad": 0, "send_errors": 0, "no_client_drops": 0,
        }
        self._late_ns = np.zeros(1 << 16, dtype=np.int64)  # ring of (sent - due) in ns
        self._late_n = 0
        self._stop = False
        self.started_s = self.clock.now()

    # -- setup -----------------------------------------------------------------
    @staticmethod
    def _bind(addr: tuple[str, int], what: str) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            s.bind(addr)
        except OSError as exc:
            s.close()
            if exc.errno == errno.EADDRINUSE:
                raise ProxyError(f"{what} address {addr[0]}:{addr[1]} is already in use") from None
            raise ProxyError(f"cannot bind {what} address {addr[0]}:{addr[1]}: {exc.strerror or exc}") from None
        s.setblocking(False)
        return s

    def close(self) -> None:
        """Close the sockets."""
        for s in (self.a, self.b):
            try:
                s.close()
            except OSError:
                pass

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop = True

    def _line(self, direction: str, sysid: int) -> DelayLine:
        name = f"{direction}/{sysid}"
        line = self.lines.get(name)
        if line is None:
            line = self.config.delay_line(self.clock, link=name)
            self.lines[name] = line
            self._dest[name] = direction
        return line

    # -- receive ---------------------------------------------------------------
    def _distance(self, direction: str, sysid: int) -> float:
        if self.fixed_distance_m is not None:
            return self.fixed_distance_m
        own = self.positions[direction].get(sysid)
        other = self._last_pos["down" if direction == "up" else "up"]
        if own is None or other is None:
            return self.config.distance_m
        try:
            d = _distance_m(own, other)
        except (ValueError, ArithmeticError):
            return self.config.distance_m
        return max(d, 1e-3) if math.isfinite(d) else self.config.distance_m

    def _handle(self, data: bytes, direction: str, now: float) -> None:
        c = self.counters
        c["datagrams_in"] += 1
        frames, garbage = _split_fast(data)
        c["frames"] += len(frames)
        if garbage:
            c["garbage_bytes"] += garbage
            c["garbage_datagrams"] += 1
            if self.garbage == "drop":
                if not frames:
                    c["garbage_datagrams_dropped"] += 1
                    return
                data = b"".join(data[f.start:f.end] for f in frames)
        for f in frames:
            if f.msgid == MSG_GLOBAL_POSITION_INT:
                pos = self._gpi.decode(data[f.start:f.end])
                if pos is None:
                    c["gpi_bad"] += 1
                else:
                    c["gpi_decoded"] += 1
                    self.positions[direction][f.sysid] = pos
                    self._last_pos[direction] = pos
        sysid = frames[0].sysid if frames else -1
        dist = self._distance(direction, sysid)
        if frames:
            f0 = frames[0]
            meta = (f0.sysid, f0.seq, f0.msgid, now, dist)
        else:
            meta = (-1, -1, -1, now, dist)
        self._line(direction, sysid).push((data, meta), now, dist, kind=meta[2])  # superseded per message id

    def _sync_realtime(self) -> None:
        # kernel receive stamps are CLOCK_REALTIME; the scheduler runs on perf_counter
        self._rt_offset_ns = time.time_ns() - time.perf_counter_ns()

    def _drain(self, sock: socket.socket, up: bool) -> None:
        direction = "up" if up else "down"
        kts = self._kernel_stamps
        now_f = self.clock.now
        for _ in range(512):
            try:
                if kts:
                    data, anc, _flags, addr = sock.recvmsg(65535, 64)
                else:
                    data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on the socket
                continue
            now = now_f()
            if kts:
                for level, kind, cdata in anc:
                    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(cdata) >= 16:
                        sec, nsec = _TIMESPEC.unpack_from(cdata)
                        t = (sec * 1_000_000_000 + nsec - self._rt_offset_ns) * 1e-9
                        if now - 1.0 < t <= now:  # ignore a stamp across a wall-clock step
                            now = t
            if up:
                if addr not in self.clients and len(self.clients) >= self.max_clients:
                    oldest = min(self.clients, key=self.clients.get)
                    del self.clients[oldest]
                self.clients[addr] = now
            self._handle(data, direction, now)

    # -- send ------------------------------------------------------------------
    def _send(self, direction: str, data: bytes) -> None:
        try:
            if direction == "up":
                self.b.sendto(data, self.forward_addr)
            else:
                if not self.clients:
                    self.counters["no_client_drops"] += 1
                    return
                for addr in self.clients:
                    self.a.sendto(data, addr)
            self.counters["datagrams_out"] += 1
        except OSError:
            self.counters["send_errors"] += 1

    def _next_due(self) -> float | None:
        best = None
        for line in self.lines.values():
            d = line.next_due_s()
            if d is not None and (best is None or d < best):
                best = d
        return best

    def _deliver(self, now: float) -> None:
        perf = time.perf_counter
        for name, line in self.lines.items():
            d = line.next_due_s()
            if d is None or d > now:
                continue
            direction = self._dest[name]
            for due, requested, (data, meta) in line.pop_due_timed(now):
                sent = perf()  # when the send starts: the scheduler's lateness, not the loopback's
                self._send(direction, data)
                self._late_ns[self._late_n & 0xFFFF] = int((sent - due) * 1e9)
                self._late_n += 1
                if self.log is not None:
                    self.log.write(f"{name},{meta[0]},{meta[1]},{meta[2]},{meta[3]:.9f},{requested:.9f},"
                                   f"{sent:.9f},{meta[4]:.3f}\n")

    def run(self, until: Callable[[], bool] | None = None, on_tick: Callable[[], None] | None = None,
            tick_s: float = 1.0) -> None:
        """Serve until :meth:`stop`, ``until()`` is true, or KeyboardInterrupt (which propagates).

        ``on_tick`` is called about every ``tick_s`` (live statistics).
        """
        clock = self.clock
        socks = [self.a, self.b]
        sel = select.select
        next_tick = clock.now() + tick_s
        next_sync = 0.0
        spin = self.spin_s
        while not self._stop and not (until is not None and until()):
            now = clock.now()
            if now >= next_sync:
                self._sync_realtime()
                next_sync = now + 1.0
            due = self._next_due()
            timeout = 0.1
            if due is not None:
                timeout = min(timeout, max(due - now - spin, 0.0))
            if on_tick is not None:
                timeout = min(timeout, max(next_tick - now, 0.0))
            readable = sel(socks, [], [], timeout)[0]
            for s in readable:
                self._drain(s, s is self.a)
            # within ``spin`` of a due time: busy-wait for it, still reading the sockets
            while True:
                due = self._next_due()
                if due is None:
                    break
                now = clock.now()
                if due - now > spin:
                    break
                if now >= due:
                    self._deliver(now)
                    continue
                readable = sel(socks, [], [], 0.0)[0]
                for s in readable:
                    self._drain(s, s is self.a)
            if on_tick is not None and clock.now() >= next_tick:
                next_tick += tick_s
                on_tick()

    def drain(self, grace_s: float = DRAIN_GRACE_S) -> int:
        """Deliver what is still in flight at its due time, for at most ``grace_s``; read nothing new.

        A stopped proxy is a link that stops taking messages, not one that loses
        those it had already taken. Whatever is due later than ``grace_s`` from
        now stays ``in_flight`` in the summary. Returns the number delivered.
        """
        clock = self.clock
        t_end = clock.now() + max(grace_s, 0.0)
        n0 = sum(line.stats.delivered for line in self.lines.values())
        while True:
            due = self._next_due()
            if due is None or due > t_end:
                break
            now = clock.now()
            if due - now > self.spin_s:
                clock.sleep(due - now - self.spin_s)
                continue
            if now >= due:
                self._deliver(now)
        return sum(line.stats.delivered for line in self.lines.values()) - n0

    # -- statistics ------------------------------------------------------------
    def lateness_s(self) -> np.ndarray:
        """Recent (up to 65536) send-start time minus due time, seconds, measured in the proxy."""
        n = min(self._late_n, self._late_ns.size)
        return self._late_ns[:n] / 1e9

    def summary(self) -> dict:
        """Counters, per-link :class:`~mavswarm.shim.LinkStats` summaries, scheduling lateness.

        Undefined figures (e.g. a mean over nothing) are ``None``, so the dict is strict JSON.
        """
        return _jsonable(self._summary())

    def _summary(self) -> dict:
        late = self.lateness_s()
        return {
            "listen": f"{self.listen_addr[0]}:{self.listen_addr[1]}",
            "forward": f"{self.forward_addr[0]}:{self.forward_addr[1]}",
            "uptime_s": self.clock.now() - self.started_s,
            "config": self.config.describe(),
            "counters": dict(self.counters),
            "scheduler_lateness_s": {
                "n": int(late.size),
                "p50": float(np.percentile(late, 50)) if late.size else math.nan,
                "p99": float(np.percentile(late, 99)) if late.size else math.nan,
            },
            "links": {name: line.stats.summary() for name, line in sorted(self.lines.items())},
        }


def _jsonable(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _ms(x) -> str:
    return "n/a" if x is None else f"{x * 1e3:.3f} ms"


def format_live(proxy: ShimProxy) -> str:
    """One status line per link, for the terminal."""
    c = proxy.counters
    parts = [f"[shim {proxy.clock.now() - proxy.started_s:7.1f} s] in {c['datagrams_in']} out {c['datagrams_out']}"
             f" garbage {c['garbage_bytes']} B"]
    for name, line in sorted(proxy.lines.items()):
        s = line.stats
        p, se = s.reliability()
        parts.append(
            f"  {name}: n {s.count} dlv {s.delivered} drop {sum(s.dropped.values())}"
            f" mean {s.mean_delay_s * 1e3:.2f} ms d {s.mean_distance_m:.1f} m P[tau<=tmax] {p:.3f}±{se:.3f}"
        )
    return "\n".join(parts)


def format_summary(summary: dict) -> str:
    """Human-readable exit summary (per link: observed reliability beside Lemma 1)."""
    c = summary["counters"]
    late = summary["scheduler_lateness_s"]
    lines = [
        f"shim summary: {summary['listen']} <-> {summary['forward']}, {summary['uptime_s']:.1f} s,"
        f" mode {summary['config']['mode']}, tau_max {summary['config']['tau_max_s'] * 1e3:.2f} ms",
        f"  datagrams in {c['datagrams_in']} out {c['datagrams_out']}, frames {c['frames']},"
        f" garbage {c['garbage_bytes']} B in {c['garbage_datagrams']} datagrams"
        f" ({c['garbage_datagrams_dropped']} dropped), positions decoded {c['gpi_decoded']} (bad {c['gpi_bad']}),"
        f" send errors {c['send_errors']}",
        f"  scheduler lateness p50 {_ms(late['p50'])}, p99 {_ms(late['p99'])} (n {late['n']})",
    ]
    for name, s in summary["links"].items():
        lines.append(format_link_summary(name, s))
    return "\n".join(lines)


def set_realtime(priority: int = 10) -> str | None:
    """Try to run this process under SCHED_FIFO (Linux, needs CAP_SYS_NICE); returns a warning or ``None``.

    The busy wait is bounded (``spin_s`` per due packet), so a real-time proxy
    leaves the CPU to others between packets; the kernel's RT throttling
    (95 % by default) bounds it anyway.
    """
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"cannot switch to real-time scheduling ({exc}); continuing with normal priority"
    return None


def main_loop(proxy: ShimProxy, stats_interval_s: float, out: TextIO = sys.stderr,
              duration_s: float | None = None) -> dict:
    """Run ``proxy`` with live statistics until stopped; return its summary. Ctrl-C ends it cleanly.

    The objects created so far are frozen out of the garbage collector, so its
    pauses stay short while serving.
    """
    import gc

    gc.collect()
    gc.freeze()
    t_end = None if duration_s is None else proxy.clock.now() + duration_s
    until = None if t_end is None else (lambda: proxy.clock.now() >= t_end)
    tick = None
    if stats_interval_s > 0:
        def tick() -> None:
            print(format_live(proxy), file=out, flush=True)
    try:
        proxy.run(until=until, on_tick=tick, tick_s=stats_interval_s if stats_interval_s > 0 else 1.0)
    except KeyboardInterrupt:
        pass
    try:
        proxy.drain()
    except KeyboardInterrupt:  # a second Ctrl-C: leave the rest in flight
        pass
    return proxy.summary()
