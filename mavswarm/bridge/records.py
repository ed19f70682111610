"""The run's records: ``ticks.csv`` (one row per control tick) and ``summary.json`` (:class:`RunSummary`).

The ``.tlog`` is each vehicle link's own (:class:`mavswarm.vehicle.Vehicle`). Records are flushed on every
way out of a run: normal end, abort, Ctrl-C and SIGTERM (see :meth:`Bridge._guarded`).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

__all__ = ["RunSummary", "TickRecorder"]


@dataclass
class RunSummary:
    """End-of-run figures (JSON-ready through :meth:`to_dict`)."""

    outcome: str = "not started"  # converged | not converged | aborted: <reason> | interrupted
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
    events: list[tuple[float, str]] = field(default_factory=list)
    links: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        def num(x):
            return None if isinstance(x, float) and (math.isnan(x) or math.isinf(x)) else x

        return {
            "outcome": self.outcome,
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
            "events": [{"t_s": t, "event": e} for t, e in self.events],
            "links": self.links,
            "counters": self.counters,
        }

    def headline(self) -> str:
        """The verdict as a person reads it, figures rounded (summary.json keeps full precision):
        ``converged; settling 12.25 s, worst spacing error 2.28 m, final 0.01 m / 0.00 m/s, min separation 1.81 m``."""
        def r(x: float) -> str:
            return "n/a" if x is None or not math.isfinite(x) else f"{x:.2f}"

        return (f"{self.outcome}; settling {r(self.settling_time_s)} s, worst spacing error "
                f"{r(self.worst_spacing_error_m)} m, final {r(self.final_spacing_error_m)} m / "
                f"{r(self.final_velocity_error_m_s)} m/s, min separation {r(self.min_separation_m)} m")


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
        if self.log_dir is None:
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
        self._csv.writerow(row)

    def close(self, summary: RunSummary) -> None:
        if self._file is not None:
            self._file.flush()
            self._file.close()
            self._file = None
            self._csv = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            (self.log_dir / "summary.json").write_text(json.dumps(summary.to_dict(), indent=2))
