"""A Monte Carlo's saved progress, so that an interrupted plan resumes to the same result.

The state is the total of the chunks merged so far (in chunk order), the index
of the next chunk to merge, and the chunks that finished out of order and wait
for their turn. :class:`Checkpoint` keeps it in one file of the report folder
(``monte-carlo.checkpoint``, written to a temporary name and renamed, so a
signal or a crash while writing leaves the previous one whole), at most once
every ``every_s`` seconds while the Monte Carlo runs, and at its end or
interruption. The file names the Monte Carlo it belongs to (a digest of its
spec): resuming another plan from it is refused with a clear error.

The file is a pickle: read it only from report folders you made.
"""

from __future__ import annotations

import os
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .mcstats import MonteCarloStats

__all__ = ["MonteCarloState", "Checkpoint", "CheckpointMismatch", "FILE_NAME"]

FILE_NAME = "monte-carlo.checkpoint"
_VERSION = 1


class CheckpointMismatch(ValueError):
    """The checkpoint belongs to another Monte Carlo (another plan, seed, run count or version)."""


@dataclass
class MonteCarloState:
    fingerprint: str
    runs: int
    chunk_size: int
    next_chunk: int = 0
    total: MonteCarloStats = field(default_factory=MonteCarloStats)
    pending: dict[int, MonteCarloStats] = field(default_factory=dict)

    @property
    def runs_done(self) -> int:
        return self.total.runs + sum(p.runs for p in self.pending.values())


class Checkpoint:
    """The checkpoint file of one report folder (``name`` tells Monte Carlos of a sweep apart)."""

    def __init__(self, directory: str | Path, name: str = FILE_NAME, every_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(directory) / name
        self.every_s = every_s
        self.clock = clock
        self._last = -float("inf")
        self.saved_runs = 0

    def exists(self) -> bool:
        return self.path.is_file()

    def load(self, spec) -> MonteCarloState | None:
        """The saved state of ``spec``'s Monte Carlo, ``None`` when there is none yet."""
        if not self.path.is_file():
            return None
        try:
            with open(self.path, "rb") as f:
                version, state = pickle.load(f)
        except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
            raise CheckpointMismatch(f"{self.path}: not a readable checkpoint ({exc})") from None
        if version != _VERSION or not isinstance(state, MonteCarloState):
            raise CheckpointMismatch(f"{self.path}: written by another version of mavswarm")
        if state.fingerprint != spec.fingerprint():
            raise CheckpointMismatch(f"{self.path}: belongs to another plan (scenario, seed or Monte Carlo settings "
                                     "differ); resume with the plan file and options it was started with")
        if (state.runs, state.chunk_size) != (spec.runs, spec.chunk_size):
            raise CheckpointMismatch(f"{self.path}: made for {state.runs} runs, not {spec.runs} "
                                     f"(resume with --runs {state.runs})")
        self.saved_runs = state.runs_done
        return state

    def save(self, state: MonteCarloState, force: bool = True) -> None:
        now = self.clock()
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as f:
            pickle.dump((_VERSION, state), f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, self.path)
        self.saved_runs = state.runs_done
