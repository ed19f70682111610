"""The settle rule: when a formation has converged, and its settling time.

Every formation tick the rule judges the largest spacing and velocity errors of
the followers — each error's mean over the last ``bridge.settle_window_s``
(telemetry noise averages out; a real offset does not), or the errors
themselves with no window — against its tolerances: 0.2 m and 0.1 m/s, or
``bridge.settle_floor_k`` times the noise floor that the vehicles' own wobble
sets (measured on the leader in the run-up, or ``bridge.settle_floor_m_s`` as
identified). The settling time is the last time an error was outside the band;
a run is converged when its errors are inside the band at its end *and* stayed
there for the last ``CONVERGED_HOLD_S`` (or ``CONVERGED_HOLD_FRACTION`` of a
shorter formation). With a hold (``run(settle_hold_s=...)``, a Monte Carlo's
early stop) the formation ends once inside the band that long. See
docs/bridge.md, "Settling on real telemetry".
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable, Sequence

import numpy as np

__all__ = ["SettleRule", "noise_floor_m_s", "SPACING_TOL_M", "VELOCITY_TOL_M_S"]

SPACING_TOL_M = 0.2
VELOCITY_TOL_M_S = 0.1
#: a run is converged when its errors stayed inside the band for the last this many seconds (or this
#: fraction of a shorter formation), not merely at its end
CONVERGED_HOLD_S = 5.0
CONVERGED_HOLD_FRACTION = 0.25
#: the run-up's last seconds over which the leader's wobble is measured (bridge.settle_floor_k), never
#: its first FLOOR_SETTLE_S (the leader's own acceleration to its target, and PX4's creep, are no wobble)
FLOOR_WINDOW_S = 15.0
FLOOR_SETTLE_S = 10.0
#: the formation's last seconds over which the leader's ground speed along its target velocity is measured, and
#: the share of the target speed under which the run's verdict says the leader fell short (into a wind beyond
#: its airspeed ceiling, or a speed limit): the followers' errors are then measured against a leader that is
#: not flying the plan
LEADER_WINDOW_S = 10.0
LEADER_SHORT_FRACTION = 0.9


def noise_floor_m_s(samples: Sequence[tuple[float, float, float]], window_s: float, rate_hz: float) -> float:
    """One vehicle's wobble σ from (t, vn, ve) samples at ``rate_hz`` flown on a constant set-point: the sd
    of the velocity's ``window_s`` moving means about a straight-line fit (slow creep is no wobble), the
    larger of the two axes. The settle rule's noise floor (``bridge.settle_floor_k``)."""
    a = np.asarray(samples, float)
    t = a[:, 0] - a[0, 0]
    slope, icpt = np.polyfit(t, a[:, 1:], 1)
    resid = a[:, 1:] - (slope[None, :] * t[:, None] + icpt[None, :])
    c = np.vstack([np.zeros((1, 2)), np.cumsum(resid, axis=0)])
    k = max(1, int(round(window_s * rate_hz)))
    return float(((c[k:] - c[:-k]) / k).std(axis=0).max())


class SettleRule:
    """The settle rule of one run (its tolerances, its window, the last time an error was out of band).

    Parameters
    ----------
    cfg : BridgeConfig
    b_over_a_s : float
        The slowest follower's b/a (s): the law turns a velocity error into spacing over this long.
    summary : RunSummary
        Where the rule writes its figures (tolerances, noise floor, errors, verdict).
    event : callable
        Takes one line of text for the run's events.
    """

    def __init__(self, cfg, b_over_a_s: float, summary, event: Callable[[str], None]):
        self.cfg = cfg
        self.b_over_a_s = float(b_over_a_s)
        self.summary = summary
        self.event = event
        self.tol_m, self.tol_m_s = SPACING_TOL_M, VELOCITY_TOL_M_S
        summary.settle_tolerance_m, summary.settle_tolerance_m_s = self.tol_m, self.tol_m_s
        #: the leader's run-up samples (t, vn, ve) for the noise floor; None once judged (or not measured)
        self.floor_samples: list | None = [] if cfg.settle_floor_k > 0 else None
        #: with a hold, the formation ends once inside the band this long (run's settle_hold_s)
        self.hold_s: float | None = None
        self.last_bad_s = -math.inf  # the last tick an error was outside the band
        self.worst_m = 0.0  # the largest spacing error seen in the formation
        self._window: deque = deque()  # (t, errors) over the last settle_window_s
        self._sums: np.ndarray | None = None
        self._leader: deque = deque()  # (t, ground speed along the target velocity, target speed), formation

    # ------------------------------------------------------------------ before the formation
    def assembled(self) -> None:
        """The assembly is done: the run-up's samples for the floor start now."""
        if self.floor_samples is not None:
            self.floor_samples.clear()

    def observe(self, now: float, t_engage_s: float, phase: str, v3: np.ndarray) -> None:
        """The leader's velocity in the run-up's last ``FLOOR_WINDOW_S`` (reported: the wobble the
        formation cannot beat, not the slow drift it rejects); at engagement, the tolerances."""
        if self.floor_samples is None:
            return
        if phase == "formation":
            self._set_tolerances()
        elif now >= t_engage_s - min(FLOOR_WINDOW_S, self.cfg.runup_s - FLOOR_SETTLE_S):
            self.floor_samples.append((now, float(v3[0, 0]), float(v3[0, 1])))

    def _set_tolerances(self) -> None:
        """At engagement: raise the tolerances to ``settle_floor_k`` times the noise floor.

        The floor is what the vehicles' own wobble leaves in the errors the rule judges, measured on
        this flight: the leader flies a constant set-point over the run-up's last ``FLOOR_WINDOW_S``; the
        spread (sd, about a straight-line fit, the larger axis) of its velocity's ``settle_window_s``
        means is one vehicle's wobble σ. A follower's velocity error is the difference of two such
        vehicles (√2·σ), and the law turns a velocity error into spacing over b/a seconds (its slowest
        follower). With k = 3 the band holds the floor's excursions over a minute; below the floor
        no settling time exists. ``settle_floor_m_s`` > 0 gives σ as identified for the airframe
        instead (PX4 SIH: from the recorded leader; a 15-s run-up measures it to ±20 % at best, and
        boots differed more). See docs/bridge.md, "Settling on real telemetry"."""
        cfg = self.cfg
        samples, self.floor_samples = self.floor_samples, None
        w = max(cfg.settle_window_s, 1.0 / cfg.rate_hz)
        if cfg.settle_floor_m_s > 0.0:
            sigma, how = cfg.settle_floor_m_s, "identified for this airframe (bridge.settle_floor_m_s)"
        elif not samples or samples[-1][0] - samples[0][0] < 3.0 * w:
            self.event("settle rule: too short a run-up to measure the noise floor; nominal tolerances")
            return
        else:
            sigma = noise_floor_m_s(samples, w, cfg.rate_hz)
            how = "measured in the run-up"
        floor_v = math.sqrt(2.0) * sigma
        kf = cfg.settle_floor_k
        self.tol_m_s = max(VELOCITY_TOL_M_S, kf * floor_v)
        self.tol_m = max(SPACING_TOL_M, kf * floor_v * self.b_over_a_s)
        s = self.summary
        s.noise_floor_m_s, s.settle_tolerance_m, s.settle_tolerance_m_s = sigma, self.tol_m, self.tol_m_s
        self.event(f"settle rule: within {self.tol_m:.2f} m / {self.tol_m_s:.2f} m/s ({kf:g} x the floor of the "
                   f"leader's wobble, {sigma:.3f} m/s sd of {w:g}-s means, {how}; nominal "
                   f"{SPACING_TOL_M:g} m / {VELOCITY_TOL_M_S:g} m/s)")

    # ------------------------------------------------------------------ in the formation
    def judge(self, now: float, t_engage_s: float, e_spacing: np.ndarray, e_vel: np.ndarray) -> bool:
        """One formation tick's errors: the summary's figures; True once settled for the hold."""
        s = self.summary
        if math.isnan(s.worst_spacing_error_m):
            self.event("formation engaged")
        self.worst_m = max(self.worst_m, float(np.abs(e_spacing).max()))
        err_s, err_v = self._errors(now, e_spacing, e_vel)
        s.worst_spacing_error_m = self.worst_m
        if err_s >= self.tol_m or err_v >= self.tol_m_s:
            self.last_bad_s = now
        s.final_spacing_error_m = err_s
        s.final_velocity_error_m_s = err_v
        s.formation_duration_s = now - t_engage_s
        return self.hold_s is not None and now - max(self.last_bad_s, t_engage_s) >= self.hold_s

    def track_leader(self, now: float, v_leader: Sequence[float], vbar: Sequence[float]) -> None:
        """A formation tick's leader velocity (north, east) against its target velocity ``vbar``: over the last
        ``LEADER_WINDOW_S``, for the verdict's ``leader_speed_fraction`` (ticks with a target below 0.5 m/s,
        a hover, are not counted)."""
        sp = math.hypot(vbar[0], vbar[1])
        if sp < 0.5:
            return
        w = self._leader
        w.append((now, (v_leader[0] * vbar[0] + v_leader[1] * vbar[1]) / sp, sp))
        while w[0][0] <= now - LEADER_WINDOW_S:
            w.popleft()

    def _errors(self, now: float, e_spacing: np.ndarray, e_vel: np.ndarray) -> tuple[float, float]:
        """The largest spacing and velocity errors the rule judges: each error's mean over the last
        ``settle_window_s``, or the errors themselves with no window."""
        w = self.cfg.settle_window_s
        if w <= 0.0:
            return float(np.abs(e_spacing).max()), float(np.abs(e_vel).max())
        e = np.concatenate([e_spacing, e_vel], axis=1)
        win = self._window
        if not win:
            self._sums = np.zeros_like(e)
        win.append((now, e))
        self._sums = self._sums + e
        while win[0][0] <= now - w:
            self._sums = self._sums - win.popleft()[1]
        m = np.abs(self._sums / len(win))
        k = e_spacing.shape[1]
        return float(m[:, :k].max()), float(m[:, k:].max())

    def verdict(self, t_engage_s: float) -> None:
        """At the loop's end: converged (inside the band at the end *and* for a while: a run that only
        touched the band in its last tick is not settled; PX4 SIH: 59.7 s of 60), the settling time."""
        s = self.summary
        held = s.formation_duration_s - max(self.last_bad_s - t_engage_s, 0.0)
        need = min(CONVERGED_HOLD_S, CONVERGED_HOLD_FRACTION * s.formation_duration_s,
                   math.inf if self.hold_s is None else self.hold_s)
        s.converged = (
            s.final_spacing_error_m < self.tol_m
            and s.final_velocity_error_m_s < self.tol_m_s
            and held >= need - 1e-6
        )
        s.settling_time_s = max(self.last_bad_s - t_engage_s, 0.0) if s.converged else math.nan
        s.outcome = "converged" if s.converged else "not converged"
        w = self._leader
        if w:
            along, target = sum(a for _, a, _ in w) / len(w), sum(v for *_, v in w) / len(w)
            s.leader_speed_fraction = float(along / target)
            if s.leader_speed_fraction < LEADER_SHORT_FRACTION:
                self.event(f"the leader made {s.leader_speed_fraction:.0%} of its target speed ({along:.1f} of "
                           f"{target:.1f} m/s) over the formation's last {w[-1][0] - w[0][0]:.0f} s: a wind beyond "
                           "what it can fly against, or a speed limit")
        self.event(s.outcome)
