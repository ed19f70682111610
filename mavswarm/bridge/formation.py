"""The formation loop: :class:`Bridge`, the fixed-rate tick that flies the paper's law.

Each tick: drain telemetry; guards (reboot, lost link, position jumps,
separation, geofence); publish every vehicle's state into the neighbour links
and read what each follower knows; then by phase — assembly
(:mod:`.assembly`), run-up (moving slots), formation (the paper's law) — a
velocity set-point per vehicle (:mod:`.setpoint`); the tick's row
(:mod:`.records`). The package docstring (:mod:`mavswarm.bridge`) describes
the whole.
"""

from __future__ import annotations

import array
import gc
import math
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..clock import Clock
from ..config import BridgeConfig, Scenario
from ..control import FormationLaw
from ..taps import Tap, Taps, TickRecord  # taps (issue 16)
from ..vehicle import NotReady, Vehicle, VehicleError, wait_reading
from .assembly import (CLIMB_RATE_MAX_M_S, IC_LEAD_MIN_S, IC_LEAD_S, JOIN_RADIUS_M, STAGGER_M,  # noqa: F401
                       AssemblyPlan, AssemblyUnsafe, ic_lead_s, optimal_assignment, slot_shift)
from .estimate import VelocityFusion
from .guards import (MAX_EXTRAPOLATION_S, FormationAborted, ModeGuard, PositionJumpGuard, SeparationGuard,
                     StaleMonitor, phase_of)
from .links import NeighbourLinks, PassThroughLinks
from .records import RunSummary, TickRecorder
from .setpoint import FastLoopGain, ShortfallCompensator

__all__ = ["Bridge", "FormationAborted", "noise_floor_m_s", "phase_of"]

ASSEMBLE_TIMEOUT_S = 120.0
SPACING_TOL_M = 0.2
#: a run is converged when its errors stayed inside the band for the last this many seconds (or this
#: fraction of a shorter formation), not merely at its end
CONVERGED_HOLD_S = 5.0
CONVERGED_HOLD_FRACTION = 0.25
#: the run-up's last seconds over which the leader's wobble is measured (bridge.settle_floor_k), never
#: its first FLOOR_SETTLE_S (the leader's own acceleration to its target, and PX4's creep, are no wobble)
FLOOR_WINDOW_S = 15.0
FLOOR_SETTLE_S = 10.0
#: the fastest a vehicle is moved back to a spot it holds (take-off climb, the leader in the assembly), m/s
HOLD_SPEED_M_S = 1.0
HOLD_CONFIRM_S = 3.0  # how long hold_all waits for every vehicle's heartbeat to report the hold/land mode
VELOCITY_TOL_M_S = 0.1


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


class Bridge:
    """Fly a scenario's formation on a set of :class:`Vehicle` (leader first).

    Parameters
    ----------
    scenario : Scenario
    vehicles : sequence of Vehicle
        ``[leader, follower_1, ..., follower_n]`` in the order of
        ``scenario.formation.followers``.
    clock : Clock
    links : NeighbourLinks, optional
        Default: :class:`PassThroughLinks`.
    log_dir : path, optional
        Where ``ticks.csv`` and ``summary.json`` go (the tlog is the vehicles').
    stop_requested : callable, optional
        Polled every tick; True ends the run safely (Ctrl-C, SIGTERM).
    on_second : callable, optional
        Called once per simulated second with a one-line status.
    on_tick : callable, optional
        ``on_tick(t_s, pos, err)`` every formation tick: time since engagement,
        positions (n + 1, 2) and errors (n, 4: δx, δy, zx, zy).
    """

    def __init__(
        self,
        scenario: Scenario,
        vehicles: Sequence[Vehicle],
        clock: Clock,
        links: NeighbourLinks | None = None,
        log_dir: str | Path | None = None,
        stop_requested: Callable[[], bool] | None = None,
        on_second: Callable[[str], None] | None = None,
        on_tick: Callable[[float, np.ndarray, np.ndarray], None] | None = None,
        taps: Sequence[Tap] = (),  # taps (issue 16): read-only observers, see mavswarm.taps
    ):
        self.sc = scenario
        self.cfg: BridgeConfig = scenario.bridge
        self.vehicles = list(vehicles)
        n = len(scenario.formation.followers)
        if len(self.vehicles) != n + 1:
            raise ValueError(f"expected {n + 1} vehicles (leader + {n} followers), got {len(self.vehicles)}")
        self.clock = clock
        self.links = links if links is not None else PassThroughLinks()
        self.stop_requested = stop_requested or (lambda: False)
        self.on_second = on_second
        self.on_tick = on_tick
        self.taps = Taps(taps)  # taps (issue 16)
        self._tap_listeners: list = []  # (vehicle, listener) the taps get each vehicle's frames by (_bind_vehicles)
        self.n = n
        fs = scenario.formation.followers
        self.offsets = np.array([f.offset_m for f in fs], float)  # (n, 2): leader minus follower
        self._offsets = self.offsets.tolist()
        self.vbar = np.array(scenario.formation.leader_velocity_m_s, float)
        self.nb = scenario.formation.neighbour_indices()
        self.law = FormationLaw.build([(f.gains_x, f.gains_y) for f in fs], self.offsets, self.nb)
        self.set_initial_conditions(scenario.simulation.initial_conditions)
        # fixed for the run (a Monte Carlo sets it from its bounds so that every run shares the prefix)
        self.ic_lead_s = ic_lead_s(self.cfg, float(np.hypot(*self.delta0.T).max(initial=0.0)),
                                   float(np.hypot(*self.z0.T).max(initial=0.0)))
        #: Called once, with the bridge, at the top of the first tick from :meth:`branch_time_s` on
        #: (before that tick's telemetry): whatever happened before is the same for every initial
        #: condition, link delay and seed. A copy taken there can :meth:`resume`.
        self.on_branch: Callable[[Bridge], None] | None = None
        self._suspended: tuple | None = None
        #: The summary's links carry Lemma 1 at each link's mean distance (a numerical integral per
        #: link; a Monte Carlo, which judges the links once at the planned spacing, leaves it out).
        self.link_model_figures = True
        #: Freeze the heap for the run (see _guarded); off where the caller manages the collector.
        self.gc_freeze = True
        self._settle_hold_s: float | None = None
        self.summary = RunSummary()
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.records = TickRecorder(self.log_dir)
        self.t_engage_s = math.nan
        self.tick_latency_s = array.array("d")  # per tick, wall seconds (a compact array: copied whole)
        alt = scenario.formation.altitude_m
        #: where each vehicle flies the run-up and the formation (leader first; bridge.formation_layer_m)
        self.altitudes_m = [alt] + [alt + self.cfg.formation_layer_m * i for i in range(n)]
        self.assembly = AssemblyPlan(n, alt, self.cfg.min_separation_m, self.altitudes_m[1:], cfg=self.cfg,
                                     names=[v.name for v in self.vehicles])
        #: setup assigns the followers' slots by the take-off spots (assembly.optimal_assignment); False: every
        #: vehicle plays the follower it was given as
        self.assign_slots = True
        #: per follower (slot), the index among the given followers of the vehicle that plays it (setup)
        self.assignment: list[int] = list(range(n))
        self._refused: str | None = None  # the assembly plan's refusal at setup (run() then aborts with it)
        # one set-point compensator per vehicle (leader first): see setpoint.py
        self.compensators = [ShortfallCompensator(self.cfg.velocity_time_constant_s, self.cfg.accel_max_m_s2,
                                                  self.cfg.shortfall_gain_1_s, self.cfg.shortfall_max_m_s)
                             for _ in self.vehicles]
        #: the settle rule's tolerances (see _set_settle_tolerances) and the leader's run-up samples for its floor
        self.tol_m, self.tol_m_s = SPACING_TOL_M, VELOCITY_TOL_M_S
        self.summary.settle_tolerance_m, self.summary.settle_tolerance_m_s = self.tol_m, self.tol_m_s
        self._floor_samples: list | None = [] if self.cfg.settle_floor_k > 0 else None
        self._vbase: tuple = (None, -math.inf, None)  # the set-points' base velocities (_velocity_base)
        #: velocities consistent with each vehicle's position track (bridge.velocity_fusion_s; estimate.py)
        self.fusion = (VelocityFusion(len(self.vehicles), self.cfg.velocity_fusion_s)
                       if self.cfg.velocity_fusion_s > 0 else None)
        self._leader_spot: tuple[float, float] | None = None  # where the leader holds during the assembly
        self.gain_filters = [FastLoopGain(self.cfg.velocity_gain, self.cfg.velocity_gain_tau_s) for _ in self.vehicles]
        # the settle rule's moving averages of the largest spacing and velocity errors (see _loop)
        self._settle_window: deque = deque()
        self._settle_sums: list = [None]
        self._slot_err = [math.inf] * len(self.offsets)
        for v in self.vehicles:
            v.idle_hook = self._keepalive_all
            v.jump_threshold_m = self.cfg.position_jump_m
        # who acts on whose position: the leader's is every follower's, a follower's its own and its listeners'
        adj = self.law.adjacency > 0
        self._uses = np.zeros((n, n + 1), bool)  # [i, k]: follower i (0-based) uses vehicle k's state
        self._uses[:, 0] = True
        self._uses[:, 1:] = adj | np.eye(n, dtype=bool)
        self._bind_vehicles()
        self._reboots_seen = [0] * (n + 1)
        self._rerequested_s: dict[int, float] = {}  # vehicle index -> when its position was last asked for

    def _bind_vehicles(self) -> None:
        """The collaborators that know the vehicles by index (leader first, then formation order)."""
        for v, listener in self._tap_listeners:  # taps (issue 16)
            v.listeners.remove(listener)
        self._tap_listeners = [(v, self.taps.listener(k)) for k, v in enumerate(self.vehicles if self.taps else ())]
        for v, listener in self._tap_listeners:
            v.listeners.append(listener)
        names = [v.name for v in self.vehicles]
        self.separation = SeparationGuard(names, self.cfg.min_separation_m)
        self.stale_monitor = StaleMonitor(names, self.cfg.stale_info_s, self._event)
        self.jumps = PositionJumpGuard(self.vehicles, self.cfg, self._uses, self._event)
        self.modes = ModeGuard(self.vehicles)

    def set_initial_conditions(self, conditions: Sequence[Any]) -> None:
        """Spacing and velocity errors (``InitialCondition`` per follower id) the run-up sets up."""
        fs = self.sc.formation.followers
        ic = {c.follower_id: c for c in conditions}
        self.delta0 = np.array([ic[f.id].spacing_error_m if f.id in ic else (0.0, 0.0) for f in fs], float)
        self.z0 = np.array([ic[f.id].velocity_error_m_s if f.id in ic else (0.0, 0.0) for f in fs], float)
        self._ics = (self.delta0.tolist(), self.z0.tolist())

    def branch_time_s(self) -> float:
        """From this time on the run depends on the initial conditions (see :func:`slot_shift`;
        the run-up's velocity feed-forward looks one velocity time constant ahead)."""
        return self.t_engage_s - min(self.ic_lead_s, self.cfg.runup_s) - self.cfg.velocity_time_constant_s

    def _keepalive_all(self) -> None:
        """While any vehicle waits for a command, keep every vehicle's set-points streaming."""
        for v in self.vehicles:
            v.poll()
            v.keep_setpoint_alive()

    # ------------------------------------------------------------------ setup
    def setup(self, takeoff: bool = True) -> None:
        """Connect, identify, request telemetry, wait for readiness, set mode, arm, take off."""
        vcfg = self.sc.vehicles
        hb_timeout = vcfg.heartbeat_timeout_s if vcfg else 10.0
        ready_timeout = vcfg.ready_timeout_s if vcfg else 90.0
        for v in self.vehicles:
            v.wait_heartbeat(hb_timeout)
            v.request_streams(self.cfg.telemetry_rate_hz or max(2.0 * self.cfg.rate_hz, 10.0))
        self._event(f"heartbeats from {', '.join(f'{v.name}=sys{v.target_system}({v.dialect})' for v in self.vehicles)}")
        self._wait_all(lambda v: v.readiness() == "", ready_timeout, "ready (GPS 3D fix, EKF position)",
                       lambda v: v.readiness() or "ready")
        leader = self.vehicles[0]
        if self.cfg.origin is not None:
            origin = self.cfg.origin
        else:
            s = leader.state
            origin = (s.lat_deg, s.lon_deg, s.alt_m - s.relative_alt_m)  # the leader's home
        for v in self.vehicles:
            v.origin = origin
        self._event(f"common NED origin lat {origin[0]:.7f} lon {origin[1]:.7f} alt {origin[2]:.1f} m")
        self._assign_and_plan(ready_timeout)
        if not takeoff or self._refused is not None:
            return
        alt = self.sc.formation.altitude_m
        for v in self.vehicles:
            if v.dialect == "px4":
                # OFFBOARD needs set-points streaming first (PX4 rejects the switch otherwise)
                self._stream_zero(v, 1.2)
                v.set_mode("OFFBOARD")
                v.arm()
            else:
                v.set_mode("GUIDED")
                v.arm()
                v.takeoff(alt)
        self._event(f"armed; climbing to {alt:g} m")
        # climb: PX4 by velocity set-points, ArduPilot by its takeoff; hold everyone meanwhile
        deadline = self.clock.now() + 20.0 + alt / 0.5
        reached: set[int] = set()
        period = 1.0 / self.cfg.rate_hz
        self.modes.arm()  # a failsafe during the climb (PX4 SIH: "No valid data from Baro") ends it at once
        spots: dict[int, tuple[float, float] | None] = {}  # where each vehicle took off: held while it climbs
        while True:
            self._poll_all()
            self.modes.check(self.clock.now())
            # each vehicle counts once it has been within 0.3 m: noisy altitude estimates (PX4 SIH: 0.4-0.5 m sd)
            # make all three within 0.3 m at the same instant a matter of luck
            reached |= {k for k, v in enumerate(self.vehicles) if abs(v.state.relative_alt_m - alt) < 0.3}
            if len(reached) == len(self.vehicles):
                break
            if self.clock.now() > deadline:
                low = [f"{v.name} at {v.state.relative_alt_m:.1f} m" for v in self.vehicles]
                raise NotReady(f"takeoff to {alt:g} m did not complete: {', '.join(low)}")
            for k, v in enumerate(self.vehicles):
                if spots.get(k) is None:
                    spots[k] = self._spot(v)
                if v.dialect == "px4" or v.state.relative_alt_m > alt - 0.5:
                    # hold the spot, not zero velocity: a loop that flies a drifting velocity estimate to zero
                    # drifts with it (PX4 SIH: 1.3 m in a 10-m climb, two vehicles 0.9 m apart at the top)
                    hn, he = self._hold(v, spots.get(k))
                    v.send_velocity_ned(hn, he, self._vd(v, alt))
            if self.stop_requested():
                raise FormationAborted("interrupted during takeoff")
            self.clock.sleep(period)
        for v in self.vehicles:  # health monitoring only from here on: spare the link
            v.set_monitor_rates(self.cfg.monitor_rate_hz, self.cfg.monitor_rate_hz)
        self._event("all at altitude")

    def try_setup(self, takeoff: bool = True) -> str | None:
        """:meth:`setup`, ending safe on failure: None when it worked, else the reason.

        On a vehicle error or an abort (e.g. interrupted) every reachable
        vehicle is told to hold, the summary says ``aborted: <reason>`` and
        the records are written — what ``fly`` and ``demo`` need before they exit.
        """
        try:
            self.setup(takeoff)
            if self._refused is not None:
                raise FormationAborted(self._refused)
        except (VehicleError, FormationAborted) as exc:
            self.summary.outcome = f"aborted: {exc}"
            self.hold_all(str(exc))
            self._close_records()
            return str(exc)
        return None

    def _assign_and_plan(self, timeout_s: float) -> None:
        """Before anything moves: who plays which follower, and the assembly from the take-off spots.

        Every vehicle's take-off spot in the common frame; the slots around the leader's; the assignment
        of least total path (:func:`.assembly.optimal_assignment`): the vehicles the bridge flies are
        permuted so that ``vehicles[i + 1]`` plays follower ``i`` (its id, neighbours, links, records and
        name: each name stays with its slot), every index-bound collaborator rebuilt. Then the plan
        (:meth:`AssemblyPlan.start`); a refusal is kept: setup takes nobody off and :meth:`run` aborts
        with it (:meth:`try_setup` at once).
        """
        self._wait_all(lambda v: math.isfinite(v.state.pos_ned_m[0]), timeout_s, "a position in the common frame",
                       lambda v: "no position in the common frame yet")
        spots = np.array([v.state.pos_ned_m[:2] for v in self.vehicles], float)
        n = self.n
        order = list(range(n))
        if self.assign_slots and n > 1:
            order = optimal_assignment(spots[1:], spots[0] - self.offsets)
        if order != list(range(n)):
            given, names = self.vehicles, [v.name for v in self.vehicles]
            self.vehicles = [given[0]] + [given[1 + k] for k in order]
            for v, name in zip(self.vehicles[1:], names[1:]):
                v.name = name
            self.assignment = [self.assignment[k] for k in order]
            self._bind_vehicles()
            spots = np.vstack([spots[:1], spots[1:][order]])
            self._event("assignment (least total path: no two paths cross): " + ", ".join(
                f"vehicle sysid {v.target_system} -> {v.name}" for v in self.vehicles[1:])
                + f" ({sum(j != k for j, k in enumerate(order))} of {n} followers play another's slot)")
        elif n:
            self._event("assignment (least total path: no two paths cross): as configured (" + ", ".join(
                f"vehicle sysid {v.target_system} -> {v.name}" for v in self.vehicles[1:]) + ")")
        try:
            self.assembly.start(spots.tolist(), (spots[0] - self.offsets).tolist())
        except AssemblyUnsafe as exc:
            self._refused = str(exc)
            self._event(f"assembly refused before take-off: {exc}")
            return
        self._event(self._plan_text())

    def _plan_text(self) -> str:
        plan = self.assembly
        by_layer = "; ".join(
            f"{alt:g} m: " + ", ".join(self.vehicles[i + 1].name for i in range(self.n) if plan.layer[i] == k)
            for k, alt in enumerate(plan.layers_m) if k in plan.layer)
        waves = f"{plan.n_waves} wave{'s' if plan.n_waves != 1 else ''}"
        if plan.relaxed:
            waves += "; margin relaxed: in a layer as close as at the take-off spots or slots"
        return (f"assembly: followers climb to their layers over their take-off spots ({by_layer or 'none'}), then "
                f"fly to their slots ({waves}), then descend; planned separation {plan.planned_summary() or '-'}"
                f" (guard {self.cfg.min_separation_m:g} m); planned {plan.duration_s:.1f} s")

    def _stream_zero(self, v: Vehicle, duration_s: float) -> None:
        end = self.clock.now() + duration_s
        while self.clock.now() < end:
            v.poll()
            v.send_velocity_ned(0.0, 0.0, 0.0)
            self.clock.sleep(0.05)

    def _wait_all(self, pred, timeout_s: float, what: str, why: Callable[[Vehicle], str]) -> None:
        deadline = self.clock.now() + timeout_s
        next_report = self.clock.now()
        while True:
            self._poll_all()
            if all(pred(v) for v in self.vehicles):
                return
            now = self.clock.now()
            if self.stop_requested():
                raise FormationAborted(f"interrupted while waiting for {what}")
            if now >= next_report and self.on_second:
                self.on_second("waiting for " + what + ": " + "; ".join(f"{v.name}: {why(v)}" for v in self.vehicles))
                next_report = now + 5.0
            if now >= deadline:
                lacking = "; ".join(f"{v.name}: {why(v)}" + (f" ({v.last_statustext(30)})" if v.last_statustext(30) else "")
                                    for v in self.vehicles if not pred(v))
                raise NotReady(f"not {what} after {timeout_s:g} s: {lacking}")
            for v in self.vehicles:
                if int(now) != int(now - 0.1):
                    v.send_heartbeat()
            self.clock.sleep(0.1)

    # ------------------------------------------------------------------ helpers
    def _poll_all(self) -> None:
        for v in self.vehicles:
            v.poll()

    @staticmethod
    def _spot(v: Vehicle) -> tuple[float, float] | None:
        """Where ``v`` is now (NE), to hold; None while it has no position."""
        p = v.state.pos_ned_m
        return (float(p[0]), float(p[1])) if math.isfinite(p[0]) and math.isfinite(p[1]) else None

    def _hold(self, v: Vehicle, spot: tuple[float, float] | None) -> tuple[float, float]:
        """Horizontal velocity that holds ``spot`` (NE; None: zero), at the run-up gain, at most HOLD_SPEED_M_S."""
        if spot is None:
            return 0.0, 0.0
        p = v.state.pos_ned_m
        k = self.cfg.runup_gain_1_s
        hn, he = k * (spot[0] - float(p[0])), k * (spot[1] - float(p[1]))
        if not (math.isfinite(hn) and math.isfinite(he)):
            return 0.0, 0.0
        s = math.hypot(hn, he)
        if s > HOLD_SPEED_M_S:
            hn, he = hn * (HOLD_SPEED_M_S / s), he * (HOLD_SPEED_M_S / s)
        return hn, he

    def _vd(self, v: Vehicle, altitude_m: float | None = None) -> float:
        """Down velocity that holds ``altitude_m`` (default: the vehicle's formation altitude)."""
        target = self.altitudes_m[self._k(v)] if altitude_m is None else altitude_m
        err = v.state.relative_alt_m - target
        if math.isnan(err):
            return 0.0
        return min(max(self.cfg.altitude_gain_1_s * err, -CLIMB_RATE_MAX_M_S), CLIMB_RATE_MAX_M_S)

    def _event(self, text: str) -> None:
        self.summary.events.append((round(self.clock.now(), 3), text))
        if self.taps:  # taps (issue 16)
            self.taps.event(self.summary.events[-1][0], text)  # taps (issue 16)

    def _views(self, now: float, fvel: np.ndarray, delays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What each follower knows of the leader's and its neighbours' velocities, and how old it is."""
        n = self.n
        v1v = np.empty((n, 2))
        vjv = np.zeros((n, n, 2))
        for i in range(n):
            view = self.links.view(i + 1, 0, now)
            v1v[i] = self.vbar if view is None else view[0]
            delays[i, 0] = math.nan if view is None else view[1]
            for j in self.nb[i]:
                view = self.links.view(i + 1, j + 1, now)
                vjv[i, j] = fvel[i] if view is None else view[0]
                delays[i, 1] = math.nan if view is None else view[1]
        return v1v, vjv

    def _separation_guard(self, p3: list, now: float) -> float:
        try:
            return self.separation.check(p3, phase_of(now, self.t_engage_s))
        finally:
            self.summary.min_separation_m = self.separation.min_seen_m

    def _k(self, v: Vehicle) -> int:
        """The index of vehicle ``v`` (0: the leader); by identity, which holds in a copied bridge too."""
        return next(k for k, u in enumerate(self.vehicles) if u is v)

    def _rerequest_position(self, v: Vehicle, now: float) -> None:
        """A vehicle that still beats but sends no position may have rebooted (ArduPilot then streams
        nothing until asked): ask for GLOBAL_POSITION_INT again, at most once a second."""
        k = self._k(v)
        if v.seconds_since_heartbeat() < 2.0 and now - self._rerequested_s.get(k, -math.inf) >= 1.0:
            self._rerequested_s[k] = now
            rate = self.cfg.telemetry_rate_hz or max(2.0 * self.cfg.rate_hz, 10.0)
            v.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                           int(1e6 / rate), wait=False)

    def _on_reboot(self, rebooted: list[int]) -> float:
        """A vehicle rebooted: abort (``on_reboot: abort``) or fly it back; return the pause in s."""
        names = ", ".join(self.vehicles[k].name for k in rebooted)
        if self.cfg.on_reboot == "abort":
            raise FormationAborted(f"{names} rebooted mid-flight (time_boot_ms went back)")
        if 0 in rebooted:
            raise FormationAborted(f"{names} rebooted mid-flight; only a follower can rejoin (the leader "
                                   f"carries the formation)")
        t0 = self.clock.now()
        for k in rebooted:
            self._reboots_seen[k] = self.vehicles[k].reboots
            self._event(f"{self.vehicles[k].name} rebooted mid-flight (time_boot_ms went back): the others hold; "
                        f"bringing it back (within {self.cfg.rejoin_timeout_s:g} s)")
            self._rejoin(k, t0 + self.cfg.rejoin_timeout_s)
        pause = self.clock.now() - t0
        if not math.isinf(self.t_engage_s):
            self.t_engage_s += pause  # the pause is not formation time
        self._event(f"formation resumed after a {pause:.1f} s pause")
        return pause

    def _rejoin(self, k: int, deadline: float) -> None:
        """Fly rebooted follower ``k`` back to its slot while every other vehicle holds.

        On its new boot the vehicle is on the ground, disarmed, in its boot
        mode, streaming nothing or its defaults: request telemetry, wait for
        readiness, set the mode, arm, take off to its staggered join altitude
        (its assembly layer), fly to its slot
        (the leader's position minus the offset) above the others, descend.
        Guards stay on: separation, the others' lost link, a second reboot,
        the stop request and ``rejoin_timeout_s``.
        """
        cfg = self.cfg
        v = self.vehicles[k]
        i = k - 1
        alt = self.altitudes_m[k]  # its formation altitude
        join_alt = self.assembly.transit_altitude_m(i)
        period = 1.0 / cfg.rate_hz
        stage = ["waiting for its heartbeat"]
        others = [u for j, u in enumerate(self.vehicles) if j != k]

        def tick(drive: Callable[[], None] | None = None) -> None:
            self._poll_all()
            now = self.clock.now()
            if self.stop_requested():
                raise FormationAborted(f"interrupted while {v.name} rejoined")
            if now > deadline:
                raise FormationAborted(f"{v.name} rebooted and did not rejoin within {cfg.rejoin_timeout_s:g} s "
                                       f"({stage[0]})")
            if v.reboots > self._reboots_seen[k]:
                raise FormationAborted(f"{v.name} rebooted again while rejoining")
            lost = [u.name for u in others if u.seconds_since_position() > cfg.lost_link_abort_s]
            if lost:
                raise FormationAborted(f"lost link to {', '.join(lost)} while {v.name} rejoined")
            self._separation_guard([u.state.pos_ned_m for u in self.vehicles], now)
            for u in others:
                u.send_velocity_ned(0.0, 0.0, self._vd(u))
            if drive is not None:
                drive()
            self.clock.sleep(period)

        def until(pred: Callable[[], bool], what: Callable[[], str], drive: Callable[[], None] | None = None) -> None:
            while not pred():
                stage[0] = what()
                tick(drive)

        until(lambda: v.seconds_since_heartbeat() < 2.0, lambda: "waiting for its heartbeat")
        stage[0] = "requesting telemetry"
        v.request_streams(cfg.telemetry_rate_hz or max(2.0 * cfg.rate_hz, 10.0))
        until(lambda: v.readiness() == "", lambda: f"not ready: {v.readiness()}")
        stage[0] = "arming"
        if v.dialect == "px4":
            t_stream = self.clock.now() + 1.2  # OFFBOARD needs set-points streaming first
            until(lambda: self.clock.now() >= t_stream, lambda: "streaming set-points for OFFBOARD",
                  lambda: v.send_velocity_ned(0.0, 0.0, 0.0))
            v.set_mode("OFFBOARD")
            v.arm()
        else:
            v.set_mode("GUIDED")
            v.arm()
            v.takeoff(join_alt)
        self._event(f"{v.name}: ready and armed on its new boot; climbing to {join_alt:g} m")

        spot = self._spot(v)

        def climb() -> None:
            if v.dialect == "px4" or v.state.relative_alt_m > join_alt - 0.5:
                v.send_velocity_ned(*self._hold(v, spot), self._vd(v, join_alt))  # over its spot (setup)

        until(lambda: abs(v.state.relative_alt_m - join_alt) < 0.5, lambda: "climbing", climb)

        def slot_error() -> np.ndarray:
            lead = np.array(self.vehicles[0].state.pos_ned_m[:2], float)
            return lead - self.offsets[i] - np.array(v.state.pos_ned_m[:2], float)

        def to_slot(altitude_m: float) -> Callable[[], None]:
            # proportional near the slot, and never faster than it can brake at half its acceleration (no overshoot)
            def drive() -> None:
                err = slot_error()
                d = float(np.hypot(*err))
                speed = min(cfg.speed_max_m_s, cfg.runup_gain_1_s * d, math.sqrt(cfg.accel_max_m_s2 * d))
                self._send(v, err * (speed / max(d, 1e-9)), altitude_m)
            return drive

        until(lambda: float(np.hypot(*slot_error())) < JOIN_RADIUS_M, lambda: "flying to its slot", to_slot(join_alt))
        until(lambda: abs(v.state.relative_alt_m - alt) < 0.3 and float(np.hypot(*slot_error())) < JOIN_RADIUS_M,
              lambda: "descending into its slot", to_slot(alt))
        self.modes.arm(k)
        self._event(f"{v.name} rejoined its slot")

    # Positions are extrapolated to the tick time with the reported velocity: telemetry from
    # different vehicles arrives at different instants, and at 7 m/s a 25 ms difference is
    # 0.18 m of apparent spacing error. Bounded by MAX_EXTRAPOLATION_S (older data is a
    # lost link anyway). The age is from the message's receive time, which is only true if the
    # message is read when it arrives: between ticks the loop waits on the sockets
    # (vehicle.wait_reading), not in a sleep.

    def _set_settle_tolerances(self) -> None:
        """At engagement: raise the settle tolerances to ``settle_floor_k`` times the noise floor.

        The floor is what the vehicles' own wobble leaves in the errors the rule judges, measured on
        this flight: the leader flies a constant set-point over the run-up's last ``FLOOR_WINDOW_S``; the
        spread (sd, about a straight-line fit, the larger axis) of its velocity's ``settle_window_s``
        means is one vehicle's wobble σ. A follower's velocity error is the difference of two such
        vehicles (√2·σ), and the law turns a velocity error into spacing over b/a seconds (its slowest
        follower). With k = 3 the band holds the floor's excursions over a minute; below the floor
        no settling time exists. ``settle_floor_m_s`` > 0 gives σ as identified for the airframe
        instead (PX4 SIH: from the recorded leader; a 15-s run-up measures it to ±20 % at best, and
        boots differed more). See docs/bridge.md, "Settling on real telemetry"."""
        samples, self._floor_samples = self._floor_samples, None
        w = max(self.cfg.settle_window_s, 1.0 / self.cfg.rate_hz)
        if self.cfg.settle_floor_m_s > 0.0:
            sigma, how = self.cfg.settle_floor_m_s, "identified for this airframe (bridge.settle_floor_m_s)"
        elif not samples or samples[-1][0] - samples[0][0] < 3.0 * w:
            self._event("settle rule: too short a run-up to measure the noise floor; nominal tolerances")
            return
        else:
            sigma = noise_floor_m_s(samples, w, self.cfg.rate_hz)
            how = "measured in the run-up"
        tau_s = max(max(g.b / g.a for g in (f.gains_x, f.gains_y)) for f in self.sc.formation.followers)
        floor_v = math.sqrt(2.0) * sigma
        kf = self.cfg.settle_floor_k
        self.tol_m_s = max(VELOCITY_TOL_M_S, kf * floor_v)
        self.tol_m = max(SPACING_TOL_M, kf * floor_v * tau_s)
        s = self.summary
        s.noise_floor_m_s, s.settle_tolerance_m, s.settle_tolerance_m_s = sigma, self.tol_m, self.tol_m_s
        self._event(f"settle rule: within {self.tol_m:.2f} m / {self.tol_m_s:.2f} m/s ({kf:g} x the floor of the "
                    f"leader's wobble, {sigma:.3f} m/s sd of {w:g}-s means, {how}; nominal "
                    f"{SPACING_TOL_M:g} m / {VELOCITY_TOL_M_S:g} m/s)")

    def _settle_errors(self, now: float, e_spacing: np.ndarray, e_vel: np.ndarray) -> tuple[float, float]:
        """The largest spacing and velocity errors the settle rule judges: each error's mean over the
        last ``settle_window_s`` (telemetry noise averages out; a real offset does not), or the
        errors themselves with no window. See docs/bridge.md, "Settling on real telemetry"."""
        w = self.cfg.settle_window_s
        if w <= 0.0:
            return float(np.abs(e_spacing).max()), float(np.abs(e_vel).max())
        e = np.concatenate([e_spacing, e_vel], axis=1)
        win, sums = self._settle_window, self._settle_sums
        if not win:
            sums[0] = np.zeros_like(e)
        win.append((now, e))
        sums[0] = sums[0] + e
        while win[0][0] <= now - w:
            sums[0] = sums[0] - win.popleft()[1]
        m = np.abs(sums[0] / len(win))
        k = e_spacing.shape[1]
        return float(m[:, :k].max()), float(m[:, k:].max())

    def _assembly_step(self, P: list, dmin: float, now: float) -> None:
        """Plan the assembly on its first tick, then advance its stages (see :class:`AssemblyPlan`)."""
        plan = self.assembly
        if not plan.started:  # (run without setup): planned from where they are now
            try:
                plan.start(P, [(P[0][0] - o[0], P[0][1] - o[1]) for o in self._offsets],
                           [v.state.relative_alt_m for v in self.vehicles])
            except AssemblyUnsafe as exc:
                raise FormationAborted(str(exc)) from None
            self._event(self._plan_text())
        if self._leader_spot is None:  # the plan's geometry is the leader where it took off (or was at its start)
            self._leader_spot = plan.leader_spot_m
        alts = [self.vehicles[i + 1].state.relative_alt_m for i in range(self.n)]
        for text in plan.update(alts, self._slot_err, dmin):
            self._event(f"assembly: {text}")

    def _assembly_limit_s(self) -> float:
        """How long the assembly may take: twice the plan's time and 30 s, at least ASSEMBLE_TIMEOUT_S."""
        d = self.assembly.duration_s
        return max(ASSEMBLE_TIMEOUT_S, 2.0 * d + 30.0) if math.isfinite(d) else ASSEMBLE_TIMEOUT_S

    def _assembled(self) -> bool:
        """Every follower joined its slot at the formation altitude (the plan's last stage)."""
        return self.assembly.done

    def _velocity_base(self, now: float, fvel: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """The velocity each follower's set-point adds the law's step to (docs/bridge.md).

        With ``velocity_base_s = 0`` the measured velocity: ``v_cmd = v + T·u``. Otherwise a reference
        velocity that integrates the acceleration the law asked for and follows the measured velocity
        only over ``velocity_base_s``: the autopilot's own velocity loop then rejects what disturbs the
        vehicle faster than that (on PX4 SIH ±0.2 m/s at 0.5-0.7 Hz, which ``v + T·u`` passes straight
        back into the set-point), while a vehicle that flies the nominal lag sees the same set-points.
        Restarts from the measurement after a gap (a hold, a rejoin) longer than half a second."""
        tau = self.cfg.velocity_base_s
        if tau <= 0.0:
            return fvel
        base, t_prev, acc_prev = self._vbase
        dt = now - t_prev
        if base is None or not 0.0 <= dt <= 0.5:
            base = fvel.copy()
        else:
            base = base + acc_prev * dt
            base += (fvel - base) * (1.0 - math.exp(-dt / tau))
        if self.jumps.held:  # flown on its measured velocity meanwhile (_send)
            rows = [k - 1 for k in self.jumps.held]
            base[rows] = fvel[rows]
        self._vbase = (base, now, np.array(accel, dtype=float))
        return base

    def _send(self, v: Vehicle, vel_xy: np.ndarray, altitude_m: float | None = None,
              measured: Sequence[float] | None = None, drift: bool = True) -> None:
        """Send ``vel_xy`` as the set-point that makes ``v`` fly it; ``measured``: its velocity as this tick's
        law uses it (position-consistent with ``velocity_fusion_s``), else as reported (outside the tick);
        ``drift``: subtract the estimate's drift that ``measured`` reveals (``drift_feedforward``)."""
        k = self._k(v)
        if self.jumps.held and k in self.jumps.held:
            # acting on a jumped position: keep the velocity (it is not affected), no climb or descent
            vn, ve = v.state.vel_ned_m_s[:2]
            v.send_velocity_ned(float(vn), float(ve), 0.0)
            return
        vn, ve = float(vel_xy[0]), float(vel_xy[1])
        # what the vehicle may fly: within the speed limit
        sp, top = math.hypot(vn, ve), self.cfg.speed_max_m_s
        if sp > top:
            vn, ve = vn * (top / sp), ve * (top / sp)
        # the set-point that makes it fly that (setpoint.py): plus the shortfall bias, over the loop's gain
        now = self.clock.now()
        comp = self.compensators[k]
        if comp.gain_1_s > 0.0:
            vel = v.state.vel_ned_m_s if measured is None else measured
            vn, ve = comp.command(now, vn, ve, float(vel[0]), float(vel[1]), clamped=sp > top)
        g = self.cfg.drift_feedforward
        if g > 0.0 and drift and measured is not None:
            # the autopilot holds its *estimate* on the set-point; what the position track says it truly
            # flies differs by the estimate's drift (fused - reported): ask for that much less
            rep = v.state.vel_ned_m_s
            vn -= g * (float(measured[0]) - float(rep[0]))
            ve -= g * (float(measured[1]) - float(rep[1]))
        if self.cfg.velocity_gain != 1.0:
            vn, ve = self.gain_filters[k].command(now, vn, ve)
        target = self.altitudes_m[k] if altitude_m is None else altitude_m
        if self.cfg.altitude_hold == "autopilot" and v.dialect == "px4":
            # PX4 holds the altitude itself: z in its local frame, whose origin is (about) its home
            v.send_velocity_xy_z(vn, ve, -target)
        else:
            v.send_velocity_ned(vn, ve, self._vd(v, target))

    def hold_all(self, reason: str) -> None:
        """Command every reachable vehicle to stop and hold (zero velocity, then BRAKE/LOITER)."""
        self._event(f"hold: {reason}")
        for v in self.vehicles:
            try:
                v.send_velocity_ned(0.0, 0.0, 0.0)
            except Exception:  # noqa: BLE001 - a dead transport must not stop the others
                pass
        # every vehicle is told at the same moment, then the heartbeats confirm (re-sent once a second):
        # one slow or silent vehicle must not delay the others' stop
        pending: dict[Vehicle, str] = {}
        for v in self.vehicles:
            if v.last_heartbeat_s == -math.inf:  # never heard from: no mode to change, no ACK to wait for
                self._event(f"{v.name}: never heard from; nothing to command")
                continue
            pending[v] = v.land_mode() if self.cfg.on_exit == "land" else v.hold_mode()
        now = self.clock.now()
        deadline, next_send = now + HOLD_CONFIRM_S, now
        while pending:
            resend = now >= next_send
            for v, mode in list(pending.items()):
                try:
                    if resend:
                        v.request_mode(mode)  # also forgets the previous DO_SET_MODE's ACK
                        continue
                    v.poll()
                    v.keep_setpoint_alive()  # PX4 leaves OFFBOARD without them before the switch
                    if v.mode == mode:
                        del pending[v]
                        continue
                    res = v.mode_request_result()
                    if res is not None and res not in (mavlink.MAV_RESULT_ACCEPTED,
                                                       mavlink.MAV_RESULT_TEMPORARILY_REJECTED):
                        why = v.last_statustext()
                        self._event(f"{v.name}: could not command {mode}: refused "
                                    f"({mavlink.enums['MAV_RESULT'][res].name}){': ' + why if why else ''}")
                        del pending[v]
                except (VehicleError, OSError) as exc:
                    self._event(f"{v.name}: could not command {mode}: {exc}")
                    del pending[v]
            if resend:
                next_send = now + 1.0
            if not pending:
                break
            if now >= deadline:
                for v, mode in pending.items():
                    self._event(f"{v.name}: could not command {mode}: heartbeat still says {v.mode} "
                                f"after {HOLD_CONFIRM_S:g} s")
                break
            self.clock.sleep(0.02)
            now = self.clock.now()

    # ------------------------------------------------------------------ records
    def _open_csv(self) -> None:
        self.records.open([v.name for v in self.vehicles], [v.name for v in self.vehicles[1:]])

    def _close_records(self) -> None:
        for v in self.vehicles:
            if v.tlog is not None:
                v.tlog.flush()
        self.records.close(self.summary)

    # ------------------------------------------------------------------ the loop
    def run(self, duration_s: float | None = None, settle_hold_s: float | None = None) -> RunSummary:
        """Run-up, then the formation for ``duration_s`` (default: the scenario's); always ends safe.

        With ``settle_hold_s`` the formation ends early, converged, once every
        spacing and velocity error has stayed within tolerance for that long
        (a Monte Carlo's early stop; the settling time is then exact).
        """
        duration_s = self.sc.simulation.duration_s if duration_s is None else duration_s
        self._settle_hold_s = settle_hold_s
        self._open_csv()
        return self._guarded(lambda: self._loop(duration_s))

    def resume(self) -> RunSummary:
        """Go on with a run from its branch point, on a copy of the bridge and of everything it flies.

        :attr:`on_branch` is called at the top of a tick, with the loop's state
        kept in the bridge: a ``copy.deepcopy`` of the bridge, its vehicles and
        their world taken there (as the plan's Monte Carlo takes one, see
        :meth:`mavswarm.plan._World.copy`) resumes exactly where the original
        went on after the call, and ends as :meth:`run` ends.
        """
        if self._suspended is None:
            raise RuntimeError("resume(): this bridge was not copied at its branch point")
        return self._guarded(lambda: self._loop(math.nan, resume=True))

    def _guarded(self, loop: Callable[[], None]) -> RunSummary:
        # Fewer, cheaper garbage collections on the control path: what exists now is long-lived
        # (freeze), and the loop itself makes little cyclic garbage (higher gen-0 threshold). A caller
        # that freezes the heap itself (the plan's Monte Carlo, around the runs of one copy) turns
        # gc_freeze off. (Not gc.get_freeze_count(): it walks every frozen object.)
        gc_thresholds = gc.get_threshold()
        freeze = self.gc_freeze
        if freeze:
            gc.freeze()
        gc.set_threshold(50_000, gc_thresholds[1], gc_thresholds[2])
        try:
            loop()
        except (FormationAborted, VehicleError) as exc:
            self.summary.outcome = f"aborted: {exc}"
            self.hold_all(str(exc))
        else:
            self.hold_all("interrupted" if self.summary.outcome == "interrupted" else "run complete")
        finally:
            gc.set_threshold(*gc_thresholds)
            if freeze:
                gc.unfreeze()
            self.summary.counters = {v.name: dict(v.counters) for v in self.vehicles}
            self.summary.links = self.links.stats(self.link_model_figures)
            self._close_records()
        return self.summary

    def _loop(self, duration_s: float, resume: bool = False) -> None:
        cfg = self.cfg
        period = 1.0 / cfg.rate_hz
        n = self.n
        if resume:  # the state the loop had when on_branch was called (a copy's, see resume())
            (t_end, assemble_deadline, last_bad, worst, last_second, lost_since, next_tick, e_spacing,
             e_vel) = self._suspended
            self._suspended = None
        else:
            t_start = self.clock.now()
            if self._refused is not None:  # setup took nobody off (see _assign_and_plan)
                raise FormationAborted(self._refused)
            self.modes.arm()  # every vehicle stays in the mode setup left it in (GUIDED / OFFBOARD)
            # assemble (leader hovers, followers join their slots), then run up for runup_s
            self.t_engage_s = math.inf
            t_end = math.inf
            assemble_deadline = t_start + ASSEMBLE_TIMEOUT_S
            last_bad = -math.inf
            worst = 0.0
            last_second = -1
            lost_since: dict[int, float] = {}
            next_tick = t_start
            e_spacing = np.full((n, 2), np.nan)
            e_vel = np.full((n, 2), np.nan)
        while True:
            now = self.clock.now()
            if now >= t_end:
                break
            if self.on_branch is not None and self.branch_time_s() <= now < self.t_engage_s:  # in the run-up
                branch, self.on_branch = self.on_branch, None
                # everything the loop carries from tick to tick, for a copy taken in the call to resume
                self._suspended = (t_end, assemble_deadline, last_bad, worst, last_second, lost_since, next_tick,
                                   e_spacing, e_vel)
                branch(self)
                self._suspended = None
            if self.stop_requested():
                self.summary.outcome = "interrupted"
                self._event("stop requested")
                return
            self._poll_all()
            t_read = time.perf_counter()  # instrumentation only: processing latency in wall time
            # ---- reboot guard: a vehicle that restarted is on the ground, disarmed, in its boot mode
            rebooted = [k for k, v in enumerate(self.vehicles) if v.reboots > self._reboots_seen[k]]
            if rebooted:
                pause = self._on_reboot(rebooted)
                t_end += pause
                assemble_deadline += pause
                lost_since.clear()
                next_tick = self.clock.now()
                continue
            # ---- mode guard: an autopilot failsafe or a ground station took a vehicle
            self.modes.check(now)
            # ---- lost-link guard
            stale = [i for i, v in enumerate(self.vehicles) if v.seconds_since_position() > cfg.lost_link_timeout_s]
            for i in list(lost_since):
                if i not in stale:
                    self._event(f"{self.vehicles[i].name}: telemetry back after {now - lost_since.pop(i):.2f} s")
            for i in stale:
                if i not in lost_since:
                    lost_since[i] = now
                    self._event(f"{self.vehicles[i].name}: no telemetry for {cfg.lost_link_timeout_s:g} s")
                self._rerequest_position(self.vehicles[i], now)
            if stale:
                oldest = min(lost_since[i] for i in stale)
                if cfg.lost_link_action == "abort" or now - oldest >= cfg.lost_link_abort_s:
                    raise FormationAborted(
                        f"lost link to {', '.join(self.vehicles[i].name for i in stale)}"
                    )
                for i, v in enumerate(self.vehicles):
                    if i not in stale:
                        v.send_velocity_ned(0.0, 0.0, self._vd(v))
                next_tick += period
                wait_reading(self.clock, self.vehicles, next_tick)  # telemetry stamped as it arrives
                continue
            self.jumps.update(now)
            # states, each position extrapolated to now with its velocity (see _extrapolation)
            states = [v.state for v in self.vehicles]
            p3_list = [st.pos_ned_m for st in states]
            p3 = np.array(p3_list, float)  # (n+1, 3)
            v3 = np.array([st.vel_ned_m_s for st in states], float)
            age = np.array([min(max(now - st.t_rx_s, 0.0), MAX_EXTRAPOLATION_S) for st in states])
            vel = v3[:, :2]
            pos = p3[:, :2] + age[:, None] * vel  # (n+1, 2)
            if self.fusion is not None:  # the velocity that the position track confirms (estimate.py)
                if self.jumps.jumping:  # a jumped position is no track: restart on the new one
                    self.fusion.reset(self.jumps.jumping)
                vel = self.fusion.update(now, pos, vel)
            # ---- separation (3-D) and geofence guards
            dmin = self._separation_guard(p3_list, now)
            far = np.hypot(pos[:, 0], pos[:, 1]).max()
            if far > cfg.geofence_radius_m:
                raise FormationAborted(f"geofence: {far:.0f} m from the origin > {cfg.geofence_radius_m:g} m")
            # ---- neighbour states through the links
            self.links.publish(now, vel, pos)
            if math.isinf(self.t_engage_s):
                phase = "assemble"
                self._assembly_step(pos.tolist(), dmin, now)
                if self._assembled():
                    self.t_engage_s = now + cfg.runup_s
                    t_end = self.t_engage_s + duration_s
                    self._event(f"assembled at hover (separation kept: {self.assembly.kept_summary()}); "
                                f"running up for {cfg.runup_s:g} s")
                    phase = "runup" if cfg.runup_s > 0 else "formation"
                    if self._floor_samples is not None:
                        self._floor_samples.clear()
                elif now > assemble_deadline + self._assembly_limit_s() - ASSEMBLE_TIMEOUT_S:
                    raise FormationAborted(f"followers did not reach their slots within {self._assembly_limit_s():.0f}"
                                           f" s (planned {self.assembly.duration_s:.0f} s)")
            else:
                phase = "runup" if now < self.t_engage_s else "formation"
                if self._floor_samples is not None:  # the noise floor of the settle rule (settle_floor_k)
                    if phase == "formation":
                        self._set_settle_tolerances()
                    elif now >= self.t_engage_s - min(FLOOR_WINDOW_S, cfg.runup_s - FLOOR_SETTLE_S):
                        # as reported: the wobble the formation cannot beat, not the slow drift it rejects
                        self._floor_samples.append((now, float(v3[0, 0]), float(v3[0, 1])))
            # leader: hover while assembling, then its target velocity (the current leg's after t = 0)
            if phase == "assemble":
                self.vbar = np.zeros(2)
            else:
                self.vbar = np.array(self.sc.formation.leader_velocity_at(now - self.t_engage_s), float)
            lead = self.vbar.copy()
            if phase == "assemble" and self.assembly.spots_m:
                # the plan's geometry is the leader where it was when the plan was made: it holds that spot
                lead += self._hold(self.vehicles[0], self._leader_spot)
            if phase == "formation" and cfg.leader_velocity_gain > 0.0:
                # hold the leader at v̄ against what its own loop lets through (its estimate's drift, wobble);
                # not in the run-up, where the settle rule measures what a constant set-point leaves
                lead += cfg.leader_velocity_gain * (self.vbar - vel[0])
            # (nor the drift feed-forward there: the run-up's leader flies a constant set-point)
            self._send(self.vehicles[0], lead, measured=vel[0], drift=phase != "runup")
            cmds = np.zeros((n, 2))
            us = np.zeros((n, 2))
            delays = np.full((n, 2), np.nan)
            fpos, fvel = pos[1:], vel[1:]
            e_spacing[:] = pos[0] - fpos - self.offsets
            e_vel[:] = fvel - vel[0]  # relative to the leader as it flies, not to its target (docs/bridge.md)
            if phase == "formation":
                # what each follower knows of the leader and of its neighbours, through the links
                if isinstance(self.links, PassThroughLinks):  # fast path: everyone sees the current states
                    v1v = np.broadcast_to(vel[0], (n, 2))
                    vjv = np.broadcast_to(fvel[None, :, :], (n, n, 2))
                    delays[:] = 0.0
                else:
                    v1v, vjv = self._views(now, fvel, delays)
                us = self.law.accel(pos[0], fpos, fvel, v1v, vjv)
                # stale-information guard: a follower acting on information older than
                # stale_info_s (a delay spike, a link outage) holds its velocity instead
                stale_rows = ~(delays <= cfg.stale_info_s).all(axis=1)  # NaN: nothing received yet
                # ... and so does one acting on telemetry too old to extrapolate (a burst of lost packets)
                tele_age = np.where(self._uses, (now - np.array([st.t_rx_s for st in states]))[None, :], 0.0)
                self.stale_monitor.report(stale_rows, delays, tele_age)
                self.summary.stale_holds = self.stale_monitor.holds
                stale_rows |= tele_age.max(axis=1) > MAX_EXTRAPOLATION_S
                if self.jumps.held:
                    stale_rows[[k - 1 for k in self.jumps.held]] = True
                us[stale_rows] = 0.0
                T = cfg.velocity_time_constant_s
                if T > 0:
                    step = T * us
                    norm = np.hypot(step[:, 0], step[:, 1])[:, None]
                    lim = T * cfg.accel_max_m_s2
                    step = np.where(norm > lim, step * (lim / np.maximum(norm, 1e-12)), step)
                    cmds = self._velocity_base(now, fvel, step / T) + step
                else:
                    cmds = self._velocity_base(now, fvel, us) + us * period
                for i in range(n):
                    self._send(self.vehicles[i + 1], cmds[i], measured=vel[i + 1])
            else:
                t_rel = -math.inf if phase == "assemble" else now - self.t_engage_s
                d0, z0 = self._ics
                P, V, off = pos.tolist(), vel.tolist(), self._offsets
                k = cfg.runup_gain_1_s
                for i in range(n):
                    me = i + 1
                    (sx, sy), _ = slot_shift(d0[i], z0[i], t_rel, cfg.runup_s, self.ic_lead_s)
                    # the slot's velocity one velocity time constant ahead: the autopilot's lag
                    _, (wx, wy) = slot_shift(d0[i], z0[i], t_rel + cfg.velocity_time_constant_s, cfg.runup_s,
                                             self.ic_lead_s)
                    ex = P[0][0] - off[i][0] + sx - P[me][0]  # slot - position
                    ey = P[0][1] - off[i][1] + sy - P[me][1]
                    slot_err = math.hypot(ex, ey)
                    self._slot_err[i] = slot_err
                    if phase == "assemble":
                        plan = self.assembly
                        if plan.holds_spot(i):  # climbing to its layer: hold the take-off spot
                            hx, hy = plan.spots_m[i]
                            cmds[i] = (k * (hx - P[me][0]), k * (hy - P[me][1]))
                        else:  # to the slot, never faster than it can brake at half its acceleration
                            sp = min(cfg.speed_max_m_s, k * slot_err, math.sqrt(cfg.accel_max_m_s2 * slot_err))
                            f = sp / max(slot_err, 1e-9)
                            cmds[i] = (V[0][0] + ex * f, V[0][1] + ey * f)
                        self._send(self.vehicles[me], cmds[i], plan.altitude_for(i), measured=vel[me])
                    else:
                        cmds[i] = (V[0][0] + wx + k * ex, V[0][1] + wy + k * ey)
                        self._send(self.vehicles[me], cmds[i], measured=vel[me])
            self.tick_latency_s.append(time.perf_counter() - t_read)
            self.summary.ticks += 1
            if phase == "formation":
                if math.isnan(self.summary.worst_spacing_error_m):
                    self._event("formation engaged")
                worst = max(worst, float(np.abs(e_spacing).max()))
                err_s, err_v = self._settle_errors(now, e_spacing, e_vel)
                self.summary.worst_spacing_error_m = worst
                if err_s >= self.tol_m or err_v >= self.tol_m_s:
                    last_bad = now
                self.summary.final_spacing_error_m = err_s
                self.summary.final_velocity_error_m_s = err_v
                self.summary.formation_duration_s = now - self.t_engage_s
                hold = self._settle_hold_s
                settled = hold is not None and now - max(last_bad, self.t_engage_s) >= hold
            if self.on_tick is not None and phase == "formation":
                self.on_tick(now - self.t_engage_s, pos.copy(), np.concatenate([e_spacing, e_vel], axis=1))
            if self.taps:  # taps (issue 16)
                self.taps.tick(TickRecord(now, phase, self.t_engage_s, pos.tolist(), vel.tolist(), e_spacing.tolist(),
                                          e_vel.tolist(), delays.tolist(), dmin))  # taps (issue 16)
            if self.records.active:
                row: list[Any] = [f"{now:.4f}", phase]
                for i, v in enumerate(self.vehicles):
                    row += [f"{pos[i, 0]:.4f}", f"{pos[i, 1]:.4f}", f"{v.state.relative_alt_m:.3f}",
                            f"{vel[i, 0]:.4f}", f"{vel[i, 1]:.4f}", f"{v.seconds_since_position():.4f}"]
                for i in range(n):
                    row += [f"{e_spacing[i, 0]:.4f}", f"{e_spacing[i, 1]:.4f}", f"{e_vel[i, 0]:.4f}",
                            f"{e_vel[i, 1]:.4f}", f"{us[i, 0]:.4f}", f"{us[i, 1]:.4f}",
                            f"{cmds[i, 0]:.4f}", f"{cmds[i, 1]:.4f}", f"{delays[i, 0]:.5f}", f"{delays[i, 1]:.5f}"]
                row.append(f"{dmin:.3f}")
                self.records.row(row)
            sec = int(now - self.t_engage_s) if phase == "formation" else -1
            if self.on_second and phase == "formation" and sec != last_second:
                last_second = sec
                self.on_second(
                    f"t={now - self.t_engage_s:5.1f} s  spacing err max {float(np.abs(e_spacing).max()):.3f} m  "
                    f"velocity err max {float(np.abs(e_vel).max()):.3f} m/s  min sep {dmin:.2f} m"
                )
            if phase == "formation" and settled:
                self._event(f"within tolerance for {self._settle_hold_s:g} s: stopping early")
                break
            next_tick += period
            wait_reading(self.clock, self.vehicles, next_tick)  # telemetry stamped as it arrives
        # converged: inside the band at the end *and* for a while: a run that only touched the band in its
        # last tick is not settled (PX4 SIH: 59.7 s of 60)
        s = self.summary
        held = s.formation_duration_s - max(last_bad - self.t_engage_s, 0.0)
        need = min(CONVERGED_HOLD_S, CONVERGED_HOLD_FRACTION * s.formation_duration_s,
                   math.inf if self._settle_hold_s is None else self._settle_hold_s)
        s.converged = (
            s.final_spacing_error_m < self.tol_m
            and s.final_velocity_error_m_s < self.tol_m_s
            and held >= need - 1e-6
        )
        self.summary.settling_time_s = max(last_bad - self.t_engage_s, 0.0) if self.summary.converged else math.nan
        self.summary.outcome = "converged" if self.summary.converged else "not converged"
        self._event(self.summary.outcome)
