"""Real-autopilot campaigns: `mavswarm fly` on ArduCopter SITL and PX4 SITL (SIH); prints JSON.

    python bench/sitl.py [--autopilot ardupilot px4] [--draws 10] [--seed 1] [--duration 60]
                         [--arducopter PATH] [--px4 PATH] [--speedup N] [--out DIR] [--netns NAME]

Per autopilot, ``--draws`` draws of three take-off spots at random in a 16 m x 16 m square, at
least 2.5 m apart (crossing joins included, and counted); per draw three SITL instances start at
those homes, ``mavswarm fly`` flies the config (configs/ardupilot-sitl.yaml, configs/px4-sitl.yaml)
for ``--duration`` s of formation, and the draw reports its outcome, settling time, worst spacing
error, minimum separation (3-D, from the vehicles' own position estimates, every tick), the
minimum separation during the assembly, and the RMS deviation of the logged errors from the
reference simulator started from the same state (:func:`reference_rms`). The JSON has the
per-draw rows and per-autopilot totals (target: >= 9 of 10 converged, none aborted by a guard,
minimum separation >= the guard).

The builds are not part of this project: give the binaries (``--arducopter`` / env
``MAVSWARM_ARDUCOPTER``: ``build/sitl/bin/arducopter`` of an ArduPilot tree, whose
``Tools/autotest/default_params/copter.parm`` is used; ``--px4`` / env ``MAVSWARM_PX4``:
``build/px4_sitl_default/bin/px4``, with its ``etc`` beside it). SITL listens on every
interface, so this script runs only in a network namespace that has nothing but loopback:
``--netns NAME`` makes one (root) and re-runs itself inside it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mavswarm.config import load_scenario  # noqa: E402
from mavswarm.control import simulate_formation  # noqa: E402
from mavswarm.bridge.formation import SPACING_TOL_M, VELOCITY_TOL_M_S  # noqa: E402

SQUARE_M = 16.0
MIN_APART_M = 2.5
HOMES = {  # the autopilots' own default homes
    "ardupilot": (-35.363261, 149.165230, 584.0),
    "px4": (47.397742, 8.545594, 489.4),
}
#: Each autopilot's velocity response for the reference simulator (first-order lag, pure delay,
#: acceleration limit) as `mavswarm identify` fitted it on these SITL builds (tests/data/identify-*.fit.json):
#: ArduCopter lag 0.50 s, delay 0.29 s, 2.47 m/s^2; PX4 SIH's fast loop lag 0.35 s, delay 0.22 s (its
#: 70 % share is scaled to 100 % by the bridge's velocity_gain; the slow 30 % is left out).
RESPONSE = {"ardupilot": {"lag_s": 0.50, "delay_s": 0.29, "accel_m_s2": 2.47},
            "px4": {"lag_s": 0.35, "delay_s": 0.22, "accel_m_s2": 6.8}}
CONFIGS = {"ardupilot": REPO / "configs" / "ardupilot-sitl.yaml", "px4": REPO / "configs" / "px4-sitl.yaml"}


# ---------------------------------------------------------------------------- isolation
def only_loopback() -> bool:
    return sorted(os.listdir("/sys/class/net")) == ["lo"]


def enter_netns(name: str) -> None:
    """Re-run this script inside network namespace ``name`` (made, with loopback up, if needed)."""
    subprocess.run(["ip", "netns", "add", name], capture_output=True)
    subprocess.run(["ip", "-n", name, "link", "set", "lo", "up"], check=True)
    argv = [a for i, a in enumerate(sys.argv) if a != "--netns" and (i == 0 or sys.argv[i - 1] != "--netns")]
    os.execvp("ip", ["ip", "netns", "exec", name, sys.executable, *argv])


# ---------------------------------------------------------------------------- draws
def draw_spots(rng: np.random.Generator, count: int = 3) -> list[tuple[float, float]]:
    """``count`` take-off spots (north, east; m) uniform in the square, pairwise >= MIN_APART_M,
    relative to the first (the leader's)."""
    while True:
        p = rng.uniform(0.0, SQUARE_M, size=(count, 2))
        d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))[np.triu_indices(count, 1)]
        if d.min() >= MIN_APART_M:
            return [(float(a - p[0, 0]), float(b - p[0, 1])) for a, b in p]


def _segments_cross(a, b, c, d) -> bool:
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
    return orient(a, b, c) * orient(a, b, d) < 0 and orient(c, d, a) * orient(c, d, b) < 0


def joins_cross(spots, offsets) -> bool:
    """Do two followers' straight paths from their spots to their slots cross?"""
    slots = [(spots[0][0] - o[0], spots[0][1] - o[1]) for o in offsets]
    paths = list(zip(spots[1:], slots))
    return any(_segments_cross(*paths[i], *paths[j]) for i in range(len(paths)) for j in range(i + 1, len(paths)))


def offset_home(home, north_m: float, east_m: float) -> tuple[float, float, float]:
    lat, lon, alt = home
    r = 6378137.0
    return (lat + math.degrees(north_m / r), lon + math.degrees(east_m / (r * math.cos(math.radians(lat)))), alt)


# ---------------------------------------------------------------------------- SITL instances
def start_ardupilot(binary: Path, homes, run_dir: Path, speedup: float) -> list[subprocess.Popen]:
    tree = binary.resolve().parents[3]
    copter_parm = tree / "Tools" / "autotest" / "default_params" / "copter.parm"
    procs = []
    for i, (lat, lon, alt) in enumerate(homes):
        d = run_dir / f"arducopter-{i}"
        d.mkdir(parents=True, exist_ok=True)
        (d / "instance.parm").write_text(f"MAV_SYSID {i + 1}\n")
        args = [str(binary), "-I", str(i), "--model", "+", "--speedup", f"{speedup:g}",
                "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0", "--defaults", f"{copter_parm},{d / 'instance.parm'}",
                "--sysid", str(i + 1), "--serial0", "tcp:0", "-w"]  # tcp:0: boot without waiting for a client
        procs.append(subprocess.Popen(args, cwd=d, stdout=open(d / "sitl.log", "w"), stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, start_new_session=True))
    return procs


def start_px4(binary: Path, homes, run_dir: Path, speedup: float) -> list[subprocess.Popen]:
    etc = binary.resolve().parents[1] / "etc"
    procs = []
    for i, (lat, lon, alt) in enumerate(homes):
        d = run_dir / f"px4-{i}"
        d.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx",
                   PX4_HOME_LAT=f"{lat:.8f}", PX4_HOME_LON=f"{lon:.8f}", PX4_HOME_ALT=f"{alt:.2f}",
                   PX4_PARAM_SDLOG_MODE="-1")
        if speedup != 1.0:
            env["PX4_SIM_SPEED_FACTOR"] = f"{speedup:g}"
        procs.append(subprocess.Popen([str(binary), "-i", str(i), "-d", "-w", str(d), str(etc)], cwd=d, env=env,
                                      stdout=open(d / "px4.log", "w"), stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, start_new_session=True))
    return procs


def instances_free(autopilot: str, count: int = 3) -> str:
    """'' when SITL instances 0..count-1 can start here, else what holds them (another SITL run)."""
    import fcntl
    import socket

    for i in range(count):
        if autopilot == "px4":
            path = f"/tmp/px4_lock-{i}"  # PX4 holds a flock on it while instance i runs (any namespace)
            if os.path.exists(path):
                with open(path) as fh:
                    try:
                        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                        fcntl.flock(fh, fcntl.LOCK_UN)
                    except OSError:
                        return f"PX4 instance {i} is already running (lock {path})"
        else:
            with socket.socket() as sk:
                sk.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a closed run's TIME_WAIT is no user
                try:
                    sk.bind(("127.0.0.1", 5760 + 10 * i))
                except OSError:
                    return f"TCP 127.0.0.1:{5760 + 10 * i} (ArduCopter instance {i}) is in use"
    return ""


def stop_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + 5.0
    for p in procs:
        try:
            p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


# ---------------------------------------------------------------------------- figures of a run
def read_ticks(path: Path):
    rows = list(csv.DictReader(open(path)))
    return rows


def _reference(sc, P0, V0, duration_s: float, response: dict | None):
    """The reference simulator from an engagement state: the paper's law through the bridge's
    set-point rule on the vehicle's response (``response``: lag, delay, acceleration limit; None:
    double integrators with the bridge's acceleration limit), the leader flying the target velocity."""
    offs = np.array([f.offset_m for f in sc.formation.followers])
    extra = {}
    accel = sc.bridge.accel_max_m_s2
    if response:
        accel = min(accel, response["accel_m_s2"])
        extra = dict(vehicle_lag_s=response["lag_s"], vehicle_delay_s=response["delay_s"],
                     setpoint_time_constant_s=sc.bridge.velocity_time_constant_s)
    return simulate_formation([(f.gains_x, f.gains_y) for f in sc.formation.followers], offs,
                              np.array(sc.formation.leader_velocity_m_s), P0[1:], V0[1:], duration_s, 1e-3,
                              leader_pos0_m=P0[0], accel_max_m_s2=accel, **extra)


def _moving_mean(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Each row's mean over the rows of the last ``window_s`` (causal, as the bridge's settle rule)."""
    c = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)])
    i = np.arange(len(t))
    j = np.searchsorted(t, t - window_s, side="right")
    return (c[i + 1] - c[j]) / (i + 1 - j).reshape(-1, *([1] * (x.ndim - 1)))


def reference_rms(sc, rows, response: dict | None = None, window_s: float = 0.0) -> float:
    """RMS distance of the logged formation errors from the reference simulator's (:func:`_reference`,
    started from the logged state at engagement), relative to the initial error norm. ``window_s`` > 0:
    both trajectories as the settle rule sees them, each error's moving mean over that window (the
    airframe's wobble and the telemetry noise, which no simulator run reproduces sample by sample, out)."""
    names = [f"follower{f.id}" for f in sc.formation.followers]
    f_rows = [r for r in rows if r["phase"] == "formation"]
    if len(f_rows) < 2:
        return math.nan
    t = np.array([float(r["t_s"]) for r in f_rows])
    t -= t[0]
    P = np.array([[[float(r[f"{nm}_n_m"]), float(r[f"{nm}_e_m"])] for nm in ["leader", *names]] for r in f_rows])
    V = np.array([[[float(r[f"{nm}_vn_m_s"]), float(r[f"{nm}_ve_m_s"])] for nm in ["leader", *names]]
                  for r in f_rows])
    E = np.array([[[float(r[f"{nm}_{k}"]) for k in ("dx_m", "dy_m", "zx_m_s", "zy_m_s")] for nm in names]
                  for r in f_rows])
    ft = _reference(sc, P[0], V[0], t[-1], response)
    idx = np.clip(np.round(t / 1e-3).astype(int), 0, len(ft.t_s) - 1)
    ref = np.concatenate([ft.spacing_error_m[idx], ft.velocity_error_m_s[idx]], axis=2)
    norm = max(np.linalg.norm(E[0]), 1e-9)
    if window_s > 0.0:
        E, ref = _moving_mean(t, E, window_s), _moving_mean(t, ref, window_s)
    return float(np.sqrt(((E - ref) ** 2).sum(axis=(1, 2)).mean()) / norm)


def reference_settling_s(sc, rows, response: dict | None = None, tol_m: float = SPACING_TOL_M,
                         tol_m_s: float = VELOCITY_TOL_M_S) -> float:
    """Settling time of the reference simulator from the logged engagement state, by the flight's own
    tolerances (0.2 m / 0.1 m/s, or the ones the flight raised to its noise floor: settle_floor_k)."""
    names = [f"follower{f.id}" for f in sc.formation.followers]
    r0 = next((r for r in rows if r["phase"] == "formation"), None)
    if r0 is None:
        return math.nan
    P = np.array([[float(r0[f"{nm}_n_m"]), float(r0[f"{nm}_e_m"])] for nm in ["leader", *names]])
    V = np.array([[float(r0[f"{nm}_vn_m_s"]), float(r0[f"{nm}_ve_m_s"])] for nm in ["leader", *names]])
    ft = _reference(sc, P, V, 60.0, response)
    bad = ((np.abs(ft.spacing_error_m).max(axis=(1, 2)) >= tol_m)
           | (np.abs(ft.velocity_error_m_s).max(axis=(1, 2)) >= tol_m_s))
    return float(ft.t_s[np.flatnonzero(bad)[-1]]) if bad.any() else 0.0


def assembly_min_separation(rows) -> float:
    vals = [float(r["min_separation_m"]) for r in rows if r["phase"] == "assemble" and r.get("min_separation_m")]
    return min(vals) if vals else math.nan


# ---------------------------------------------------------------------------- one draw
def draw_config(autopilot: str, run_dir: Path, overrides: list[str], override_file: str | None = None) -> Path:
    """The autopilot's config, or one that extends it with ``--bridge KEY=VALUE`` overrides and the
    sections of ``--override FILE`` (e.g. a formation: with other gains)."""
    if not overrides and not override_file:
        return CONFIGS[autopilot]
    import yaml

    doc = yaml.safe_load(Path(override_file).read_text()) if override_file else {}
    bridge = dict(doc.pop("bridge", None) or {})
    for kv in overrides:
        k, _, v = kv.partition("=")
        bridge[k.strip()] = yaml.safe_load(v)
    doc.pop("extends", None)
    path = run_dir / "config.yaml"
    path.write_text(yaml.safe_dump({"extends": str(CONFIGS[autopilot]), **doc, "bridge": bridge}))
    return path


def fly_draw(autopilot: str, binary: Path, spots, run_dir: Path, args) -> dict:
    config = draw_config(autopilot, run_dir, args.bridge, getattr(args, "override", None))
    sc = load_scenario(config)
    homes = [offset_home(HOMES[autopilot], n, e) for n, e in spots]
    starter = start_ardupilot if autopilot == "ardupilot" else start_px4
    busy = instances_free(autopilot)
    if busy:
        return {"spots_ne_m": [[round(a, 2), round(b, 2)] for a, b in spots], "outcome": f"not flown: {busy}"}
    procs = starter(binary, homes, run_dir, args.speedup)
    t0 = time.monotonic()
    try:
        cmd = [sys.executable, "-m", "mavswarm.cli", "fly", str(config), "--duration",
               f"{args.duration:g}", "--log-dir", str(run_dir / "runs"), "--speedup", f"{args.speedup:g}"]
        with open(run_dir / "fly.log", "w") as log:
            r = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                               timeout=(600.0 + 3.0 * args.duration) / args.speedup + 120.0)
        code = r.returncode
    except subprocess.TimeoutExpired:
        code = "timeout"
    finally:
        stop_all(procs)
    wall = time.monotonic() - t0
    row = {"spots_ne_m": [[round(a, 2), round(b, 2)] for a, b in spots],
           "joins_cross": joins_cross(spots, [f.offset_m for f in sc.formation.followers]),
           "exit": code, "wall_s": round(wall, 1)}
    runs = sorted((run_dir / "runs").glob("*/summary.json"))
    if not runs:
        row["outcome"] = f"no summary (fly exit {code}; see {run_dir / 'fly.log'})"
        return row
    return analyse_run(autopilot, sc, runs[-1].parent, row)


def analyse_run(autopilot: str, sc, run: Path, row: dict) -> dict:
    """``row`` with one flight's figures: its summary, and its ticks against the reference simulator."""
    s = json.loads((run / "summary.json").read_text())
    if not (run / "ticks.csv").exists():  # ended before the loop (setup failed)
        row.update(outcome=s["outcome"], min_separation_m=s["min_separation_m"], run_dir=str(run))
        return row
    ticks = read_ticks(run / "ticks.csv")
    if not any(r["phase"] == "formation" for r in ticks):  # aborted before the formation
        row.update(outcome=s["outcome"], min_separation_m=s["min_separation_m"], run_dir=str(run),
                   assembly_min_separation_m=assembly_min_separation(ticks))
        return row
    tol = dict(tol_m=s.get("settle_tolerance_m") or SPACING_TOL_M, tol_m_s=s.get("settle_tolerance_m_s") or VELOCITY_TOL_M_S)
    row.update(outcome=s["outcome"], settling_time_s=s["settling_time_s"],
               settle_tolerance_m=tol["tol_m"], settle_tolerance_m_s=tol["tol_m_s"],
               noise_floor_m_s=s.get("noise_floor_m_s"),
               worst_spacing_error_m=s["worst_spacing_error_m"], min_separation_m=s["min_separation_m"],
               assembly_min_separation_m=assembly_min_separation(ticks),
               reference_rms=reference_rms(sc, ticks, RESPONSE[autopilot]),
               reference_rms_smoothed=reference_rms(sc, ticks, RESPONSE[autopilot], sc.bridge.settle_window_s),
               reference_settling_s=reference_settling_s(sc, ticks, RESPONSE[autopilot], **tol),
               ideal_settling_s=reference_settling_s(sc, ticks, **tol),
               run_dir=str(run))
    return row


def figure(ticks_csv: Path, path: Path, title: str) -> Path:
    """Two panels of one flight: the ground tracks (take-off, assembly, run-up, formation) and the
    formation's spacing and velocity errors over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_ticks(ticks_csv)
    names = [c[:-4] for c in rows[0] if c.endswith("_n_m")]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    ln = np.array([float(r["leader_n_m"]) for r in rows])
    le = np.array([float(r["leader_e_m"]) for r in rows])
    for nm in names[1:]:
        n = np.array([float(r[f"{nm}_n_m"]) for r in rows]) - ln
        e = np.array([float(r[f"{nm}_e_m"]) for r in rows]) - le
        ax1.plot(e, n, lw=0.8, label=nm)
        ax1.plot(e[0], n[0], "o", ms=5, color=ax1.lines[-1].get_color())
    ax1.plot(0.0, 0.0, "k^", ms=7, label="leader")
    ax1.set(xlabel="east of the leader (m)", ylabel="north of the leader (m)", aspect="equal",
            title="followers relative to the leader: take-off (dots) to the slots")
    ax1.legend(fontsize=8)
    f_rows = [r for r in rows if r["phase"] == "formation"]
    t = np.array([float(r["t_s"]) for r in f_rows])
    t -= t[0]
    for nm in names[1:]:
        for k, ls in (("dx_m", "-"), ("dy_m", "--")):
            ax2.plot(t, [float(r[f"{nm}_{k}"]) for r in f_rows], ls, lw=1, label=f"{nm} {k[:2]} (m)")
        for k, ls in (("zx_m_s", "-"), ("zy_m_s", "--")):
            ax2.plot(t, [float(r[f"{nm}_{k}"]) for r in f_rows], ls, lw=0.7, alpha=0.6, label=f"{nm} {k[:2]} (m/s)")
    try:  # the flight's settle band (raised to its noise floor on PX4), else the nominal spacing one
        band = float(json.loads((ticks_csv.parent / "summary.json").read_text())["settle_tolerance_m"])
    except (OSError, ValueError, KeyError, TypeError):
        band = SPACING_TOL_M
    ax2.axhline(band, color="k", lw=0.5, ls=":")
    ax2.axhline(-band, color="k", lw=0.5, ls=":")
    ax2.set(xlabel="formation time (s)", ylabel="error",
            title=f"spacing (δ) and velocity (z) errors; the settle band ±{band:.2g} dotted")
    ax2.legend(fontsize=7, ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def campaign(autopilot: str, binary: Path, args) -> dict:
    rng = np.random.default_rng(args.seed)
    guard = load_scenario(CONFIGS[autopilot]).bridge.min_separation_m
    rows = []
    for k in range(args.draws):
        spots = draw_spots(rng)
        run_dir = Path(args.out) / autopilot / f"draw-{k:02d}"
        run_dir.mkdir(parents=True, exist_ok=True)
        row = fly_draw(autopilot, binary, spots, run_dir, args)
        rows.append(row)
        print(json.dumps({"autopilot": autopilot, "draw": k, **row}), file=sys.stderr, flush=True)
    return summarise(rows, str(binary), guard)


def summarise(rows: list[dict], binary: str, guard: float) -> dict:
    """One autopilot's campaign figures from its rows."""
    seps = [r["min_separation_m"] for r in rows if isinstance(r.get("min_separation_m"), (int, float))]
    return {
        "binary": binary,
        "draws": len(rows),
        "crossing_draws": sum(bool(r.get("joins_cross")) for r in rows),
        "converged": sum(r.get("outcome") == "converged" for r in rows),
        "aborted": sum(str(r.get("outcome", "")).startswith("aborted") for r in rows),
        "aborted_by_separation_guard": sum("minimum separation" in str(r.get("outcome", "")) for r in rows),
        # issue 12's bar per draw: settled within 1.5x the reference simulator's time (same tolerances), and
        # the logged errors within 25 % RMS of its trajectory
        "settled_within_1_5x_reference": sum(
            r.get("outcome") == "converged" and r.get("settling_time_s") is not None
            and r.get("reference_settling_s") is not None
            and r["settling_time_s"] <= 1.5 * max(r["reference_settling_s"], 1.0 / 20) for r in rows),
        "rms_within_25_percent": sum(isinstance(r.get("reference_rms"), float) and r["reference_rms"] <= 0.25
                                     for r in rows),
        # ... and as the settle rule sees them (settle_window_s means of both)
        "rms_within_25_percent_smoothed": sum(isinstance(r.get("reference_rms_smoothed"), float)
                                              and r["reference_rms_smoothed"] <= 0.25 for r in rows),
        "min_separation_m": min(seps) if seps else None,
        "guard_m": guard,
        "rows": rows,
    }


def draw_figure(autopilot: str, rows: list[dict], png: str) -> Path | None:
    """The first crossing draw that flew to the end (else the first such draw) into ``png``."""
    flown = [r for r in rows if r.get("run_dir") and r.get("worst_spacing_error_m") is not None]
    pick = next((r for r in flown if r.get("joins_cross")), flown[0] if flown else None)
    if pick is None:
        return None
    return figure(Path(pick["run_dir"]) / "ticks.csv", Path(png), f"{autopilot}: {pick['outcome']}, take-off spots "
                  f"{pick['spots_ne_m']}" + (" (joins cross)" if pick.get("joins_cross") else ""))


def reanalyse(path: Path) -> int:
    """Print a campaign's JSON again with every flown draw's figures recomputed from its run directory
    (the draw's config.yaml where it had one, else the autopilot's config as it is now)."""
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        print(f"bench/sitl.py: --reanalyse {path}: {exc}", file=sys.stderr)
        return 2
    for a in ("ardupilot", "px4"):
        if a not in out:
            continue
        rows = []
        for r in out[a]["rows"]:
            run = Path(r["run_dir"]) if r.get("run_dir") else None
            if run is None or not (run / "summary.json").exists():
                rows.append(r)
                continue
            draw_cfg = run.parent.parent / "config.yaml"
            sc = load_scenario(draw_cfg if draw_cfg.exists() else CONFIGS[a])
            keep = {k: r[k] for k in ("spots_ne_m", "joins_cross", "exit", "wall_s") if k in r}
            rows.append(analyse_run(a, sc, run, keep))
        figure_png = out[a].get("figure")
        out[a] = summarise(rows, out[a].get("binary", ""), load_scenario(CONFIGS[a]).bridge.min_separation_m)
        if figure_png:
            out[a]["figure"] = str(draw_figure(a, rows, figure_png))
    out["reanalysed_from"] = str(path)
    print(json.dumps(out, indent=2))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--autopilot", nargs="+", choices=("ardupilot", "px4"), default=["ardupilot", "px4"])
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=60.0, help="formation seconds per draw")
    ap.add_argument("--speedup", type=float, default=1.0, help="SITL and bridge speed-up (ArduPilot --speedup)")
    ap.add_argument("--arducopter", default=os.environ.get("MAVSWARM_ARDUCOPTER"))
    ap.add_argument("--px4", default=os.environ.get("MAVSWARM_PX4"))
    ap.add_argument("--out", default=str(REPO / "runs" / f"sitl-{time.strftime('%Y%m%d-%H%M%S')}"))
    ap.add_argument("--bridge", action="append", default=[], metavar="KEY=VALUE",
                    help="override a bridge: key of the autopilot's config (repeatable; for experiments)")
    ap.add_argument("--override", default=None, metavar="YAML",
                    help="sections that replace the autopilot config's (e.g. formation: with tuned gains)")
    ap.add_argument("--figure", default=None, metavar="PNG",
                    help="also draw the first crossing draw that flew to the end (else the first draw) into PNG")
    ap.add_argument("--netns", default=None, help="make this loopback-only network namespace and run inside it")
    ap.add_argument("--reanalyse", default=None, metavar="JSON",
                    help="fly nothing: recompute a campaign's figures from its JSON's run directories")
    args = ap.parse_args()
    if args.reanalyse:
        return reanalyse(Path(args.reanalyse))
    if not 1 <= args.draws <= 1000 or not args.duration > 0 or not 0 < args.speedup <= 20:
        print("bench/sitl.py: --draws 1..1000, --duration > 0, --speedup in (0, 20]", file=sys.stderr)
        return 2
    binaries = {"ardupilot": args.arducopter, "px4": args.px4}
    missing = [a for a in args.autopilot if not binaries[a] or not Path(binaries[a]).is_file()]
    if missing:
        print(f"bench/sitl.py: not run: no SITL build for {', '.join(missing)} (--arducopter / MAVSWARM_ARDUCOPTER, "
              f"--px4 / MAVSWARM_PX4)", file=sys.stderr)
        return 2
    if not only_loopback():
        if args.netns:
            enter_netns(args.netns)
        print("bench/sitl.py: SITL listens on every interface: run inside a loopback-only network namespace "
              "(--netns NAME makes one)", file=sys.stderr)
        return 2
    out = {"machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                       "python": platform.python_version()},
           "draws_per_autopilot": args.draws, "seed": args.seed, "duration_s": args.duration,
           "speedup": args.speedup, "square_m": SQUARE_M, "min_apart_m": MIN_APART_M, "bridge_overrides": args.bridge,
           "override": args.override}
    for a in args.autopilot:
        out[a] = campaign(a, Path(binaries[a]), args)
        if args.figure:
            png = draw_figure(a, out[a]["rows"], args.figure.replace("{autopilot}", a))
            if png is not None:
                out[a]["figure"] = str(png)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
