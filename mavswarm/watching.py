"""Who watches a flight: the taps ``fly`` and ``demo`` attach (``--gcs``, ``--view``) and the report at the end.

A thin composition of :mod:`mavswarm.gcs`, :mod:`mavswarm.view` and
:mod:`mavswarm.report` for the CLI; nothing here runs on the control loop.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable, Sequence

__all__ = ["WatchError", "open_taps", "close_taps", "final_report"]


class WatchError(ValueError):
    """A bad ``--gcs`` or ``--view`` (the message names the option)."""


def open_taps(prog: str, sc: Any, vehicles: Sequence[Any], links: Any, gcs: str | None, view: str | None,
              say: Callable[[str], None] = print) -> list:
    """The taps a run asked for (command line first, then the config's ``bridge.gcs`` / ``bridge.view``)."""
    from .gcs import GcsForwarder
    from .vehicle import EndpointError
    from .view import LiveView, meta_of, parse_view_address

    gcs = gcs if gcs is not None else sc.bridge.gcs
    view = view if view is not None else sc.bridge.view
    taps: list = []
    ids = [f.id for f in sc.formation.followers]
    try:
        if gcs:
            try:
                fwd = GcsForwarder(gcs, vehicles, ids)
            except EndpointError as exc:
                raise WatchError(f"--gcs {exc}") from None
            taps.append(fwd)
            if fwd.exposed:
                print(f"{prog}: --gcs {gcs} listens on {fwd.exposed}: reachable from other machines, not only "
                      f"127.0.0.1", file=sys.stderr, flush=True)
            say(f"{prog}: forwarding every vehicle's MAVLink to and from the ground station at {gcs}")
        if view:
            try:
                host, port = parse_view_address(view)
            except ValueError as exc:
                raise WatchError(str(exc)) from None
            meta = meta_of([v.name for v in vehicles], ids, [f.offset_m for f in sc.formation.followers],
                           sc.stability.delay_requirement_s if sc.shim is not None else None,
                           f"mavswarm {prog.split()[-1]}: {sc.name}")
            try:
                lv = LiveView(host, port, meta, links)
            except OSError as exc:
                raise WatchError(f"--view {view}: {exc}") from None
            taps.append(lv)
            if host not in ("127.0.0.1", "localhost", "::1"):
                print(f"{prog}: the live view listens on {host}: reachable from other machines", file=sys.stderr,
                      flush=True)
            say(f"{prog}: live view at {lv.url}")
    except WatchError:
        close_taps(taps)
        raise
    return taps


def close_taps(taps: Sequence[Any]) -> None:
    for t in taps:
        try:
            t.close()
        except Exception:  # noqa: BLE001 - closing one watcher must not keep the others open
            pass


def final_report(prog: str, run_dir: Path, say: Callable[[str], None] = print) -> Path | None:
    """Write ``report.html`` in ``run_dir``; a failure is reported, never raised (the run's records stand)."""
    from .report import ReportError, write_report

    try:
        path = write_report(run_dir)
    except (ReportError, OSError, ImportError) as exc:
        print(f"{prog}: report.html not written: {exc}", file=sys.stderr, flush=True)
        return None
    say(f"{prog}: report {path}")
    return path
