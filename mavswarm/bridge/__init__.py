"""The formation bridge: the paper's control law flying MAVLink vehicles.

A fixed-rate loop on an injected clock. Each tick:

1. drain telemetry from every vehicle (:meth:`Vehicle.poll`);
2. publish each vehicle's velocity into the neighbour-state links (a
   zero-delay pass-through, or the delay shim) and read what each follower
   currently *knows* of the leader and of its neighbours;
3. compute each follower's :math:`u_i` on both axes with
   :func:`mavswarm.control.control_accel`;
4. turn it into a velocity set-point and send it.

The package, one phase or step a module: :mod:`.assembly` (conflict-free
assembly from any take-off spots, the run-up's moving slots), :mod:`.launch`
(setup: readiness, origin, assignment, arm, climb), :mod:`.formation` (the
:class:`Bridge`: it only sequences the tick's steps), :mod:`.loop_state`
(what the loop carries from tick to tick, one tick's data), :mod:`.guards`
(reboots, modes, lost link, position jumps, separation, geofence, stale
information), :mod:`.rejoin` (a rebooted follower flown back),
:mod:`.estimate` (each vehicle's state at the tick, its velocity made
consistent with its own position track, for an estimator whose velocity
drifts: PX4 SIH's EKF2), :mod:`.links` (what a follower knows of the others,
through the delay shim or not), :mod:`.phase` (assembly, run-up, formation),
:mod:`.law` (each follower's u, the stale holds), :mod:`.targets` (what each
vehicle is to fly), :mod:`.setpoint` (from wanted velocity to the set-point
sent, with the shortfall compensation), :mod:`.settle` (the settle rule),
:mod:`.records` (``ticks.csv``, ``summary.json``, the tick's record),
:mod:`.hold` (ending safe). docs/bridge.md, "The loop, step by step", says
where each step lives.

**From acceleration to a velocity set-point.** Autopilots take velocity
set-points and track them with a lag. Modelling that lag as first order with
time constant T (``bridge.velocity_time_constant_s``), the command
:math:`v_{cmd} = v_i + T u_i` gives :math:`\\dot v_i = (v_{cmd} - v_i)/T = u_i`:
the vehicle accelerates as the law asks (up to its own acceleration limit). An
autopilot that falls short of its set-points (PX4) gets a slow bias on top
(:class:`~.setpoint.ShortfallCompensator`).
The increment :math:`T u_i` is clamped to :math:`T a_{\\max}` and the speed to
``speed_max_m_s``; the velocity-only type_mask 0x0DC7 is used on both
ArduPilot (GUIDED) and PX4 (OFFBOARD). Altitude is held by a proportional
climb-rate term.

**Phases.** ``setup`` (heartbeats, streams, readiness, mode, arm, takeoff),
``runup`` (the leader accelerates to its target velocity; the followers
track moving slots that put them at the configured initial spacing and
velocity errors at t = 0), ``formation`` (the paper's law), ``stop``
(hold or land). Guards: minimum separation, lost link, geofence, stale
information (delayed links, telemetry too old to extrapolate), position jumps
(``on_position_jump``), reboots (``on_reboot``: abort, or rejoin a follower
while the others hold). See docs/bridge.md, "Guards".
"""

from .assembly import AssemblyPlan, AssemblyUnsafe, ic_lead_s, slot_shift
from .estimate import VelocityFusion
from .formation import Bridge
from .guards import FormationAborted, ModeGuard, PositionJumpGuard, SeparationGuard, StaleMonitor, phase_of
from .links import DelayedLinks, NeighbourLinks, PassThroughLinks, link_lines, make_links
from .records import RunSummary, TickRecorder
from .setpoint import FastLoopGain, ShortfallCompensator

__all__ = [
    "Bridge",
    "FormationAborted",
    "AssemblyPlan",
    "AssemblyUnsafe",
    "NeighbourLinks",
    "PassThroughLinks",
    "DelayedLinks",
    "make_links",
    "link_lines",
    "RunSummary",
    "TickRecorder",
    "ShortfallCompensator",
    "FastLoopGain",
    "VelocityFusion",
    "SeparationGuard",
    "ModeGuard",
    "PositionJumpGuard",
    "StaleMonitor",
    "ic_lead_s",
    "slot_shift",
    "phase_of",
]
