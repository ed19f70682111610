"""A fleet of mock vehicles on one clock, with in-memory links."""

from __future__ import annotations

import hashlib
import math
from typing import Any, Callable, Sequence

from .clock import VirtualClock
from .config import MockConfig
from .faults import BurstLoss, LossModel, Outages
from .geo import LocalFrame
from .personalities import make_vehicle
from .vehicle import MockVehicle

__all__ = ["Fleet", "MemoryLink", "DEFAULT_HOME", "signing_key_from_text"]

#: ArduPilot SITL's default home (CMAC, Canberra): lat, lon, alt AMSL.
DEFAULT_HOME = (-35.363261, 149.165230, 584.0)


def signing_key_from_text(text: str) -> bytes:
    """Turn a signing secret into the 32-byte MAVLink 2 key.

    Parameters
    ----------
    text : str
        64 hexadecimal digits (the key itself) or any other passphrase, which
        is hashed with SHA-256 (the MAVProxy ``signing setup`` convention).

    Returns
    -------
    bytes
        32-byte key.
    """
    t = text.strip()
    if not t:
        raise ValueError("signing key is empty")
    if len(t) == 64:
        try:
            return bytes.fromhex(t)
        except ValueError:
            pass
    return hashlib.sha256(t.encode("utf-8")).digest()


class MemoryLink:
    """In-memory byte transport between one client and one vehicle.

    Bytes written by the client are queued and parsed by the vehicle at the
    next :meth:`Fleet.step`; bytes the vehicle produces accumulate until
    :meth:`read`.  The encode/decode path is exactly the one UDP uses.
    """

    def __init__(self, fleet: "Fleet", index: int, name: str = "default") -> None:
        self._fleet = fleet
        self.index = index
        self._channel = ("mem", index, name)  # the vehicle's parser for this client (stable in a copy)
        self._inbox: list[bytes] = []
        self._inbox_bytes = 0
        self._out = bytearray()
        self.frames_out = 0

    def write(self, data: bytes) -> None:
        """Queue client -> vehicle bytes (excess beyond ``rx_queue_limit_bytes`` is dropped and counted)."""
        if not data:
            return
        v = self._fleet.vehicles[self.index]
        if not v.alive:
            v.counters["rx_dropped_dead"] += len(data)
            return
        room = v.cfg.rx_queue_limit_bytes - self._inbox_bytes
        if len(data) > room:
            v.counters["flood_dropped_bytes"] += len(data) - max(room, 0)
            data = data[:max(room, 0)]
            if not data:
                return
        self._inbox.append(bytes(data))
        self._inbox_bytes += len(data)

    def read(self) -> bytes:
        """Return everything the vehicle sent since the last read (``b""`` if nothing)."""
        out = bytes(self._out)
        self._out.clear()
        return out

    def _deliver(self, frames: Sequence[bytes]) -> None:
        if not frames:
            return
        self._out += b"".join(frames) if len(frames) > 1 else frames[0]
        self.frames_out += len(frames)
        if len(self._out) > 8 * 1024 * 1024:  # nobody reads: keep memory bounded
            del self._out[: len(self._out) - 4 * 1024 * 1024]

    def _pump(self) -> None:
        if not self._inbox:
            return
        inbox, self._inbox, self._inbox_bytes = self._inbox, [], 0
        for chunk in inbox:
            self._fleet.feed(self.index, chunk, self._channel)


class Fleet:
    """N mock vehicles sharing one clock.

    Parameters
    ----------
    count : int
        Number of vehicles; vehicle ``i`` has system id ``i + 1``, component 1.
    personality : {"ardupilot", "px4"}
        Autopilot personality of every vehicle.
    clock : VirtualClock or WallClock, optional
        Time source (default: a new :class:`VirtualClock` at 0).
    home : tuple of float, optional
        ``(lat_deg, lon_deg, alt_m)`` of vehicle 0's home; vehicle ``i``'s home
        is moved by ``i * config.instance_offset_ned_m``.  Each vehicle's
        LOCAL_POSITION_NED origin is its own home.
    config : MockConfig, optional
        Behaviour (each vehicle gets its own copy, changed by PARAM_SET).
    seed : int
        Seed of the noise generators (vehicle ``i`` uses a stream derived from
        ``seed`` and ``i``).
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key for every vehicle.
    homes_ned_m : sequence of (n, e, d), optional
        Each vehicle's home as an offset from ``home`` (metres, NED), instead of
        ``i * config.instance_offset_ned_m``: take-off spots as a real field has them.
    """

    def __init__(self, count: int = 1, personality: str = "ardupilot", clock: Any = None,
                 home: tuple[float, float, float] = DEFAULT_HOME, config: MockConfig | None = None,
                 seed: int = 0, signing_key: bytes | None = None,
                 homes_ned_m: Sequence[Sequence[float]] | None = None) -> None:
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 250:
            raise ValueError(f"count: expected an integer 1..250, got {count!r}")
        if personality not in ("ardupilot", "px4"):
            raise ValueError(f"personality: expected 'ardupilot' or 'px4', got {personality!r}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("signing_key: expected 32 bytes")
        lat, lon, alt = (float(x) for x in home)
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise ValueError(f"home: latitude/longitude out of range: {home!r}")
        self.count = count
        self.personality = personality
        self.clock = clock if clock is not None else VirtualClock()
        self.config = config if config is not None else MockConfig()
        self.seed = int(seed)
        base = LocalFrame(lat, lon, alt)
        on, oe, od = self.config.instance_offset_ned_m
        if homes_ned_m is None:
            offsets = [(on * i, oe * i, od * i) for i in range(count)]
        else:
            offsets = [tuple(float(x) for x in h) for h in homes_ned_m]
            if len(offsets) != count or any(len(h) != 3 or not all(math.isfinite(x) for x in h) for h in offsets):
                raise ValueError(f"homes_ned_m: expected {count} finite (n, e, d) offsets, got {homes_ned_m!r}")
        t0 = self.clock.now()
        self.vehicles: list[MockVehicle] = [
            make_vehicle(personality, index=i, sysid=i + 1, home=base.offset(*offsets[i]) if any(offsets[i]) else base,
                         config=self.config, clock=self.clock, seed=self.seed, signing_key=signing_key, t_s=t0)
            for i in range(count)
        ]
        self._links: dict[int, MemoryLink] = {}
        self._sinks: list[list[Callable[[Sequence[bytes]], None]]] = [[] for _ in range(count)]
        self._loss: dict[int, tuple[LossModel, bool]] = {}
        self._scheduled: list[tuple[float, int, dict]] = []
        for k, f in enumerate(self.config.faults):
            self._schedule(k, dict(f), t0)

    # -------------------------------------------------------------- links
    def memory_link(self, i: int, name: str = "default") -> MemoryLink:
        """Return an in-memory link to vehicle ``i``.

        Parameters
        ----------
        i : int
            Vehicle index.
        name : str
            Links are created on first use and then returned again for the same
            ``(i, name)``; a different name gives an independent second client
            (e.g. a GCS next to the bridge), which receives the same frames.

        Returns
        -------
        MemoryLink
        """
        self._check(i)
        key = (i, name)
        link = self._links.get(key)
        if link is None:
            link = MemoryLink(self, i, name)
            self._links[key] = link
            self._sinks[i].append(link._deliver)
        return link

    def add_sink(self, i: int, sink: Callable[[Sequence[bytes]], None]) -> None:
        """Register a callable that receives every list of frames vehicle ``i`` sends (used by servers)."""
        self._check(i)
        self._sinks[i].append(sink)

    def remove_sink(self, i: int, sink: Callable[[Sequence[bytes]], None]) -> None:
        """Unregister a sink added with :meth:`add_sink`."""
        if sink in self._sinks[i]:
            self._sinks[i].remove(sink)

    def _check(self, i: int) -> None:
        if not 0 <= i < self.count:
            raise IndexError(f"vehicle index {i} out of range 0..{self.count - 1}")

    # -------------------------------------------------------------- time
    def step(self, dt_s: float) -> float:
        """Advance the virtual clock by ``dt_s`` and run every vehicle up to it.

        Queued input bytes are processed first, then physics, timeouts and
        telemetry run in sub-steps of at most ``config.physics_dt_s``; the
        produced frames are delivered to the links.

        Parameters
        ----------
        dt_s : float
            Seconds of simulated time (>= 0).

        Returns
        -------
        float
            The clock time after the step.
        """
        if not hasattr(self.clock, "advance"):
            raise TypeError("Fleet.step() needs a VirtualClock; with a WallClock call update()")
        self.clock.advance(dt_s)
        return self.update()  # pumps queued input first, then runs the vehicles

    def update(self) -> float:
        """Run every vehicle up to ``clock.now()`` (any clock); return that time."""
        now = self.clock.now()
        while self._scheduled and self._scheduled[0][0] <= now:
            _, i, f = self._scheduled.pop(0)
            if f["kind"] == "reboot":
                self.restart(i)
            else:
                self.gps_jump(i, f["offset_ned_m"], f.get("reset_after_s"))
        self._pump()
        for v in self.vehicles:
            v.advance_to(now)
        self.flush()
        return now

    def _pump(self) -> None:
        for link in self._links.values():
            link._pump()

    def flush(self) -> None:
        """Deliver frames produced so far (e.g. replies generated while feeding) to all sinks."""
        for i, (v, sinks) in enumerate(zip(self.vehicles, self._sinks)):
            if v.outbox:
                frames = v.outbox
                v.outbox = []
                if i in self._loss:
                    model, now = self._loss[i][0], self.clock.now()
                    kept = [f for f in frames if not model.lost(now)]
                    v.counters["link_lost_frames"] += len(frames) - len(kept)
                    frames = kept
                    if not frames:
                        continue
                for sink in sinks:
                    sink(frames)

    def feed(self, i: int, data: bytes, channel: Any) -> None:
        """Bytes from a client to vehicle ``i`` (through its uplink loss model, if any)."""
        loss = self._loss.get(i)
        v = self.vehicles[i]
        if loss is not None and loss[1] and loss[0].lost(self.clock.now()):
            v.counters["link_lost_chunks"] += 1
            return
        v.feed(data, channel)

    def reseed(self, seed: int) -> None:
        """Restart every vehicle's noise generator from ``seed`` (as if the fleet had been made with it).

        Lets a caller branch many runs from one shared state (e.g. a Monte
        Carlo branching from one airborne formation) with independent noise.
        """
        self.seed = int(seed)
        for v in self.vehicles:
            v.reseed(self.seed)

    # -------------------------------------------------------------- failures
    def kill(self, i: int) -> None:
        """Failure injection: vehicle ``i`` stops sending and receiving (state frozen)."""
        self._check(i)
        v = self.vehicles[i]
        v.alive = False
        v.outbox.clear()

    def set_link_loss(self, i: int, model: LossModel | None, uplink: bool = True) -> None:
        """Failure injection: vehicle ``i``'s link loses packets per ``model`` (None: a clean link again).

        Every frame the vehicle sends asks ``model.lost(now)``; with ``uplink``
        so does every chunk of bytes it receives (commands, set-points), on
        every transport. Lost frames are counted (``link_lost_frames``,
        ``link_lost_chunks``). See :mod:`sitl_mock.faults`.
        """
        self._check(i)
        if model is None:
            self._loss.pop(i, None)
        else:
            if not callable(getattr(model, "lost", None)):
                raise TypeError("model: expected a loss model with lost(t_s) (sitl_mock.faults)")
            self._loss[i] = (model, bool(uplink))

    def gps_jump(self, i: int, offset_ned_m: Sequence[float], reset_after_s: float | None = None) -> None:
        """Failure injection: vehicle ``i``'s GPS fix jumps by ``offset_ned_m`` (see :meth:`MockVehicle.gps_jump`)."""
        self._check(i)
        self.vehicles[i].gps_jump(tuple(offset_ned_m), reset_after_s)
        self.flush()

    def _schedule(self, k: int, f: dict, t0: float) -> None:
        """A ``faults:`` entry of the config (validated there) as an action at its time."""
        i = f["vehicle"]
        if not 0 <= i < self.count:
            raise ValueError(f"faults[{k}].vehicle: expected 0..{self.count - 1}, got {i}")
        if f["kind"] in ("gps_jump", "reboot"):
            self._scheduled.append((t0 + f["at_s"], i, f))
            self._scheduled.sort(key=lambda x: x[0])
        elif f["kind"] == "burst_loss":
            self.set_link_loss(i, BurstLoss(f["mean_good_s"], f["mean_bad_s"], min_bad_s=f.get("min_bad_s", 0.0),
                                            max_bad_s=f.get("max_bad_s", math.inf),
                                            seed=f.get("seed", self.seed * 7919 + i), start_s=t0),
                               f.get("uplink", True))
        else:  # outages
            self.set_link_loss(i, Outages.periodic(t0 + f["at_s"], f["duration_s"], f.get("period_s", math.inf),
                                                   f.get("count", 1)), f.get("uplink", True))

    def add_fault(self, fault: dict) -> None:
        """Schedule one ``faults:`` entry (as in :class:`MockConfig`) with its ``at_s`` counted from now.

        Raises ValueError (naming the key) for a bad entry.
        """
        from .faults import check_fault

        f = check_fault(0, fault)
        self._schedule(0, f, self.clock.now())

    def restart(self, i: int) -> None:
        """Reboot vehicle ``i``: same sysid, new boot (time_boot_ms from 0), on the ground at its home, disarmed
        (as a SITL instance restarts).  After the first boot the estimator takes ``reboot_ready_delay_s``
        (when set) to be ready: the real autopilot's time to be armable again."""
        self._check(i)
        v = self.vehicles[i]
        v.alive = True
        v.boot(self.clock.now())
