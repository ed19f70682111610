"""The run's records: ``ticks.csv`` (one row per control tick) and ``summary.json`` (:class:`RunSummary`).

The records step of the tick (:func:`record_tick`): the row of ``ticks.csv``, the taps' record (issue 16),
``on_tick`` and ``on_second``.

The ``.tlog`` is each vehicle link's own (:class:`mavswarm.vehicle.Vehicle`). Records are flushed on every
way out of a run: normal end, abort, Ctrl-C and SIGTERM (see :meth:`Bridge._guarded`), in every phase:
``ticks.csv`` is opened (its header written) when the setup starts, so a run stopped during the take-off
leaves a readable ``ticks.csv`` too (its take-off ticks, phase ``takeoff``, when the climb records them:
:func:`record_climb`), and :func:`close_run` writes a complete ``summary.json`` (``phase``: where the run
was when it ended) whichever way the run ended.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..taps import TickRecord  # taps (issue 16)
from .loop_state import LoopState, Tick
from .settle import LEADER_SHORT_FRACTION

__all__ = ["RunSummary", "TickRecorder", "record_tick", "tick_row", "record_climb", "close_run", "PHASES"]

#: where a run can be (``RunSummary.phase``): connecting, readiness and the plan; arming and the climb; then the
#: loop's phases (:mod:`.phase`)
PHASES = ("setup", "takeoff", "assemble", "runup", "formation")


@dataclass
class RunSummary:
    """End-of-run figures (JSON-ready through :meth:`to_dict`)."""

    outcome: str = "not started"  # converged | not converged | aborted: <reason> | interrupted
    phase: str = "setup"  # where the run was when it ended (PHASES): with "interrupted", where the stop came
    converged: bool = False
    settling_time_s: float = math.nan
    worst_spacing_error_m: float = math.nan
    final_spacing_error_m: float = math.nan
    final_velocity_error_m_s: float = math.nan
    min_separation_m: float = math.inf
    formation_duration_s: float = 0.0
    ticks: int = 0
    stale_holds: int = 0  # times a follower held its velocity on stale information
    settle_tolerance_m: float = math.nan  # the settle rule's tolerances (nominal, or raised to the noise floor)
    settle_tolerance_m_s: float = math.nan
    noise_floor_m_s: float = math.nan  # the leader's own wobble in the run-up (settle_window_s means), if measured
    #: the leader's mean ground speed along its target velocity over the formation's last 10 s, as a share of the
    #: target speed (settle.LEADER_WINDOW_S; nan without a moving target): below 0.9 the verdict says it fell short
    leader_speed_fraction: float = math.nan
    events: list[tuple[float, str]] = field(default_factory=list)
    links: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        def num(x):
            return None if isinstance(x, float) and (math.isnan(x) or math.isinf(x)) else x

        return {
            "outcome": self.outcome,
            "phase": self.phase,
            "converged": self.converged,
            "settling_time_s": num(self.settling_time_s),
            "worst_spacing_error_m": num(self.worst_spacing_error_m),
            "final_spacing_error_m": num(self.final_spacing_error_m),
            "final_velocity_error_m_s": num(self.final_velocity_error_m_s),
            "min_separation_m": num(self.min_separation_m),
            "formation_duration_s": self.formation_duration_s,
            "ticks": self.ticks,
            "stale_holds": self.stale_holds,
            "settle_tolerance_m": num(self.settle_tolerance_m),
            "settle_tolerance_m_s": num(self.settle_tolerance_m_s),
            "noise_floor_m_s": num(self.noise_floor_m_s),
            "leader_speed_fraction": num(self.leader_speed_fraction),
            "events": [{"t_s": t, "event": e} for t, e in self.events],
            "links": self.links,
            "counters": self.counters,
        }

    def headline(self) -> str:
        """The verdict as a person reads it, figures rounded (summary.json keeps full precision):
        ``converged; settling 12.25 s, worst spacing error 2.28 m, final 0.01 m / 0.00 m/s, min separation 1.81 m``."""
        def r(x: float) -> str:
            return "n/a" if x is None or not math.isfinite(x) else f"{x:.2f}"

        where = f" in {self.phase}" if self.outcome == "interrupted" else ""  # where the stop came
        short = ""
        if math.isfinite(self.leader_speed_fraction) and self.leader_speed_fraction < LEADER_SHORT_FRACTION:
            short = f"; the leader made only {self.leader_speed_fraction:.0%} of its target speed"
        return (f"{self.outcome}{where}; settling {r(self.settling_time_s)} s, worst spacing error "
                f"{r(self.worst_spacing_error_m)} m, final {r(self.final_spacing_error_m)} m / "
                f"{r(self.final_velocity_error_m_s)} m/s, min separation {r(self.min_separation_m)} m{short}")


class TickRecorder:
    """``ticks.csv`` and ``summary.json`` in ``log_dir`` (nothing when it is None)."""

    def __init__(self, log_dir: str | Path | None):
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self._file = None
        self._csv = None

    @property
    def active(self) -> bool:
        return self._csv is not None

    def open(self, names: Sequence[str], follower_names: Sequence[str]) -> None:
        """Write the header (once: a recorder already open, since the setup, goes on appending)."""
        if self.log_dir is None or self._csv is not None:
            return
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.log_dir / "ticks.csv", "w", newline="")  # noqa: SIM115
        cols = ["t_s", "phase"]
        for nm in names:
            cols += [f"{nm}_{k}" for k in ("n_m", "e_m", "alt_m", "vn_m_s", "ve_m_s", "age_s")]
        for nm in follower_names:
            cols += [f"{nm}_{k}" for k in ("dx_m", "dy_m", "zx_m_s", "zy_m_s", "ux_m_s2", "uy_m_s2",
                                           "cmd_vn_m_s", "cmd_ve_m_s", "leader_delay_s", "neighbour_delay_s")]
        cols.append("min_separation_m")
        self._csv = csv.writer(self._file)
        self._csv.writerow(cols)

    def row(self, row: Sequence[Any]) -> None:
        """One row (the columns of :meth:`open`)."""
        self._csv.writerow(row)

    def close(self, summary: RunSummary) -> None:
        """Flush and close ``ticks.csv``, write ``summary.json``."""
        if self._file is not None:
            self._file.flush()
            self._file.close()
            self._file = None
            self._csv = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            (self.log_dir / "summary.json").write_text(json.dumps(summary.to_dict(), indent=2))


def tick_row(tick: Tick, vehicles: Sequence, e_spacing: np.ndarray, e_vel: np.ndarray) -> list:
    """One row of ``ticks.csv`` (the columns of :meth:`TickRecorder.open`)."""
    pos, vel, us, cmds, delays = tick.pos, tick.vel, tick.us, tick.cmds, tick.delays
    row: list[Any] = [f"{tick.now_s:.4f}", tick.phase]
    for i, v in enumerate(vehicles):
        row += [f"{pos[i, 0]:.4f}", f"{pos[i, 1]:.4f}", f"{v.state.relative_alt_m:.3f}",
                f"{vel[i, 0]:.4f}", f"{vel[i, 1]:.4f}", f"{v.seconds_since_position():.4f}"]
    for i in range(len(vehicles) - 1):
        row += [f"{e_spacing[i, 0]:.4f}", f"{e_spacing[i, 1]:.4f}", f"{e_vel[i, 0]:.4f}",
                f"{e_vel[i, 1]:.4f}", f"{us[i, 0]:.4f}", f"{us[i, 1]:.4f}",
                f"{cmds[i, 0]:.4f}", f"{cmds[i, 1]:.4f}", f"{delays[i, 0]:.5f}", f"{delays[i, 1]:.5f}"]
    row.append(f"{tick.dmin_m:.3f}")
    return row


def record_tick(bridge, st: LoopState, tick: Tick) -> None:
    """The records step: ``on_tick`` (formation ticks), the taps, the row of ``ticks.csv``, ``on_second``
    (once per formation second: a one-line status)."""
    now, phase, t_engage = tick.now_s, tick.phase, bridge.t_engage_s
    e_s, e_v = st.e_spacing_m, st.e_vel_m_s
    if bridge.on_tick is not None and phase == "formation":
        bridge.on_tick(now - t_engage, tick.pos.copy(), np.concatenate([e_s, e_v], axis=1))
    if bridge.taps:  # taps (issue 16)
        bridge.taps.tick(TickRecord(now, phase, t_engage, tick.pos.tolist(), tick.vel.tolist(), e_s.tolist(),
                                    e_v.tolist(), tick.delays.tolist(), tick.dmin_m))  # taps (issue 16)
    bridge.summary.phase = phase
    if bridge.records.active:
        bridge.records.row(tick_row(tick, bridge.vehicles, e_s, e_v))
    sec = int(now - t_engage) if phase == "formation" else -1
    if bridge.on_second and phase == "formation" and sec != st.last_second:
        st.last_second = sec
        bridge.on_second(
            f"t={now - t_engage:5.1f} s  spacing err max {float(np.abs(e_s).max()):.3f} m  "
            f"velocity err max {float(np.abs(e_v).max()):.3f} m/s  min sep {tick.dmin_m:.2f} m"
        )


def record_climb(bridge) -> None:
    """One take-off tick (phase ``takeoff``): a row of ``ticks.csv`` from the vehicles' telemetry, for the climb
    loop (:func:`.launch.setup`) to call once a tick. Spacing errors from the slots as they stand; no law, no
    command (zero, NaN delays); the separation is the 3-D minimum (the guard is not judged here)."""
    bridge.summary.phase = "takeoff"
    if not bridge.records.active:
        return
    vs = bridge.vehicles
    now = bridge.clock.now()
    p3 = np.array([v.state.pos_ned_m for v in vs], float)
    v3 = np.array([v.state.vel_ned_m_s for v in vs], float)
    d = np.linalg.norm(p3[:, None] - p3[None, :], axis=-1)
    d[np.diag_indices(len(vs))] = np.inf
    dmin = float(np.nanmin(d)) if len(vs) > 1 and not np.isnan(d).all() else math.inf
    n = len(vs) - 1
    tick = Tick(now, [v.state for v in vs], p3.tolist(), v3, p3[:, :2], v3[:, :2], phase="takeoff", dmin_m=dmin,
                us=np.zeros((n, 2)), cmds=np.full((n, 2), np.nan), delays=np.full((n, 2), np.nan))
    e_s = p3[:1, :2] - p3[1:, :2] - bridge.offsets
    e_v = v3[1:, :2] - v3[:1, :2]
    bridge.records.row(tick_row(tick, vs, e_s, e_v))


def close_run(bridge) -> None:
    """The records on every way out of a run (its end, an abort, Ctrl-C, SIGTERM, in any phase): the tlogs
    flushed; ``ticks.csv`` (at least its header: a run stopped before its first tick) and ``summary.json``
    with the links' and vehicles' figures and the phase the run ended in."""
    for v in bridge.vehicles:
        if v.tlog is not None:
            v.tlog.flush()
    s = bridge.summary
    if s.phase == "setup" and any(getattr(v, "armed", False) for v in bridge.vehicles):
        s.phase = "takeoff"  # armed but no tick yet: stopped in the climb (or at its top)
    if not s.counters:
        s.counters = {v.name: dict(v.counters) for v in bridge.vehicles}
    if not s.links:
        try:
            s.links = bridge.links.stats(bridge.link_model_figures)
        except Exception as exc:  # noqa: BLE001 - the records must still be written
            s.links = {"error": f"{exc.__class__.__name__}: {exc}"}
    if bridge.log_dir is not None and not bridge.records.active and not (bridge.log_dir / "ticks.csv").exists():
        bridge.records.open([v.name for v in bridge.vehicles], [v.name for v in bridge.vehicles[1:]])
    bridge.records.close(s)
