"""Ground-station forwarding: a ground station attaches to a running swarm, as through mavlink-router.

:class:`GcsForwarder` is a :class:`mavswarm.taps.Tap`. With ``fly --gcs
udpout:127.0.0.1:14550`` (or the config's ``bridge.gcs``):

* every frame each vehicle sends the bridge is forwarded, unchanged, to the
  ground-station endpoint (system ids kept: QGroundControl or MAVProxy sees
  every vehicle);
* every frame the ground station sends is routed, unchanged, to the vehicle
  its ``target_system`` names (to all of them when it names none or 0), so it
  can change a mode or take over; it goes out through the vehicle's own link
  (its .tlog records it). Telemetry rates stay the bridge's: a ground
  station's REQUEST_DATA_STREAM and MAV_CMD_SET_MESSAGE_INTERVAL are not passed
  on (counted as ``filtered``; MAVProxy asks for 4 Hz streams, the bridge flies on 40 Hz);
* the bridge publishes its own state there as MAVLink, from its own component
  id (191, ``MAV_COMP_ID_ONBOARD_COMPUTER``) under the system id of the vehicle
  the values are about, as a companion computer on that vehicle would:
  NAMED_VALUE_FLOAT per follower ``f<id>dx``/``f<id>dy`` (spacing error, m),
  ``f<id>zx``/``f<id>zy`` (velocity error, m/s), ``f<id>age`` (age of the
  leader's state it acts on, s) from the follower's system id, and ``min_sep``
  (m) from the leader's, at ``publish_rate_hz``; STATUSTEXT for every phase
  change and every event the bridge records (guards, holds), from the leader's.
  Ground stations keep their state per system id (MAVProxy's ``status
  NAMED_VALUE_FLOAT*`` shows the selected vehicle's; its graph module takes
  them all, ``graph NAMED_VALUE_FLOAT[f2dx].value``). No HEARTBEAT from that
  component: it would stand in for the vehicle's own in a ground station's
  per-system cache.

Which vehicle a value is about. The bridge assigns the slots at setup (least total path from the take-off
spots, :func:`mavswarm.bridge.assembly.optimal_assignment`): the vehicle that flies follower ``i``'s slot
may be another than the config's ``vehicles.followers[i]``. The bridge then reorders its vehicles and
each *name* stays with its slot (the vehicle that flies follower 3's slot is named ``follower3``), so the
forwarder labels by name, not by the position in the list it was given: ``f3dx`` goes out under the
system id of the vehicle now named ``follower3``, whichever that is (vehicles without names: by position).

On the bridge's thread the forwarder only appends the vehicles' frames, the
records it publishes and the events to a bounded deque (no system call; when
full the oldest go, counted as ``to_gcs_dropped``). The ground-station socket is
served by another process (``python -m mavswarm.gcs``, at nice +10: its MAVLink
encoding and parsing never compete with the control loop for the
interpreter), fed by a helper thread every 10 ms (:class:`mavswarm.feeder.Feeder`).
Frames from the ground station come back through the process's stdout to a
reader thread and a second deque, which the bridge's thread empties at its
next tick or received frame and hands to the vehicles (a vehicle's link is
only ever written from one thread). With MAVLink 2 signing on the vehicle links, the
ground station must sign with the same key (frames are forwarded as they are,
never re-signed).
"""

from __future__ import annotations

import collections
import json
import math
import os
import select
import struct
import sys
import threading
from typing import Any, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

import mavwire

from .taps import TickRecord

__all__ = ["GcsForwarder", "BRIDGE_SYSTEM_ID", "BRIDGE_COMPONENT_ID"]

BRIDGE_SYSTEM_ID = 255  # the bridge's system id towards the vehicles (and the ground-station endpoint's)
BRIDGE_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191: not an autopilot (1), not MAVProxy (230)
_STATUSTEXT_LEN = 50
_HDR = struct.Struct(">cH")  # message type, payload length
_IN_HDR = struct.Struct(">BH")  # target system (0: all), frame length


def _rate_request(m: Any) -> bool:
    """A request that would change a vehicle's telemetry rates (the bridge's to set)."""
    t = m.get_type()
    return t == "REQUEST_DATA_STREAM" or (t in ("COMMAND_LONG", "COMMAND_INT")
                                          and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)


class _Null:
    def write(self, data: bytes) -> None:
        pass


class GcsForwarder:
    """Forward every vehicle's MAVLink traffic to and from a ground station; publish the bridge's state.

    Parameters
    ----------
    connection : str
        pymavlink connection string of the ground station (``udpout:127.0.0.1:14550``, ``tcp:...``,
        ``udpin:127.0.0.1:P``). Loopback unless the string says otherwise (then :attr:`exposed`
        names the address).
    vehicles : sequence of Vehicle
        ``[leader, follower_1, ...]``, the bridge's.
    follower_ids : sequence of int
        Follower ids in formation order (the names of the published values).
    publish_rate_hz : float
        NAMED_VALUE_FLOAT rate.
    queue_len : int
        Items (frames, records, events) held for the server at most; beyond, the oldest are dropped.

    Raises
    ------
    EndpointError
        The connection cannot be opened (the message says why).

    Attributes
    ----------
    counters : dict
        ``to_vehicles`` / ``unroutable`` (frames from the ground station), ``to_gcs_dropped``;
        after :meth:`close`, also the server's ``to_gcs`` (frames), ``from_gcs``, ``filtered``,
        ``published``, ``from_gcs_bad``.
    """

    def __init__(self, connection: str, vehicles: Sequence[Any], follower_ids: Sequence[int],
                 publish_rate_hz: float = 10.0, queue_len: int = 8192):
        from .feeder import Feeder, StartError
        from .vehicle import EndpointError, exposed_address

        self.connection = connection
        self.exposed = exposed_address(connection)
        self.vehicles = list(vehicles)
        #: the slots' names (leader, then formation order), which the bridge keeps with the slots whatever
        #: vehicle it assigns to them
        self._slot_names = [getattr(v, "name", None) for v in self.vehicles]
        self.follower_ids = list(follower_ids)
        self.counters: dict[str, int] = {"to_vehicles": 0, "unroutable": 0}
        self._in: collections.deque = collections.deque(maxlen=1024)  # (target system, frame) from the GCS
        self._inbuf = b""
        self._sysids: list | None = None
        self._phase: str | None = None
        self._pub_dt = 1.0 / publish_rate_hz
        self._next_pub = -math.inf
        try:
            self._feed = Feeder(["mavswarm.gcs", connection, json.dumps(self.follower_ids)], b"", _encode,
                                on_output=self._on_output, maxlen=queue_len)
        except StartError as exc:
            raise EndpointError(str(exc)) from None

    # ------------------------------------------------------------ the Tap (bridge thread: never blocks)
    def on_packet(self, k: int, raw: bytes) -> None:
        self._feed.put(raw)
        if self._in:
            self._deliver()

    def on_tick(self, record: TickRecord) -> None:
        self._check_sysids()
        if record.phase != self._phase:
            self._phase = record.phase
            self._feed.put(("E", f"phase: {record.phase}"))
        if record.t_s >= self._next_pub:
            self._next_pub = record.t_s + self._pub_dt
            self._feed.put(("R", (record.t_s, record.spacing_error_m, record.velocity_error_m_s,
                                  [d[0] for d in record.delay_s], record.min_separation_m)))
        if self._in:
            self._deliver()

    def on_event(self, t_s: float, text: str) -> None:
        self._check_sysids()
        self._feed.put(("E", text))

    def _check_sysids(self) -> None:
        ids = [v.target_system for v in self.slot_vehicles()]
        if ids != self._sysids:
            self._sysids = ids
            self._feed.put(("S", ids))

    def slot_vehicles(self) -> list:
        """The vehicles by slot (leader first, then formation order): the one named as each slot is, since the
        bridge's slot assignment renames the vehicle it assigns to a slot after the slot; by position when a
        name is missing or not unique."""
        names = [getattr(v, "name", None) for v in self.vehicles]
        if names == self._slot_names:
            return self.vehicles
        by_name = {nm: v for nm, v in zip(names, self.vehicles)}
        if None in by_name or len(by_name) != len(names) or set(by_name) != set(self._slot_names):
            return self.vehicles
        return [by_name[nm] for nm in self._slot_names]

    def _deliver(self) -> None:
        """Hand the ground station's frames to the vehicles they are for (on the bridge's thread)."""
        while self._in:
            sysid, raw = self._in.popleft()
            sent = False
            for v in self.vehicles:
                if sysid == 0 or v.target_system == sysid:
                    v.mav.file.write(raw)  # the vehicle's own send path: its transport, counters and .tlog
                    sent = True
            self.counters["to_vehicles" if sent else "unroutable"] += 1

    # ------------------------------------------------------------ the reader thread
    def _on_output(self, chunk: bytes) -> None:
        buf = self._inbuf + chunk
        i = 0
        while len(buf) - i >= _IN_HDR.size:
            sysid, n = _IN_HDR.unpack_from(buf, i)
            if len(buf) - i - _IN_HDR.size < n:
                break
            raw = buf[i + _IN_HDR.size:i + _IN_HDR.size + n]
            i += _IN_HDR.size + n
            if sysid == 255 and raw[:1] == b"{":  # the server's counters, at its end
                try:
                    self._server_counters = json.loads(raw)
                except ValueError:
                    pass
                continue
            self._in.append((sysid, raw))
        self._inbuf = buf[i:]

    # ------------------------------------------------------------ lifetime
    @property
    def pid(self) -> int:
        return self._feed.pid

    @property
    def dropped(self) -> int:
        """Frames, records and events the server was too slow to take (the oldest went)."""
        return self._feed.dropped

    def close(self) -> None:
        """Send what is queued, end the server's input; it sends its counters and exits."""
        self._feed.close()
        self.counters["to_gcs_dropped"] = self._feed.dropped
        self.counters.update(getattr(self, "_server_counters", {}))

    def __enter__(self) -> "GcsForwarder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _encode(items: list) -> bytes:
    """The writer thread's bytes for a batch: runs of frames as F messages, the rest one message each."""
    out = bytearray()
    frames = bytearray()

    def flush_frames() -> None:
        if frames:
            out.extend(_HDR.pack(b"F", len(frames)) + frames)
            frames.clear()

    for it in items:
        if isinstance(it, (bytes, bytearray)):
            if len(frames) + len(it) > 60_000:
                flush_frames()
            frames.extend(it)
            continue
        flush_frames()
        kind, value = it
        payload = value.encode("utf-8")[:60_000] if kind == "E" else json.dumps(value).encode()
        out.extend(_HDR.pack(kind.encode(), len(payload)) + payload)
    flush_frames()
    return bytes(out)


def _frame_len(buf: bytes, i: int) -> int:
    """Length of the MAVLink frame at ``buf[i]`` (0 if it does not start one)."""
    if i + 2 > len(buf):
        return 0
    if buf[i] == 0xFD:
        if i + 3 > len(buf):
            return 0
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 1 else 0)
    if buf[i] == 0xFE:
        return 8 + buf[i + 1]
    return 0


def _count_frames(data: bytes) -> int:
    n = i = 0
    while i < len(data):
        k = _frame_len(data, i)
        if k <= 0:
            break
        i += k
        n += 1
    return max(n, 1)


# --------------------------------------------------------------------------- #
# The server process
# --------------------------------------------------------------------------- #


class _Server:
    def __init__(self, connection: str, follower_ids: list[int]):
        from .vehicle import open_transport

        self.transport = open_transport(connection, source_system=BRIDGE_SYSTEM_ID)
        self.follower_ids = follower_ids
        self.sysids: list = []
        self.enc: dict[int, Any] = {}  # one encoder (one sequence number) per system id published as
        self.dec = mavwire.MAVLink(_Null(), srcSystem=BRIDGE_SYSTEM_ID, srcComponent=BRIDGE_COMPONENT_ID)
        self.dec.robust_parsing = True
        self.counters = {"to_gcs": 0, "from_gcs": 0, "filtered": 0, "published": 0, "from_gcs_bad": 0}
        self.lock = threading.Lock()  # the transport's writes: the input thread and the main loop

    def write(self, data: bytes) -> None:
        with self.lock:
            self.transport.write(data)

    def encoder(self, k: int) -> Any | None:
        sysid = self.sysids[k] if k < len(self.sysids) else None
        if sysid is None:
            return None
        if sysid not in self.enc:
            self.enc[sysid] = mavwire.MAVLink(_Null(), srcSystem=sysid, srcComponent=BRIDGE_COMPONENT_ID)
        return self.enc[sysid]

    def send(self, k: int, encode: str, *fields: Any) -> None:
        enc = self.encoder(k)
        if enc is not None:
            self.write(getattr(enc, encode)(*fields).pack(enc))
            self.counters["published"] += 1

    def statustext(self, text: str) -> None:
        text = "mavswarm: " + text
        sev = mavlink.MAV_SEVERITY_WARNING if any(w in text for w in ("hold", "abort", "lost", "jump", "stale",
                                                                       "rebooted")) else mavlink.MAV_SEVERITY_INFO
        chunks = [text[i:i + _STATUSTEXT_LEN] for i in range(0, len(text), _STATUSTEXT_LEN)][:8]
        msg_id = (self.counters["published"] % 65535) + 1 if len(chunks) > 1 else 0
        for seq, chunk in enumerate(chunks):
            self.send(0, "statustext_encode", sev, chunk.encode("utf-8")[:_STATUSTEXT_LEN], msg_id, seq)

    def publish(self, r: list) -> None:
        t_s, spacing, velocity, age, min_sep = r
        t_ms = int(t_s * 1e3) & 0xFFFFFFFF
        for i, fid in enumerate(self.follower_ids):
            (dx, dy), (zx, zy) = spacing[i], velocity[i]
            for name, value in ((f"f{fid}dx", dx), (f"f{fid}dy", dy), (f"f{fid}zx", zx), (f"f{fid}zy", zy),
                                (f"f{fid}age", age[i])):
                if value is not None and math.isfinite(value):
                    self.send(i + 1, "named_value_float_encode", t_ms, name.encode(), float(value))
        if min_sep is not None and math.isfinite(min_sep):
            self.send(0, "named_value_float_encode", t_ms, b"min_sep", float(min_sep))

    def bridge_input(self, stdin) -> None:
        """The bridge's messages (type, length, payload) until EOF."""
        while True:
            hdr = stdin.read(_HDR.size)
            if len(hdr) < _HDR.size:
                return
            kind, n = _HDR.unpack(hdr)
            payload = stdin.read(n)
            if kind == b"F":
                i = 0
                while i < len(payload):  # datagrams of whole frames, at most ~1.2 kB (one frame when longer)
                    j = i
                    while j < len(payload) and (j == i or j - i + _frame_len(payload, j) <= 1200):
                        n = _frame_len(payload, j)
                        j = j + n if n > 0 else len(payload)
                    self.write(payload[i:j])
                    i = j
                self.counters["to_gcs"] += _count_frames(payload)
            elif kind == b"R":
                self.publish(json.loads(payload))
            elif kind == b"E":
                self.statustext(payload.decode("utf-8", errors="replace"))
            elif kind == b"S":
                self.sysids = json.loads(payload)

    def gcs_input(self, out) -> None:
        """What the ground station sends, to the bridge: (target system, length, frame)."""
        data = self.transport.recv()
        if not data:
            return
        try:
            msgs = self.dec.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - malformed bytes are counted and dropped
            self.counters["from_gcs_bad"] += 1
            return
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.counters["from_gcs_bad"] += 1
                continue
            self.counters["from_gcs"] += 1
            if _rate_request(m):
                self.counters["filtered"] += 1
                continue
            raw = bytes(m.get_msgbuf())
            out.write(_IN_HDR.pack(int(getattr(m, "target_system", 0) or 0) & 0xFF, len(raw)) + raw)
            out.flush()


def _serve(connection: str, follower_ids: list[int]) -> int:
    try:
        os.nice(10)  # the control loop first
    except OSError:
        pass
    from .vehicle import EndpointError

    out = sys.stdout.buffer
    try:
        srv = _Server(connection, follower_ids)
    except EndpointError as exc:
        out.write(f"ERROR {exc}\n".encode())
        out.flush()
        return 2
    out.write(b"READY\n")
    out.flush()
    done = threading.Event()

    def pump() -> None:
        try:
            srv.bridge_input(sys.stdin.buffer)
        finally:
            done.set()

    threading.Thread(target=pump, daemon=True).start()
    try:
        while not done.is_set():
            fd = srv.transport.fileno()  # each time: a tcp: link's descriptor changes when it reconnects
            if fd is not None:
                select.select([fd], [], [], 0.05)
            else:
                done.wait(0.01)
            srv.gcs_input(out)
        c = json.dumps(srv.counters).encode()
        out.write(_IN_HDR.pack(255, len(c)) + c)
        out.flush()
    except BrokenPipeError:  # the bridge is gone
        pass
    finally:
        srv.transport.close()
    return 0


if __name__ == "__main__":  # pragma: no cover - the server process of GcsForwarder
    sys.exit(_serve(sys.argv[1], json.loads(sys.argv[2])))
