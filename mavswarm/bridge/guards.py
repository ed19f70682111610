"""The guards, the last line of defence: separation, position jumps, stale information.

Each is a small collaborator of the :class:`~mavswarm.bridge.Bridge` that the
tick asks once; a guard that trips raises :class:`FormationAborted` (the
bridge then holds every vehicle and writes its records), one that changes
what a follower may do says so through ``event``. The lost-link, geofence and
reboot guards live in the tick itself (they change its flow). See
docs/bridge.md, "Guards".
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

__all__ = ["FormationAborted", "phase_of", "SeparationGuard", "ModeGuard", "PositionJumpGuard", "StaleMonitor",
           "MAX_EXTRAPOLATION_S"]

MAX_EXTRAPOLATION_S = 0.25  # telemetry older than this is too old to extrapolate to the tick


class FormationAborted(Exception):
    """The run stopped on a guard (the reason is in the message and the summary)."""


MAX_EXTRAPOLATION_S = 0.25
ASSEMBLE_TIMEOUT_S = 120.0
SPACING_TOL_M = 0.2
HOLD_CONFIRM_S = 3.0  # how long hold_all waits for every vehicle's heartbeat to report the hold/land mode
VELOCITY_TOL_M_S = 0.1


def phase_of(now_s: float, t_engage_s: float) -> str:
    """'run-up' before the formation engages, else 'formation'."""
    if math.isinf(t_engage_s):
        return "assembly"
    return "run-up" if now_s < t_engage_s else "formation"


class SeparationGuard:
    """Smallest 3-D distance between any two vehicles; abort below ``min_separation_m``.

    Parameters
    ----------
    names : sequence of str
        The vehicles' names, leader first (for the abort's message).
    min_separation_m : float
    """

    def __init__(self, names: Sequence[str], min_separation_m: float):
        self.names = list(names)
        self.min_separation_m = float(min_separation_m)
        n = len(self.names)
        self._pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
        self.min_seen_m = math.inf

    def check(self, p3: list, phase: str) -> float:
        """The smallest distance now; raises :class:`FormationAborted` below the guard.

        ``p3``: each vehicle's NED position (NaN without one yet, e.g. rebooting: such pairs never count).
        Plain Python: for a handful of vehicles numpy's per-call overhead costs more than the arithmetic.
        """

        dmin, pair = math.inf, (0, 0)
        for a, b in self._pairs:
            d = math.dist(p3[a], p3[b])
            if d < dmin:  # False for NaN
                dmin, pair = d, (a, b)
        self.min_seen_m = min(self.min_seen_m, dmin)
        if dmin < self.min_separation_m:
            a, b = self.names[pair[0]], self.names[pair[1]]
            raise FormationAborted(f"minimum separation {dmin:.2f} m < {self.min_separation_m:g} m "
                                   f"({a}-{b}, {phase})")
        return dmin


class ModeGuard:
    """A vehicle that leaves the mode it was flown in stops the run.

    The bridge flies vehicles in GUIDED (ArduPilot) or OFFBOARD (PX4); a heartbeat in any other
    mode means the autopilot's own failsafe took it (PX4: "No offboard signal", ~1 s without
    set-points; ArduPilot: GUID_TIMEOUT), or a ground station or pilot took over. Either way the
    bridge must stop commanding the formation: the others hold and the run aborts, naming the mode
    and the autopilot's last STATUSTEXT.
    """

    #: A vehicle whose heartbeat says disarmed in another mode may have rebooted: the reboot guard
    #: (time_boot_ms going back, on the next position report) gets this long to say so first.
    REBOOT_GRACE_S = 2.0

    def __init__(self, vehicles: Sequence):
        self.vehicles = list(vehicles)
        self.expected: list[str | None] = [None] * len(self.vehicles)
        self._disarmed_since: dict[int, float] = {}

    def arm(self, k: int | None = None) -> None:
        """From now on, vehicle ``k`` (default: every one) must stay in the mode its heartbeat says now."""
        for j in (range(len(self.vehicles)) if k is None else (k,)):
            self.expected[j] = self.vehicles[j].mode
            self._disarmed_since.pop(j, None)

    def check(self, now: float) -> None:
        for k, v in enumerate(self.vehicles):
            want = self.expected[k]
            if want is None or v.mode == want:
                continue
            if not v.armed and now - self._disarmed_since.setdefault(k, now) < self.REBOOT_GRACE_S:
                continue
            why = v.last_statustext(5.0)
            state = "" if v.armed else ", disarmed"
            raise FormationAborted(f"{v.name} left {want} (now {v.mode}{state}{': ' + why if why else ''})")


class PositionJumpGuard:
    """GPS jumps: hold the users of a jumped position, then accept it or abort (``on_position_jump``).

    A jump (:meth:`Vehicle._check_jump`) starts a confirmation window of
    ``position_jump_confirm_s``; the jumped vehicle (if a follower) and every
    follower that uses its position hold their velocity meanwhile. A step
    back that cancels the jump (a glitch that reverted) ends the window at
    once; further steps restart it. At its end the new position is accepted
    (``accept``) or the run aborts (``abort``). EKF_STATUS_REPORT's
    EKF_GPS_GLITCHING (ArduPilot rejecting its GPS) is reported as events.

    Parameters
    ----------
    vehicles : sequence of Vehicle
        Leader first.
    cfg : BridgeConfig
    uses : (n, n + 1) bool array
        ``[i, k]``: follower i (0-based) acts on vehicle k's position.
    event : callable
        Takes one line of text for the run's events.
    """

    def __init__(self, vehicles: Sequence, cfg, uses: np.ndarray, event: Callable[[str], None]):
        self.vehicles = list(vehicles)
        self.cfg = cfg
        self.uses = uses
        self.event = event
        n1 = len(self.vehicles)
        self._jumps_seen = [0] * n1
        self._jump: dict[int, dict] = {}  # vehicle index -> the jump under confirmation
        self._glitching = [False] * n1
        #: vehicle indices holding their velocity on a jumped position
        self.held: set[int] = set()

    def update(self, now: float) -> set[int]:
        """Look at the jumps seen since the last call; the vehicle indices that hold now."""

        cfg = self.cfg
        for k, v in enumerate(self.vehicles):
            if v.ekf_gps_glitching != self._glitching[k]:
                self._glitching[k] = v.ekf_gps_glitching
                self.event(f"{v.name}: EKF reports a GPS glitch (GPS rejected; its position may reset)"
                            if v.ekf_gps_glitching else f"{v.name}: EKF GPS glitch cleared")
            new = v.position_jumps[self._jumps_seen[k]:]
            self._jumps_seen[k] = len(v.position_jumps)
            for _t, step, dt in new:
                j = self._jump.setdefault(k, {"offset": np.zeros(3), "t0": now})
                j["offset"] += step
                j["until"] = now + cfg.position_jump_confirm_s
                size = float(np.linalg.norm(step))
                if float(np.linalg.norm(j["offset"])) < cfg.position_jump_m:
                    del self._jump[k]
                    self.event(f"{v.name}: position stepped back {size:.2f} m: the jump reverted; controllers resume")
                    continue
                users = [self.vehicles[i + 1].name for i in np.flatnonzero(self.uses[:, k])]
                self.event(f"{v.name}: position jumped {size:.2f} m in {dt * 1e3:.0f} ms, more than its velocity "
                            f"explains (> {cfg.position_jump_m:g} m): {', '.join(users)} hold their velocity "
                            f"for {cfg.position_jump_confirm_s:g} s")
        for k, j in list(self._jump.items()):
            if now >= j["until"]:
                name, size = self.vehicles[k].name, float(np.linalg.norm(j["offset"]))
                if cfg.on_position_jump == "abort":
                    raise FormationAborted(f"{name}: position jumped {size:.2f} m and stayed "
                                           f"(GPS jump or EKF reset; on_position_jump: abort)")
                del self._jump[k]
                self.event(f"{name}: new position accepted ({size:.2f} m off the old track, steady for "
                            f"{cfg.position_jump_confirm_s:g} s); controllers resume")
        self.held = {i + 1 for k in self._jump for i in np.flatnonzero(self.uses[:, k])}
        return self.held

    @property
    def jumping(self) -> list[int]:
        """The vehicle indices whose position jump is under confirmation."""
        return list(self._jump)


class StaleMonitor:
    """Events when a follower starts and stops holding on stale information.

    Stale: the leader's or a neighbour's state through the links older than
    ``stale_info_s``, or the telemetry of a vehicle it uses (itself, the
    leader, its neighbours) older than ``MAX_EXTRAPOLATION_S``.
    """

    def __init__(self, names: Sequence[str], stale_info_s: float, event: Callable[[str], None]):
        self.names = list(names)  # leader first
        self.stale_info_s = float(stale_info_s)
        self.event = event
        self.stale: set[int] = set()  # followers (0-based) holding on stale information
        self.holds = 0  # times a follower started holding

    def report(self, stale_rows: np.ndarray, delays: np.ndarray, tele_age: np.ndarray) -> None:

        for i in range(len(self.names) - 1):
            name = self.names[i + 1]
            k_old = int(np.argmax(tele_age[i]))
            tele_stale = tele_age[i, k_old] > MAX_EXTRAPOLATION_S
            if (stale_rows[i] or tele_stale) and i not in self.stale:
                self.stale.add(i)
                self.holds += 1
                if stale_rows[i]:
                    age = np.nan_to_num(delays[i], nan=np.inf).max()
                    why = (f"information {'never received' if math.isinf(age) else f'{age:.2f} s old'}"
                           f" (> {self.stale_info_s:g} s)")
                else:
                    why = (f"telemetry of {self.names[k_old]} {tele_age[i, k_old]:.2f} s old"
                           f" (> {MAX_EXTRAPOLATION_S:g} s, too old to extrapolate)")
                self.event(f"{name}: {why}: holding its velocity")
            elif not (stale_rows[i] or tele_stale) and i in self.stale:
                self.stale.discard(i)
                self.event(f"{name}: information fresh again")
