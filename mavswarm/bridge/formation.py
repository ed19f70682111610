"""The formation loop: :class:`Bridge`, the fixed-rate tick that flies the paper's law.

The Bridge only sequences the steps; each lives in the file named after it. A tick:

1. drain telemetry (:meth:`Vehicle.poll`);
2. guards (:mod:`.guards`): reboots (:mod:`.rejoin` flies a rebooted follower back), modes, lost link
   (the others hold this tick), position jumps;
3. the estimate (:mod:`.estimate`): each position extrapolated to the tick, each velocity consistent
   with its own position track; then the separation and geofence guards on it;
4. publish every vehicle's state into the neighbour links (:mod:`.links`);
5. the phase (:mod:`.phase`): the assembly's stages (:mod:`.assembly`) until every follower joined
   its slot, the run-up (moving slots), the formation; the settle rule's noise floor (:mod:`.settle`);
6. the law (:mod:`.law`): each follower's u from what it knows through the links, stale holds;
7. what each vehicle is to fly (:mod:`.targets`) and the set-point that makes it fly that
   (:mod:`.setpoint`);
8. the settle rule (:mod:`.settle`) and the tick's records (:mod:`.records`: ticks.csv, taps,
   on_tick, on_second).

What the loop carries from tick to tick is one :class:`~.loop_state.LoopState` (``loop_state``); a
copy of the bridge taken at its branch point goes on from it (:meth:`Bridge.resume`). Before the
loop: :mod:`.launch` (setup); after it, on every way out: :mod:`.hold`. The package docstring
(:mod:`mavswarm.bridge`) describes the whole.
"""

from __future__ import annotations

import array
import gc
import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..clock import Clock
from ..config import BridgeConfig, Scenario
from ..control import FormationLaw
from ..taps import Tap, Taps  # taps (issue 16)
from ..vehicle import Vehicle, VehicleError, wait_reading
from . import hold, launch, records, rejoin
from .assembly import (CLIMB_RATE_MAX_M_S, IC_LEAD_MIN_S, IC_LEAD_S, JOIN_RADIUS_M, STAGGER_M,  # noqa: F401
                       AssemblyPlan, AssemblyUnsafe, ic_lead_s, optimal_assignment, slot_shift)
from .estimate import VelocityFusion, estimate_tick
from .guards import (FormationAborted, LostLinkGuard, ModeGuard, PositionJumpGuard, SeparationGuard, StaleMonitor,
                     check_geofence, phase_of, rebooted)
from .hold import HOLD_CONFIRM_S  # noqa: F401
from .law import LawStep, users_of
from .links import NeighbourLinks, PassThroughLinks
from .loop_state import LoopState, Tick
from .phase import ASSEMBLE_TIMEOUT_S, assembly_limit_s
from .phase import advance as advance_phase
from .records import RunSummary, TickRecorder
from .setpoint import SetpointWriter, VelocityBase
from .settle import (CONVERGED_HOLD_FRACTION, CONVERGED_HOLD_S, FLOOR_SETTLE_S, FLOOR_WINDOW_S,  # noqa: F401
                     SPACING_TOL_M, VELOCITY_TOL_M_S, SettleRule, noise_floor_m_s)
from .targets import HOLD_SPEED_M_S, formation_wanted, hold_velocity, leader_wanted, slot_wanted  # noqa: F401

__all__ = ["Bridge", "FormationAborted", "noise_floor_m_s", "phase_of"]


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
        #: What the loop carries from tick to tick (None outside a run); see loop_state.py
        self.loop_state: LoopState | None = None
        self._at_branch = False  # inside on_branch: a copy taken now can resume
        #: The summary's links carry Lemma 1 at each link's mean distance (a numerical integral per
        #: link; a Monte Carlo, which judges the links once at the planned spacing, leaves it out).
        self.link_model_figures = True
        #: Freeze the heap for the run (see _guarded); off where the caller manages the collector.
        self.gc_freeze = True
        self.summary = RunSummary()
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.records = TickRecorder(self.log_dir)
        self.t_engage_s = math.nan
        self.tick_latency_s = array.array("d")  # per tick, wall seconds (a compact array: copied whole)
        self.tick_cpu_s = array.array("d")  # per tick, the thread's CPU seconds over the same span (the load aside)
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
        # the steps' collaborators (each step's own memory lives in its collaborator)
        self.setpoints = SetpointWriter(self.cfg, n + 1, self.altitudes_m)  # setpoint.py
        self.velocity_base = VelocityBase(self.cfg.velocity_base_s)  # the formation set-points' base velocities
        b_over_a = max((max(g.b / g.a for g in (f.gains_x, f.gains_y)) for f in fs), default=0.0)
        self.settle = SettleRule(self.cfg, b_over_a, self.summary, self._event)  # settle.py
        #: velocities consistent with each vehicle's position track (bridge.velocity_fusion_s; estimate.py)
        self.fusion = (VelocityFusion(len(self.vehicles), self.cfg.velocity_fusion_s)
                       if self.cfg.velocity_fusion_s > 0 else None)
        self._leader_spot: tuple[float, float] | None = None  # where the leader holds during the assembly
        for v in self.vehicles:
            v.idle_hook = self._keepalive_all
            v.jump_threshold_m = self.cfg.position_jump_m
        # who acts on whose position: the leader's is every follower's, a follower's its own and its listeners'
        self._uses = users_of(self.law.adjacency)  # [i, k]: follower i (0-based) uses vehicle k's state
        self.law_step = LawStep(self.law, self.nb, self._uses, self.cfg.stale_info_s)  # law.py
        self._bind_vehicles()
        self._reboots_seen = [0] * (n + 1)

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
        self.lost_link = LostLinkGuard(self.vehicles, self.cfg, self._event)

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

    # ------------------------------------------------------------------ before and after the loop
    def setup(self, takeoff: bool = True) -> None:
        """Connect, identify, request telemetry, wait for readiness, set mode, arm, take off (:mod:`.launch`)."""
        self._open_csv()  # ticks.csv from the start: a stop during the take-off leaves it too (records.py)
        launch.setup(self, takeoff)

    def hold_all(self, reason: str) -> None:
        """Command every reachable vehicle to stop and hold (zero velocity, then BRAKE/LOITER; :mod:`.hold`)."""
        hold.hold_all(self, reason)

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

    # ------------------------------------------------------------------ helpers
    def _poll_all(self) -> None:
        for v in self.vehicles:
            v.poll()
            while v.link_events:  # a TCP link came back (vehicle.py), in this poll or an earlier one
                k, down_s, dropped = v.link_events.popleft()
                self._event(f"{v.name}: link re-established ({v.transport.name}, reconnect {k}, down "
                            f"{down_s:.2f} s, {dropped} writes dropped in all)")

    @staticmethod
    def _spot(v: Vehicle) -> tuple[float, float] | None:
        """Where ``v`` is now (NE), to hold; None while it has no position."""
        p = v.state.pos_ned_m
        return (float(p[0]), float(p[1])) if math.isfinite(p[0]) and math.isfinite(p[1]) else None

    def _hold(self, v: Vehicle, spot: tuple[float, float] | None) -> tuple[float, float]:
        """Horizontal velocity that holds ``spot`` (NE; None: zero), at the run-up gain (:func:`.targets.hold_velocity`)."""
        return hold_velocity(v.state.pos_ned_m, spot, self.cfg.runup_gain_1_s)

    def _vd(self, v: Vehicle, altitude_m: float | None = None, k: int | None = None) -> float:
        """Down velocity that holds ``altitude_m`` (default: the vehicle's formation altitude; ``k`` its index)."""
        return self.setpoints.climb(v, self._k(v) if k is None else k, altitude_m)

    def _send(self, v: Vehicle, vel_xy: Sequence[float], altitude_m: float | None = None,
              measured: Sequence[float] | None = None, drift: bool = True, k: int | None = None) -> None:
        """Send ``vel_xy`` as the set-point that makes ``v`` (index ``k``) fly it (:meth:`.setpoint.SetpointWriter.send`)."""
        self.setpoints.send(self.clock.now(), v, self._k(v) if k is None else k, vel_xy, altitude_m, measured, drift,
                            self.jumps.held)

    def _event(self, text: str) -> None:
        self.summary.events.append((round(self.clock.now(), 3), text))
        if self.taps:  # taps (issue 16)
            self.taps.event(self.summary.events[-1][0], text)  # taps (issue 16)

    def _separation_guard(self, p3: list, now: float) -> float:
        try:
            return self.separation.check(p3, phase_of(now, self.t_engage_s))
        finally:
            self.summary.min_separation_m = self.separation.min_seen_m

    def _k(self, v: Vehicle) -> int:
        """The index of vehicle ``v`` (0: the leader); by identity, which holds in a copied bridge too."""
        return next(k for k, u in enumerate(self.vehicles) if u is v)

    def _assembly_limit_s(self) -> float:
        """How long the assembly may take (:func:`.phase.assembly_limit_s`)."""
        return assembly_limit_s(self.assembly)

    # ------------------------------------------------------------------ records
    def _open_csv(self) -> None:
        self.records.open([v.name for v in self.vehicles], [v.name for v in self.vehicles[1:]])

    def _close_records(self) -> None:
        records.close_run(self)

    # ------------------------------------------------------------------ the loop
    def run(self, duration_s: float | None = None, settle_hold_s: float | None = None) -> RunSummary:
        """Run-up, then the formation for ``duration_s`` (default: the scenario's); always ends safe.

        With ``settle_hold_s`` the formation ends early, converged, once every
        spacing and velocity error has stayed within tolerance for that long
        (a Monte Carlo's early stop; the settling time is then exact).
        """
        duration_s = self.sc.simulation.duration_s if duration_s is None else duration_s
        self.settle.hold_s = settle_hold_s
        self._open_csv()
        return self._guarded(lambda: self._loop(duration_s))

    def resume(self) -> RunSummary:
        """Go on with a run from its branch point, on a copy of the bridge and of everything it flies.

        :attr:`on_branch` is called at the top of a tick, with the loop's state
        (:attr:`loop_state`) kept in the bridge: a ``copy.deepcopy`` of the bridge, its vehicles and
        their world taken there (as the plan's Monte Carlo takes one, see
        :meth:`mavswarm.plan._World.copy`) resumes exactly where the original
        went on after the call, and ends as :meth:`run` ends.
        """
        if not self._at_branch or self.loop_state is None:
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
        """The ticks: each step in the file named after it (see the module docstring); the Bridge sequences."""
        if resume:  # the state the loop had when on_branch was called (a copy's, see resume())
            self._at_branch = False
            st = self.loop_state
        else:
            st = self._start_loop(duration_s)
        period = 1.0 / self.cfg.rate_hz
        while True:
            now = self.clock.now()
            if now >= st.t_end_s:
                break
            self._branch_point(now)
            if self.stop_requested():
                self.summary.outcome = "interrupted"
                self._event("stop requested")
                return
            self._poll_all()
            t_read, c_read = time.perf_counter(), time.thread_time()  # instrumentation only: processing latency
            if self._flow_guards(st, now):  # a rejoin's pause, or a lost link (the others held): next tick
                continue
            tick = self._estimate(now)  # the estimate, then the separation and geofence guards on it
            advance_phase(self, st, tick)  # the assembly's stages, engagement, run-up, formation
            self._fly(st, tick)  # the law, what each vehicle is to fly, the set-points
            self.tick_latency_s.append(time.perf_counter() - t_read)
            self.tick_cpu_s.append(time.thread_time() - c_read)
            self.summary.ticks += 1
            settled = tick.phase == "formation" and self.settle.judge(now, self.t_engage_s, st.e_spacing_m,
                                                                      st.e_vel_m_s)
            records.record_tick(self, st, tick)
            if settled:
                self._event(f"within tolerance for {self.settle.hold_s:g} s: stopping early")
                break
            st.next_tick_s += period
            wait_reading(self.clock, self.vehicles, st.next_tick_s)  # telemetry stamped as it arrives
        self.settle.verdict(self.t_engage_s)

    def _start_loop(self, duration_s: float) -> LoopState:
        """A fresh loop: the assembly first (leader hovers, followers join their slots), then the run-up."""
        if self._refused is not None:  # setup took nobody off (see launch.assign_and_plan)
            raise FormationAborted(self._refused)
        self.modes.arm()  # every vehicle stays in the mode setup left it in (GUIDED / OFFBOARD)
        self.t_engage_s = math.inf
        self.loop_state = LoopState.start(self.clock.now(), self.n, duration_s, ASSEMBLE_TIMEOUT_S)
        return self.loop_state

    def _branch_point(self, now: float) -> None:
        """In the run-up, from :meth:`branch_time_s` on: call :attr:`on_branch` once (a copy taken there resumes)."""
        if self.on_branch is not None and self.branch_time_s() <= now < self.t_engage_s:
            branch, self.on_branch = self.on_branch, None
            self._at_branch = True
            try:
                branch(self)
            finally:
                self._at_branch = False

    def _flow_guards(self, st: LoopState, now: float) -> bool:
        """The guards that change the loop's flow (:mod:`.guards`); True: no law this tick."""
        back = rebooted(self.vehicles, self._reboots_seen)
        if back:  # on the ground, disarmed, in its boot mode: abort or fly it back (rejoin.py)
            pause = rejoin.on_reboot(self, back)
            st.t_end_s += pause
            st.assemble_deadline_s += pause
            st.lost_since_s.clear()
            st.next_tick_s = self.clock.now()
            return True
        self.modes.check(now)  # an autopilot failsafe or a ground station took a vehicle
        stale = self.lost_link.check(now, st.lost_since_s)
        if stale:  # the others hold
            for i, v in enumerate(self.vehicles):
                if i not in stale:
                    v.send_velocity_ned(0.0, 0.0, self._vd(v, k=i))
            st.next_tick_s += 1.0 / self.cfg.rate_hz
            wait_reading(self.clock, self.vehicles, st.next_tick_s)  # telemetry stamped as it arrives
            return True
        self.jumps.update(now)
        return False

    def _estimate(self, now: float) -> Tick:
        """The estimate step (:mod:`.estimate`), the separation (3-D) and geofence guards on it, and every
        vehicle's state published into the neighbour links."""
        tick = estimate_tick(self.vehicles, now, self.fusion, self.jumps.jumping)
        tick.dmin_m = self._separation_guard(tick.p3, now)
        check_geofence(tick.pos, self.cfg.geofence_radius_m)
        self.links.publish(now, tick.vel, tick.pos)
        return tick

    def _fly(self, st: LoopState, tick: Tick) -> None:
        """The leader's set-point, the errors, the law (:mod:`.law`, in the formation), what each follower is
        to fly (:mod:`.targets`) and its set-point (:mod:`.setpoint`)."""
        cfg, now, phase, n = self.cfg, tick.now_s, tick.phase, self.n
        pos, vel = tick.pos, tick.vel
        # leader: hover while assembling, then its target velocity (the current leg's after t = 0)
        if phase == "assemble":
            self.vbar = np.zeros(2)
        else:
            self.vbar = np.array(self.sc.formation.leader_velocity_at(now - self.t_engage_s), float)
        # the plan's geometry is the leader where it was when the plan was made: it holds that spot
        spot = self._hold(self.vehicles[0], self._leader_spot) if phase == "assemble" and self.assembly.spots_m \
            else None
        lead = leader_wanted(phase, self.vbar, vel[0], spot, cfg.leader_velocity_gain)
        # (nor the drift feed-forward in the run-up: its leader flies a constant set-point)
        self._send(self.vehicles[0], lead, measured=vel[0], drift=phase != "runup", k=0)
        st.e_spacing_m[:] = pos[0] - pos[1:] - self.offsets
        st.e_vel_m_s[:] = vel[1:] - vel[0]  # relative to the leader as it flies, not to its target (docs/bridge.md)
        alts: list = [None] * n
        if phase == "formation":
            self.settle.track_leader(now, vel[0], self.vbar)  # did it make its target speed (the verdict says)
            held = self.jumps.held
            tick.us, tick.delays = self.law_step.accels(tick, self.links, self.vbar, self.stale_monitor, held)
            self.summary.stale_holds = self.stale_monitor.holds
            tick.cmds = formation_wanted(now, tick.us, vel[1:], cfg, self.velocity_base,
                                         [k - 1 for k in held] if held else ())
        else:
            tick.us, tick.delays = np.zeros((n, 2)), np.full((n, 2), np.nan)
            t_rel = -math.inf if phase == "assemble" else now - self.t_engage_s
            tick.cmds, alts = slot_wanted(phase, t_rel, self._ics, pos.tolist(), vel.tolist(), self._offsets, cfg,
                                          self.ic_lead_s, self.assembly, st.slot_err_m)
        cmds, meas = tick.cmds.tolist(), vel.tolist()  # plain floats: one set-point per vehicle (setpoint.py)
        for i in range(n):
            self._send(self.vehicles[i + 1], cmds[i], alts[i], measured=meas[i + 1], k=i + 1)
