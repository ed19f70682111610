"""Ending safe: every reachable vehicle told to stop and hold (or land), each confirmed by its heartbeat.

:func:`hold_all` (``Bridge.hold_all``) runs on every way out of a run (the end, an abort, Ctrl-C, SIGTERM).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..vehicle import Vehicle, VehicleError

if TYPE_CHECKING:
    from .formation import Bridge

__all__ = ["hold_all", "HOLD_CONFIRM_S"]

HOLD_CONFIRM_S = 3.0  # how long hold_all waits for every vehicle's heartbeat to report the hold/land mode


def hold_all(b: Bridge, reason: str) -> None:
    """Command every reachable vehicle to stop and hold (zero velocity, then BRAKE/LOITER)."""
    b._event(f"hold: {reason}")
    for v in b.vehicles:
        try:
            v.send_velocity_ned(0.0, 0.0, 0.0)
        except Exception:  # noqa: BLE001 - a dead transport must not stop the others
            pass
    # every vehicle is told at the same moment, then the heartbeats confirm (re-sent once a second):
    # one slow or silent vehicle must not delay the others' stop
    pending: dict[Vehicle, str] = {}
    for v in b.vehicles:
        if v.last_heartbeat_s == -math.inf:  # never heard from: no mode to change, no ACK to wait for
            b._event(f"{v.name}: never heard from; nothing to command")
            continue
        pending[v] = v.land_mode() if b.cfg.on_exit == "land" else v.hold_mode()
    now = b.clock.now()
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
                    b._event(f"{v.name}: could not command {mode}: refused "
                             f"({mavlink.enums['MAV_RESULT'][res].name}){': ' + why if why else ''}")
                    del pending[v]
            except (VehicleError, OSError) as exc:
                b._event(f"{v.name}: could not command {mode}: {exc}")
                del pending[v]
        if resend:
            next_send = now + 1.0
        if not pending:
            break
        if now >= deadline:
            for v, mode in pending.items():
                b._event(f"{v.name}: could not command {mode}: heartbeat still says {v.mode} "
                         f"after {HOLD_CONFIRM_S:g} s")
            break
        b.clock.sleep(0.02)
        now = b.clock.now()
