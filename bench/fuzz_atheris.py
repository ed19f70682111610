"""Coverage-guided fuzzing (atheris / libFuzzer) of the MAVLink parsers; prints JSON counts.

    pip install -e ".[fuzz]"                       # atheris: optional, Linux x86-64 wheels
    python bench/fuzz_atheris.py [--runs N] [--seed S] [--target NAME ...]

The same targets as ``bench/fuzz.py``, but the inputs evolve towards new
coverage of the instrumented code (sitl_mock, mavswarm, mavwire and pymavlink's
parser) instead of being drawn blindly:

* ``sitl_mock_ardupilot``, ``sitl_mock_px4`` — ``MockVehicle.feed`` of a fresh
  vehicle of each personality, then one physics step (replies, streams);
* ``vehicle_link`` — the bridge's :meth:`mavswarm.vehicle.Vehicle.poll`;
* ``shim_framing`` — :func:`mavswarm.shim_proxy.split_frames`, which must also
  account for every byte (frames + garbage = input).

Each target runs in its own process (libFuzzer ends the process when its
runs are done) for ``--runs`` executions, seeded with valid frames of the
messages the bridge and the mock exchange. The parent prints, per target,
the executions, libFuzzer's coverage counters (``cov``: edges, ``ft``:
features), the corpus size, the wall time and the crashes (any exception,
or an invariant that failed; 0 expected). Exit status 1 if any target crashed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
TARGETS = ("sitl_mock_ardupilot", "sitl_mock_px4", "vehicle_link", "shim_framing")


def make_target(name: str):
    """The one-input function of a target (plain Python: usable without atheris, e.g. by the tests)."""
    from mavswarm.clock import VirtualClock
    from mavswarm.shim_proxy import split_frames
    from mavswarm.vehicle import Transport, Vehicle
    from sitl_mock import Fleet
    from sitl_mock import VirtualClock as MockClock

    if name.startswith("sitl_mock_"):
        personality = name.rsplit("_", 1)[1]

        def one(data: bytes) -> None:
            fleet = Fleet(count=1, personality=personality, clock=MockClock())
            fleet.vehicles[0].feed(data, channel="fuzz")
            fleet.step(0.05)
        return one
    if name == "vehicle_link":
        class Pipe(Transport):
            name = "fuzz"
            data = b""

            def recv(self) -> bytes:
                out, self.data = self.data, b""
                return out

            def write(self, data: bytes) -> None:
                pass

        pipe = Pipe()
        v = Vehicle("fuzz", pipe, VirtualClock(), target_system=1)
        v.origin = (-35.363261, 149.165230, 584.0)
        v.jump_threshold_m = 1.0

        def one(data: bytes) -> None:
            pipe.data = data
            v.poll()
        return one
    if name == "shim_framing":
        def one(data: bytes) -> None:
            frames, garbage = split_frames(data)
            framed = sum(f.end - f.start for f in frames)
            if framed + garbage != len(data) or any(not 0 <= f.start < f.end <= len(data) for f in frames):
                raise AssertionError(f"split_frames lost bytes: {len(data)} in, {framed} framed + {garbage} garbage")
        return one
    raise ValueError(f"unknown target {name!r}; expected one of {', '.join(TARGETS)}")


def seed_corpus(directory: Path) -> None:
    """Valid frames (and a few glued together) as the starting corpus."""
    import numpy as np
    sys.path.insert(0, str(HERE))
    from fuzz import _valid_frames

    frames = _valid_frames(np.random.default_rng(0), 1) + _valid_frames(np.random.default_rng(1), 255)
    directory.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(frames):
        (directory / f"frame{k}").write_bytes(f)
    (directory / "glued").write_bytes(b"".join(frames))


def child(target: str, runs: int, seed: int, corpus: str) -> None:
    """Run one target under libFuzzer (this process ends when the runs are done)."""
    import atheris

    with atheris.instrument_imports(include=["sitl_mock", "mavswarm", "mavwire", "pymavlink"]):
        import mavswarm.shim_proxy  # noqa: F401
        import mavswarm.vehicle  # noqa: F401
        import sitl_mock  # noqa: F401
        import pymavlink.dialects.v20.ardupilotmega  # noqa: F401
    one = make_target(target)
    atheris.Setup([sys.argv[0], f"-runs={runs}", f"-seed={seed}", "-max_len=1024", "-print_final_stats=1",
                   f"-artifact_prefix={corpus}/../crash-", corpus], one)
    atheris.Fuzz()


def parse_stats(stderr: str) -> dict:
    """Executions, coverage and corpus size from libFuzzer's last status line and final stats."""
    out: dict = {}
    status = [ln for ln in stderr.splitlines() if re.match(r"#\d+\s", ln)]
    if status:
        last = status[-1]
        for key, pat in (("cov_edges", r"cov: (\d+)"), ("features", r"ft: (\d+)"), ("corpus", r"corp: (\d+)")):
            m = re.search(pat, last)
            if m:
                out[key] = int(m.group(1))
    m = re.search(r"stat::number_of_executed_units: (\d+)", stderr)
    if m:
        out["executions"] = int(m.group(1))
    m = re.search(r"stat::peak_rss_mb: (\d+)", stderr)
    if m:
        out["peak_rss_mb"] = int(m.group(1))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=100_000, help="executions per target (default 100000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--target", action="append", choices=TARGETS, help="only these targets (repeatable)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--corpus", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.runs < 1:
        ap.error(f"--runs must be >= 1, got {a.runs}")
    if a.child:
        child(a.child, a.runs, a.seed, a.corpus)
        return 0
    try:
        import atheris  # noqa: F401
    except ImportError:
        print('fuzz_atheris: atheris is not installed (pip install -e ".[fuzz]"; Linux x86-64 wheels for '
              "CPython 3.10-3.13)", file=sys.stderr)
        return 2
    from importlib.metadata import version

    out: dict = {"machine": {"python": platform.python_version(), "cpu": platform.machine(), "cores": os.cpu_count()},
                 "atheris": version("atheris"), "runs_per_target": a.runs, "seed": a.seed}
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.target or TARGETS:
            corpus = Path(tmp) / name / "corpus"
            seed_corpus(corpus)
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, __file__, "--child", name, "--runs", str(a.runs), "--seed",
                                str(a.seed), "--corpus", str(corpus)], capture_output=True, text=True)
            res = parse_stats(r.stderr)
            crashes = sorted(p.name for p in (Path(tmp) / name).glob("crash-*"))
            res.update(wall_s=round(time.perf_counter() - t0, 1), exit_status=r.returncode, crashes=len(crashes))
            if r.returncode != 0 or crashes:
                ok = False
                res["error"] = "\n".join(r.stderr.strip().splitlines()[-25:])
            out[name] = res
    print(json.dumps(out, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
