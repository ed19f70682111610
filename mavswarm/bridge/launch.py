"""The launch: from connected vehicles to every vehicle at altitude, the assembly planned.

:func:`setup` (``Bridge.setup``): heartbeats and telemetry streams; readiness (GPS 3D fix, EKF
position); the common NED origin (the leader's home, or ``bridge.origin``); who plays which follower
and the assembly's plan from the take-off spots (:func:`assign_and_plan`: refused plans take nobody
off); then mode, arm and the climb to the formation altitude, every vehicle held over its take-off spot.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..vehicle import NotReady, Vehicle
from .assembly import AssemblyUnsafe, optimal_assignment
from .guards import FormationAborted

if TYPE_CHECKING:
    from .formation import Bridge

__all__ = ["setup", "connect", "arm_and_climb", "climb", "interruptible", "together", "assign_and_plan",
           "plan_text", "wait_all"]

OFFBOARD_LEAD_S = 1.2  # zero-velocity set-points streamed to every PX4 vehicle before OFFBOARD is asked
MODE_TIMEOUT_S = 10.0  # every vehicle in its mode (OFFBOARD / GUIDED) within this, or NotReady
ARM_TIMEOUT_S = 10.0  # every vehicle armed within this (each climbs the moment it is), or NotReady
RESEND_S = 1.0  # a mode or arming request repeated this often to a vehicle that has not complied
STEP_S = 0.05  # the set-point stream's period while modes and arming are waited for (20 Hz)


def setup(b: Bridge, takeoff: bool = True) -> None:
    """Connect, identify, request telemetry, wait for readiness, set mode, arm, take off.

    Every wait in it, the vehicles' own (heartbeat, command ACKs, a mode in the heartbeat) included, ends at
    once with :class:`FormationAborted` when the bridge is asked to stop (:func:`interruptible`)."""
    with interruptible(b):
        connect(b)
        if not takeoff or b._refused is not None:
            return
        alt = b.sc.formation.altitude_m
        spots = arm_and_climb(b, alt)
        b._event(f"armed; climbing to {alt:g} m")
        climb(b, alt, spots)


@contextmanager
def interruptible(b: Bridge) -> Iterator[None]:
    """While in it, every wait of a vehicle (:meth:`Vehicle.wait_for`: heartbeats, ACKs, modes) keeps every
    vehicle's set-points streaming, as the bridge's keepalive does, and raises :class:`FormationAborted` as
    soon as the bridge's stop is requested (a SIGTERM is acted on within one wait step, not after the ACK's
    timeout). The vehicles' own hooks are restored on the way out, so ending safe is not interrupted."""
    given = {id(v): (v, v.idle_hook) for v in b.vehicles}

    def hook() -> None:
        if b.stop_requested():
            raise FormationAborted("interrupted during setup")
        b._keepalive_all()

    for v, _ in given.values():
        v.idle_hook = hook
    try:
        yield
    finally:
        for v, old in given.values():
            v.idle_hook = old


def connect(b: Bridge) -> None:
    """Heartbeats, telemetry streams, readiness, the common NED origin, the assignment and the assembly's plan."""
    vcfg = b.sc.vehicles
    hb_timeout = vcfg.heartbeat_timeout_s if vcfg else 10.0
    ready_timeout = vcfg.ready_timeout_s if vcfg else 90.0
    for v in b.vehicles:
        v.wait_heartbeat(hb_timeout)
        v.request_streams(b.cfg.telemetry_rate_hz or max(2.0 * b.cfg.rate_hz, 10.0))
    b._event(f"heartbeats from {', '.join(f'{v.name}=sys{v.target_system}({v.dialect})' for v in b.vehicles)}")
    wait_all(b, lambda v: v.readiness() == "", ready_timeout, "ready (GPS 3D fix, EKF position)",
             lambda v: v.readiness() or "ready")
    leader = b.vehicles[0]
    if b.cfg.origin is not None:
        origin = b.cfg.origin
    else:
        s = leader.state
        origin = (s.lat_deg, s.lon_deg, s.alt_m - s.relative_alt_m)  # the leader's home
    for v in b.vehicles:
        v.origin = origin
    b._event(f"common NED origin lat {origin[0]:.7f} lon {origin[1]:.7f} alt {origin[2]:.1f} m")
    assign_and_plan(b, ready_timeout)


def arm_and_climb(b: Bridge, alt: float) -> dict[int, tuple[float, float] | None]:
    """Mode and arming for every vehicle together, each one's climb begun the moment it is seen armed.

    PX4: zero-velocity set-points to every PX4 vehicle for :data:`OFFBOARD_LEAD_S` (PX4 takes OFFBOARD only
    with them flowing), then OFFBOARD asked of all, then the arming of all; every PX4 vehicle's set-points
    stream at :data:`STEP_S` throughout (zero on the ground, the climb once armed). ArduPilot: GUIDED for
    all, the arming of all, each one's take-off sent as soon as it is armed. So no vehicle sits armed on the
    ground waiting for the others (PX4 disarms after COM_DISARM_PRFLT, 10 s; ArduPilot after DISARM_DELAY),
    whatever N. Requests go out without waiting for their ACKs and are repeated every :data:`RESEND_S` to
    whoever has not complied; :class:`NotReady` names who had not after :data:`MODE_TIMEOUT_S` /
    :data:`ARM_TIMEOUT_S`. Returns where each vehicle took off (held while it climbs), by index.
    """
    vs = b.vehicles
    spots: dict[int, tuple[float, float] | None] = {}
    climbing: set[int] = set()
    px4 = [k for k, v in enumerate(vs) if v.dialect == "px4"]
    want = ["OFFBOARD" if v.dialect == "px4" else "GUIDED" for v in vs]

    def tick() -> None:
        for k, v in enumerate(vs):  # a vehicle seen armed climbs at once
            if v.armed and k not in climbing:
                climbing.add(k)
                spots[k] = b._spot(v)
                if v.dialect != "px4":
                    v.takeoff(alt)  # ArduPilot acks at once (a refusal raises CommandDenied)
        for k in px4:
            v = vs[k]
            if k in climbing:  # hold the spot while climbing (see climb)
                hn, he = b._hold(v, spots.get(k))
                v.send_velocity_ned(hn, he, b._vd(v, alt))
            else:
                v.send_velocity_ned(0.0, 0.0, 0.0)

    if px4:
        t_end = b.clock.now() + OFFBOARD_LEAD_S
        together(b, "streaming set-points", 2.0 * OFFBOARD_LEAD_S, tick, lambda k: b.clock.now() >= t_end,
                 lambda k: None, lambda v: "streaming")
    together(b, "in the flight mode asked (" + "/".join(sorted(set(want))) + ")", MODE_TIMEOUT_S, tick,
             lambda k: vs[k].mode == want[k], lambda k: vs[k].request_mode(want[k]),
             lambda v: f"mode {v.mode}", refused=lambda k: _refused(vs[k].mode_request_result()))
    together(b, "armed", ARM_TIMEOUT_S, tick, lambda k: k in climbing,
             lambda k: vs[k].command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait=False),
             lambda v: "disarmed" if not v.armed else "armed")
    return spots


def _refused(result: int | None) -> bool:
    """A final refusal (not a temporary one: PX4 rejects OFFBOARD until its set-points are seen)."""
    return result in (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED)


def together(b: Bridge, what: str, timeout_s: float, tick: Callable[[], None], done: Callable[[int], bool],
             ask: Callable[[int], object], why: Callable[[Vehicle], str],
             refused: Callable[[int], bool] = lambda k: False) -> None:
    """Until ``done(k)`` holds for every vehicle index ``k``: ``tick()`` every :data:`STEP_S` (set-points),
    ``ask(k)`` of each vehicle not done every :data:`RESEND_S`, a heartbeat every second, the stop request
    checked every step. :class:`NotReady` after ``timeout_s`` (or at once when ``refused(k)``), naming each
    vehicle not done (``why``) and its last STATUSTEXT."""
    deadline = b.clock.now() + timeout_s
    asked: dict[int, float] = {}
    next_beat = b.clock.now()
    while True:
        b._poll_all()
        tick()
        pending = [k for k in range(len(b.vehicles)) if not done(k)]
        if not pending:
            return
        if b.stop_requested():
            raise FormationAborted(f"interrupted while waiting until {what}")
        now = b.clock.now()
        no = [k for k in pending if k in asked and refused(k)]  # an answer to what was asked here
        if now >= deadline or no:
            lacking = "; ".join(f"{b.vehicles[k].name}: {why(b.vehicles[k])}"
                                + (f" ({t})" if (t := b.vehicles[k].last_statustext(30)) else "")
                                for k in (no or pending))
            raise NotReady(f"not {what}" + (" (refused)" if no else f" after {timeout_s:g} s") + f": {lacking}")
        for k in pending:
            if now - asked.get(k, -math.inf) >= RESEND_S - 1e-9:
                ask(k)
                asked[k] = now
        if now >= next_beat:
            for v in b.vehicles:
                v.send_heartbeat()
            next_beat = now + 1.0
        b.clock.sleep(STEP_S)


def climb(b: Bridge, alt: float, spots: dict[int, tuple[float, float] | None]) -> None:
    """Every vehicle to ``alt``: PX4 by velocity set-points, ArduPilot by its takeoff; everyone held over its spot."""
    deadline = b.clock.now() + 20.0 + alt / 0.5
    reached: set[int] = set()
    period = 1.0 / b.cfg.rate_hz
    b.modes.arm()  # a failsafe during the climb (PX4 SIH: "No valid data from Baro") ends it at once
    while True:
        b._poll_all()
        b.modes.check(b.clock.now())
        # each vehicle counts once it has been within 0.3 m: noisy altitude estimates (PX4 SIH: 0.4-0.5 m sd)
        # make all three within 0.3 m at the same instant a matter of luck
        reached |= {k for k, v in enumerate(b.vehicles) if abs(v.state.relative_alt_m - alt) < 0.3}
        if len(reached) == len(b.vehicles):
            break
        if b.clock.now() > deadline:
            low = [f"{v.name} at {v.state.relative_alt_m:.1f} m" for v in b.vehicles]
            raise NotReady(f"takeoff to {alt:g} m did not complete: {', '.join(low)}")
        for k, v in enumerate(b.vehicles):
            if spots.get(k) is None:
                spots[k] = b._spot(v)
            if v.dialect == "px4" or v.state.relative_alt_m > alt - 0.5:
                # hold the spot, not zero velocity: a loop that flies a drifting velocity estimate to zero
                # drifts with it (PX4 SIH: 1.3 m in a 10-m climb, two vehicles 0.9 m apart at the top)
                hn, he = b._hold(v, spots.get(k))
                v.send_velocity_ned(hn, he, b._vd(v, alt))
        if b.stop_requested():
            raise FormationAborted("interrupted during takeoff")
        b.clock.sleep(period)
    for v in b.vehicles:  # health monitoring only from here on: spare the link
        v.set_monitor_rates(b.cfg.monitor_rate_hz, b.cfg.monitor_rate_hz)
    b._event("all at altitude")


def assign_and_plan(b: Bridge, timeout_s: float) -> None:
    """Before anything moves: who plays which follower, and the assembly from the take-off spots.

    Every vehicle's take-off spot in the common frame; the slots around the leader's; the assignment
    of least total path (:func:`.assembly.optimal_assignment`): the vehicles the bridge flies are
    permuted so that ``vehicles[i + 1]`` plays follower ``i`` (its id, neighbours, links, records and
    name: each name stays with its slot), every index-bound collaborator rebuilt. Then the plan
    (:meth:`AssemblyPlan.start`); a refusal is kept: setup takes nobody off and :meth:`run` aborts
    with it (:meth:`try_setup` at once).
    """
    wait_all(b, lambda v: math.isfinite(v.state.pos_ned_m[0]), timeout_s, "a position in the common frame",
             lambda v: "no position in the common frame yet")
    spots = np.array([v.state.pos_ned_m[:2] for v in b.vehicles], float)
    n = b.n
    order = list(range(n))
    if b.assign_slots and n > 1:
        order = optimal_assignment(spots[1:], spots[0] - b.offsets)
    if order != list(range(n)):
        given, names = b.vehicles, [v.name for v in b.vehicles]
        b.vehicles = [given[0]] + [given[1 + k] for k in order]
        for v, name in zip(b.vehicles[1:], names[1:]):
            v.name = name
        b.assignment = [b.assignment[k] for k in order]
        b._bind_vehicles()
        spots = np.vstack([spots[:1], spots[1:][order]])
        b._event("assignment (least total path: no two paths cross): " + ", ".join(
            f"vehicle sysid {v.target_system} -> {v.name}" for v in b.vehicles[1:])
                 + f" ({sum(j != k for j, k in enumerate(order))} of {n} followers play another's slot)")
    elif n:
        b._event("assignment (least total path: no two paths cross): as configured (" + ", ".join(
            f"vehicle sysid {v.target_system} -> {v.name}" for v in b.vehicles[1:]) + ")")
    try:
        b.assembly.start(spots.tolist(), (spots[0] - b.offsets).tolist())
    except AssemblyUnsafe as exc:
        b._refused = str(exc)
        b._event(f"assembly refused before take-off: {exc}")
        return
    b._event(plan_text(b))


def plan_text(b: Bridge) -> str:
    """The assembly's plan in one line for the events: layers, waves, the separation it keeps, its time."""
    plan = b.assembly
    by_layer = "; ".join(
        f"{alt:g} m: " + ", ".join(b.vehicles[i + 1].name for i in range(b.n) if plan.layer[i] == k)
        for k, alt in enumerate(plan.layers_m) if k in plan.layer)
    waves = f"{plan.n_waves} wave{'s' if plan.n_waves != 1 else ''}"
    if plan.relaxed:
        waves += "; margin relaxed: in a layer as close as at the take-off spots or slots"
    return (f"assembly: followers climb to their layers over their take-off spots ({by_layer or 'none'}), then "
            f"fly to their slots ({waves}), then descend; planned separation {plan.planned_summary() or '-'}"
            f" (guard {b.cfg.min_separation_m:g} m); planned {plan.duration_s:.1f} s")


def wait_all(b: Bridge, pred, timeout_s: float, what: str, why: Callable[[Vehicle], str]) -> None:
    """Poll every vehicle until ``pred`` holds for all, beating meanwhile; :class:`NotReady` after ``timeout_s``
    naming each vehicle that lacks it (``why``) and its last STATUSTEXT."""
    deadline = b.clock.now() + timeout_s
    next_report = b.clock.now()
    while True:
        b._poll_all()
        if all(pred(v) for v in b.vehicles):
            return
        now = b.clock.now()
        if b.stop_requested():
            raise FormationAborted(f"interrupted while waiting for {what}")
        if now >= next_report and b.on_second:
            b.on_second("waiting for " + what + ": " + "; ".join(f"{v.name}: {why(v)}" for v in b.vehicles))
            next_report = now + 5.0
        if now >= deadline:
            lacking = "; ".join(f"{v.name}: {why(v)}" + (f" ({v.last_statustext(30)})" if v.last_statustext(30) else "")
                                for v in b.vehicles if not pred(v))
            raise NotReady(f"not {what} after {timeout_s:g} s: {lacking}")
        for v in b.vehicles:
            if int(now) != int(now - 0.1):
                v.send_heartbeat()
        b.clock.sleep(0.1)
