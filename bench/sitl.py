"""Real-autopilot campaigns: `mavswarm fly` on ArduCopter SITL and PX4 SITL (SIH); prints JSON.

    python bench/sitl.py [--autopilot ardupilot px4] [--draws 10] [--seed 1] [--duration 60]
                         [--arducopter PATH] [--px4 PATH] [--speedup N] [--out DIR] [--netns NAME]
                         [--workers N | --scheduler tcp://HOST:PORT | --scheduler local]

Per autopilot, ``--draws`` draws of N take-off spots at random in a 16 m x 16 m square, at
least 2.5 m apart (crossing joins included, and counted), N the vehicles of the flown config (three
in the autopilot configs; ``--override`` with a ``formation: {shape, count}`` flies a swarm); per
draw N SITL instances start at those homes (their command lines, instance numbers, system ids,
ports and defaults from :mod:`mavswarm.sitl_instances`, as ``mavswarm sitl`` starts them), ``mavswarm fly`` flies the config (configs/ardupilot-sitl.yaml, configs/px4-sitl.yaml)
for ``--duration`` s of formation, and the draw reports its outcome, settling time, worst spacing
error, minimum separation (3-D, from the vehicles' own position estimates, every tick), the
minimum separation during the assembly, and the RMS deviation of the logged errors from the
reference simulator started from the same state (:func:`reference_rms`). The JSON has the
per-draw rows and per-autopilot totals (target: >= 9 of 10 converged, none aborted by a guard,
minimum separation >= the guard).

Where the draws run. Each draw is one task, :func:`run_draw` ``(autopilot, binary, draw index,
spots, settings) -> row``, dispatched by the plan's executors (:mod:`mavswarm.executors`): one
draw at a time in this process (``--workers 1``, the default), ``--workers N`` draws at once in a
local process pool, or one draw per worker of a Dask cluster (``--scheduler tcp://HOST:PORT``, or
``local`` for a LocalCluster of ``--workers`` processes started here), as ``mavswarm plan
--scheduler`` does. The spots are drawn here, in draw order, from ``--seed``; the rows are put
back in draw order whatever order they finish in, and the totals are computed from them: the JSON
is the same in content on every executor (but for wall times, run directories, ``machine`` and
``executor``). A task never raises: an exception is a row whose outcome is ``error: ...``.

Concurrent draws on one machine do not collide: a draw takes the first free *slot* of its
machine (a lock file ``mavswarm-sitl-AUTOPILOT-slot-S.lock`` in the temporary directory, held
while it flies, whose instances no other SITL holds) and flies instances NS .. NS+N-1 (system
ids NS+1..NS+N; ArduCopter on TCP 5760 + 10 i, PX4 on UDP 14540 + i), its config's vehicles
rewritten to match. For three vehicles ArduCopter has 8 slots per machine, PX4 3 (PX4 ends at
instance 9; 2 slots of 5, 1 of 10: :func:`slots`); a draw waits for a slot (bounded), and the local
executors never run more draws at once than there are slots. Slot 0 is instances 0..N-1, the
autopilot config's own ports. Each draw's row also has ``assembly_s``, take-off to the formation
assembled at hover, and the totals its maximum, the settling time's median and 90th percentile.

The builds are not part of this project: give the binaries (``--arducopter`` / env
``MAVSWARM_ARDUCOPTER``: ``build/sitl/bin/arducopter`` of an ArduPilot tree, whose
``Tools/autotest/default_params/copter.parm`` is used; ``--px4`` / env ``MAVSWARM_PX4``:
``build/px4_sitl_default/bin/px4``, with its ``etc`` beside it). On a Dask cluster the path is
handed to each task: a worker flies with the binary at that path on its machine, else with the one
its own ``MAVSWARM_ARDUCOPTER`` / ``MAVSWARM_PX4`` names, else its draw is a "not flown: no SITL
build" row; the workers need mavswarm installed (the task functions travel with the task).

SITL listens on every interface, so the draws run only in a network namespace that has nothing but
loopback. ``--netns NAME`` makes one (root) and re-runs this script inside it, before any executor
starts, so that the pool's processes and a ``--scheduler local`` cluster's workers are in it too.
With ``--scheduler tcp://...`` this script only talks to the scheduler and is not moved; the check
is each task's: a worker in a loopback-only namespace flies; a worker outside one flies nothing
(its row says so) unless ``--netns NAME`` was given, in which case the task runs its SITL
instances and ``mavswarm fly`` in namespace NAME of the worker's machine through ``ip netns exec``
(the worker must run as root; NAME is made if missing). Workers started inside a loopback-only
namespace can only reach a scheduler inside it, so for a cluster of several machines the workers
run outside and ``--netns`` puts the draws in.

``--stand-in SECONDS`` flies nothing: each draw's row is computed from its spots alone (even draws
take SECONDS), for testing the dispatch without SITL builds.
"""

from __future__ import annotations

import argparse
import contextlib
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
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mavswarm.config import load_scenario, load_scenario_text  # noqa: E402
from mavswarm.control import simulate_formation  # noqa: E402
from mavswarm.bridge.formation import SPACING_TOL_M, VELOCITY_TOL_M_S  # noqa: E402
from mavswarm.sitl_launcher import only_loopback  # noqa: E402
from mavswarm.sitl_instances import (BINARY_ENV, block_busy, block_endpoints,  # noqa: E402
                                     max_instances, plan_swarm)

SQUARE_M = 16.0
MIN_APART_M = 2.5
#: Each autopilot's velocity response for the reference simulator (first-order lag, pure delay,
#: acceleration limit) as `mavswarm identify` fitted it on these SITL builds (tests/data/identify-*.fit.json):
#: ArduCopter lag 0.50 s, delay 0.29 s, 2.47 m/s^2; PX4 SIH's fast loop lag 0.35 s, delay 0.22 s (its
#: 70 % share is scaled to 100 % by the bridge's velocity_gain; the slow 30 % is left out).
RESPONSE = {"ardupilot": {"lag_s": 0.50, "delay_s": 0.29, "accel_m_s2": 2.47},
            "px4": {"lag_s": 0.35, "delay_s": 0.22, "accel_m_s2": 6.8}}
CONFIGS = {"ardupilot": REPO / "configs" / "ardupilot-sitl.yaml", "px4": REPO / "configs" / "px4-sitl.yaml"}
DRAW_VEHICLES = 3  # SITL instances per draw of the autopilot configs: the leader and two followers
ARDUPILOT_SLOT_INSTANCES = 24  # ArduCopter instances one machine gives its concurrent draws (8 of 3)


def slots(autopilot: str, count: int = DRAW_VEHICLES) -> int:
    """Concurrent draws of ``count`` vehicles per machine: slot s flies instances ``count s .. count s + count - 1``.
    PX4 ends at instance 9 (above it every instance pushes its API link to 14549: 3 slots of 3, 2 of 5, 1 of
    10); ArduCopter's ports (TCP 5760 + 10 i, UDP 5501 + 10 i) have room for 24 instances (8 slots of 3)."""
    cap = max_instances(autopilot) if autopilot == "px4" else ARDUPILOT_SLOT_INSTANCES
    return max(1, cap // max(1, count))


#: concurrent draws of the autopilot configs' three vehicles per machine
SLOTS = {a: slots(a) for a in ("ardupilot", "px4")}


# ---------------------------------------------------------------------------- isolation
def make_netns(name: str) -> str:
    """Make network namespace ``name`` (if new) with its loopback up; '' when done, else why not."""
    subprocess.run(["ip", "netns", "add", name], capture_output=True)
    r = subprocess.run(["ip", "-n", name, "link", "set", "lo", "up"], capture_output=True, text=True)
    return "" if r.returncode == 0 else (r.stderr.strip() or f"ip -n {name} link set lo up: exit {r.returncode}")


def enter_netns(name: str) -> None:
    """Re-run this script inside network namespace ``name`` (made, with loopback up, if needed)."""
    why = make_netns(name)
    if why:
        print(f"bench/sitl.py: --netns {name}: {why}", file=sys.stderr)
        sys.exit(2)
    argv = [a for i, a in enumerate(sys.argv) if a != "--netns" and (i == 0 or sys.argv[i - 1] != "--netns")]
    os.execvp("ip", ["ip", "netns", "exec", name, sys.executable, *argv])


def worker_netns(name: str | None) -> tuple[list[str], str]:
    """How a task outside a loopback-only namespace runs its processes: ``(["ip", "netns", "exec", name], "")``
    once namespace ``name`` exists on this machine with nothing but loopback, else ``([], why not)``."""
    if not name:
        return [], (f"worker on {platform.node()} is not in a loopback-only network namespace (start the "
                    "worker inside one, or give --netns NAME: each draw then runs in NAME, as root)")
    why = make_netns(name)
    if not why:
        r = subprocess.run(["ip", "netns", "exec", name, "ls", "/sys/class/net"], capture_output=True, text=True)
        if r.returncode != 0:
            why = r.stderr.strip() or f"exit {r.returncode}"
        elif r.stdout.split() != ["lo"]:
            why = f"it has interfaces besides lo: {' '.join(r.stdout.split())}"
    if why:
        return [], f"worker on {platform.node()} is not in a loopback-only namespace and cannot use {name}: {why}"
    return ["ip", "netns", "exec", name], ""


def _die_with_parent():
    """A ``preexec_fn`` (Linux): the child gets SIGTERM when the thread that started it ends, so that a
    worker killed outright (a Dask cluster's teardown) takes its SITL instances and its flight with it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: the child only calls it
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


@contextlib.contextmanager
def _sigterm_unwinds():
    """In a main thread that SIGTERM would kill outright (a pool worker, this script), SIGTERM raises
    SystemExit instead for the block, so that a draw's ``finally`` stops its SITL instances first."""
    import threading

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return

    def on_term(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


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


# ---------------------------------------------------------------------------- SITL instances
def start_instances(plan, prefix: list[str] = ()) -> list[subprocess.Popen]:
    """Start the instances of ``plan`` (:func:`mavswarm.sitl_instances.plan_swarm`: their command lines,
    environments, files and directories), each in its own session, ``prefix`` before every command line."""
    procs = []
    try:
        for inst in plan.instances:
            inst.directory.mkdir(parents=True, exist_ok=True)
            for name, text in inst.files.items():
                (inst.directory / name).write_text(text)
            with open(inst.log_path, "w") as log:
                procs.append(subprocess.Popen([*prefix, *inst.argv], cwd=inst.directory,
                                              env={**os.environ, **inst.env}, stdout=log, stderr=subprocess.STDOUT,
                                              stdin=subprocess.DEVNULL, start_new_session=True,
                                              preexec_fn=_die_with_parent()))
    except BaseException:
        stop_all(procs)
        raise
    return procs


def instances_free(autopilot: str, count: int = DRAW_VEHICLES, first: int = 0) -> str:
    """'' when SITL instances first..first+count-1 can start here, else what holds them (another SITL run)."""
    return block_busy(autopilot, first, count)


@contextlib.contextmanager
def draw_slot(autopilot: str, wait_s: float = 0.0, slot_dir: str | None = None, busy=instances_free,
              poll_s: float = 0.5, name: str = "mavswarm-sitl", count: int = DRAW_VEHICLES):
    """This machine's first free slot for one draw of ``count`` vehicles, held for the block: yields ``s``
    (the draw flies instances ``count s .. count s + count - 1``), or None when none came free within ``wait_s``.

    A slot is free when its lock file (``mavswarm-sitl-AUTOPILOT-slot-S.lock`` in ``slot_dir``, default
    the temporary directory: one per machine, whatever the network namespace) can be locked and
    ``busy(autopilot, count, count s)`` finds its instances free (no other SITL run holds them). The lock is the
    kernel's (flock): it goes with the process that held it, however that ends. ``name``: the lock files'
    prefix (stand-in draws have their own and never take a real draw's slot). A slot's lock file names
    ``count`` when it is not 3 (``...-slot-S-of-COUNT.lock``): draws of other sizes have other slots."""
    import fcntl
    import tempfile

    d = Path(slot_dir or tempfile.gettempdir())
    deadline = time.monotonic() + wait_s
    while True:
        for s in range(slots(autopilot, count)):
            size = "" if count == DRAW_VEHICLES else f"-of-{count}"
            try:
                fh = open(d / f"{name}-{autopilot}-slot-{s}{size}.lock", "a")
            except OSError:  # another user's
                continue
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                continue
            if busy(autopilot, count, count * s):
                fh.close()
                continue
            try:
                yield s
            finally:
                fh.close()  # and the lock with it
            return
        if time.monotonic() >= deadline:
            yield None
            return
        time.sleep(poll_s)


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
                              neighbours=sc.formation.neighbour_indices(), leader_pos0_m=P0[0],
                              accel_max_m_s2=accel, **extra)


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
    return reference_rms_both(sc, rows, response, window_s)[1 if window_s > 0.0 else 0]


def reference_rms_both(sc, rows, response: dict | None = None, window_s: float = 0.0) -> tuple[float, float]:
    """:func:`reference_rms` raw and on ``window_s`` means, from one run of the reference simulator."""
    names = [f"follower{f.id}" for f in sc.formation.followers]
    f_rows = [r for r in rows if r["phase"] == "formation"]
    if len(f_rows) < 2:
        return math.nan, math.nan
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
    raw = float(np.sqrt(((E - ref) ** 2).sum(axis=(1, 2)).mean()) / norm)
    if not window_s > 0.0:
        return raw, raw
    E, ref = _moving_mean(t, E, window_s), _moving_mean(t, ref, window_s)
    return raw, float(np.sqrt(((E - ref) ** 2).sum(axis=(1, 2)).mean()) / norm)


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
def draw_config(autopilot: str, run_dir: Path, overrides: list[str], override_file: str | None = None, *,
                override_doc: dict | None = None, config_text: str | None = None, first_instance: int = 0) -> Path:
    """The draw's config, ``run_dir/config.yaml``: the autopilot's config extended with the sections of
    ``--override FILE`` (e.g. a formation: with other gains; ``override_doc``: that file already read),
    the ``--bridge KEY=VALUE`` overrides, and the vehicles of the draw's SITL instances (from
    ``first_instance``: :func:`mavswarm.sitl_instances.block_endpoints`). ``config_text``: the autopilot's
    config as the campaign read it, written beside as ``autopilot.yaml`` (a worker needs no copy of
    configs/); else it is extended from configs/."""
    import yaml

    if override_doc is None:
        override_doc = yaml.safe_load(Path(override_file).read_text()) if override_file else {}
    doc = {k: v for k, v in (override_doc or {}).items() if k != "extends"}
    bridge = dict(doc.pop("bridge", None) or {})
    for kv in overrides:
        k, _, v = kv.partition("=")
        bridge[k.strip()] = yaml.safe_load(v)
    if config_text is not None:
        (run_dir / "autopilot.yaml").write_text(config_text)
        base = "autopilot.yaml"
    else:
        base = str(CONFIGS[autopilot])
    out = {"extends": base, **doc, "bridge": bridge}
    path = run_dir / "config.yaml"
    # the formation's followers, whatever the endpoints the config has (a shape may have more than its vehicles:)
    ids = [f.id for f in load_scenario_text(yaml.safe_dump({**out, "vehicles": None}), str(path),
                                            base_dir=run_dir).formation.followers]
    (_, lead_id, _, lead_conn), *rest = block_endpoints(autopilot, first_instance, 1 + len(ids))
    out["vehicles"] = {**(doc.get("vehicles") or {}),
                       "leader": {"connection": lead_conn, "system_id": lead_id},
                       "followers": [{"id": fid, "connection": conn, "system_id": sysid}
                                     for fid, (_, sysid, _, conn) in zip(ids, rest)]}
    path.write_text(yaml.safe_dump(out))
    return path


def _spots_row(spots) -> dict:
    return {"spots_ne_m": [[round(a, 2), round(b, 2)] for a, b in spots]}


def _mavswarm_root() -> Path:
    """Where this machine's mavswarm package lives (the flight runs with the same one)."""
    import mavswarm

    return Path(mavswarm.__file__).resolve().parents[1]


def fly_draw(autopilot: str, binary: Path, spots, run_dir: Path, args, first_instance: int = 0,
             prefix: list[str] = ()) -> dict:
    """Fly one draw: SITL instances ``first_instance..`` (one per vehicle of the draw's config) at the spots
    (:func:`mavswarm.sitl_instances.plan_swarm`, in ``run_dir/sitl``), ``mavswarm fly`` on them, the row.
    ``args``: ``duration``, ``speedup``, ``bridge`` (and optionally ``override``, ``override_doc``,
    ``config_text``: see :func:`draw_config`); ``prefix`` goes before every command (``ip netns exec NAME``)."""
    config = draw_config(autopilot, run_dir, getattr(args, "bridge", None) or [], getattr(args, "override", None),
                         override_doc=getattr(args, "override_doc", None),
                         config_text=getattr(args, "config_text", None), first_instance=first_instance)
    sc = load_scenario(config)
    from mavswarm.sitl_instances import SitlError

    try:
        plan = plan_swarm(sc, autopilot, binary, run_dir / "sitl", speedup=args.speedup,
                          first_instance=first_instance, spots_ne_m=spots)
    except SitlError as exc:  # an instance or port another run holds, a build without its defaults
        return {**_spots_row(spots), "outcome": f"not flown: {exc}"}
    procs = start_instances(plan, prefix)
    t0 = time.monotonic()
    try:
        cmd = [*prefix, sys.executable, "-m", "mavswarm.cli", "fly", str(config), "--duration",
               f"{args.duration:g}", "--log-dir", str(run_dir / "runs"), "--speedup", f"{args.speedup:g}"]
        with open(run_dir / "fly.log", "w") as log:
            r = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=_mavswarm_root(),
                               timeout=draw_timeout_s(args.duration, args.speedup),
                               preexec_fn=_die_with_parent())
        code = r.returncode
    except subprocess.TimeoutExpired:
        code = "timeout"
    finally:
        stop_all(procs)
    wall = time.monotonic() - t0
    row = {**_spots_row(spots), "joins_cross": joins_cross(spots, [f.offset_m for f in sc.formation.followers]),
           "exit": code, "wall_s": round(wall, 1)}
    runs = sorted((run_dir / "runs").glob("*/summary.json"))
    if not runs:
        row["outcome"] = f"no summary (fly exit {code}; see {run_dir / 'fly.log'})"
        return row
    return analyse_run(autopilot, sc, runs[-1].parent, row)


def draw_timeout_s(duration_s: float, speedup: float) -> float:
    """How long one flight may take (the boot, the assembly, the run-up and the formation)."""
    return (600.0 + 3.0 * duration_s) / speedup + 120.0


def stand_in_flight(autopilot: str, k: int, spots, run_dir: Path, opts) -> dict:
    """Fly nothing: a row whose figures are functions of the spots alone (even draws take
    ``opts.stand_in_s``), through the draw's own config: the dispatch tested without SITL."""
    t0 = time.monotonic()
    config = draw_config(autopilot, run_dir, opts.bridge, override_doc=opts.override_doc,
                         config_text=opts.config_text, first_instance=opts.first_instance)
    sc = load_scenario(config)
    if k % 2 == 0:
        time.sleep(opts.stand_in_s)
    p = np.array(spots)
    sep = float(np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))[np.triu_indices(len(p), 1)].min())
    spread = float(np.abs(p).sum())
    return {**_spots_row(spots), "joins_cross": joins_cross(spots, [f.offset_m for f in sc.formation.followers]),
            "exit": 0, "wall_s": round(time.monotonic() - t0, 1),
            "outcome": "converged" if sep >= 5.0 else "aborted: minimum separation (stand-in)",
            "settling_time_s": 5.0 + spread / 10.0, "reference_settling_s": 5.0 + spread / 12.0,
            "worst_spacing_error_m": sep / 10.0, "min_separation_m": sep / 4.0,
            "reference_rms": spread / 200.0, "reference_rms_smoothed": spread / 300.0, "run_dir": str(run_dir)}


def resolve_binary(autopilot: str, binary: str | None) -> Path | None:
    """The build this machine flies: ``binary`` where it is a file here, else the one this machine's
    ``MAVSWARM_ARDUCOPTER`` / ``MAVSWARM_PX4`` names; None when neither is."""
    for b in (binary, os.environ.get(BINARY_ENV[autopilot])):
        if b and Path(b).is_file():
            return Path(b)
    return None


def draw_settings(args) -> dict:
    """What every draw's task needs besides its spots, as plain data (it travels to the workers)."""
    import yaml

    return {"out": str(Path(args.out).resolve()), "duration": args.duration, "speedup": args.speedup,
            "bridge": list(args.bridge), "override": args.override,
            "override_doc": yaml.safe_load(Path(args.override).read_text()) if args.override else None,
            "config_text": {a: CONFIGS[a].read_text() for a in ("ardupilot", "px4")},
            "netns": args.netns if remote_scheduler(args) else None,
            "stand_in_s": args.stand_in, "slot_wait_s": 2.0 * draw_timeout_s(args.duration, args.speedup)}


def run_draw(autopilot: str, binary: str | None, k: int, spots, settings: dict) -> dict:
    """One draw, wherever it runs (a module-level function: any executor's worker can run it): its row.

    ``binary`` is the path the campaign was given; the worker flies the build at that path on its
    machine, else the one its own ``MAVSWARM_ARDUCOPTER`` / ``MAVSWARM_PX4`` names. The draw flies only
    in a loopback-only network namespace: the worker's own, or ``settings["netns"]`` entered for its
    processes; else its row is "not flown". It takes a free slot of this machine (:func:`draw_slot`)
    for its instance numbers, and writes into ``settings["out"]/AUTOPILOT/draw-KK`` (on the worker's
    machine). It never raises: an exception is the row's outcome (``error: ...``)."""
    try:
        with _sigterm_unwinds():
            return _run_draw(autopilot, binary, k, spots, settings)
    except Exception as exc:  # noqa: BLE001 - the campaign goes on; the row says what happened
        return {**_spots_row(spots), "outcome": f"error: {exc.__class__.__name__}: {exc} (on {platform.node()})"}


def _run_draw(autopilot: str, binary: str | None, k: int, spots, settings: dict) -> dict:
    opts = SimpleNamespace(**{**settings, "config_text": settings["config_text"][autopilot]})
    run_dir = Path(opts.out) / autopilot / f"draw-{k:02d}"
    run_dir.mkdir(parents=True, exist_ok=True)
    stand_in = opts.stand_in_s is not None
    prefix: list[str] = []
    if not stand_in:
        exe = resolve_binary(autopilot, binary)
        if exe is None:
            return {**_spots_row(spots), "outcome": f"not flown: no SITL build at {binary} on {platform.node()} "
                                                    f"(nor ${BINARY_ENV[autopilot]})"}
        if not only_loopback():
            prefix, why = worker_netns(opts.netns)
            if why:
                return {**_spots_row(spots), "outcome": f"not flown: {why}"}
    busy = (lambda *_a: "") if stand_in else instances_free
    with draw_slot(autopilot, 30.0 if stand_in else opts.slot_wait_s, getattr(opts, "slot_dir", None), busy,
                   name="mavswarm-stand-in" if stand_in else "mavswarm-sitl", count=len(spots)) as slot:
        if slot is None:
            return {**_spots_row(spots), "outcome": f"not flown: every {autopilot} slot on {platform.node()} "
                                                    "stayed busy (other SITL runs hold their instances)"}
        first = len(spots) * slot
        (run_dir / "draw.json").write_text(json.dumps(
            {"autopilot": autopilot, "draw": k, "slot": slot, "instances": list(range(first, first + len(spots))),
             "host": platform.node(), "pid": os.getpid(), "netns_prefix": prefix}))
        if stand_in:
            opts.first_instance = first
            return stand_in_flight(autopilot, k, spots, run_dir, opts)
        return fly_draw(autopilot, exe, spots, run_dir, opts, first, prefix)


def assembly_s(summary: dict) -> float | None:
    """Seconds from take-off (the bridge's "armed; climbing" event) to the formation assembled at hover;
    None when the flight never got there."""
    t = {}
    for ev in summary.get("events") or []:
        text = str(ev.get("event", ""))
        for key, start in (("armed", "armed; climbing"), ("assembled", "assembled at hover")):
            if text.startswith(start) and key not in t:
                t[key] = float(ev["t_s"])
    return t["assembled"] - t["armed"] if len(t) == 2 else None


def analyse_run(autopilot: str, sc, run: Path, row: dict) -> dict:
    """``row`` with one flight's figures: its summary, and its ticks against the reference simulator."""
    s = json.loads((run / "summary.json").read_text())
    row["assembly_s"] = assembly_s(s)
    if not (run / "ticks.csv").exists():  # ended before the loop (setup failed)
        row.update(outcome=s["outcome"], min_separation_m=s["min_separation_m"], run_dir=str(run))
        return row
    ticks = read_ticks(run / "ticks.csv")
    if not any(r["phase"] == "formation" for r in ticks):  # aborted before the formation
        row.update(outcome=s["outcome"], min_separation_m=s["min_separation_m"], run_dir=str(run),
                   assembly_min_separation_m=assembly_min_separation(ticks))
        return row
    tol = dict(tol_m=s.get("settle_tolerance_m") or SPACING_TOL_M, tol_m_s=s.get("settle_tolerance_m_s") or VELOCITY_TOL_M_S)
    rms, rms_smoothed = reference_rms_both(sc, ticks, RESPONSE[autopilot], sc.bridge.settle_window_s)
    row.update(outcome=s["outcome"], settling_time_s=s["settling_time_s"],
               settle_tolerance_m=tol["tol_m"], settle_tolerance_m_s=tol["tol_m_s"],
               noise_floor_m_s=s.get("noise_floor_m_s"),
               worst_spacing_error_m=s["worst_spacing_error_m"], min_separation_m=s["min_separation_m"],
               assembly_min_separation_m=assembly_min_separation(ticks),
               reference_rms=rms, reference_rms_smoothed=rms_smoothed,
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


def remote_scheduler(args) -> bool:
    """Are the draws dispatched to a Dask cluster that this script did not start?"""
    return getattr(args, "scheduler", None) not in (None, "local")


def campaign(autopilot: str, binary: Path | str, args, executor=None, settings: dict | None = None,
             progress=None) -> dict:
    """One autopilot's draws on ``executor`` (default: this process), their rows in draw order, and the totals."""
    from mavswarm.executors import InProcess, executor_for

    settings = settings or draw_settings(args)
    sc = campaign_scenario(autopilot, settings)
    count = 1 + len(sc.formation.followers)
    rng = np.random.default_rng(args.seed)
    # here, in draw order: the same spots on any executor
    draws = [draw_spots(rng, count) for _ in range(args.draws)]
    guard = sc.bridge.min_separation_m
    if progress is None:
        def progress(k: int, row: dict) -> None:
            print(json.dumps({"autopilot": autopilot, "draw": k, **row}), file=sys.stderr, flush=True)
    rows: list[dict | None] = [None] * len(draws)
    tasks = ((k, run_draw, (autopilot, str(binary), k, spots, settings)) for k, spots in enumerate(draws))
    with executor_for(executor, InProcess) as ex:
        # one draw per worker; on this machine, no more at once than it has slots (a cluster's are per machine)
        window = ex.workers if remote_scheduler(args) else min(ex.workers, slots(autopilot, count))
        for k, row in ex.run_unordered(tasks, max(1, window)):
            if rows[k] is None:  # once, whatever a cluster re-sends
                rows[k] = row
                progress(k, row)
    return summarise(rows, str(binary), guard)


def campaign_scenario(autopilot: str, settings: dict):
    """The scenario every draw of ``autopilot`` flies (its config with ``--override`` and ``--bridge``): how
    many vehicles, which guard."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        text = settings["config_text"][autopilot]
        return load_scenario(draw_config(autopilot, Path(d), settings["bridge"], override_doc=settings["override_doc"],
                                         config_text=text))


def run_campaign(args, executor=None, progress=None) -> dict:
    """The campaign's JSON document: every autopilot's draws on ``executor`` (default: the one the
    options ask for, made here and closed at the end: this process, a local pool, or Dask)."""
    from mavswarm.executors import executor_for, make_executor

    binaries = {"ardupilot": args.arducopter, "px4": args.px4}
    settings = draw_settings(args)
    out = {"machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                       "python": platform.python_version()},
           "draws_per_autopilot": args.draws, "seed": args.seed, "duration_s": args.duration,
           "speedup": args.speedup, "square_m": SQUARE_M, "min_apart_m": MIN_APART_M, "bridge_overrides": args.bridge,
           "override": args.override}
    with executor_for(executor, lambda: make_executor(args.workers, args.scheduler, args.draws)) as ex:
        out["executor"] = ex.describe()
        print(f"bench/sitl.py: draws on {ex.describe()}", file=sys.stderr, flush=True)
        for a in args.autopilot:
            binary = binaries[a] or ("stand-in" if args.stand_in is not None else "")
            out[a] = campaign(a, binary, args, ex, settings, None if progress is None else
                              (lambda k, row, a=a: progress(a, k, row)))
            if args.figure:
                png = draw_figure(a, out[a]["rows"], args.figure.replace("{autopilot}", a))
                if png is not None:
                    out[a]["figure"] = str(png)
    return out


def summarise(rows: list[dict], binary: str, guard: float) -> dict:
    """One autopilot's campaign figures from its rows."""
    seps = [r["min_separation_m"] for r in rows if isinstance(r.get("min_separation_m"), (int, float))]
    asm = [r["assembly_s"] for r in rows if isinstance(r.get("assembly_s"), (int, float))]
    settle = [r["settling_time_s"] for r in rows
              if r.get("outcome") == "converged" and isinstance(r.get("settling_time_s"), (int, float))]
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
        "vehicles": max((len(r.get("spots_ne_m") or ()) for r in rows), default=0),
        # issue 21's bar: the assembly done within 60 s of take-off, in every draw
        "assembly_s_max": max(asm) if asm else None,
        "assembled_within_60_s": sum(a <= 60.0 for a in asm),
        "settling_s_median": float(np.median(settle)) if settle else None,
        "settling_s_p90": float(np.percentile(settle, 90)) if settle else None,
        "rows": rows,
    }


def draw_figure(autopilot: str, rows: list[dict], png: str) -> Path | None:
    """The first crossing draw that flew to the end (else the first such draw) into ``png``."""
    flown = [r for r in rows if r.get("run_dir") and r.get("worst_spacing_error_m") is not None
             and (Path(r["run_dir"]) / "ticks.csv").exists()]  # a cluster's run directories may be elsewhere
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


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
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
    ap.add_argument("--netns", default=None,
                    help="make this loopback-only network namespace and run inside it (with --scheduler "
                         "tcp://...: the namespace each worker runs its draws in, as root)")
    ap.add_argument("--workers", type=int, default=1,
                    help="draws at once on this machine (default 1; with --scheduler local: Dask workers)")
    ap.add_argument("--scheduler", default=None, metavar="ADDR",
                    help="run the draws on a Dask cluster: tcp://HOST:PORT of its scheduler, or 'local'")
    ap.add_argument("--stand-in", type=float, default=None, metavar="SECONDS",
                    help="fly nothing: each row computed from its spots (even draws take SECONDS); tests the dispatch")
    ap.add_argument("--reanalyse", default=None, metavar="JSON",
                    help="fly nothing: recompute a campaign's figures from its JSON's run directories")
    return ap.parse_args(argv)


def main() -> int:
    args = parse_args()
    if args.reanalyse:
        return reanalyse(Path(args.reanalyse))
    if not 1 <= args.draws <= 1000 or not args.duration > 0 or not 0 < args.speedup <= 20:
        print("bench/sitl.py: --draws 1..1000, --duration > 0, --speedup in (0, 20]", file=sys.stderr)
        return 2
    if not 1 <= args.workers <= 64 or (args.stand_in is not None and not 0 <= args.stand_in <= 60):
        print("bench/sitl.py: --workers 1..64, --stand-in 0..60 s", file=sys.stderr)
        return 2
    if args.scheduler is not None and args.scheduler != "local":
        from mavswarm.plan import SCHEDULER_RE

        if not SCHEDULER_RE.match(args.scheduler):
            print(f"bench/sitl.py: --scheduler: expected tcp://HOST:PORT or 'local', got {args.scheduler!r}",
                  file=sys.stderr)
            return 2
    stand_in = args.stand_in is not None
    binaries = {"ardupilot": args.arducopter, "px4": args.px4}
    # a cluster's workers check their own builds: here, only that a path is named
    missing = [] if stand_in else [a for a in args.autopilot if not binaries[a] or not (
        remote_scheduler(args) or Path(binaries[a]).is_file())]
    if missing:
        print(f"bench/sitl.py: not run: no SITL build for {', '.join(missing)} (--arducopter / MAVSWARM_ARDUCOPTER, "
              f"--px4 / MAVSWARM_PX4)", file=sys.stderr)
        return 2
    if not stand_in and not remote_scheduler(args) and not only_loopback():
        if args.netns:
            enter_netns(args.netns)  # before any executor: the pool's processes, a local cluster's workers are in it
        print("bench/sitl.py: SITL listens on every interface: run inside a loopback-only network namespace "
              "(--netns NAME makes one)", file=sys.stderr)
        return 2
    from mavswarm.executors import ExecutorError

    def on_term(signum, _frame):  # unwinds: the executor is terminated, every draw's SITL instances stopped
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_term)
    try:
        out = run_campaign(args)
    except ExecutorError as exc:
        print(f"bench/sitl.py: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bench/sitl.py: interrupted (the finished draws' rows are above)", file=sys.stderr)
        return 130
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
