"""Benchmark of the MAVLink codec: pymavlink's own path against mavwire's fast path; prints JSON.

    python bench/codec.py [--n N]

Per message, on one core: building the message and encoding it (``pack``), and
decoding one frame (``parse_buffer``), for the two messages a dry run exchanges
most (GLOBAL_POSITION_INT from the vehicles, SET_POSITION_TARGET_LOCAL_NED to
them) and a HEARTBEAT. Both give the same bytes and the same message objects
(tests/test_mavwire.py); this measures only the time.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

from pymavlink.dialects.v20 import ardupilotmega as M

import mavwire


def _messages():
    return {
        "GLOBAL_POSITION_INT": lambda: M.MAVLink_global_position_int_message(
            123456, 473977418, 85455939, 488000, 10000, 512, -498, 3, 9000),
        "SET_POSITION_TARGET_LOCAL_NED": lambda: M.MAVLink_set_position_target_local_ned_message(
            123456, 2, 1, M.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 5.2, 4.8, -0.1, 0, 0, 0, 0, 0),
        "HEARTBEAT": lambda: M.MAVLink_heartbeat_message(2, 3, 217, 4, 4, 3),
    }


def _time(fn, n: int) -> float:
    best = float("inf")
    for _ in range(5):  # best of five: the figure of the code, not of the machine's other load
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    args = ap.parse_args()
    out: dict = {"machine": {"python": platform.python_version(), "cpu": platform.machine()},
                 "fastcrc": mavwire._mcrf4xx is not None, "us_per_message": {}}
    for name, make in _messages().items():
        slow, fast = M.MAVLink(None, 1, 1), mavwire.MAVLink(None, 1, 1)
        frame = make().pack(slow)
        assert fast.pack(make()) == make().pack(M.MAVLink(None, 1, 1))
        ps, pf = M.MAVLink(None), mavwire.MAVLink(None)
        row = {
            "encode_pymavlink": _time(lambda: make().pack(slow), args.n),
            "encode_mavwire": _time(lambda: fast.pack(make()), args.n),
            "decode_pymavlink": _time(lambda: ps.parse_buffer(frame), args.n),
            "decode_mavwire": _time(lambda: pf.parse_buffer(frame), args.n),
        }
        row["encode_speedup"] = row["encode_pymavlink"] / row["encode_mavwire"]
        row["decode_speedup"] = row["decode_pymavlink"] / row["decode_mavwire"]
        out["us_per_message"][name] = row
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
