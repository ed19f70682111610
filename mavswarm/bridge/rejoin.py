"""The reboot guard's action: a follower that rebooted mid-flight is flown back while the others hold.

``bridge.on_reboot``: ``abort``, or ``rejoin`` (:func:`on_reboot`): on its new boot the vehicle is on the
ground, disarmed, in its boot mode; :func:`rejoin` brings it back to its slot (telemetry, readiness, mode,
arm, take-off to its assembly layer, over to its slot above the others, down), guards on. The pause is no
formation time. See docs/bridge.md, "Guards".
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

import numpy as np

from .assembly import JOIN_RADIUS_M
from .guards import FormationAborted

if TYPE_CHECKING:
    from .formation import Bridge

__all__ = ["on_reboot", "rejoin"]


def on_reboot(b: Bridge, rebooted: list[int]) -> float:
    """A vehicle rebooted: abort (``on_reboot: abort``) or fly it back; return the pause in s."""
    names = ", ".join(b.vehicles[k].name for k in rebooted)
    if b.cfg.on_reboot == "abort":
        raise FormationAborted(f"{names} rebooted mid-flight (time_boot_ms went back)")
    if 0 in rebooted:
        raise FormationAborted(f"{names} rebooted mid-flight; only a follower can rejoin (the leader "
                               f"carries the formation)")
    t0 = b.clock.now()
    for k in rebooted:
        b._reboots_seen[k] = b.vehicles[k].reboots
        b._event(f"{b.vehicles[k].name} rebooted mid-flight (time_boot_ms went back): the others hold; "
                 f"bringing it back (within {b.cfg.rejoin_timeout_s:g} s)")
        rejoin(b, k, t0 + b.cfg.rejoin_timeout_s)
    pause = b.clock.now() - t0
    if not math.isinf(b.t_engage_s):
        b.t_engage_s += pause  # the pause is not formation time
    b._event(f"formation resumed after a {pause:.1f} s pause")
    return pause


def rejoin(b: Bridge, k: int, deadline: float) -> None:
    """Fly rebooted follower ``k`` back to its slot while every other vehicle holds.

    On its new boot the vehicle is on the ground, disarmed, in its boot
    mode, streaming nothing or its defaults: request telemetry, wait for
    readiness, set the mode, arm, take off to its staggered join altitude
    (its assembly layer), fly to its slot
    (the leader's position minus the offset) above the others, descend.
    Guards stay on: separation, the others' lost link, a second reboot,
    the stop request and ``rejoin_timeout_s``.
    """
    cfg = b.cfg
    v = b.vehicles[k]
    i = k - 1
    alt = b.altitudes_m[k]  # its formation altitude
    join_alt = b.assembly.transit_altitude_m(i)
    period = 1.0 / cfg.rate_hz
    stage = ["waiting for its heartbeat"]
    others = [u for j, u in enumerate(b.vehicles) if j != k]

    def tick(drive: Callable[[], None] | None = None) -> None:
        b._poll_all()
        now = b.clock.now()
        if b.stop_requested():
            raise FormationAborted(f"interrupted while {v.name} rejoined")
        if now > deadline:
            raise FormationAborted(f"{v.name} rebooted and did not rejoin within {cfg.rejoin_timeout_s:g} s "
                                   f"({stage[0]})")
        if v.reboots > b._reboots_seen[k]:
            raise FormationAborted(f"{v.name} rebooted again while rejoining")
        lost = [u.name for u in others if u.seconds_since_position() > cfg.lost_link_abort_s]
        if lost:
            raise FormationAborted(f"lost link to {', '.join(lost)} while {v.name} rejoined")
        b._separation_guard([u.state.pos_ned_m for u in b.vehicles], now)
        for u in others:
            u.send_velocity_ned(0.0, 0.0, b._vd(u))
        if drive is not None:
            drive()
        b.clock.sleep(period)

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
        t_stream = b.clock.now() + 1.2  # OFFBOARD needs set-points streaming first
        until(lambda: b.clock.now() >= t_stream, lambda: "streaming set-points for OFFBOARD",
              lambda: v.send_velocity_ned(0.0, 0.0, 0.0))
        v.set_mode("OFFBOARD")
        v.arm()
    else:
        v.set_mode("GUIDED")
        v.arm()
        v.takeoff(join_alt)
    b._event(f"{v.name}: ready and armed on its new boot; climbing to {join_alt:g} m")

    spot = b._spot(v)

    def climb() -> None:
        if v.dialect == "px4" or v.state.relative_alt_m > join_alt - 0.5:
            v.send_velocity_ned(*b._hold(v, spot), b._vd(v, join_alt))  # over its spot (setup)

    until(lambda: abs(v.state.relative_alt_m - join_alt) < 0.5, lambda: "climbing", climb)

    def slot_error() -> np.ndarray:
        lead = np.array(b.vehicles[0].state.pos_ned_m[:2], float)
        return lead - b.offsets[i] - np.array(v.state.pos_ned_m[:2], float)

    def to_slot(altitude_m: float) -> Callable[[], None]:
        # proportional near the slot, and never faster than it can brake at half its acceleration (no overshoot)
        def drive() -> None:
            err = slot_error()
            d = float(np.hypot(*err))
            speed = min(cfg.speed_max_m_s, cfg.runup_gain_1_s * d, math.sqrt(cfg.accel_max_m_s2 * d))
            b._send(v, err * (speed / max(d, 1e-9)), altitude_m)
        return drive

    until(lambda: float(np.hypot(*slot_error())) < JOIN_RADIUS_M, lambda: "flying to its slot", to_slot(join_alt))
    until(lambda: abs(v.state.relative_alt_m - alt) < 0.3 and float(np.hypot(*slot_error())) < JOIN_RADIUS_M,
          lambda: "descending into its slot", to_slot(alt))
    b.modes.arm(k)
    b._event(f"{v.name} rejoined its slot")
