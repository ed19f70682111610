"""Injected time for the bridge, the shim and dry runs.

Every piece of logic reads time from a clock object and waits through it:

* :class:`WallClock` — monotonic wall time; ``sleep`` really waits, and
  ``wait_readable`` waits for a socket as well (so telemetry can be read, and
  time-stamped, as it arrives rather than at the next tick).
* :class:`VirtualClock` — time moves only when ``sleep``/``advance`` is called;
  hooks registered with :meth:`VirtualClock.on_advance` run on each advance
  (e.g. stepping an in-process sitl_mock fleet), so the same bridge code flies
  in-process thousands of times faster than real time.
"""

from __future__ import annotations

import select
import time
from typing import Callable, Protocol, Sequence

__all__ = ["Clock", "WallClock", "VirtualClock"]


class Clock(Protocol):
    """What the bridge needs of a clock."""

    def now(self) -> float:  # pragma: no cover - protocol
        """Seconds, monotonic."""

    def sleep(self, dt_s: float) -> None:  # pragma: no cover - protocol
        """Let ``dt_s`` seconds pass."""


class WallClock:
    """The machine's monotonic clock (``time.perf_counter``), optionally sped up.

    On Linux ``perf_counter`` is CLOCK_MONOTONIC, shared by every process, so
    time stamps taken in different processes (or by the kernel, for received
    packets) can be compared when ``speedup`` is 1.

    Parameters
    ----------
    speedup : float
        Simulated seconds per wall second (1 for real vehicles; N to fly a
        sitl_mock started with ``--speedup N``).
    """

    def __init__(self, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.speedup = float(speedup)

    def now(self) -> float:
        """Monotonic seconds (simulated seconds when sped up)."""
        return time.perf_counter() * self.speedup

    def sleep(self, dt_s: float) -> None:
        """Block for ``dt_s`` simulated seconds (no-op when <= 0)."""
        if dt_s > 0:
            time.sleep(dt_s / self.speedup)

    def wait_readable(self, fds: Sequence[int], dt_s: float) -> list[int]:
        """Block until one of ``fds`` is readable or ``dt_s`` simulated seconds passed; the readable ones.

        A descriptor that cannot be waited on (closed meanwhile) ends the wait at once and is
        returned, so the caller's read finds out what happened to it.
        """
        try:
            return list(select.select(list(fds), [], [], max(dt_s, 0.0) / self.speedup)[0])
        except (OSError, ValueError):
            return list(fds)


class VirtualClock:
    """A clock that moves only when told to.

    Parameters
    ----------
    start_s : float
        Initial time.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)
        self._hooks: list[Callable[[float], None]] = []

    def now(self) -> float:
        """Current virtual time in seconds."""
        return self._now

    def on_advance(self, hook: Callable[[float], None]) -> None:
        """Call ``hook(dt_s)`` after each advance (e.g. ``fleet.step``)."""
        self._hooks.append(hook)

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` >= 0 and run the hooks; return the new time."""
        if not dt_s >= 0:
            raise ValueError(f"cannot move a clock backwards ({dt_s})")
        self._now += dt_s
        for hook in self._hooks:
            hook(dt_s)
        return self._now

    def sleep(self, dt_s: float) -> None:
        """Same as :meth:`advance` (ignores non-positive durations)."""
        if dt_s > 0:
            self.advance(dt_s)

    def wait_readable(self, fds: Sequence[int], dt_s: float) -> list[int]:
        """Virtual time has no sockets to wait for: :meth:`sleep` for ``dt_s``, nothing readable."""
        self.sleep(dt_s)
        return []
