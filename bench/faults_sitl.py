"""Faults on the real autopilots: each fault injected into a real SITL formation; prints JSON.

    python bench/faults_sitl.py [--autopilot ardupilot px4] [--faults NAME ...] [--draws 2] [--seed 1]
                                [--duration 60] [--speedup 2] [--netns NAME] [--out DIR]
                                [--arducopter PATH] [--px4 PATH] [--stand-in]

Per autopilot and fault, ``--draws`` flights of the autopilot's config (configs/ardupilot-sitl.yaml,
configs/px4-sitl.yaml: three vehicles, bench/sitl.py's take-off spots drawn from ``--seed``), one SITL
instance per vehicle (a free slot of bench/sitl.py's), ``mavswarm fly`` on them, and the fault injected at a
random instant of the phase it belongs to (uniform in 5..20 s of the formation, which leaves it 40 s to recover;
0.5..3 s after the leader armed for the take-off; 1..8 s into the assembly):

=================  ====================================================================================
wind-3/6/9         ArduCopter only (PX4's SIH has no wind model): SIM_WIND_SPD 3/6/9 m/s from a random
                   SIM_WIND_DIR, the same at every height (SIM_WIND_T 1), from boot
gusty              ArduCopter: 6 m/s with SIM_WIND_TURB 2
reboot             a follower gets MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (forced while armed: ArduCopter's
                   magic 20190226) from a second MAVLink client; the bridge flies with ``on_reboot: rejoin``;
                   SITL re-executes itself and drops its TCP clients: the bridge's TCP transport reconnects
gps-glitch         a follower's GPS jumps 10 m north for 10 s: ArduCopter SIM_GPS1_GLTCH_X (degrees of
                   latitude, libraries/SITL/SIM_GPS.cpp); PX4 SYS_FAILURE_EN 1 at boot and
                   MAV_CMD_INJECT_FAILURE (GPS, "wrong") for 10 s
telemetry-2s/10s   everything between the bridge and one follower dropped for 2 s / 10 s, at a proxy on
                   the bridge's transport (TCP for ArduCopter, UDP for PX4)
burst-loss         the neighbour links (the bridge's delay shim, a trace): every message on every link
                   delayed 5 s and dropped as late (policy drop_late) for 3 s
delay-spike        the same links: 1.5 s delays (3.3 x the certified 454 ms) for 3 s, delivered late
gcs-takeover       a second MAVLink client switches a follower to LOITER (ArduCopter) / AUTO.LOITER (PX4)
sigterm-takeoff,   SIGTERM to ``mavswarm fly`` during the take-off / the assembly / the formation
sigterm-assembly,
sigterm-formation
=================  ====================================================================================

Each row: the fault, when (phase and the bridge's time from the engagement), the expected outcome and the
observed one, whether they agree, the minimum separation after the fault (from ticks.csv), the time to
recover (from the fault's end until every follower is back within the settle band, or until every vehicle
holds when the outcome is a hold), every vehicle's mode at the end (a second MAVLink client), and whether
``flight.tlog``, ``ticks.csv`` and ``summary.json`` are complete and readable. The JSON is rewritten to
``--out``/faults-sitl.json after every row; ``--rejudge JSON`` judges a campaign's rows again from their run
directories, ``--table JSON[,JSON]`` prints them as docs/reliability.md's table. The row logic
(:func:`judge`, :func:`records_complete`, :func:`recovery_s`) reads only the run directory and is tested
without SITL (tests/test_bench_faults_sitl.py); ``--stand-in`` flies the in-memory mock instead (the logic
end to end, no binaries).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import wind_sitl  # noqa: E402

#: the delay the formation is certified for with the vehicle's response (docs/reliability.md: "constant 0.3 s delay |
#: converges (certified bound 454 ms)"); the paper's own requirement is 18.2 ms
CERTIFIED_DELAY_S = 0.454
#: ArduCopter SITL (ANGLE_MAX 30 deg) flies at most ~10.4-10.7 m/s through the air (tests/data/wind-arducopter-
#: formation-6-headwind.csv); with 9.3 m/s needed it converged, the followers' headroom to close up ~1 m/s: above
#: this airspeed at the formation's velocity a wind row expects a safe end, not convergence
AIRSPEED_FEASIBLE_M_S = 9.5
#: modes a vehicle may end in: it holds (BRAKE / LOITER / PX4's AUTO.LOITER), lands, or hovers in GUIDED
#: (ArduCopter stops on its own once set-points end: GUID_TIMEOUT 3 s)
HOLDING = {"ardupilot": {"BRAKE", "LOITER", "LAND", "GUIDED", "POSHOLD"},
           "px4": {"AUTO.LOITER", "AUTO.LAND", "AUTO.RTL", "POSCTL"}}
ARDUPILOT_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
                   16: "POSHOLD", 17: "BRAKE"}
PX4_MODES = {(4, 3): "AUTO.LOITER", (4, 6): "AUTO.LAND", (4, 5): "AUTO.RTL", (4, 2): "AUTO.TAKEOFF",
             (6, 0): "OFFBOARD", (3, 0): "POSCTL", (2, 0): "ALTCTL"}


@dataclass(frozen=True)
class Fault:
    """One fault of the campaign: how it is set up and injected, and what the run must do."""

    name: str
    autopilots: tuple = ("ardupilot", "px4")
    phase: str = "formation"  # formation | take-off | assembly | boot
    length_s: float = 0.0  # how long the fault lasts (0: an event)
    expected: str = "converged"  # converged | aborted: WORDS | holds (SIGTERM)
    expect_events: tuple = ()  # words one of the summary's events must contain
    boot_params: dict = field(default_factory=dict)  # per autopilot: ArduCopter defaults / PX4 params at boot
    bridge: tuple = ()  # --bridge KEY=VALUE
    shim: dict | None = None  # a shim: section (the neighbour links)
    note: str = ""

    def expect(self, autopilot: str) -> str:
        """The expected outcome on ``autopilot`` (``expected`` may be one per autopilot)."""
        return self.expected[autopilot] if isinstance(self.expected, dict) else self.expected

    def events_for(self, autopilot: str) -> tuple:
        return self.expect_events[autopilot] if isinstance(self.expect_events, dict) else self.expect_events


def wind_fault(name: str, speed: float, turb: float) -> Fault:
    return Fault(name, ("ardupilot",), "boot", 0.0, "converged",
                 boot_params={"ardupilot": {"SIM_WIND_T": 1, "SIM_WIND_SPD": speed, "SIM_WIND_TURB": turb}},
                 note="direction drawn per flight; PX4 SIH has no wind model")


FAULTS = {f.name: f for f in [
    wind_fault("wind-3", 3.0, 0.0), wind_fault("wind-6", 6.0, 0.0), wind_fault("wind-9", 9.0, 0.0),
    wind_fault("gusty", 6.0, 2.0),
    Fault("reboot", expected={"ardupilot": "converged", "px4": "converged"},
          expect_events={"ardupilot": ("rebooted mid-flight", "rejoined its slot"), "px4": ()},
          bridge=("on_reboot=rejoin", "rejoin_timeout_s=150"),
          note="others hold; the follower re-arms (ArduCopter ~40 s), takes off, rejoins; else aborted within "
               "rejoin_timeout_s 150 s. ArduCopter SITL re-executes itself on a reboot and drops its TCP clients: "
               "the bridge's TCP transport connects again by itself (mavswarm.vehicle.TcpTransport; until "
               "2026-12-25 this row went through a proxy that did). PX4 refuses the reboot while armed "
               "(Commander: param1 1 only when disarmed): the formation flies on"),
    Fault("gps-glitch", length_s=10.0, expected={"ardupilot": "aborted: position jump", "px4": "converged"},
          expect_events={"ardupilot": ("jump",), "px4": ()}, boot_params={"px4": {"SYS_FAILURE_EN": 1}},
          note="ArduCopter: on_position_jump: abort (the default): the jumped follower and its users hold 2 s, then "
               "all hold. PX4 752ecd3d implements GPS failure injection only in simulator_mavlink, not in SIH's "
               "sensor_gps_sim: the injection is acknowledged and nothing happens"),
    Fault("telemetry-2s", length_s=2.0, expected="converged", expect_events=("no telemetry",),
          note="lost link after 1 s: the others get zero set-points; telemetry back: resumes"),
    Fault("telemetry-10s", length_s=10.0, expected="aborted: lost link", expect_events=("no telemetry",),
          note="lost_link_abort_s 5 s: all hold; the cut vehicle stops on its own (GUID_TIMEOUT / OFFBOARD loss)"),
    Fault("burst-loss", length_s=3.0, expected="converged",
          expect_events=("s old (> 1 s): holding its velocity", "information fresh again"),
          shim={"mode": "trace", "policy": "drop_late"},
          note="every follower's neighbour information stale > stale_info_s 1 s: they hold their velocity, resume"),
    Fault("delay-spike", length_s=3.0, expected="converged",
          expect_events=("s old (> 1 s): holding its velocity", "information fresh again"),
          shim={"mode": "trace", "policy": "deliver_late"},
          note=f"1.5 s delays on every neighbour link for 3 s: {1.5 / CERTIFIED_DELAY_S:.1f} x the certified "
               f"{CERTIFIED_DELAY_S * 1e3:.0f} ms, beyond stale_info_s 1 s: the followers hold their velocity, resume"),
    Fault("gcs-takeover", expected="aborted: left", expect_events=("left",),
          note="the mode guard: all hold; the taken vehicle stays the ground station's"),
    Fault("sigterm-takeoff", phase="take-off", expected="holds"),
    Fault("sigterm-assembly", phase="assembly", expected="holds"),
    Fault("sigterm-formation", expected="holds"),
]}


# ---------------------------------------------------------------------------- reading a run
def read_ticks(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def engage_time_s(ticks: list[dict]) -> float | None:
    """The bridge's time of the first formation tick (None: never engaged)."""
    return next((float(r["t_s"]) for r in ticks if r["phase"] == "formation"), None)


def records_complete(run: Path) -> tuple[bool, str]:
    """Are ``flight.tlog``, ``ticks.csv`` and ``summary.json`` there, complete and readable? ('' or why not)."""
    why = []
    try:
        s = json.loads((run / "summary.json").read_text())
        if "outcome" not in s or "events" not in s:
            why.append("summary.json lacks outcome/events")
    except (OSError, ValueError) as exc:
        why.append(f"summary.json: {exc.__class__.__name__}")
    try:
        with open(run / "ticks.csv", newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows:
            why.append("ticks.csv empty")
        elif any(len(r) != len(rows[0]) for r in rows[1:]):
            why.append("ticks.csv has a truncated row")
    except OSError as exc:
        why.append(f"ticks.csv: {exc.__class__.__name__}")
    why += _tlog_problems(run / "flight.tlog")
    return not why, "; ".join(why)


def _tlog_problems(path: Path) -> list[str]:
    """A .tlog is 8-byte big-endian µs stamps, each before one MAVLink frame: parse it all."""
    try:
        from pymavlink import mavutil

        m = mavutil.mavlink_connection(str(path), notimestamps=False)
        n = 0
        while m.recv_msg() is not None:
            n += 1
        m.close()
    except Exception as exc:  # noqa: BLE001 - the row says what went wrong
        return [f"flight.tlog: {exc.__class__.__name__}: {exc}"]
    return [] if n > 0 else ["flight.tlog: no packets"]


def min_separation_after(ticks: list[dict], t_s: float | None) -> float | None:
    """The smallest logged separation from the fault on (from half a second before: the last tick before it)."""
    vals = [float(r["min_separation_m"]) for r in ticks
            if r.get("min_separation_m") and (t_s is None or float(r["t_s"]) >= t_s - 0.5)]
    vals = [v for v in vals if math.isfinite(v)]
    return min(vals) if vals else None


def recovery_s(ticks: list[dict], t_end_s: float, tol_m: float, tol_m_s: float, window_s: float = 0.0
               ) -> float | None:
    """Seconds from ``t_end_s`` (the fault's end) until every follower's spacing and velocity errors are inside
    the settle band and stay there to the end of the formation; None when they never do. ``window_s`` > 0: each
    error judged by its mean over the last ``window_s``, as the bridge's settle rule does (settle_window_s)."""
    f = [r for r in ticks if r["phase"] == "formation" and float(r["t_s"]) >= t_end_s]
    if not f:
        return None
    names = sorted({k[:-5] for k in f[0] if k.endswith("_dx_m")})
    t = np.array([float(r["t_s"]) for r in f])
    d = np.array([[abs(float(r[f"{n}_{k}"])) for n in names for k in ("dx_m", "dy_m")] for r in f])
    z = np.array([[abs(float(r[f"{n}_{k}"])) for n in names for k in ("zx_m_s", "zy_m_s")] for r in f])
    if window_s > 0.0:
        d = np.abs(_moving_mean(t, np.array([[float(r[f"{n}_{k}"]) for n in names for k in ("dx_m", "dy_m")]
                                             for r in f]), window_s))
        z = np.abs(_moving_mean(t, np.array([[float(r[f"{n}_{k}"]) for n in names for k in ("zx_m_s", "zy_m_s")]
                                             for r in f]), window_s))
    bad = (d.max(axis=1) > tol_m) | (z.max(axis=1) > tol_m_s)
    if bad[-1]:
        return None
    k = np.flatnonzero(bad)
    t_ok = t[k[-1] + 1] if k.size else t[0]
    return max(0.0, float(t_ok) - t_end_s)


def _moving_mean(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Each row's mean over the rows of the last ``window_s`` (causal)."""
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i = np.arange(len(t))
    j = np.searchsorted(t, t - window_s, side="right")
    return (c[i + 1] - c[j]) / (i + 1 - j)[:, None]


def settle_window_s(run: Path) -> float:
    """The flight's ``bridge.settle_window_s`` (its draw's config.yaml, two levels up), else 1 s (the default)."""
    cfg = run.parent.parent / "config.yaml"
    try:
        from mavswarm.config import load_scenario

        return float(load_scenario(cfg).bridge.settle_window_s) if cfg.exists() else 1.0
    except Exception:  # noqa: BLE001 - a config that no longer loads: the default
        return 1.0


def hold_time_s(summary: dict, t_s: float | None) -> float | None:
    """Seconds from ``t_s`` to the bridge's ``hold:`` event (every vehicle commanded to hold)."""
    ev = next((e["t_s"] for e in summary.get("events", []) if str(e["event"]).startswith("hold")
               and (t_s is None or e["t_s"] >= t_s - 1.0)), None)
    return None if ev is None or t_s is None else max(0.0, ev - t_s)


def judge(fault: Fault, autopilot: str, run: Path | None, injected: dict, final_modes: dict | None) -> dict:
    """The row's verdict from the run directory: observed outcome, as expected?, min separation after the
    fault, time to recover, records complete. ``injected``: ``t_s`` (bridge time of the fault; None: from
    boot), ``length_s``; ``final_modes``: each vehicle's mode after the flight (None: not read)."""
    expected = fault.expect(autopilot)
    need = injected.get("airspeed_needed_m_s")
    if need is not None and need > AIRSPEED_FEASIBLE_M_S:
        expected = "safe end"  # the formation's velocity is out of the airframe's reach: no guard, holding at the end
    row = {"fault": fault.name, "expected": expected, "note": fault.note}
    if run is None or not (run / "summary.json").exists():
        row.update(observed="no records", as_expected=False, records_complete=False,
                   records_problems="no run directory")
        return row
    ok, why = records_complete(run)
    s = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    ticks = read_ticks(run / "ticks.csv") if (run / "ticks.csv").exists() else []
    t_f = injected.get("t_s")
    t_end = None if t_f is None else t_f + injected.get("length_s", 0.0)
    eng = engage_time_s(ticks)
    observed = str(s.get("outcome", "?"))
    events = [str(e["event"]) for e in s.get("events", [])]
    row.update(observed=observed, records_complete=ok, records_problems=why,
               when={"phase": injected.get("phase", fault.phase),
                     "t_from_engagement_s": None if (t_f is None or eng is None) else round(t_f - eng, 2)},
               min_separation_after_m=min_separation_after(ticks, t_f), guard_m=injected.get("guard_m"),
               events=[e for e in events if _relevant(e)][:12])
    holding = HOLDING[autopilot]
    row["final_modes"] = final_modes
    all_hold = final_modes is not None and all(m in holding for m in final_modes.values())
    if expected == "holds":
        stopped = "interrupted" in observed  # the bridge's outcome when SIGTERM / SIGINT stopped it
        row["as_expected"] = bool(all_hold and ok and stopped)
        row["observed"] = f"{observed}; ends in {', '.join(sorted(set((final_modes or {}).values())))}"
        row["stopped_by_signal"] = stopped
        row["recover_s"] = hold_time_s(s, t_f)
    elif expected == "converged":
        row["as_expected"] = observed == "converged" and all(any(w in e for e in events)
                                                             for w in fault.events_for(autopilot))
        tol = (s.get("settle_tolerance_m") or 0.2, s.get("settle_tolerance_m_s") or 0.1)
        row["recover_s"] = (s.get("settling_time_s") if t_end is None
                            else recovery_s(ticks, t_end, *tol, window_s=settle_window_s(run)))
    elif expected == "safe end":
        row["as_expected"] = observed in ("converged", "not converged") and (final_modes is None or all_hold)
        row["recover_s"] = s.get("settling_time_s")
    else:
        words = expected.split(":", 1)[1].strip()
        row["as_expected"] = (observed.startswith("aborted") and words in observed
                              and (final_modes is None or all_hold))
        row["recover_s"] = hold_time_s(s, t_f)
    guard = injected.get("guard_m")
    sep = row["min_separation_after_m"]
    row["separation_breached"] = bool(guard is not None and sep is not None and sep < guard)
    return row


def _relevant(event: str) -> bool:
    return any(w in event for w in ("telemetry", "jump", "GPS", "reboot", "rejoin", "left", "hold", "stale",
                                    "stop", "abort", "converged", "engaged", "interrupted", "resumed", "mode"))


# ---------------------------------------------------------------------------- a second MAVLink client
class Monitor:
    """A second MAVLink client of one SITL instance (a ground station's link: ArduCopter's SERIAL1, PX4's
    GCS port 18570 + i), read by a thread: the vehicle's mode, armed state and height; it sends commands."""

    def __init__(self, autopilot: str, connection: str):
        from pymavlink import mavutil

        self.autopilot = autopilot
        self.ml = mavutil.mavlink
        self.m = mavutil.mavlink_connection(connection, source_system=245, source_component=190,
                                            autoreconnect=True)
        self.mode = "?"
        self.armed = False
        self.alt_m = math.nan
        self.acks: dict[int, int] = {}
        self.target = None
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        last_hb = 0.0
        while not self._stop:
            now = time.monotonic()
            if now - last_hb > 1.0:
                try:
                    self.m.mav.heartbeat_send(6, 8, 0, 0, 0)
                except OSError:
                    pass
                last_hb = now
            try:
                msg = self.m.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError):
                continue
            if msg is None:
                continue
            t = msg.get_type()
            if t == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != 6:
                self.target = msg.get_srcSystem()
                self.armed = bool(msg.base_mode & self.ml.MAV_MODE_FLAG_SAFETY_ARMED)
                self.mode = mode_name(self.autopilot, msg.custom_mode)
            elif t == "GLOBAL_POSITION_INT":
                self.alt_m = msg.relative_alt / 1000.0
            elif t == "COMMAND_ACK":
                self.acks[msg.command] = msg.result

    def wait_target(self, timeout_s: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.target is None and time.monotonic() < deadline:
            time.sleep(0.1)
        return self.target is not None

    def command(self, cmd: int, *p: float) -> None:
        p = list(p) + [0.0] * (7 - len(p))
        self.m.mav.command_long_send(self.target or 1, 1, cmd, 0, *p)

    def set_param(self, name: str, value: float) -> None:
        for _ in range(3):  # unacknowledged: sent thrice (the reader thread owns the replies)
            self.m.mav.param_set_send(self.target or 1, 1, name.encode(), float(value),
                                      self.ml.MAV_PARAM_TYPE_REAL32)

    def set_mode(self, name: str) -> None:
        if self.autopilot == "ardupilot":
            num = next(k for k, v in ARDUPILOT_MODES.items() if v == name)
            self.command(self.ml.MAV_CMD_DO_SET_MODE, 1, num)
        else:
            main, sub = next(k for k, v in PX4_MODES.items() if v == name)
            self.command(self.ml.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (1 = reboot the autopilot); ArduPilot refuses while armed unless
        forced (COMMAND_INT y = 20190226, libraries/GCS_MAVLink/GCS_Common.cpp)."""
        cmd = self.ml.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
        if self.autopilot == "ardupilot":
            self.m.mav.command_int_send(self.target or 1, 1, 0, cmd, 0, 0, 1, 0, 0, 0, 0, 20190226, 0)
        else:
            self.command(cmd, 1)

    def close(self) -> None:
        self._stop = True
        self._t.join(2.0)
        self.m.close()


def mode_name(autopilot: str, custom_mode: int) -> str:
    if autopilot == "ardupilot":
        return ARDUPILOT_MODES.get(custom_mode, str(custom_mode))
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return PX4_MODES.get((main, sub), PX4_MODES.get((main, 0), f"{main}.{sub}"))


def monitor_connection(autopilot: str, inst) -> str:
    if autopilot == "ardupilot":
        return f"tcp:127.0.0.1:{inst.port + 2}"  # SERIAL1 (SERIAL0 at the base port, SERIAL1 at + 2)
    return f"udpout:127.0.0.1:{18570 + inst.number}"


# ---------------------------------------------------------------------------- cutting a vehicle's link
class Cut:
    """A proxy on the bridge's transport to one vehicle that can drop everything both ways for a while."""

    def __init__(self):
        self.until = 0.0
        self.dropped_bytes = 0
        self._stop = False

    def cut(self, seconds: float) -> None:
        self.until = time.monotonic() + seconds

    def _pass(self, data: bytes) -> bool:
        if time.monotonic() < self.until:
            self.dropped_bytes += len(data)
            return False
        return True

    def close(self) -> None:
        self._stop = True


class TcpCut(Cut):
    """ArduCopter: the bridge connects to ``listen_port``; each connection is forwarded to ``target_port``. The
    vehicle's side is reconnected when it drops (SITL re-executes itself on a reboot and closes its sockets),
    the bridge's side kept: the link survives the autopilot's reboot as a telemetry radio's does."""

    def __init__(self, listen_port: int, target_port: int):
        super().__init__()
        self.srv = socket.create_server(("127.0.0.1", listen_port))
        self.srv.settimeout(0.5)
        self.target_port = target_port
        self.reconnects = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _vehicle(self, timeout_s: float = 120.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self._stop:
            try:
                return socket.create_connection(("127.0.0.1", self.target_port), timeout=2.0)
            except OSError:
                time.sleep(0.5)
        return None

    def _serve(self) -> None:
        while not self._stop:
            try:
                a, _ = self.srv.accept()
            except OSError:
                continue
            b = self._vehicle()
            while b is not None and not self._stop:
                gone = self._pump(a, b)
                b.close()
                if gone is a:
                    break
                self.reconnects += 1
                b = self._vehicle()
            a.close()

    def _pump(self, a, b):
        """Forward both ways until one side closes; that side."""
        import select

        peer = {a: b, b: a}
        while not self._stop:
            r, _, _ = select.select([a, b], [], [], 0.5)
            for s in r:
                try:
                    d = s.recv(65536)
                except OSError:
                    d = b""
                if not d:
                    return s
                if self._pass(d):
                    try:
                        peer[s].sendall(d)
                    except OSError:
                        return peer[s]
        return None

    def close(self) -> None:
        super().close()
        self.srv.close()


class UdpCut(Cut):
    """PX4: takes the vehicle's API datagrams on ``vehicle_port`` (14540 + i) and hands them to the bridge's
    ``udpin`` at ``bridge_port``; the bridge's replies go back to the vehicle."""

    def __init__(self, vehicle_port: int, bridge_port: int):
        super().__init__()
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", vehicle_port))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.bridge = ("127.0.0.1", bridge_port)
        self.vehicle = None
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        import select

        while not self._stop:
            r, _, _ = select.select([self.a, self.b], [], [], 0.5)
            for s in r:
                try:
                    d, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if s is self.a:
                    self.vehicle = addr
                    if self._pass(d):
                        self.b.sendto(d, self.bridge)
                elif self.vehicle is not None and self._pass(d):
                    self.a.sendto(d, self.vehicle)

    def close(self) -> None:
        super().close()
        self.a.close()
        self.b.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------- the neighbour links' trace
def shim_trace(path: Path, start_s: float, length_s: float, delay_s: float, total_s: float = 400.0) -> Path:
    """A delay trace for the bridge's shim: 1 ms everywhere, ``delay_s`` from ``start_s`` for ``length_s``
    (trace time: from the first neighbour message, i.e. the first tick of the assembly)."""
    rows = [(0.0, 0.001), (start_s, delay_s), (start_s + length_s, 0.001), (total_s, 0.001)]
    path.write_text("t_s,delay_s\n" + "".join(f"{t:.3f},{d:.4f}\n" for t, d in rows))
    return path


# ---------------------------------------------------------------------------- one flight with one fault
class Flight:
    """What an injector may use while ``mavswarm fly`` runs: the process, the records, the SITL instances,
    a monitor per vehicle, the proxy of a cut vehicle, the bridge's clock."""

    def __init__(self, autopilot: str, fly: subprocess.Popen, run_parent: Path, insts, speedup: float):
        self.autopilot, self.fly, self.run_parent, self.insts, self.speedup = autopilot, fly, run_parent, insts, speedup
        self.monitors: list[Monitor] = []
        self.cut: Cut | None = None

    def bridge_now(self) -> float:
        """The bridge's clock (mavswarm.clock.WallClock: perf_counter x speedup; shared by every process)."""
        return time.perf_counter() * self.speedup

    def alive(self) -> bool:
        return self.fly.poll() is None

    def last_tick(self) -> tuple[str | None, float | None]:
        """(phase, bridge time) of the newest row of the run's ticks.csv (block-buffered: up to ~1 s old)."""
        runs = sorted(self.run_parent.glob("*/ticks.csv"))
        if not runs:
            return None, None
        with open(runs[-1], "rb") as fh:
            fh.seek(0, 2)
            fh.seek(max(0, fh.tell() - 8192))
            lines = fh.read().split(b"\n")[:-1]
        for ln in reversed(lines):
            parts = ln.split(b",")
            if len(parts) > 2 and parts[0] != b"t_s":
                try:
                    return parts[1].decode(), float(parts[0])
                except ValueError:
                    continue
        return None, None

    def wait(self, pred, timeout_s: float, step_s: float = 0.1) -> bool:
        """Until ``pred()`` or the flight ends or ``timeout_s`` (wall) passes; True when ``pred()`` came true."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.alive():
            if pred():
                return True
            time.sleep(step_s)
        return False

    def at_phase(self, phase: str, rng, lo_s: float, hi_s: float, timeout_s: float = 600.0) -> float | None:
        """Wait for ``phase`` in the ticks, then a random ``lo_s..hi_s`` of bridge time; the bridge time now
        (None: the flight ended or the phase never came)."""
        if not self.wait(lambda: self.last_tick()[0] == phase, timeout_s):
            return None
        t = self.bridge_now() + float(rng.uniform(lo_s, hi_s))
        self.wait(lambda: self.bridge_now() >= t, 1e6)
        return self.bridge_now() if self.alive() else None


def follower_k(flight: Flight) -> int:
    """The faulted vehicle: the last follower (follower3 in the autopilot configs)."""
    return len(flight.insts) - 1


def inject(fault: Fault, flight: Flight, rng) -> dict:
    """Inject ``fault`` into the running flight; what was done and when (bridge time ``t_s``)."""
    name = fault.name
    ap = flight.autopilot
    k = follower_k(flight)
    if name.startswith("wind") or name == "gusty" or name in ("burst-loss", "delay-spike"):
        return {"phase": fault.phase if fault.phase == "boot" else "formation", "t_s": None}
    if name == "sigterm-takeoff":
        ok = flight.wait(lambda: flight.monitors[0].armed, 600.0)
        t_arm = flight.bridge_now()
        flight.wait(lambda: flight.bridge_now() >= t_arm + float(rng.uniform(0.5, 3.0)), 60.0)
        alt = flight.monitors[0].alt_m
        flight.fly.send_signal(signal.SIGTERM)
        return {"phase": "take-off" if ok else "before take-off", "t_s": flight.bridge_now(),
                "leader_alt_m": None if math.isnan(alt) else round(alt, 2)}
    if name == "sigterm-assembly":
        t = flight.at_phase("assemble", rng, 1.0, 8.0)
        phase = flight.last_tick()[0]
        flight.fly.send_signal(signal.SIGTERM)
        return {"phase": phase, "t_s": t}
    t = flight.at_phase("formation", rng, 5.0, 20.0)
    if t is None:
        return {"phase": "not reached", "t_s": None, "injected": False}
    # the config's last follower entry (its system id): the assignment may fly it in another follower's slot
    out = {"phase": "formation", "t_s": t, "length_s": fault.length_s, "vehicle_sysid": flight.insts[k].system_id}
    mon = flight.monitors[k]
    if name == "sigterm-formation":
        flight.fly.send_signal(signal.SIGTERM)
    elif name == "reboot":
        mon.reboot()
        flight.wait(lambda: mon.ml.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN in mon.acks, 5.0)
        out["ack"] = mon.acks.get(mon.ml.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)
    elif name == "gps-glitch":
        out.update(_gps_glitch(flight, mon, fault.length_s))
    elif name.startswith("telemetry"):
        flight.cut.cut(fault.length_s / flight.speedup)
        flight.wait(lambda: False, fault.length_s / flight.speedup + 0.5)
        out["dropped_bytes"] = flight.cut.dropped_bytes
    elif name == "gcs-takeover":
        mode = "LOITER" if ap == "ardupilot" else "AUTO.LOITER"
        mon.set_mode(mode)
        out["mode"] = mode
    return out


def _gps_glitch(flight: Flight, mon: Monitor, length_s: float) -> dict:
    """ArduCopter: SIM_GPS1_GLTCH_X (degrees of latitude added to the simulated GPS; 9e-5 deg = 10.0 m north)
    for ``length_s``; PX4: MAV_CMD_INJECT_FAILURE (GPS, WRONG) for ``length_s``, then OK."""
    ml = mon.ml
    end = flight.bridge_now() + length_s
    if flight.autopilot == "ardupilot":
        mon.set_param("SIM_GPS1_GLTCH_X", 9.0e-5)
        flight.wait(lambda: flight.bridge_now() >= end, 1e6)
        mon.set_param("SIM_GPS1_GLTCH_X", 0.0)
        return {"glitch": "SIM_GPS1_GLTCH_X 9e-5 deg (10.0 m north)"}
    mon.command(ml.MAV_CMD_INJECT_FAILURE, ml.FAILURE_UNIT_SENSOR_GPS, ml.FAILURE_TYPE_WRONG, 0)
    flight.wait(lambda: ml.MAV_CMD_INJECT_FAILURE in mon.acks, 3.0)
    ack = mon.acks.get(ml.MAV_CMD_INJECT_FAILURE)
    flight.wait(lambda: flight.bridge_now() >= end, 1e6)
    mon.command(ml.MAV_CMD_INJECT_FAILURE, ml.FAILURE_UNIT_SENSOR_GPS, ml.FAILURE_TYPE_OK, 0)
    return {"glitch": "MAV_CMD_INJECT_FAILURE GPS WRONG", "ack": ack}


def draw_setup(autopilot: str, fault: Fault, run_dir: Path, rng, settings: dict, first: int):
    """The flight's config (bench/sitl.py's draw_config with the fault's bridge keys and shim section), its
    boot parameters, and the proxy of a cut vehicle (its connection in the config rewritten); ``(config,
    params, cut, trace_start_s)``."""
    import yaml

    sb = wind_sitl.bench_sitl()
    doc, trace_start = {}, None
    if fault.shim is not None:
        # trace time 0 = the first tick of the assembly; the formation engages ~15 s (assembly) + 25 s (run-up)
        # later: the fault lands 5..20 s into it (where it landed is read back from ticks.csv)
        trace_start = 40.0 + float(rng.uniform(5.0, 20.0))
        delay = 5.0 if fault.shim["policy"] == "drop_late" else 1.5
        shim_trace(run_dir / "trace.csv", trace_start, fault.length_s, delay)
        doc["shim"] = {**fault.shim, "trace_csv": "trace.csv"}
    config = sb.draw_config(autopilot, run_dir, [*fault.bridge, *settings.get("bridge", [])], override_doc=doc,
                            first_instance=first)
    params = dict(fault.boot_params.get(autopilot, {}))
    if "SIM_WIND_SPD" in params:
        params["SIM_WIND_DIR"] = round(float(rng.uniform(0.0, 360.0)), 1)
    cut = None
    if fault.name.startswith("telemetry"):
        cfg = yaml.safe_load(config.read_text())
        f = cfg["vehicles"]["followers"][-1]
        port = int(f["connection"].rsplit(":", 1)[1])
        listen = free_port()
        # made once the instances are planned (PX4's: the proxy takes the vehicle's API port, which the plan checks)
        cut = (TcpCut, listen, port) if autopilot == "ardupilot" else (UdpCut, port, listen)
        f["connection"] = f"{'tcp' if autopilot == 'ardupilot' else 'udpin'}:127.0.0.1:{listen}"
        config.write_text(yaml.safe_dump(cfg))
    return config, params, cut, trace_start


def fly_fault(autopilot: str, binary: Path, spots, run_dir: Path, fault: Fault, rng, settings: dict,
              first: int) -> dict:
    """One flight with one fault: SITL up, ``mavswarm fly``, the fault injected, the vehicles' final modes,
    everything stopped; the row (:func:`judge`)."""
    from mavswarm.config import load_scenario

    sb = wind_sitl.bench_sitl()
    run_dir.mkdir(parents=True, exist_ok=True)
    config, params, cut_spec, trace_start = draw_setup(autopilot, fault, run_dir, rng, settings, first)
    sc = load_scenario(config)
    speedup = settings["speedup"]
    procs, insts = wind_sitl.start_arducopter(sb, binary, first, 3, run_dir / "sitl", params, spots, speedup, sc,
                                              autopilot=autopilot)
    try:
        cut = cut_spec[0](*cut_spec[1:]) if cut_spec else None
    except OSError:
        sb.stop_all(procs)
        raise
    flight, injected, modes, code = None, {}, None, None
    t0 = time.monotonic()
    try:
        cmd = [sys.executable, "-m", "mavswarm.cli", "fly", str(config), "--duration", f"{settings['duration']:g}",
               "--log-dir", str(run_dir / "runs"), "--speedup", f"{speedup:g}"]
        with open(run_dir / "fly.log", "w") as log:
            fly = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        flight = Flight(autopilot, fly, run_dir / "runs", insts, speedup)
        flight.cut = cut
        flight.monitors = [_monitor(autopilot, i) for i in insts]
        injected = inject(fault, flight, rng)
        try:
            code = fly.wait(sb.draw_timeout_s(settings["duration"], speedup))
        except subprocess.TimeoutExpired:
            fly.kill()
            code = "timeout"
        modes = _final_modes(flight)
        if cut is not None:
            injected.update(proxy_dropped_bytes=cut.dropped_bytes, proxy_reconnects=getattr(cut, "reconnects", 0))
    finally:
        for m in (flight.monitors if flight else []):
            m.close()
        if cut is not None:
            cut.close()
        sb.stop_all(procs)
    runs = sorted((run_dir / "runs").glob("*/summary.json"))
    run = runs[-1].parent if runs else None
    if trace_start is not None and run is not None and (run / "ticks.csv").exists():
        ticks = read_ticks(run / "ticks.csv")
        if ticks:
            injected["t_s"] = float(ticks[0]["t_s"]) + trace_start
            injected["length_s"] = fault.length_s
    injected["guard_m"] = sc.bridge.min_separation_m
    if "SIM_WIND_SPD" in params:
        injected["airspeed_needed_m_s"] = airspeed_needed_m_s(sc.formation.leader_velocity_m_s, params)
    row = judge(fault, autopilot, run, injected, modes)
    row.update(autopilot=autopilot, exit=code, wall_s=round(time.monotonic() - t0, 1), boot_params=params,
               injected={k: v for k, v in injected.items() if k != "guard_m"},
               run_dir=str(run) if run else str(run_dir))
    return row


def airspeed_needed_m_s(velocity_ne_m_s, params: dict) -> float:
    """The airspeed the formation's velocity needs in ArduCopter SITL's wind (SIM_WIND_DIR: where it comes from)."""
    d = math.radians(params["SIM_WIND_DIR"])
    w = -params["SIM_WIND_SPD"] * np.array([math.cos(d), math.sin(d)])
    return round(float(np.hypot(*(np.asarray(velocity_ne_m_s, float) - w))), 2)


def rejudge(path: Path) -> dict:
    """A campaign's JSON with every row judged again from its run directory (the rows keep what was injected)."""
    doc = json.loads(Path(path).read_text())
    for ap in ("ardupilot", "px4"):
        if ap not in doc:
            continue
        rows = []
        for r in doc[ap]["rows"]:
            run = Path(r["run_dir"]) if r.get("run_dir") else None
            if r.get("fault") not in FAULTS or run is None or not (run / "summary.json").exists():
                rows.append(r)
                continue
            inj = dict(r.get("injected") or {})
            if "t_s" not in inj and (r.get("when") or {}).get("t_from_engagement_s") is not None:
                eng = engage_time_s(read_ticks(run / "ticks.csv"))
                inj["t_s"] = None if eng is None else eng + r["when"]["t_from_engagement_s"]
            inj.setdefault("length_s", FAULTS[r["fault"]].length_s)
            inj["guard_m"] = r.get("guard_m")
            if (r.get("boot_params") or {}).get("SIM_WIND_SPD") is not None:
                inj["airspeed_needed_m_s"] = airspeed_needed_m_s((5.0, 5.0), r["boot_params"])
            new = judge(FAULTS[r["fault"]], ap, run, inj, r.get("final_modes"))
            keep = {k: r[k] for k in ("autopilot", "exit", "wall_s", "boot_params", "draw", "spots_ne_m") if k in r}
            rows.append({**new, **keep, "injected": {k: v for k, v in inj.items() if k != "guard_m"},
                         "run_dir": r["run_dir"]})
        doc[ap]["rows"] = rows
        doc[ap]["totals"] = totals(rows)
    doc["rejudged_from"] = str(path)
    return doc


def markdown_table(doc: dict) -> str:
    """The campaign's rows as the docs' table (docs/reliability.md)."""
    head = ("| autopilot | fault | when (s from engagement) | expected | observed | as expected | min separation "
            "after (m) | recover (s) | records complete |\n|---|---|---|---|---|---|---|---|---|\n")
    out = []
    for ap in ("ardupilot", "px4"):
        for r in (doc.get(ap) or {}).get("rows", []):
            w = r.get("when") or {}
            t = w.get("t_from_engagement_s")
            when = w.get("phase", "?") + ("" if t is None else f" {t:.1f}")
            wind = r.get("boot_params") or {}
            fault = r["fault"] + (f" (from {wind['SIM_WIND_DIR']:g} deg; {r['injected'].get('airspeed_needed_m_s')} "
                                  f"m/s airspeed needed)" if "SIM_WIND_DIR" in wind else "")
            sep, rec = r.get("min_separation_after_m"), r.get("recover_s")
            out.append(f"| {ap} | {fault} | {when} | {r.get('expected')} | {str(r.get('observed')).replace('|', '/')} "
                       f"| {'yes' if r.get('as_expected') else '**no**'} | {'' if sep is None else f'{sep:.2f}'} "
                       f"| {'' if rec is None else f'{rec:.1f}'} "
                       f"| {'yes' if r.get('records_complete') else '**no**'} |")
    return head + "\n".join(out) + "\n"


def _monitor(autopilot: str, inst) -> Monitor:
    deadline = time.monotonic() + 60.0
    while True:
        try:
            return Monitor(autopilot, monitor_connection(autopilot, inst))
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _final_modes(flight: Flight) -> dict:
    """Each vehicle's mode a moment after the flight ended (the hold is confirmed within 3 s by the bridge)."""
    time.sleep(1.5)  # noqa: the monitors' heartbeats (1 Hz) report the mode the bridge left them in
    return {i.role: (m.mode if m.target is not None else "no heartbeat") for i, m in zip(flight.insts, flight.monitors)}


# ---------------------------------------------------------------------------- the campaign
def faults_for(autopilot: str, names: list[str] | None) -> list[Fault]:
    """The faults flown on ``autopilot``, in the order ``names`` gives (default: all)."""
    return [FAULTS[n] for n in (names or FAULTS) if autopilot in FAULTS[n].autopilots]


def totals(rows: list[dict]) -> dict:
    """Per fault: flights, as expected, records complete, separation breached, the smallest separation after it."""
    out = {}
    for r in rows:
        t = out.setdefault(r["fault"], {"flights": 0, "as_expected": 0, "records_complete": 0,
                                        "separation_breached": 0, "min_separation_after_m": None})
        t["flights"] += 1
        t["as_expected"] += bool(r.get("as_expected"))
        t["records_complete"] += bool(r.get("records_complete"))
        t["separation_breached"] += bool(r.get("separation_breached"))
        s = r.get("min_separation_after_m")
        if s is not None:
            old = t["min_separation_after_m"]
            t["min_separation_after_m"] = s if old is None else min(s, old)
    return out


def run_campaign(args, fly=None, progress=None) -> dict:
    """Every autopilot's faults x draws, one flight at a time; the JSON document (also written, after every
    row, to ``--out``/faults-sitl.json). ``fly``: the flight function (default :func:`fly_fault`)."""
    sb = wind_sitl.bench_sitl()
    fly = fly or fly_fault
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "node": platform.node()},
           "seed": args.seed, "draws": args.draws, "duration_s": args.duration, "speedup": args.speedup,
           "certified_delay_s": CERTIFIED_DELAY_S,
           "px4_wind": "PX4 SITL's SIH has no wind model (simulator_sih: no wind input): wind rows are ArduCopter's"}
    binaries = {"ardupilot": args.arducopter, "px4": args.px4}
    settings = {"duration": args.duration, "speedup": args.speedup, "bridge": list(args.bridge)}
    for ap in args.autopilot:
        rows: list[dict] = []
        doc[ap] = {"binary_env": {"ardupilot": "MAVSWARM_ARDUCOPTER", "px4": "MAVSWARM_PX4"}[ap], "rows": rows}
        for fi, fault in enumerate(faults_for(ap, args.faults)):
            for d in range(args.draws):
                rng = np.random.default_rng([args.seed, fi, d])
                spots = sb.draw_spots(rng)
                run_dir = out_dir / ap / f"{fault.name}-{d:02d}"
                row = _one(sb, fly, ap, binaries[ap], spots, run_dir, fault, rng, settings)
                row.update(draw=d, spots_ne_m=[[round(a, 2), round(b, 2)] for a, b in spots])
                rows.append(row)
                doc[ap]["totals"] = totals(rows)
                (out_dir / "faults-sitl.json").write_text(json.dumps(doc, indent=2))
                (progress or _progress)(ap, row)
    return doc


def _px4_server_alive(number: int) -> bool:
    """Is PX4 instance ``number`` running anywhere on this machine (its server socket, shared by every network
    namespace, answers)? A PX4 started on it would exit with "PX4 server already running for instance N"."""
    path = f"/tmp/px4-sock-{number}"
    if not os.path.exists(path):
        return False
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sk:
        try:
            sk.connect(path)
            return True
        except OSError:
            return False


def _busy(sb):
    def busy(autopilot: str, count: int, first: int) -> str:
        why = sb.instances_free(autopilot, count, first)
        if not why and autopilot == "px4":
            alive = [i for i in range(first, first + count) if _px4_server_alive(i)]
            why = f"PX4 instances {alive} run elsewhere on this machine" if alive else ""
        return why
    return busy


def _one(sb, fly, ap, binary, spots, run_dir, fault, rng, settings) -> dict:
    """One row; never raises (an exception is the row's observed outcome)."""
    try:
        with sb.draw_slot(ap, 1200.0, busy=_busy(sb)) as slot:
            if slot is None:
                return {"fault": fault.name, "autopilot": ap, "observed": "not flown: no free slot",
                        "as_expected": False}
            return fly(ap, Path(binary) if binary else None, spots, run_dir, fault, rng, settings,
                       sb.DRAW_VEHICLES * slot)
    except Exception as exc:  # noqa: BLE001 - the campaign goes on; the row says what happened
        return {"fault": fault.name, "autopilot": ap, "observed": f"error: {exc.__class__.__name__}: {exc}",
                "as_expected": False, "records_complete": False}


def _progress(ap: str, row: dict) -> None:
    keep = ("fault", "draw", "expected", "observed", "as_expected", "min_separation_after_m", "recover_s",
            "records_complete", "wall_s")
    print(json.dumps({"autopilot": ap, **{k: row.get(k) for k in keep}}), file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- stand-in (no SITL)
def stand_in_fly(ap, binary, spots, run_dir: Path, fault: Fault, rng, settings, first) -> dict:
    """Fly the in-memory mock instead of SITL (virtual clock): telemetry cuts of follower3 through the mock
    fleet's link loss at a random formation instant, every other fault as a clean flight; the row by
    :func:`judge` as a real flight's. For testing the row logic end to end without binaries."""
    sys.path.insert(0, str(REPO / "tests"))
    from test_bridge import in_memory, mock_scenario  # noqa: E402

    from sitl_mock.faults import Outages

    run_dir.mkdir(parents=True, exist_ok=True)
    sc = mock_scenario(lost_link_timeout_s=1.0, lost_link_abort_s=5.0)
    fleet, clock, bridge, tlog = in_memory("ardupilot", sc, run_dir)
    bridge.setup()
    injected = {"phase": "formation", "t_s": None, "length_s": fault.length_s, "guard_m": sc.bridge.min_separation_m}
    at = float(rng.uniform(5.0, 15.0))
    state = {"engaged": None}

    def hook(_dt):
        if state["engaged"] is None and not math.isinf(bridge.t_engage_s) and clock.now() >= bridge.t_engage_s:
            state["engaged"] = clock.now()
        if state["engaged"] is not None and injected["t_s"] is None and clock.now() >= state["engaged"] + at:
            injected["t_s"] = clock.now()
            if fault.name.startswith("telemetry"):
                fleet.set_link_loss(2, Outages([(clock.now(), clock.now() + fault.length_s)]))
    if fault.name.startswith("telemetry") or fault.name == "sigterm-formation":
        clock.on_advance(hook)
    if fault.name == "sigterm-formation":  # what the CLI's SIGTERM handler does: ask the bridge to stop
        bridge.stop_requested = lambda: injected["t_s"] is not None
    s = bridge.run(settings["duration"])
    tlog.close()
    modes = {"leader": "BRAKE", "follower2": "BRAKE", "follower3": "BRAKE"} if s.outcome else None
    row = judge(fault, ap, run_dir, injected, modes)
    row.update(autopilot=ap, stand_in=True, run_dir=str(run_dir))
    return row


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--autopilot", nargs="+", choices=("ardupilot", "px4"), default=["ardupilot", "px4"])
    ap.add_argument("--faults", nargs="+", default=None, metavar="NAME", help=f"of: {', '.join(FAULTS)}")
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=60.0, help="formation seconds per flight")
    ap.add_argument("--speedup", type=float, default=2.0)
    ap.add_argument("--arducopter", default=os.environ.get("MAVSWARM_ARDUCOPTER"))
    ap.add_argument("--px4", default=os.environ.get("MAVSWARM_PX4"))
    ap.add_argument("--bridge", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--netns", default=None, help="make this loopback-only network namespace and run inside it")
    ap.add_argument("--out", default=str(REPO / "runs" / f"faults-sitl-{time.strftime('%Y%m%d-%H%M%S')}"))
    ap.add_argument("--stand-in", action="store_true", help="fly the in-memory mock instead of SITL (no binaries)")
    ap.add_argument("--rejudge", default=None, metavar="JSON",
                    help="fly nothing: judge a campaign's rows again from their run directories")
    ap.add_argument("--table", default=None, metavar="JSON", help="fly nothing: a campaign's rows as a markdown table")
    return ap.parse_args(argv)


def check_args(args) -> str:
    """'' when the options are usable, else the one-line reason."""
    unknown = [n for n in (args.faults or []) if n not in FAULTS]
    if unknown:
        return f"--faults: unknown {', '.join(unknown)} (known: {', '.join(FAULTS)})"
    if not 1 <= args.draws <= 100 or not args.duration > 0 or not 0 < args.speedup <= 10:
        return "--draws 1..100, --duration > 0, --speedup in (0, 10]"
    if not args.stand_in:
        names = {"ardupilot": args.arducopter, "px4": args.px4}
        missing = [a for a in args.autopilot if not names[a] or not Path(names[a]).is_file()]
        if missing:
            return (f"not run: no SITL build for {', '.join(missing)} (--arducopter / MAVSWARM_ARDUCOPTER, "
                    f"--px4 / MAVSWARM_PX4)")
    return ""


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.table:
        try:
            docs = [json.loads(Path(p).read_text()) for p in args.table.split(",")]
        except (OSError, ValueError) as exc:
            print(f"bench/faults_sitl.py: --table {args.table}: {exc.__class__.__name__}: {exc}", file=sys.stderr)
            return 2
        print("".join(markdown_table(d) if i == 0 else markdown_table(d).split("\n", 2)[2]
                      for i, d in enumerate(docs)), end="")
        return 0
    if args.rejudge:
        try:
            print(json.dumps(rejudge(Path(args.rejudge)), indent=2))
        except (OSError, ValueError, KeyError) as exc:
            print(f"bench/faults_sitl.py: --rejudge {args.rejudge}: {exc.__class__.__name__}: {exc}", file=sys.stderr)
            return 2
        return 0
    why = check_args(args)
    if why:
        print(f"bench/faults_sitl.py: {why}", file=sys.stderr)
        return 2
    if not args.stand_in:
        sb = wind_sitl.bench_sitl()
        if not sb.only_loopback():
            if not args.netns:
                print("bench/faults_sitl.py: SITL listens on every interface: run inside a loopback-only network "
                      "namespace (--netns NAME makes one)", file=sys.stderr)
                return 2
            sb.enter_netns(args.netns)

    def on_term(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_term)
    try:
        doc = run_campaign(args, fly=stand_in_fly if args.stand_in else None)
    except KeyboardInterrupt:
        print("bench/faults_sitl.py: interrupted (the rows so far are in --out/faults-sitl.json)", file=sys.stderr)
        return 130
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
