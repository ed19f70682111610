"""Link faults for failure injection: packet loss in bursts.

A loss model answers :meth:`lost` for a packet at a time; :class:`Fleet`
asks it for every frame a vehicle sends and (optionally) every chunk of
bytes it receives (:meth:`Fleet.set_link_loss`).

* :class:`BurstLoss` — a Gilbert–Elliott channel in continuous time: the link
  alternates between a *good* state (loss probability ``loss_good``) and a
  *bad* one (``loss_bad``, default 1: an outage); the time spent in each is
  exponential with the given means, a bad spell clipped to
  ``[min_bad_s, max_bad_s]``. Seeded, so a run is reproducible.
* :class:`Outages` — fixed outage windows (e.g. every 10 s for 1.5 s).

Both record the bad spells they produced in :attr:`spells` (start, end) so a
test can relate what the bridge saw to what was injected.
"""

from __future__ import annotations

import math
import random
from typing import Sequence

__all__ = ["LossModel", "BurstLoss", "Outages"]


class LossModel:
    """Interface: ``lost(t_s)`` for one packet at ``t_s`` (non-decreasing times)."""

    spells: list[tuple[float, float]]

    def lost(self, t_s: float) -> bool:  # pragma: no cover - interface
        """True when the packet sent at ``t_s`` is lost."""
        raise NotImplementedError


def _check(name: str, v: float, lo: float = 0.0, hi: float = math.inf, strict: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) and v != math.inf:
        raise ValueError(f"{name}: expected a number, got {v!r}")
    if (v <= lo if strict else v < lo) or v > hi:
        raise ValueError(f"{name}: expected {'>' if strict else '>='} {lo:g}{f' and <= {hi:g}' if hi < math.inf else ''},"
                         f" got {v!r}")
    return float(v)


class BurstLoss(LossModel):
    """Gilbert–Elliott burst loss in continuous time.

    Parameters
    ----------
    mean_good_s, mean_bad_s : float
        Mean time in the good and in the bad state (exponential sojourns).
    loss_good, loss_bad : float
        Packet loss probability in each state (default 0 and 1).
    min_bad_s, max_bad_s : float
        A bad spell lasts at least / at most this long.
    seed : int
        Seed of the channel's own random stream.
    start_s, end_s : float
        The channel starts in the good state at ``start_s``; from ``end_s`` on
        it stays good (a bad spell running then is cut short).
    """

    def __init__(self, mean_good_s: float, mean_bad_s: float, loss_good: float = 0.0, loss_bad: float = 1.0,
                 min_bad_s: float = 0.0, max_bad_s: float = math.inf, seed: int = 0, start_s: float = 0.0,
                 end_s: float = math.inf) -> None:
        self.mean_good_s = _check("mean_good_s", mean_good_s, strict=True)
        self.mean_bad_s = _check("mean_bad_s", mean_bad_s, strict=True)
        self.loss_good = _check("loss_good", loss_good, hi=1.0)
        self.loss_bad = _check("loss_bad", loss_bad, hi=1.0)
        self.min_bad_s = _check("min_bad_s", min_bad_s)
        self.max_bad_s = _check("max_bad_s", max_bad_s)
        if self.max_bad_s < self.min_bad_s:
            raise ValueError(f"max_bad_s: expected >= min_bad_s ({self.min_bad_s:g}), got {max_bad_s!r}")
        if not end_s > start_s:
            raise ValueError(f"end_s: expected > start_s ({start_s:g}), got {end_s!r}")
        self.end_s = float(end_s)
        self.rng = random.Random(seed)
        self.bad = False
        self.spells: list[tuple[float, float]] = []
        self._until = float(start_s) + self.rng.expovariate(1.0 / self.mean_good_s)

    def _advance(self, t_s: float) -> None:
        while t_s >= self._until and self._until < self.end_s:
            t0 = self._until
            if self.bad:
                self.bad = False
                self._until = t0 + self.rng.expovariate(1.0 / self.mean_good_s)
            else:
                self.bad = True
                d = min(max(self.rng.expovariate(1.0 / self.mean_bad_s), self.min_bad_s), self.max_bad_s)
                self._until = min(t0 + d, self.end_s)
                self.spells.append((t0, self._until))

    def lost(self, t_s: float) -> bool:
        self._advance(t_s)
        if t_s >= self.end_s:
            self.bad = False
            return False
        p = self.loss_bad if self.bad else self.loss_good
        return p >= 1.0 or (p > 0.0 and self.rng.random() < p)


class Outages(LossModel):
    """Every packet is lost inside the given ``[start_s, end_s)`` windows, none outside.

    ``Outages.periodic(first_s, duration_s, period_s, count)`` builds regular ones.
    """

    def __init__(self, windows: Sequence[tuple[float, float]]) -> None:
        spells = []
        for k, w in enumerate(windows):
            try:
                t0, t1 = (float(x) for x in w)
            except (TypeError, ValueError):
                raise ValueError(f"windows[{k}]: expected (start_s, end_s), got {w!r}") from None
            if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
                raise ValueError(f"windows[{k}]: expected finite start_s < end_s, got {w!r}")
            spells.append((t0, t1))
        self.spells = sorted(spells)

    @classmethod
    def periodic(cls, first_s: float, duration_s: float, period_s: float, count: int) -> "Outages":
        """``count`` outages of ``duration_s``, the first at ``first_s``, one every ``period_s``."""
        _check("duration_s", duration_s, strict=True)
        _check("period_s", period_s, lo=duration_s, strict=True)
        starts = [first_s + (k * period_s if k else 0.0) for k in range(int(count))]
        return cls([(t, t + duration_s) for t in starts])

    def lost(self, t_s: float) -> bool:
        return any(t0 <= t_s < t1 for t0, t1 in self.spells)


#: ``faults:`` entries of :class:`~sitl_mock.config.MockConfig`: kind -> (required keys, optional keys).
FAULT_KEYS = {
    "gps_jump": (("vehicle", "at_s", "offset_ned_m"), ("reset_after_s",)),
    "burst_loss": (("vehicle", "mean_good_s", "mean_bad_s"), ("min_bad_s", "max_bad_s", "seed", "uplink")),
    "outage": (("vehicle", "at_s", "duration_s"), ("period_s", "count", "uplink")),
    "reboot": (("vehicle", "at_s"), ()),
}


def check_fault(k: int, f: object) -> dict:
    """Validate one ``faults:`` entry; ValueError names ``faults[k].key``."""
    where = f"faults[{k}]"
    if not isinstance(f, dict):
        raise ValueError(f"{where}: expected a mapping with a kind, got {f!r}")
    kind = f.get("kind")
    if kind not in FAULT_KEYS:
        raise ValueError(f"{where}.kind: expected one of {', '.join(FAULT_KEYS)}, got {kind!r}")
    req, opt = FAULT_KEYS[kind]
    for key in f:
        if key != "kind" and key not in req + opt:
            raise ValueError(f"{where}.{key}: unknown key for {kind}; expected {', '.join(req + opt)}")
    for key in req:
        if key not in f:
            raise ValueError(f"{where}.{key}: required for {kind}")
    out = dict(f)
    for key, v in f.items():
        if key in ("kind",):
            continue
        if key in ("vehicle", "count", "seed"):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{where}.{key}: expected an integer >= 0, got {v!r}")
        elif key == "uplink":
            if not isinstance(v, bool):
                raise ValueError(f"{where}.{key}: expected true or false, got {v!r}")
        elif key == "offset_ned_m":
            if (not isinstance(v, (list, tuple)) or len(v) != 3
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
                raise ValueError(f"{where}.{key}: expected three finite numbers [n, e, d], got {v!r}")
            out[key] = tuple(float(x) for x in v)
        else:
            strict = key in ("mean_good_s", "mean_bad_s", "duration_s", "period_s")
            try:
                out[key] = _check(f"{where}.{key}", v, strict=strict)
            except ValueError as exc:
                raise ValueError(str(exc)) from None
    return out
