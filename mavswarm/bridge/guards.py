"""The guards, the last line of defence: separation, geofence, lost link, modes, position jumps, stale information.

Each is a small collaborator of the :class:`~mavswarm.bridge.Bridge` that the
tick asks once; a guard that trips raises :class:`FormationAborted` (the
bridge then holds every vehicle and writes its records), one that changes
what a follower may do says so through ``event``. The tick asks them in this
order: reboots (the bridge flies the rebooted follower back, :mod:`.rejoin`),
modes (:class:`ModeGuard`), lost link (:class:`LostLinkGuard`: the others
hold this tick), position jumps (:class:`PositionJumpGuard`), then, on the
tick's estimate, separation (:class:`SeparationGuard`) and the geofence
(:func:`check_geofence`); stale information (:class:`StaleMonitor`) inside
the law's step (:mod:`.law`). See docs/bridge.md, "Guards".
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["FormationAborted", "phase_of", "SeparationGuard", "ModeGuard", "PositionJumpGuard", "StaleMonitor",
           "LostLinkGuard", "check_geofence", "rebooted", "MAX_EXTRAPOLATION_S"]

MAX_EXTRAPOLATION_S = 0.25  # telemetry older than this is too old to extrapolate to the tick


class FormationAborted(Exception):
    """The run stopped on a guard (the reason is in the message and the summary)."""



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
        self._iu = np.triu_indices(n, 1)  # the same pairs as index arrays (numpy's path)
        self.min_seen_m = math.inf

    #: From this many vehicles on the distances are computed with numpy (below, plain Python is faster)
    NUMPY_FROM = 16

    def check(self, p3: list, phase: str) -> float:
        """The smallest distance now; raises :class:`FormationAborted` below the guard.

        ``p3``: each vehicle's NED position (NaN without one yet, e.g. rebooting: such pairs never count).
        Plain Python for a handful of vehicles (numpy's per-call overhead costs more than the arithmetic),
        numpy over every pair at once from :attr:`NUMPY_FROM` vehicles on (100 vehicles: 4950 pairs).
        """
        if len(self.names) >= self.NUMPY_FROM:
            dmin, pair = self._closest_numpy(p3)
        else:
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

    def _closest_numpy(self, p3: list) -> tuple[float, tuple[int, int]]:
        """The closest pair (first in the order of the plain loop on ties), every pair at once."""
        p = np.asarray(p3, float)
        ia, ib = self._iu
        # per axis over the pairs, summed in the order sum(axis=1) sums (the same bits); a (pairs, 3) array
        # summed along its short axis costs four times as much at 100 vehicles
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        t = x[ia] - x[ib]
        d2 = t * t
        t = y[ia] - y[ib]
        d2 += t * t
        t = z[ia] - z[ib]
        d2 += t * t
        d = np.sqrt(d2)
        d[np.isnan(d)] = math.inf
        j = int(np.argmin(d))
        if not d[j] < math.inf:
            return math.inf, (0, 0)
        return float(d[j]), (int(ia[j]), int(ib[j]))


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
        """One formation tick: an event for each follower that starts or stops holding (in follower order).

        ``stale_rows``: (n,) the followers whose information through the links is stale; ``delays``: (n, 2)
        its ages; ``tele_age``: (n, n + 1) the age of the telemetry of each vehicle a follower uses (0 where
        it does not). Vectorised over the followers; only those whose state changed are looked at one by one.
        """
        n = len(self.names) - 1
        if n <= 0:
            return
        k_old = np.argmax(tele_age, axis=1)
        tele_stale = tele_age[np.arange(n), k_old] > MAX_EXTRAPOLATION_S
        now_stale = np.asarray(stale_rows, bool) | tele_stale
        was = np.zeros(n, bool)
        if self.stale:
            was[list(self.stale)] = True
        for i in np.flatnonzero(now_stale != was).tolist():
            name = self.names[i + 1]
            if now_stale[i]:
                self.stale.add(i)
                self.holds += 1
                if stale_rows[i]:
                    age = np.nan_to_num(delays[i], nan=np.inf).max()
                    why = (f"information {'never received' if math.isinf(age) else f'{age:.2f} s old'}"
                           f" (> {self.stale_info_s:g} s)")
                else:
                    k = int(k_old[i])
                    why = (f"telemetry of {self.names[k]} {tele_age[i, k]:.2f} s old"
                           f" (> {MAX_EXTRAPOLATION_S:g} s, too old to extrapolate)")
                self.event(f"{name}: {why}: holding its velocity")
            else:
                self.stale.discard(i)
                self.event(f"{name}: information fresh again")


def rebooted(vehicles: Sequence, seen: Sequence[int]) -> list[int]:
    """The reboot guard: indices of the vehicles that restarted (time_boot_ms went back) since ``seen``.

    A vehicle that restarted is on the ground, disarmed, in its boot mode: the bridge aborts or flies
    it back (``on_reboot``, :mod:`.rejoin`)."""
    return [k for k, v in enumerate(vehicles) if v.reboots > seen[k]]


def check_geofence(pos_m: np.ndarray, radius_m: float) -> None:
    """The geofence: abort when any vehicle (horizontal positions, (n+1, 2)) is farther than ``radius_m``
    from the common origin."""
    far = np.hypot(pos_m[:, 0], pos_m[:, 1]).max()
    if far > radius_m:
        raise FormationAborted(f"geofence: {far:.0f} m from the origin > {radius_m:g} m")


class LostLinkGuard:
    """A vehicle without a position report for ``lost_link_timeout_s``: the others hold, it is asked again.

    :meth:`check` says which vehicles are lost this tick (the bridge then holds the others and skips the
    law); the run aborts at once with ``lost_link_action: abort``, else once the oldest loss is
    ``lost_link_abort_s`` old. A vehicle that still beats but sends no position may have rebooted
    (ArduPilot then streams nothing until asked): GLOBAL_POSITION_INT is asked for again, at most once a
    second. The times the links went missing are the loop's (:class:`~.loop_state.LoopState`).
    """

    def __init__(self, vehicles: Sequence, cfg, event: Callable[[str], None]):
        self.vehicles = list(vehicles)
        self.cfg = cfg
        self.event = event
        self._rerequested_s: dict[int, float] = {}  # vehicle index -> when its position was last asked for

    def check(self, now: float, lost_since: dict[int, float]) -> list[int]:
        """The indices of the vehicles lost now (events as links go and come back); raises to abort."""
        cfg = self.cfg
        stale = [i for i, v in enumerate(self.vehicles) if v.seconds_since_position() > cfg.lost_link_timeout_s]
        for i in list(lost_since):
            if i not in stale:
                self.event(f"{self.vehicles[i].name}: telemetry back after {now - lost_since.pop(i):.2f} s")
        for i in stale:
            if i not in lost_since:
                lost_since[i] = now
                self.event(f"{self.vehicles[i].name}: no telemetry for {cfg.lost_link_timeout_s:g} s")
            self._rerequest_position(i, now)
        if stale:
            oldest = min(lost_since[i] for i in stale)
            if cfg.lost_link_action == "abort" or now - oldest >= cfg.lost_link_abort_s:
                raise FormationAborted(f"lost link to {', '.join(self.vehicles[i].name for i in stale)}")
        return stale

    def _rerequest_position(self, k: int, now: float) -> None:
        v = self.vehicles[k]
        if v.seconds_since_heartbeat() < 2.0 and now - self._rerequested_s.get(k, -math.inf) >= 1.0:
            self._rerequested_s[k] = now
            rate = self.cfg.telemetry_rate_hz or max(2.0 * self.cfg.rate_hz, 10.0)
            v.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                           int(1e6 / rate), wait=False)
