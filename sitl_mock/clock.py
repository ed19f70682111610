"""Clocks for sitl_mock: time is injected, never read ad hoc.

Two implementations share one small interface:

* :class:`VirtualClock` -- advanced explicitly by a test or a dry run;
  nothing moves unless ``advance`` is called.
* :class:`WallClock` -- follows ``time.monotonic`` (optionally ``speedup``
  times faster), used by the UDP/TCP server and the CLI.

Both expose ``now()`` (seconds, float, monotonic) and ``unix_epoch_s`` (the
Unix time that corresponds to ``now() == 0``), so that SYSTEM_TIME and the
signing timestamp can be derived without reading the system clock in logic.
"""

from __future__ import annotations

import time

__all__ = ["VirtualClock", "WallClock"]

#: Default Unix epoch of a virtual clock: 2025-01-01T00:00:00Z.
DEFAULT_VIRTUAL_EPOCH_S = 1735689600.0


class VirtualClock:
    """A clock that only moves when told to.

    Parameters
    ----------
    start_s : float
        Initial value of :meth:`now`, in seconds.
    unix_epoch_s : float
        Unix time (seconds) corresponding to ``now() == 0``.
    """

    def __init__(self, start_s: float = 0.0, unix_epoch_s: float = DEFAULT_VIRTUAL_EPOCH_S) -> None:
        self._now_s = float(start_s)
        self.unix_epoch_s = float(unix_epoch_s)

    def now(self) -> float:
        """Return the current virtual time in seconds."""
        return self._now_s

    def advance(self, dt_s: float) -> float:
        """Move the clock forward.

        Parameters
        ----------
        dt_s : float
            Seconds to advance; must be >= 0.

        Returns
        -------
        float
            The new time in seconds.
        """
        if not dt_s >= 0.0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s!r}")
        self._now_s += float(dt_s)
        return self._now_s

    def __repr__(self) -> str:
        return f"VirtualClock(now={self._now_s:.6f})"


class WallClock:
    """A clock that follows the monotonic wall clock, optionally sped up.

    Parameters
    ----------
    speedup : float
        Simulated seconds per wall-clock second (1.0 = real time).
    start_s : float
        Value of :meth:`now` at construction.
    """

    def __init__(self, speedup: float = 1.0, start_s: float = 0.0) -> None:
        if not speedup > 0.0:
            raise ValueError(f"speedup must be > 0, got {speedup!r}")
        self.speedup = float(speedup)
        self._t0_wall_s = time.monotonic()
        self._start_s = float(start_s)
        self.unix_epoch_s = time.time() - self._start_s

    def now(self) -> float:
        """Return simulated seconds: ``start_s + speedup * wall seconds elapsed``."""
        return self._start_s + (time.monotonic() - self._t0_wall_s) * self.speedup

    def wall_seconds_until(self, t_s: float) -> float:
        """Return the wall-clock seconds until simulated time ``t_s`` (may be <= 0)."""
        return (t_s - self.now()) / self.speedup

    def __repr__(self) -> str:
        return f"WallClock(speedup={self.speedup}, now={self.now():.3f})"
