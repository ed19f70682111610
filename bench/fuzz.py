"""Long fuzz profile: arbitrary and mutated MAVLink bytes into every parser; prints JSON counts.

    python bench/fuzz.py [--cases N] [--seed S]

Targets (each gets N cases):

* ``sitl_mock``   — ``MockVehicle.feed`` of an ArduPilot and a PX4 vehicle;
* ``vehicle_link`` — the bridge's :class:`mavswarm.vehicle.Vehicle` parser (``poll``);
* ``shim_framing`` — the proxy's :func:`mavswarm.shim_proxy.split_frames`.

A case is random bytes, a valid frame with 1–4 bytes changed, a truncated
frame, frames glued to garbage, or a flood of valid frames. After every batch
a clean probe frame must still be understood (no stalled parser), and the
process's peak memory is reported (no unbounded growth). Any exception is a
failure: the script exits 1 and prints the first one.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
import traceback

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavswarm.clock import VirtualClock
from mavswarm.shim_proxy import split_frames
from mavswarm.vehicle import Transport, Vehicle
from sitl_mock import Fleet
from sitl_mock import VirtualClock as MockClock


class _Sink:
    def write(self, _b: bytes) -> None:
        pass


def _valid_frames(rng: np.random.Generator, sysid: int) -> list[bytes]:
    enc = mavlink.MAVLink(_Sink(), srcSystem=sysid, srcComponent=1)
    enc.seq = int(rng.integers(0, 256))
    return [
        enc.heartbeat_encode(6, 8, 0, 0, 0).pack(enc),
        enc.command_long_encode(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0).pack(enc),
        enc.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DC7, 0, 0, 0, 1.0, 2.0, 0, 0, 0, 0, 0, 0).pack(enc),
        enc.global_position_int_encode(1000, -353632610, 1491652300, 594000, 10000, 500, -300, 0, 0).pack(enc),
        enc.param_request_list_encode(1, 1).pack(enc),
    ]


def _case(rng: np.random.Generator, frames: list[bytes]) -> bytes:
    kind = int(rng.integers(0, 5))
    if kind == 0:
        return rng.bytes(int(rng.integers(1, 300)))
    f = bytearray(frames[int(rng.integers(0, len(frames)))])
    if kind == 1:
        for _ in range(int(rng.integers(1, 5))):
            f[int(rng.integers(0, len(f)))] = int(rng.integers(0, 256))
        return bytes(f)
    if kind == 2:
        return bytes(f[: int(rng.integers(1, len(f)))])
    if kind == 3:
        return rng.bytes(int(rng.integers(0, 40))) + bytes(f) + rng.bytes(int(rng.integers(0, 40)))
    return b"".join(frames[int(i)] for i in rng.integers(0, len(frames), int(rng.integers(5, 40))))


class _Pipe(Transport):
    name = "fuzz"

    def __init__(self) -> None:
        self.inbox = bytearray()

    def recv(self) -> bytes:
        out = bytes(self.inbox)
        self.inbox.clear()
        return out

    def write(self, data: bytes) -> None:
        pass


def fuzz_mock(n: int, rng: np.random.Generator, personality: str) -> dict:
    fleet = Fleet(count=1, personality=personality, clock=MockClock())
    v = fleet.vehicles[0]
    frames = _valid_frames(rng, 255)
    probe_ok = 0
    for k in range(n):
        v.feed(_case(rng, frames), channel="fuzz")
        if k % 1000 == 999:
            fleet.step(0.05)
            v.take_output()
            before = v.counters.get("commands", 0)
            for _ in range(8):  # a false start holds at most one maximal frame (280 bytes), as in ArduPilot
                e = mavlink.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
                v.feed(e.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0).pack(e), channel="fuzz")
            probe_ok += v.counters.get("commands", 0) > before
    return {"cases": n, "probes_understood": probe_ok, "probes": n // 1000, "counters": dict(v.counters)}


def fuzz_vehicle_link(n: int, rng: np.random.Generator) -> dict:
    pipe = _Pipe()
    v = Vehicle("fuzz", pipe, VirtualClock(), target_system=1)
    v.origin = (-35.363261, 149.165230, 584.0)
    frames = _valid_frames(rng, 1)
    probe_ok = 0
    for k in range(n):
        pipe.inbox += _case(rng, frames)
        v.poll()
        if k % 1000 == 999:
            v.state.have_position = False
            for _ in range(10):
                pipe.inbox += frames[3]
                v.poll()
            probe_ok += v.state.have_position
    return {"cases": n, "probes_understood": probe_ok, "probes": n // 1000, "counters": dict(v.counters)}


def fuzz_framing(n: int, rng: np.random.Generator) -> dict:
    frames = _valid_frames(rng, 1)
    total = garbage = nframes = 0
    for _ in range(n):
        data = _case(rng, frames)
        got, g = split_frames(data)
        total += len(data)
        garbage += g
        nframes += len(got)
    return {"cases": n, "bytes": total, "garbage_bytes": garbage, "frames": nframes}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=100_000, help="cases per target")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    out: dict = {"machine": {"python": platform.python_version(), "cpu": platform.machine()}, "seed": a.seed}
    ok = True
    for name, fn in (("sitl_mock_ardupilot", lambda: fuzz_mock(a.cases, rng, "ardupilot")),
                     ("sitl_mock_px4", lambda: fuzz_mock(a.cases, rng, "px4")),
                     ("vehicle_link", lambda: fuzz_vehicle_link(a.cases, rng)),
                     ("shim_framing", lambda: fuzz_framing(a.cases, rng))):
        t0 = time.perf_counter()
        try:
            res = fn()
            res["survived"] = res.get("probes_understood", 1) == res.get("probes", 1)
        except Exception:  # noqa: BLE001 - the point of the exercise
            res = {"survived": False, "exception": traceback.format_exc(limit=5)}
        res["wall_s"] = time.perf_counter() - t0
        ok &= res["survived"]
        out[name] = res
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out, indent=2, default=str))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
