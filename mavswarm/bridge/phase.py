"""The phase rule: which phase a tick is in, and the assembly's stages until the formation engages.

``assemble`` (the leader hovers over its spot, the followers join their slots by the plan's stages,
:class:`.assembly.AssemblyPlan`, planned on the first tick when setup did not), then ``runup`` for
``bridge.runup_s`` (the engagement time is fixed when the assembly is done: the loop's end with it),
then ``formation``. An assembly that takes longer than :func:`assembly_limit_s` aborts. In the run-up
the settle rule samples the leader for its noise floor (:mod:`.settle`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .assembly import AssemblyPlan, AssemblyUnsafe
from .guards import FormationAborted
from .launch import plan_text
from .loop_state import LoopState, Tick

if TYPE_CHECKING:
    from .formation import Bridge

__all__ = ["advance", "assembly_limit_s", "ASSEMBLE_TIMEOUT_S"]

ASSEMBLE_TIMEOUT_S = 120.0


def assembly_limit_s(plan: AssemblyPlan) -> float:
    """How long the assembly may take: twice the plan's time and 30 s, at least ASSEMBLE_TIMEOUT_S."""
    d = plan.duration_s
    return max(ASSEMBLE_TIMEOUT_S, 2.0 * d + 30.0) if math.isfinite(d) else ASSEMBLE_TIMEOUT_S


def advance(b: Bridge, st: LoopState, tick: Tick) -> None:
    """Set ``tick.phase``; in the assembly, advance its stages and engage once it is done."""
    cfg, now = b.cfg, tick.now_s
    if not math.isinf(b.t_engage_s):
        tick.phase = "runup" if now < b.t_engage_s else "formation"
        b.settle.observe(now, b.t_engage_s, tick.phase, tick.v3)
        return
    tick.phase = "assemble"
    _assembly_step(b, tick.pos.tolist(), tick.dmin_m, st.slot_err_m)
    plan = b.assembly
    if plan.done:  # every follower joined its slot at the formation altitude (the plan's last stage)
        b.t_engage_s = now + cfg.runup_s
        st.t_end_s = b.t_engage_s + st.formation_s
        b._event(f"assembled at hover (separation kept: {plan.kept_summary()}); running up for {cfg.runup_s:g} s")
        tick.phase = "runup" if cfg.runup_s > 0 else "formation"
        b.settle.assembled()
    elif now > st.assemble_deadline_s + assembly_limit_s(plan) - ASSEMBLE_TIMEOUT_S:
        raise FormationAborted(f"followers did not reach their slots within {assembly_limit_s(plan):.0f}"
                               f" s (planned {plan.duration_s:.0f} s)")


def _assembly_step(b: Bridge, P: list, dmin: float, slot_err_m: list) -> None:
    """Plan the assembly on its first tick, then advance its stages (see :class:`AssemblyPlan`)."""
    plan = b.assembly
    if not plan.started:  # (run without setup): planned from where they are now
        try:
            plan.start(P, [(P[0][0] - o[0], P[0][1] - o[1]) for o in b._offsets],
                       [v.state.relative_alt_m for v in b.vehicles])
        except AssemblyUnsafe as exc:
            raise FormationAborted(str(exc)) from None
        b._event(plan_text(b))
    if b._leader_spot is None:  # the plan's geometry is the leader where it took off (or was at its start)
        b._leader_spot = plan.leader_spot_m
    alts = [b.vehicles[i + 1].state.relative_alt_m for i in range(b.n)]
    for text in plan.update(alts, slot_err_m, dmin):
        b._event(f"assembly: {text}")
