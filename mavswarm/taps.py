"""Read-only observers of a flight: the one interface the bridge offers to watchers.

A :class:`Tap` sees three things, always on the bridge's own thread:

* ``on_tick(record)`` — once per control tick, a :class:`TickRecord`
  (positions, velocities, errors, link delays, phase);
* ``on_event(t_s, text)`` — every event the bridge records (phases, guards, holds);
* ``on_packet(k, raw)`` — every MAVLink frame received from vehicle ``k``
  (0 the leader, 1..n the followers), as raw bytes.

A tap must return at once: it hands what it needs on without waiting
(a non-blocking pipe to a process of its own, dropping on overflow) and does
its work there. A slow or
vanished consumer (a browser, a ground station) loses updates, never ticks.
:class:`Taps` fans the calls out and measures what they cost the bridge's thread
(``cost_s``: wall seconds spent in taps per tick, for bench/bridge.py). A tap
that raises is dropped (its error kept in :attr:`Taps.failed`): a watcher
never ends a flight.

The ground-station forwarder (:mod:`mavswarm.gcs`) and the live view
(:mod:`mavswarm.view`) are taps.
"""

from __future__ import annotations

import array
import time
from dataclasses import dataclass
from typing import Any, Protocol, Sequence

__all__ = ["TickRecord", "Tap", "Taps"]


@dataclass(frozen=True, slots=True)
class TickRecord:
    """One control tick as the bridge saw it (plain lists: cheap to copy, JSON-ready).

    Vehicle index 0 is the leader, 1..n the followers in formation order.
    Positions are the common NED frame's north/east metres.
    """

    t_s: float  # bridge clock
    phase: str  # assemble | runup | formation
    t_engage_s: float  # when the formation engages (inf while assembling)
    pos_m: list  # (n + 1) x [north, east]
    vel_m_s: list  # (n + 1) x [vn, ve]
    spacing_error_m: list  # n x [dx, dy]: leader - follower - offset
    velocity_error_m_s: list  # n x [zx, zy]: follower - leader target velocity
    delay_s: list  # n x [leader link, neighbour link] age of the information acted on (NaN: none)
    min_separation_m: float


class Tap(Protocol):
    """What the bridge calls; every method must return at once (see the module docstring)."""

    def on_tick(self, record: TickRecord) -> None:
        ...

    def on_event(self, t_s: float, text: str) -> None:
        ...

    def on_packet(self, k: int, raw: bytes) -> None:
        ...


class Taps:
    """Fan-out to several taps, timing what they cost the caller's thread."""

    def __init__(self, taps: Sequence[Tap] = ()):
        self.taps = list(taps)
        #: wall seconds spent in the taps, per tick (on_tick plus the packets and events since the last tick)
        self.cost_s = array.array("d")
        self._pending_s = 0.0
        #: (tap, exception) of every tap dropped because it raised
        self.failed: list[tuple[Tap, BaseException]] = []

    def _drop(self, tap: Tap, exc: BaseException) -> None:
        if tap in self.taps:
            self.taps.remove(tap)
            self.failed.append((tap, exc))

    def __bool__(self) -> bool:
        return bool(self.taps)

    def tick(self, record: TickRecord) -> None:
        self.cost_s.append(self._pending_s + self._each("on_tick", record))
        self._pending_s = 0.0

    def event(self, t_s: float, text: str) -> None:
        self._pending_s += self._each("on_event", t_s, text)

    def packet(self, k: int, raw: bytes) -> None:
        self._pending_s += self._each("on_packet", k, raw)

    def _each(self, method: str, *args: Any) -> float:
        """Call ``method(*args)`` on every tap; a tap that raises is dropped. Returns the time it took."""
        t0 = time.perf_counter()
        for tap in tuple(self.taps):  # (a dropped tap leaves the list)
            try:
                getattr(tap, method)(*args)
            except Exception as exc:  # noqa: BLE001 - a watcher never ends a flight
                self._drop(tap, exc)
        return time.perf_counter() - t0

    def listener(self, k: int):
        """A :attr:`mavswarm.vehicle.Vehicle.listeners` callback feeding vehicle ``k``'s frames to the taps."""

        def on_message(m) -> None:
            self.packet(k, m.get_msgbuf())

        return on_message
