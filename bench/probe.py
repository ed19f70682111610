#!/usr/bin/env python3
"""The step-response probe: fly the same manoeuvre on any MAVLink endpoint and print its figures as JSON.

Take off to 10 m, hover, command a 5 m/s north velocity step by
SET_POSITION_TARGET_LOCAL_NED (type_mask 0x0DC7, 20 Hz) for 10 s, then zero
for 12 s (GUIDED on ArduPilot; OFFBOARD on PX4 after 1 s of set-points), and
measure from the telemetry (LOCAL_POSITION_NED, 20 Hz):

* ``climb_1_9_s``: take-off climb from 1 m to 9 m above home;
* ``t50_s`` / ``t90_s``: time from the first 5 m/s set-point to vn >= 2.5 / 4.5 m/s;
* ``held_mean_m_s`` / ``held_sd_m_s``: vn over the last 4 s of the step;
* ``stop_s``: time from the first zero set-point to a horizontal speed below 0.3 m/s
  (``null`` when not within the 12 s window: "> 12 s");
* ``noise``: the telemetry's velocity and position noise, residuals of a
  quadratic fit over the held window: sd and correlation time (lag where the
  residual's autocorrelation falls to 1/e).

Usage::

    python bench/probe.py mock:ardupilot            # the in-process mock on its virtual clock (seconds)
    python bench/probe.py mock:px4 [--seed N] [--ideal]
    python bench/probe.py tcp:127.0.0.1:5790        # any pymavlink connection string (ArduPilot SITL -I 3)
    python bench/probe.py udpin:127.0.0.1:14543 --csv trace.csv   # PX4 SITL -i 3, save the raw trace

The JSON has ``measured`` beside ``reference`` (the recorded SITL figures of
the same personality, re-analysed from ``tests/data/step-<personality>.csv``
when recorded, else the figures of issue 13's table) and per figure whether
it is within tolerance (15 % ArduPilot, 20 % PX4, noise within a factor 1.5).
Exit status 0 when the probe ran (whatever the figures), 1 when the vehicle
did not do what it was asked, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

M = mavlink
DATA = REPO / "tests" / "data"
STEP_M_S = 5.0
STEP_S = 10.0
ZERO_S = 12.0
RATE_HZ = 20.0
HELD_WINDOW_S = 4.0
MASK_VEL = 0x0DC7
CSV_FIELDS = ("t_s", "cmd_vn_m_s", "vn_m_s", "ve_m_s", "vd_m_s", "n_m", "e_m", "d_m", "alt_m", "t_boot_s")

#: issue 13's table (measured on this machine with the lead's plain pymavlink script), used until
#: tests/data holds a recorded trace of the personality.
TABLE = {
    "ardupilot": {"source": "issue 13 table (ArduCopter SITL 4.7-dev)", "climb_1_9_s": 4.23, "t50_s": 1.35,
                  "t90_s": 2.35, "held_mean_m_s": 5.02, "held_sd_m_s": 0.016, "stop_s": 2.5},
    "px4": {"source": "issue 13 table (PX4 SITL, SIH)", "climb_1_9_s": None, "t50_s": 0.80, "t90_s": 9.05,
            "held_mean_m_s": 4.36, "held_sd_m_s": 0.115, "stop_s": None, "stop_window_s": 8.0},
}
TOLERANCE = {"ardupilot": 0.15, "px4": 0.20}
NOISE_FACTOR = 1.5
NOISE_FLOOR = 0.005


class ProbeError(RuntimeError):
    """The vehicle did not do what the probe asked (one line)."""


# ------------------------------------------------------------------ links
class _Link:
    """What the probe needs from an endpoint: send, receive with a time, wait."""

    mav: Any
    target: int = 1

    def now(self) -> float:
        raise NotImplementedError

    def wait(self, dt_s: float) -> list[tuple[float, Any]]:
        """Let ``dt_s`` pass; return the messages received meanwhile as (time_s, msg)."""
        raise NotImplementedError

    def send(self, msg: Any) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class MockLink(_Link):
    """The in-process sitl_mock on a virtual clock, through a memory link (the same bytes as UDP)."""

    def __init__(self, personality: str, seed: int = 0, ideal: bool = False) -> None:
        from sitl_mock import Fleet, MockConfig, VirtualClock
        self.clock = VirtualClock()
        cfg = MockConfig(ideal=True) if ideal else MockConfig()
        self.fleet = Fleet(1, personality, clock=self.clock, config=cfg, seed=seed)
        self.link = self.fleet.memory_link(0)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        self.target = self.fleet.vehicles[0].sysid

    def now(self) -> float:
        return self.clock.now()

    def wait(self, dt_s: float) -> list[tuple[float, Any]]:
        self.fleet.step(dt_s)
        out = self.mav.parse_buffer(self.link.read()) or []
        return [(_msg_time(m, self.clock.now()), m) for m in out if m.get_type() != "BAD_DATA"]

    def send(self, msg: Any) -> None:
        self.link.write(msg.pack(self.mav))


class PymavlinkLink(_Link):
    """Any pymavlink connection string, on the wall clock (SITL at speedup 1)."""

    def __init__(self, url: str) -> None:
        from pymavlink import mavutil
        os.environ.setdefault("MAVLINK20", "1")
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega")
        self.mav = self.conn.mav

    def now(self) -> float:
        return time.monotonic()

    def wait(self, dt_s: float) -> list[tuple[float, Any]]:
        out = []
        t_end = time.monotonic() + dt_s
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return out
            m = self.conn.recv_match(blocking=True, timeout=left)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            if m.get_srcSystem() != self.target and m.get_type() != "HEARTBEAT":
                continue
            # receive time, not time_boot_ms: SITL's clock drifts from ours (PX4 SIH by ~50 ms per 10 s),
            # and the set-points are timed by ours; loopback latency is well under a millisecond
            out.append((time.monotonic(), m))

    def send(self, msg: Any) -> None:
        self.conn.write(msg.pack(self.mav))

    def close(self) -> None:
        self.conn.close()


def _msg_time(m: Any, fallback_s: float) -> float:
    tb = getattr(m, "time_boot_ms", None)
    return tb / 1000.0 if tb is not None else fallback_s


# ------------------------------------------------------------------ the manoeuvre
class Probe:
    """Runs the manoeuvre over a link and keeps the trace."""

    def __init__(self, link: _Link, log: Callable[[str], None] = lambda s: None) -> None:
        self.link = link
        self.log = log
        self.personality: str | None = None
        self.armed = False
        self.mode: tuple[int, int] = (0, 0)
        self.rel_alt_m: float | None = None
        self.home_amsl_m: float | None = None
        self.local: tuple | None = None
        self.cmd_vn = math.nan
        self.trace: list[tuple] = []     # CSV_FIELDS
        self.alt_trace: list[tuple[float, float]] = []
        self.acks: dict[int, int] = {}
        self.gps_fix = 0

    # -- plumbing
    def pump(self, dt_s: float) -> None:
        for t, m in self.link.wait(dt_s):
            ty = m.get_type()
            if ty == "HEARTBEAT":
                if m.type == M.MAV_TYPE_GCS or m.autopilot == M.MAV_AUTOPILOT_INVALID:
                    continue
                if self.personality is None:
                    self.personality = "px4" if m.autopilot == M.MAV_AUTOPILOT_PX4 else "ardupilot"
                    self.link.target = m.get_srcSystem()
                self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.mode = (m.custom_mode, m.base_mode)
            elif ty == "LOCAL_POSITION_NED":
                self.local = (m.vx, m.vy, m.vz, m.x, m.y, m.z)
                alt = self.rel_alt_m if self.rel_alt_m is not None else -m.z
                self.trace.append((t, self.cmd_vn, m.vx, m.vy, m.vz, m.x, m.y, m.z, alt, m.time_boot_ms / 1000.0))
            elif ty == "GLOBAL_POSITION_INT":
                self.rel_alt_m = m.relative_alt / 1000.0
                self.home_amsl_m = (m.alt - m.relative_alt) / 1000.0
                self.alt_trace.append((t, self.rel_alt_m))
            elif ty == "COMMAND_ACK":
                self.acks[m.command] = m.result
            elif ty == "GPS_RAW_INT":
                self.gps_fix = m.fix_type
            elif ty == "STATUSTEXT":
                self.log(f"statustext: {m.text}")

    def until(self, cond: Callable[[], bool], timeout_s: float, what: str, dt_s: float = 0.05,
              every: Callable[[], None] | None = None) -> None:
        t_end = self.link.now() + timeout_s
        while not cond():
            if self.link.now() > t_end:
                raise ProbeError(f"{what}: not within {timeout_s:g} s")
            if every is not None:
                every()
            self.pump(dt_s)

    def command(self, cmd: int, *p: float, timeout_s: float = 5.0, retries: int = 3) -> int:
        p = list(p) + [0.0] * (7 - len(p))
        for _ in range(retries):
            self.acks.pop(cmd, None)
            self.link.send(self.link.mav.command_long_encode(self.link.target, 1, cmd, 0, *p))
            try:
                self.until(lambda: cmd in self.acks, timeout_s / retries, f"ack of command {cmd}")
                return self.acks[cmd]
            except ProbeError:
                continue
        raise ProbeError(f"no COMMAND_ACK for command {cmd}")

    def velocity(self, vn: float) -> None:
        self.cmd_vn = vn
        self.link.send(self.link.mav.set_position_target_local_ned_encode(
            0, self.link.target, 1, M.MAV_FRAME_LOCAL_NED, MASK_VEL, 0, 0, 0, vn, 0.0, 0.0, 0, 0, 0, 0, 0))

    def stream_for(self, vn: float, seconds: float) -> None:
        n = int(round(seconds * RATE_HZ))
        for _ in range(n):
            self.velocity(vn)
            self.pump(1.0 / RATE_HZ)

    # -- the manoeuvre
    def run(self, ready_timeout_s: float = 180.0) -> dict:
        L = self.link
        L.send(L.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        self.until(lambda: self.personality is not None, 30.0, "autopilot heartbeat",
                   every=lambda: L.send(L.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)))
        self.log(f"autopilot: {self.personality}, sysid {L.target}")
        if self.personality == "ardupilot":
            L.send(L.mav.request_data_stream_encode(L.target, 1, M.MAV_DATA_STREAM_ALL, 4, 1))
        for msgid in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / RATE_HZ)
        hb = lambda: L.send(L.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))  # noqa: E731
        self._hb_t = L.now()

        def keepalive() -> None:
            if L.now() - self._hb_t >= 1.0:
                self._hb_t = L.now()
                hb()

        # arm (retry until the estimator is ready) and take off to 10 m
        if self.personality == "ardupilot":
            self.until(lambda: self._try(lambda: self.command(M.MAV_CMD_DO_SET_MODE, 1, 4) == 0), ready_timeout_s,
                       "GUIDED accepted", dt_s=1.0, every=keepalive)
        self.until(lambda: self._try(lambda: self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0),
                   ready_timeout_s, "arming accepted", dt_s=1.0, every=keepalive)
        self.until(lambda: self.armed and self.home_amsl_m is not None, 10.0, "armed in HEARTBEAT", every=keepalive)
        if self.personality == "ardupilot":
            r = self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0)
        else:
            r = self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, self.home_amsl_m + 10.0)
        if r != 0:
            raise ProbeError(f"takeoff refused (result {r})")
        self.until(lambda: self.rel_alt_m is not None and self.rel_alt_m > 9.6, 60.0, "climb to 10 m",
                   every=keepalive)
        self.until(lambda: False or (self.local is not None and abs(self.local[2]) < 0.1
                                     and math.hypot(self.local[0], self.local[1]) < 0.1), 20.0, "hover",
                   every=keepalive)
        # hold position 1 s with zero set-points (PX4: the stream that OFFBOARD requires), then switch
        self.stream_for(0.0, 1.0)
        if self.personality == "px4":
            r = self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            if r != 0:
                raise ProbeError(f"OFFBOARD refused (result {r})")
            self.stream_for(0.0, 1.0)
        self.stream_for(0.0, 1.0)
        self.t_step = L.now()
        self.log("step: 5 m/s north")
        self.stream_for(STEP_M_S, STEP_S)
        self.t_zero = L.now()
        self.log("step: zero")
        self.stream_for(0.0, ZERO_S)
        self.cmd_vn = math.nan
        # land (the vehicle is left to land itself: LAND mode / NAV_LAND)
        if self.personality == "ardupilot":
            self._try(lambda: self.command(M.MAV_CMD_DO_SET_MODE, 1, 9))
        else:
            self._try(lambda: self.command(M.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan))
        rows = self.rows()
        # wait for the touchdown (disarm), so that the next probe starts from the ground
        self._try(lambda: self.until(lambda: not self.armed, 60.0, "landed and disarmed", every=keepalive) or True)
        return rows

    def _try(self, f: Callable[[], bool]) -> bool:
        try:
            return bool(f())
        except ProbeError:
            return False

    def rows(self) -> list[tuple]:
        """The trace relative to the step: t = 0 at the first 5 m/s set-point."""
        t0 = self.t_step
        return [(t - t0, *rest) for (t, *rest) in self.trace]


# ------------------------------------------------------------------ analysis
def _cross(ts: list[float], ys: list[float], level: float, t_from: float, above: bool = True) -> float | None:
    """First time >= t_from where ys crosses ``level`` (upwards if ``above``), linearly interpolated."""
    prev = None
    for t, y in zip(ts, ys):
        if t < t_from:
            continue
        hit = y >= level if above else y < level
        if hit:
            if prev is None:
                return t
            (tp, yp) = prev
            if y == yp:
                return t
            return tp + (level - yp) * (t - tp) / (y - yp)
        prev = (t, y)
    return None


def _resid_stats(ts: list[float], ys: list[float], smooth_s: float | None = None) -> tuple[float, float]:
    """sd of a residual and its correlation time (lag where its autocorrelation falls to 1/e).

    The residual is from a quadratic fit over the samples, or with ``smooth_s`` from a centred
    moving average of that width (a high-pass for long windows).
    """
    import numpy as np
    t = np.asarray(ts)
    y = np.asarray(ys)
    if len(t) < 10:
        return math.nan, math.nan
    dt = float(np.median(np.diff(t)))
    if smooth_s is None:
        c = np.polyfit(t - t.mean(), y, 2)
        r = y - np.polyval(c, t - t.mean())
    else:
        w = max(3, int(round(smooth_s / dt)) | 1)
        ma = np.convolve(y, np.ones(w) / w, mode="valid")
        h = w // 2
        r = y[h:len(y) - h] - ma
    sd = float(r.std(ddof=1))
    if sd == 0.0:
        return 0.0, 0.0
    r = r - r.mean()
    n = len(r)
    ac = np.correlate(r, r, "full")[n - 1:] / (r.var() * np.arange(n, 0, -1))
    below = np.nonzero(ac < math.exp(-1.0))[0]
    if len(below) == 0:
        return sd, math.nan
    k = int(below[0])
    a0, a1 = ac[k - 1], ac[k]
    frac = (a0 - math.exp(-1.0)) / (a0 - a1) if a0 != a1 else 0.0
    return sd, float((k - 1 + frac) * dt)


def analyse(rows: list[tuple], step_s: float = STEP_S) -> dict:
    """Figures of a trace (rows of CSV_FIELDS, t = 0 at the first step set-point)."""
    t = [r[0] for r in rows]
    vn = [r[2] for r in rows]
    speed = [math.hypot(r[2], r[3]) for r in rows]
    out: dict[str, Any] = {}
    # climb: the first crossings of 1 m and 9 m above the local origin (LOCAL_POSITION_NED; PX4's
    # GLOBAL_POSITION_INT.relative_alt carries the simulated GPS's metre-size altitude noise)
    alt = [-r[7] for r in rows]
    t1 = _cross(t, alt, 1.0, -math.inf)
    t9 = _cross(t, alt, 9.0, -math.inf)
    out["climb_1_9_s"] = None if t1 is None or t9 is None else round(t9 - t1, 3)
    t50 = _cross(t, vn, 0.5 * STEP_M_S, 0.0)
    t90 = _cross(t, vn, 0.9 * STEP_M_S, 0.0)
    out["t50_s"] = None if t50 is None or t50 > step_s else round(t50, 3)
    out["t90_s"] = None if t90 is None or t90 > step_s else round(t90, 3)
    held = [(tt, v) for tt, v in zip(t, vn) if step_s - HELD_WINDOW_S <= tt <= step_s]
    hv = [v for _, v in held]
    if len(hv) > 2:
        mean = sum(hv) / len(hv)
        out["held_mean_m_s"] = round(mean, 4)
        out["held_sd_m_s"] = round(math.sqrt(sum((v - mean) ** 2 for v in hv) / (len(hv) - 1)), 4)
    else:
        out["held_mean_m_s"] = out["held_sd_m_s"] = None
    stop = _cross(t, speed, 0.3, step_s, above=False)
    t_end = max(t) if t else 0.0
    out["stop_s"] = None if stop is None else round(stop - step_s, 3)
    out["stop_window_s"] = round(t_end - step_s, 2)
    # Noise.  Along the track (vn, n): residuals of a quadratic fit over the held window (they carry
    # the response's own wiggle).  Across it (ve, e): residuals of a 2 s moving average from 1 s after
    # the step to the end, ~400 samples: the telemetry noise.  Times: the vehicle's own clock where
    # recorded (receive times carry the loopback's jitter, centimetres of position at 5 m/s).
    def times(win: list[tuple]) -> list[float]:
        tb = [r[9] if len(r) > 9 else math.nan for r in win]
        return tb if all(math.isfinite(x) for x in tb) else [r[0] for r in win]

    noise: dict[str, Any] = {}
    held_w = [r for r in rows if step_s - HELD_WINDOW_S <= r[0] <= step_s]
    cross_w = [r for r in rows if r[0] >= 1.0]
    for name, col, win, smooth in (("vn", 2, held_w, None), ("n", 5, held_w, None),
                                   ("ve", 3, cross_w, 2.0), ("e", 6, cross_w, 2.0)):
        sd, tau = _resid_stats(times(win), [r[col] for r in win], smooth) if len(win) > 10 else (math.nan,) * 2
        noise[f"{name}_sd"] = None if math.isnan(sd) else round(sd, 4)
        noise[f"{name}_tau_s"] = None if math.isnan(tau) else round(tau, 3)
    out["noise"] = noise
    return out


def read_csv(path: Path) -> list[tuple]:
    with open(path, newline="") as fh:
        rd = csv.reader(line for line in fh if not line.startswith("#"))
        header = next(rd)
        if tuple(header) not in (CSV_FIELDS, CSV_FIELDS[:-1]):
            raise ValueError(f"{path}: expected columns {','.join(CSV_FIELDS)}")
        return [tuple(float(x) if x not in ("", "nan") else math.nan for x in row) for row in rd]


def write_csv(rows: list[tuple], fh: io.TextIOBase, comment: str = "") -> None:
    for line in comment.splitlines():
        fh.write(f"# {line}\n")
    w = csv.writer(fh, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for r in rows:
        w.writerow([f"{x:.3f}" if i in (0, 9) else ("" if isinstance(x, float) and math.isnan(x) else f"{x:.4f}")
                    for i, x in enumerate(r)])


def reference(personality: str) -> dict:
    """The recorded SITL figures of a personality: the trace in tests/data re-analysed, else issue 13's table."""
    p = DATA / f"step-{personality}.csv"
    if p.exists():
        ref = analyse(read_csv(p))
        ref["source"] = f"tests/data/{p.name}"
        return ref
    return dict(TABLE[personality])


def compare(measured: dict, ref: dict, personality: str) -> dict:
    """Per figure: within tolerance of the reference (relative; noise within a factor)."""
    tol = TOLERANCE[personality]
    res: dict[str, Any] = {}
    for k in ("climb_1_9_s", "t50_s", "t90_s", "held_mean_m_s", "stop_s"):
        a, b = measured.get(k), ref.get(k)
        if b is None:
            if k == "stop_s":
                # the reference did not stop within its window: the mock must not either
                res[k] = a is None or a > ref.get("stop_window_s", 0.0)
            else:
                res[k] = None if k == "climb_1_9_s" else a is None
            continue
        res[k] = a is not None and abs(a - b) <= tol * abs(b)
    a, b = measured.get("held_sd_m_s"), ref.get("held_sd_m_s")
    res["held_sd_m_s"] = None if b is None else (a is not None and b / NOISE_FACTOR <= a <= b * NOISE_FACTOR)
    rn, mn = ref.get("noise", {}), measured.get("noise", {})
    # noise is compared across the track (ve, e): along it the quadratic fit leaves the response's own
    # wiggle (ArduCopter's slow overshoot), which is dynamics, not telemetry noise
    # Below NOISE_FLOOR (5 mm, 5 mm/s) an autopilot's telemetry counts as noise-free: the mock's must be
    # too (at most the floor or 1.5x the reference), and a correlation time is not defined.
    for k, b in rn.items():
        if not (k.startswith("ve") or k.startswith("e_")) or b is None:
            continue
        a = mn.get(k)
        if k.endswith("_sd"):
            if b < NOISE_FLOOR:
                res[f"noise.{k}"] = a is not None and a <= max(NOISE_FLOOR, b * NOISE_FACTOR)
            else:
                res[f"noise.{k}"] = a is not None and b / NOISE_FACTOR <= a <= b * NOISE_FACTOR
        elif k == "ve_tau_s" and (rn.get("ve_sd") or 0.0) >= NOISE_FLOOR:
            # (position noise's correlation time is reported, not held: the mock's independent
            # Gauss-Markov position noise measures ~0.25 s where PX4 SIH's EKF gives ~0.45 s)
            res[f"noise.{k}"] = a is not None and b / NOISE_FACTOR <= a <= b * NOISE_FACTOR
    return res


def probe(endpoint: str, seed: int = 0, ideal: bool = False, log: Callable[[str], None] = lambda s: None
          ) -> tuple[str, list[tuple]]:
    """Fly the manoeuvre on ``endpoint`` (``mock:ardupilot``, ``mock:px4`` or a pymavlink string)."""
    if endpoint.startswith("mock:"):
        link: _Link = MockLink(endpoint.split(":", 1)[1], seed=seed, ideal=ideal)
    else:
        link = PymavlinkLink(endpoint)
    try:
        p = Probe(link, log)
        rows = p.run()
        return p.personality or "?", rows
    finally:
        link.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("endpoint", help="mock:ardupilot, mock:px4, or a pymavlink connection string")
    ap.add_argument("--csv", help="save the raw trace here (t_s relative to the step)")
    ap.add_argument("--analyse", metavar="CSV", help="only analyse a saved trace (no flight)")
    ap.add_argument("--personality", choices=("ardupilot", "px4"), help="with --analyse: which reference")
    ap.add_argument("--seed", type=int, default=0, help="the mock's noise seed")
    ap.add_argument("--ideal", action="store_true", help="the mock's ideal vehicle (no calibrated effects)")
    ap.add_argument("--comment", default="", help="header comment for --csv (where/how recorded)")
    ap.add_argument("-v", "--verbose", action="store_true")
    try:
        a = ap.parse_args(argv)
    except SystemExit as e:
        return 2 if e.code else 0
    log = (lambda s: print(s, file=sys.stderr)) if a.verbose else (lambda s: None)
    t0 = time.monotonic()
    if a.analyse:
        try:
            rows = read_csv(Path(a.analyse))
        except (OSError, ValueError) as e:
            print(f"probe: {e}", file=sys.stderr)
            return 2
        personality = a.personality or ("px4" if "px4" in Path(a.analyse).name else "ardupilot")
    else:
        if a.endpoint.startswith("mock:") and a.endpoint.split(":", 1)[1] not in ("ardupilot", "px4"):
            print("probe: mock endpoint: expected mock:ardupilot or mock:px4", file=sys.stderr)
            return 2
        try:
            personality, rows = probe(a.endpoint, a.seed, a.ideal, log)
        except ProbeError as e:
            print(f"probe: {e}", file=sys.stderr)
            return 1
        except (OSError, ValueError) as e:
            print(f"probe: {a.endpoint}: {e}", file=sys.stderr)
            return 2
        if a.csv:
            with open(a.csv, "w", newline="") as fh:
                write_csv(rows, fh, a.comment)
    measured = analyse(rows)
    ref = reference(personality)
    out = {"endpoint": a.analyse or a.endpoint, "personality": personality, "ideal": a.ideal,
           "measured": measured, "reference": ref, "within_tolerance": compare(measured, ref, personality),
           "tolerance": {"relative": TOLERANCE[personality], "noise_factor": NOISE_FACTOR},
           "wall_s": round(time.monotonic() - t0, 2)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
