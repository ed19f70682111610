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

Nothing here runs on the control loop but a few deque appends: the socket is
served by the forwarder's own thread; frames queued beyond ``queue_len``
are dropped (counted in :attr:`counters`), never waited for. Frames from the
ground station are handed to the vehicles on the bridge's thread, at its next
tick or received frame (so a vehicle's link is only ever written from one
thread). With MAVLink 2 signing on the vehicle links, the ground station must
sign with the same key (frames are forwarded as they are, never re-signed).
"""

from __future__ import annotations

import collections
import math
import selectors
import threading
import time
from typing import Any, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

import mavwire

from .taps import TickRecord
from .vehicle import EndpointError, Vehicle, exposed_address, open_transport

__all__ = ["GcsForwarder", "BRIDGE_SYSTEM_ID", "BRIDGE_COMPONENT_ID"]

BRIDGE_SYSTEM_ID = 255  # the bridge's system id towards the vehicles (and the ground-station endpoint's)
BRIDGE_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191: not an autopilot (1), not MAVProxy (230)
_STATUSTEXT_LEN = 50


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
        Frames held for the ground station at most (older ones are dropped).
    transport : Transport, optional
        An open endpoint instead of ``connection`` (tests).

    Raises
    ------
    EndpointError
        The connection cannot be opened.
    """

    def __init__(self, connection: str, vehicles: Sequence[Vehicle], follower_ids: Sequence[int],
                 publish_rate_hz: float = 10.0, queue_len: int = 4096, transport: Any = None):
        self.connection = connection
        self.exposed = exposed_address(connection)
        self.vehicles = list(vehicles)
        self.follower_ids = list(follower_ids)
        self.publish_period_s = 1.0 / publish_rate_hz
        self._transport = transport if transport is not None else open_transport(connection,
                                                                                 source_system=BRIDGE_SYSTEM_ID)
        self._out: collections.deque = collections.deque(maxlen=queue_len)  # raw frames for the GCS
        self._in: collections.deque = collections.deque(maxlen=queue_len)  # (system id or 0, raw) for vehicles
        self._events: collections.deque = collections.deque(maxlen=256)
        self._latest: TickRecord | None = None
        self._phase: str | None = None
        self.counters = {"to_gcs": 0, "to_gcs_dropped": 0, "from_gcs": 0, "to_vehicles": 0, "unroutable": 0,
                         "published": 0, "from_gcs_bad": 0, "filtered": 0}
        self._enc: dict[int, Any] = {}  # one encoder (one sequence number) per system id published as
        self._dec = mavwire.MAVLink(_Null(), srcSystem=BRIDGE_SYSTEM_ID, srcComponent=BRIDGE_COMPONENT_ID)
        self._dec.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="mavswarm-gcs", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ the Tap (bridge thread: never blocks)
    def on_packet(self, k: int, raw: bytes) -> None:
        if len(self._out) == self._out.maxlen:
            self.counters["to_gcs_dropped"] += 1
        self._out.append(raw)
        if self._in:
            self._deliver()

    def on_tick(self, record: TickRecord) -> None:
        self._latest = record
        if record.phase != self._phase:
            self._phase = record.phase
            self._events.append(f"phase: {record.phase}")
        if self._in:
            self._deliver()

    def on_event(self, t_s: float, text: str) -> None:
        self._events.append(text)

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

    # ------------------------------------------------------------ the forwarder's thread
    def _serve(self) -> None:
        sel = selectors.DefaultSelector()
        fd = self._transport.fileno()
        if fd is not None:
            sel.register(fd, selectors.EVENT_READ)
        next_pub = time.monotonic()
        try:
            while not self._stop.is_set():
                if fd is not None:
                    sel.select(0.02)  # 50 wake-ups a second at most: fewer hand-overs of the GIL
                else:
                    self._stop.wait(0.02)
                self._read_gcs()
                while self._out:
                    self._transport.write(self._out.popleft())
                    self.counters["to_gcs"] += 1
                now = time.monotonic()
                while self._events:
                    self._statustext(self._events.popleft())
                if now >= next_pub:
                    next_pub = now + self.publish_period_s
                    self._publish(self._latest)
        finally:
            sel.close()

    def _read_gcs(self) -> None:
        data = self._transport.recv()
        if not data:
            return
        try:
            msgs = self._dec.parse_buffer(data) or []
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
            self._in.append((int(getattr(m, "target_system", 0) or 0), bytes(m.get_msgbuf())))

    def _encoder(self, k: int) -> Any | None:
        """The encoder for vehicle ``k``'s system id (None until its heartbeat named it)."""
        sysid = self.vehicles[k].target_system if k < len(self.vehicles) else None
        if sysid is None:
            return None
        if sysid not in self._enc:
            self._enc[sysid] = mavwire.MAVLink(_Null(), srcSystem=sysid, srcComponent=BRIDGE_COMPONENT_ID)
        return self._enc[sysid]

    def _send(self, k: int, encode: str, *fields: Any) -> None:
        enc = self._encoder(k)
        if enc is None:
            return
        self._transport.write(getattr(enc, encode)(*fields).pack(enc))
        self.counters["published"] += 1

    def _statustext(self, text: str) -> None:
        text = "mavswarm: " + text
        sev = mavlink.MAV_SEVERITY_WARNING if any(w in text for w in ("hold", "abort", "lost", "jump", "stale",
                                                                       "rebooted")) else mavlink.MAV_SEVERITY_INFO
        chunks = [text[i:i + _STATUSTEXT_LEN] for i in range(0, len(text), _STATUSTEXT_LEN)][:8]
        msg_id = (self.counters["published"] % 65535) + 1 if len(chunks) > 1 else 0
        for seq, chunk in enumerate(chunks):
            self._send(0, "statustext_encode", sev, chunk.encode("utf-8")[:_STATUSTEXT_LEN], msg_id, seq)

    def _publish(self, r: TickRecord | None) -> None:
        if r is None:
            return
        t_ms = int(r.t_s * 1e3) & 0xFFFFFFFF
        for i, fid in enumerate(self.follower_ids):
            (dx, dy), (zx, zy) = r.spacing_error_m[i], r.velocity_error_m_s[i]
            for name, value in ((f"f{fid}dx", dx), (f"f{fid}dy", dy), (f"f{fid}zx", zx), (f"f{fid}zy", zy),
                                (f"f{fid}age", r.delay_s[i][0])):
                if math.isfinite(value):
                    self._send(i + 1, "named_value_float_encode", t_ms, name.encode(), float(value))
        if math.isfinite(r.min_separation_m):
            self._send(0, "named_value_float_encode", t_ms, b"min_sep", float(r.min_separation_m))

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop the thread (flushing what is queued) and release the endpoint."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._transport.close()

    def __enter__(self) -> "GcsForwarder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_gcs(connection: str, vehicles: Sequence[Vehicle], follower_ids: Sequence[int]) -> GcsForwarder:
    """:class:`GcsForwarder`, its endpoint errors as :class:`EndpointError` naming the option."""
    try:
        return GcsForwarder(connection, vehicles, follower_ids)
    except EndpointError as exc:
        raise EndpointError(f"--gcs {exc}") from None
