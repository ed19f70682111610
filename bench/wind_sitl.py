"""Real ArduCopter SITL in wind: one vehicle station-keeping, recorded at 10 Hz; prints JSON.

    python bench/wind_sitl.py station --arducopter PATH --netns NAME [--wind-speed 6] [--turbulence 1]
                                      [--direction 45] [--calm-s 40] [--wind-s 60] [--csv OUT.csv]

One ArduCopter SITL instance (a free slot of bench/sitl.py's, so it never takes another run's instances)
takes off in GUIDED to 10 m and is held there by the bridge's kind of set-point: a zero horizontal velocity
(SET_POSITION_TARGET_LOCAL_NED, velocity only, 20 Hz; the vertical velocity a P loop on the altitude). The
flight has phases: ``calm`` (no wind), then the wind is switched on (``SIM_WIND_SPD``, ``SIM_WIND_DIR``,
``SIM_WIND_TURB``; ``SIM_WIND_T 1``: the same wind at every height, where ArduPilot's default square-root
profile below ``SIM_WIND_T_ALT`` 60 m would give 6 * sqrt(10/60) = 2.45 m/s at 10 m), ``onset`` (the first
20 s after, while the wind slews in with ``SIM_WIND_TC`` 5 s and the controller's integrators take it up),
``wind`` (the rest). Every LOCAL_POSITION_NED is a row. The figures per steady phase: the horizontal
distance from the hold point (where the vehicle was when the zero set-point began: RMS, max, mean offset)
and the horizontal velocity (RMS: the set-point is zero, so the velocity is the velocity error).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def bench_sitl():
    """bench/sitl.py as a module (its SITL starter, slots, namespace handling)."""
    spec = importlib.util.spec_from_file_location("bench_sitl", REPO / "bench" / "sitl.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


VELOCITY_TYPE_MASK = 0x0DC7
ALT_M = 10.0
ONSET_S = 20.0


class Link:
    """A pymavlink link to one SITL instance, with the few commands a station-keeping flight needs."""

    def __init__(self, connection: str, timeout_s: float = 60.0):
        from pymavlink import mavutil

        self.mavutil = mavutil
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.m = mavutil.mavlink_connection(connection, source_system=250, autoreconnect=False)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        if self.m.wait_heartbeat(timeout=30) is None:
            raise TimeoutError(f"{connection}: no heartbeat")
        self.target = self.m.target_system

    def set_param(self, name: str, value: float, timeout_s: float = 5.0) -> None:
        mav = self.m.mav
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            mav.param_set_send(self.target, 1, name.encode(), float(value),
                               self.mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            msg = self.m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if msg is not None and msg.param_id == name and abs(msg.param_value - value) < 1e-3:
                return
        raise TimeoutError(f"param {name}={value} not acknowledged")

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.target, 1, cmd, 0, *p)

    def message_interval(self, msg_id: int, hz: float) -> None:
        self.command(self.mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def velocity(self, vn: float, ve: float, vd: float) -> None:
        t_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        self.m.mav.set_position_target_local_ned_send(t_ms, self.target, 1, 1, VELOCITY_TYPE_MASK,
                                                      0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)

    def heartbeat(self) -> None:
        self.m.mav.heartbeat_send(6, 8, 0, 0, 0)


def arm_and_take_off(link: Link, alt_m: float = ALT_M, timeout_s: float = 180.0) -> None:
    """GUIDED, arm (retried until the EKF and the pre-arm checks allow it), take off to ``alt_m``."""
    ml = link.mavutil.mavlink
    deadline = time.monotonic() + timeout_s
    next_try = 0.0
    while time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_try:
            link.heartbeat()
            link.m.mav.set_mode_send(link.target, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
            link.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            next_try = now + 2.0
        msg = link.m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() == link.target and msg.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED \
                and msg.custom_mode == 4:
            break
    else:
        raise TimeoutError("not armed in GUIDED")
    link.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt_m)
    while time.monotonic() < deadline:
        msg = link.m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1.0)
        if msg is not None and msg.relative_alt / 1000.0 > alt_m - 0.3:
            return
    raise TimeoutError("take-off did not reach its altitude")


def hold(link: Link, seconds: float, phase_of, rows: list, t0: float, d_target: float) -> None:
    """Zero horizontal velocity set-points at 20 Hz for ``seconds``; every LOCAL_POSITION_NED a row
    ``(t_s, phase, n, e, d, vn, ve, vd)``; ``phase_of(t_s)`` names the phase."""
    end = time.monotonic() + seconds
    next_sp = next_hb = 0.0
    d_now = d_target
    while (now := time.monotonic()) < end:
        if now >= next_sp:
            link.velocity(0.0, 0.0, float(np.clip(0.8 * (d_target - d_now), -1.0, 1.0)))
            next_sp = now + 0.05
        if now >= next_hb:
            link.heartbeat()
            next_hb = now + 1.0
        msg = link.m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
        if msg is None:
            continue
        d_now = msg.z
        t_s = now - t0
        rows.append((t_s, phase_of(t_s), msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))


def station_figures(rows: list, hold_ne: tuple[float, float]) -> dict:
    """Per phase: horizontal distance from the hold point (RMS, max, mean offset N/E) and horizontal speed RMS."""
    out = {}
    for phase in dict.fromkeys(r[1] for r in rows):
        a = np.array([r[2:8] for r in rows if r[1] == phase], float)
        dn, de = a[:, 0] - hold_ne[0], a[:, 1] - hold_ne[1]
        fn, fe = dn - dn.mean(), de - de.mean()
        out[phase] = {"samples": len(a),
                      "position_error_rms_m": float(np.sqrt((dn ** 2 + de ** 2).mean())),
                      "position_error_max_m": float(np.sqrt(dn ** 2 + de ** 2).max()),
                      "mean_offset_ne_m": [float(dn.mean()), float(de.mean())],
                      "position_wander_rms_m": float(np.sqrt((fn ** 2 + fe ** 2).mean())),
                      "velocity_error_rms_m_s": float(np.sqrt((a[:, 3] ** 2 + a[:, 4] ** 2).mean())),
                      "velocity_error_max_m_s": float(np.sqrt(a[:, 3] ** 2 + a[:, 4] ** 2).max())}
    return out


HEADER = """\
# ArduCopter SITL 4.7.0-dev (ArduPilot upstream 90700977c5; ./waf configure --board sitl && ./waf copter; frame +,
# copter.parm defaults, eeprom wiped, --speedup 1), one vehicle in GUIDED at {alt:g} m held by zero horizontal
# velocity set-points (SET_POSITION_TARGET_LOCAL_NED type_mask 0x0DC7, 20 Hz; vertical a P loop on the altitude).
# Phases: calm (no wind); at the first onset row SIM_WIND_SPD {spd:g}, SIM_WIND_DIR {dir:g} (deg, where the wind
# comes from), SIM_WIND_TURB {turb:g}, SIM_WIND_T 1 (no height profile: {spd:g} m/s at {alt:g} m), SIM_WIND_TC 5
# (default) are set; onset = the first {onset:g} s after, wind = the rest. Rows: every LOCAL_POSITION_NED (10 Hz),
# NED metres / m/s in the vehicle's local frame; hold_n_m/hold_e_m = where the zero set-point began.
# Command: python bench/wind_sitl.py station --arducopter ARDUPILOT/build/sitl/bin/arducopter --netns NAME
#          --wind-speed {spd:g} --turbulence {turb:g} --direction {dir:g} --calm-s {calm:g} --wind-s {wind:g}
"""


def write_csv(path: Path, rows: list, hold_ne, args) -> None:
    with open(path, "w") as fh:
        fh.write(HEADER.format(alt=ALT_M, spd=args.wind_speed, dir=args.direction, turb=args.turbulence,
                               onset=ONSET_S, calm=args.calm_s, wind=args.wind_s))
        fh.write(f"# hold_n_m={hold_ne[0]:.3f} hold_e_m={hold_ne[1]:.3f}\n")
        fh.write("t_s,phase,n_m,e_m,d_m,vn_m_s,ve_m_s,vd_m_s\n")
        for t, ph, n, e, d, vn, ve, vd in rows:
            fh.write(f"{t:.3f},{ph},{n:.3f},{e:.3f},{d:.3f},{vn:.3f},{ve:.3f},{vd:.3f}\n")


def start_arducopter(sb, binary: Path, first: int, count: int, out_dir: Path, params: dict | None = None,
                     spots_ne_m=None, speedup: float = 1.0, scenario=None, prefix=(), autopilot: str = "ardupilot"):
    """Start ``count`` SITL instances from ``first`` (mavswarm.sitl_instances' plan for ``scenario``'s vehicles,
    default the autopilot config's, the first ``count`` of them), ArduCopter ``params`` appended to each
    instance's defaults; ``(processes, instances)``."""
    import dataclasses

    from mavswarm.config import load_scenario
    from mavswarm.sitl_instances import plan_swarm

    sc = scenario or load_scenario(sb.CONFIGS[autopilot])
    plan = plan_swarm(sc, autopilot, binary, out_dir, speedup=speedup, first_instance=first, spots_ne_m=spots_ne_m)
    if autopilot != "ardupilot":  # PX4 takes parameters at boot from PX4_PARAM_<NAME> in its environment
        env = {f"PX4_PARAM_{k}": f"{v:g}" for k, v in (params or {}).items()}
        insts = [dataclasses.replace(i, env={**i.env, **env}) for i in plan.instances[:count]]
        return sb.start_instances(dataclasses.replace(plan, instances=tuple(insts)), list(prefix)), insts
    extra = "".join(f"{k} {v:g}\n" for k, v in (params or {}).items())
    insts = [dataclasses.replace(i, files={**i.files, "instance.parm": i.files["instance.parm"] + extra})
             for i in plan.instances[:count]]
    return sb.start_instances(dataclasses.replace(plan, instances=tuple(insts)), list(prefix)), insts


def station(args) -> dict:
    sb = bench_sitl()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with sb.draw_slot("ardupilot", 600.0) as slot:
        if slot is None:
            raise RuntimeError("no free ArduCopter slot")
        first = sb.DRAW_VEHICLES * slot
        procs, insts = start_arducopter(sb, Path(args.arducopter), first, 1, out_dir,
                                        {"SIM_WIND_T": 1, "SIM_WIND_DIR": args.direction})
        try:
            link = Link(insts[0].connection)
            ml = link.mavutil.mavlink
            link.message_interval(ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
            link.message_interval(ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0)
            arm_and_take_off(link)
            rows: list = []
            t0 = time.monotonic()
            hold(link, 3.0, lambda t: "settle", rows, t0, -ALT_M)
            hold_ne = (rows[-1][2], rows[-1][3])
            rows.clear()
            t0 = time.monotonic()
            hold(link, args.calm_s, lambda t: "calm", rows, t0, -ALT_M)
            link.set_param("SIM_WIND_TURB", args.turbulence)
            link.set_param("SIM_WIND_SPD", args.wind_speed)
            t_on = time.monotonic() - t0
            hold(link, args.wind_s + ONSET_S, lambda t: "onset" if t < t_on + ONSET_S else "wind", rows, t0, -ALT_M)
            link.m.mav.set_mode_send(link.target, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)  # LAND
        finally:
            sb.stop_all(procs)
    if args.csv:
        write_csv(Path(args.csv), rows, hold_ne, args)
    return {"wind_speed_m_s": args.wind_speed, "turbulence_m_s": args.turbulence, "direction_deg": args.direction,
            "wind_on_at_s": round(t_on, 2), "hold_ne_m": hold_ne, "phases": station_figures(rows, hold_ne)}


def wind_params(speed_m_s: float, turbulence_m_s: float, direction_deg: float) -> dict:
    """ArduCopter SITL's wind: the same at every height (SIM_WIND_T 1), from ``direction_deg``."""
    return {"SIM_WIND_T": 1, "SIM_WIND_SPD": speed_m_s, "SIM_WIND_TURB": turbulence_m_s, "SIM_WIND_DIR": direction_deg}


def fly_formation(sb, binary: Path, spots, run_dir: Path, params: dict, duration_s: float, speedup: float,
                  overrides=(), during=None, first: int | None = None) -> dict:
    """One flight of configs/ardupilot-sitl.yaml on three SITL instances at ``spots`` with ``params``;
    ``during(proc, run_dir, insts)``, when given, runs beside the flight (a fault injector). The row
    (bench/sitl.py's analyse_run) with ``run``: the run directory."""
    import subprocess

    from mavswarm.config import load_scenario

    run_dir.mkdir(parents=True, exist_ok=True)
    config = sb.draw_config("ardupilot", run_dir, list(overrides), first_instance=first)
    sc = load_scenario(config)
    procs, insts = start_arducopter(sb, binary, first, 3, run_dir / "sitl", params, spots, speedup, sc)
    t0 = time.monotonic()
    code = None
    try:
        cmd = [sys.executable, "-m", "mavswarm.cli", "fly", str(config), "--duration", f"{duration_s:g}",
               "--log-dir", str(run_dir / "runs"), "--speedup", f"{speedup:g}"]
        with open(run_dir / "fly.log", "w") as log:
            fly = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
            extra = during(fly, run_dir, insts) if during else {}
            try:
                code = fly.wait(sb.draw_timeout_s(duration_s, speedup))
            except subprocess.TimeoutExpired:
                fly.kill()
                code = "timeout"
    finally:
        sb.stop_all(procs)
    row = {"spots_ne_m": [[round(a, 2), round(b, 2)] for a, b in spots], "exit": code,
           "wall_s": round(time.monotonic() - t0, 1), **(extra or {})}
    runs = sorted((run_dir / "runs").glob("*/summary.json"))
    if not runs:
        row["outcome"] = f"no summary (fly exit {code})"
        return row
    row = sb.analyse_run("ardupilot", sc, runs[-1].parent, row)
    row["run"] = str(runs[-1].parent)
    return row


def formation_figures(ticks: list[dict], tail_s: float = 30.0) -> dict:
    """Spacing and velocity error RMS (per follower axis pooled) over the formation, and over its last ``tail_s``."""
    f = [r for r in ticks if r["phase"] == "formation"]
    if not f:
        return {}
    names = sorted({k[:-5] for k in f[0] if k.endswith("_dx_m")})
    t = np.array([float(r["t_s"]) for r in f])
    dxy = np.array([[[float(r[f"{n}_dx_m"]), float(r[f"{n}_dy_m"])] for n in names] for r in f])
    zxy = np.array([[[float(r[f"{n}_zx_m_s"]), float(r[f"{n}_zy_m_s"])] for n in names] for r in f])
    tail = t >= t[-1] - tail_s
    rms = lambda a: float(np.sqrt((a ** 2).sum(-1).mean()))  # noqa: E731 - per follower: |error| RMS
    return {"formation_s": float(t[-1] - t[0]), "spacing_error_rms_m": rms(dxy), "velocity_error_rms_m_s": rms(zxy),
            f"spacing_error_rms_last_{tail_s:g}s_m": rms(dxy[tail]),
            f"velocity_error_rms_last_{tail_s:g}s_m_s": rms(zxy[tail]),
            "spacing_mean_last_m": {n: [float(v) for v in dxy[tail, i].mean(0)] for i, n in enumerate(names)}}


def airspeed_figures(ticks: list[dict], speed_m_s: float, direction_deg: float, target_m_s=(5.0, 5.0)) -> dict:
    """Where the wind takes the airframe in the formation: each vehicle's airspeed (ground velocity minus the
    wind, which blows *from* ``direction_deg``), the leader's ground speed against its target, and how far the
    followers fall short of their set-points (|cmd - v|)."""
    f = [r for r in ticks if r["phase"] == "formation"]
    if not f:
        return {}
    w = -speed_m_s * np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg))])
    out = {"wind_to_ne_m_s": [float(x) for x in w],
           "target_airspeed_m_s": float(np.hypot(*(np.array(target_m_s) - w)))}
    for nm in ["leader", *sorted({k[:-5] for k in f[0] if k.endswith("_dx_m")})]:
        v = np.array([[float(r[f"{nm}_vn_m_s"]), float(r[f"{nm}_ve_m_s"])] for r in f])
        air = np.hypot(*(v - w).T)
        d = {"airspeed_max_m_s": float(air.max()), "airspeed_p95_m_s": float(np.percentile(air, 95)),
             "ground_speed_mean_m_s": float(np.hypot(*v.T).mean())}
        if nm != "leader":
            c = np.array([[float(r[f"{nm}_cmd_vn_m_s"]), float(r[f"{nm}_cmd_ve_m_s"])] for r in f])
            short = np.hypot(*(c - v).T)
            d.update(shortfall_rms_m_s=float(np.sqrt((short ** 2).mean())),
                     shortfall_over_0_5_fraction=float((short > 0.5).mean()))
        out[nm] = d
    return out


FORMATION_COLS = ["leader_n_m", "leader_e_m", "leader_alt_m", "leader_vn_m_s", "leader_ve_m_s"] + [
    f"follower{i}_{k}" for i in (2, 3) for k in ("n_m", "e_m", "alt_m", "vn_m_s", "ve_m_s", "dx_m", "dy_m",
                                                 "zx_m_s", "zy_m_s", "cmd_vn_m_s", "cmd_ve_m_s")] + ["min_separation_m"]


def write_formation_csv(path: Path, ticks: list[dict], header: str) -> None:
    f = [r for r in ticks if r["phase"] == "formation"][::2]
    t0 = float(f[0]["t_s"])
    with open(path, "w") as fh:
        fh.write(header)
        fh.write(",".join(["t_s", *FORMATION_COLS]) + "\n")
        for r in f:
            fh.write(",".join([f"{float(r['t_s']) - t0:.3f}", *(r[c] for c in FORMATION_COLS)]) + "\n")


def read_station_csv(path: Path) -> tuple[list, tuple[float, float]]:
    """A station-keeping recording (:func:`write_csv`): its rows as :func:`hold` makes them, and the hold point."""
    import csv

    lines = Path(path).read_text().splitlines()
    hold_line = next(ln for ln in lines if ln.startswith("# hold_n_m="))
    hold_ne = tuple(float(kv.split("=")[1]) for kv in hold_line[2:].split())
    rows = [(float(r["t_s"]), r["phase"], *(float(r[k]) for k in ("n_m", "e_m", "d_m", "vn_m_s", "ve_m_s", "vd_m_s")))
            for r in csv.DictReader(ln for ln in lines if not ln.startswith("#"))]
    return rows, hold_ne


def read_formation_csv(path: Path) -> list[dict]:
    """A formation recording (:func:`write_formation_csv`) as ticks.csv rows of the formation phase."""
    import csv

    lines = [ln for ln in Path(path).read_text().splitlines() if not ln.startswith("#")]
    return [{**r, "phase": "formation"} for r in csv.DictReader(lines)]


def reanalyse(path: Path) -> dict:
    """A formation row's figures again from its run directory (``"run"``) and wind."""
    sb = bench_sitl()
    row = json.loads(path.read_text())
    ticks = sb.read_ticks(Path(row["run"]) / "ticks.csv")
    w = row["wind"]
    row["figures"] = formation_figures(ticks)
    row["airspeed"] = airspeed_figures(ticks, w["SIM_WIND_SPD"], w["SIM_WIND_DIR"])
    return row


def formation(args) -> dict:
    sb = bench_sitl()
    rng = np.random.default_rng(args.seed)
    spots = [sb.draw_spots(rng) for _ in range(args.draw + 1)][-1]
    params = {**wind_params(args.wind_speed, args.turbulence, args.direction),
              **{k: float(v) for k, _, v in (kv.partition("=") for kv in args.param)}}
    with sb.draw_slot("ardupilot", 600.0) as slot:
        if slot is None:
            raise RuntimeError("no free ArduCopter slot")
        row = fly_formation(sb, Path(args.arducopter), spots, Path(args.out), params, args.duration, args.speedup,
                            args.bridge, first=sb.DRAW_VEHICLES * slot)
    if "run" in row:
        ticks = sb.read_ticks(Path(row["run"]) / "ticks.csv")
        row["wind"] = params
        row["figures"] = formation_figures(ticks)
        row["airspeed"] = airspeed_figures(ticks, args.wind_speed, args.direction)
        if args.csv:
            write_formation_csv(Path(args.csv), ticks, FORMATION_HEADER.format(
                spd=args.wind_speed, turb=args.turbulence, dir=args.direction, seed=args.seed, draw=args.draw,
                speedup=args.speedup, duration=args.duration, outcome=row.get("outcome"),
                settling=row.get("settling_time_s"), sep=row.get("min_separation_m"), spots=row["spots_ne_m"]))
    return row


FORMATION_HEADER = """\
# ArduCopter SITL 4.7.0-dev (ArduPilot upstream 90700977c5; ./waf configure --board sitl && ./waf copter; frame +,
# copter.parm defaults, eeprom wiped), three instances, --speedup {speedup:g}, each with SIM_WIND_T 1 (no height
# profile), SIM_WIND_SPD {spd:g}, SIM_WIND_DIR {dir:g} (deg, from), SIM_WIND_TURB {turb:g} in its defaults from boot;
# mavswarm fly configs/ardupilot-sitl.yaml --duration {duration:g} --speedup {speedup:g}, take-off spots {spots} (N, E m
# from the leader; bench/sitl.py's draw {draw} of seed {seed}), as run by: python bench/wind_sitl.py formation
# --netns NAME --wind-speed {spd:g} --turbulence {turb:g} --direction {dir:g} --seed {seed} --draw {draw}
# --speedup {speedup:g} --duration {duration:g} (ARDUPILOT/build/sitl/bin/arducopter from $MAVSWARM_ARDUCOPTER).
# The formation phase of ticks.csv from its first tick, every 2nd tick (10 Hz); t_s from the engagement; errors
# dx/dy (m) and zx/zy (m/s) as the bridge logged them; outcome {outcome}, settling {settling} s, min separation {sep} m
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=["station", "formation"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--draw", type=int, default=0, help="formation: which of bench/sitl.py's draws of --seed")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--bridge", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="formation: another ArduCopter parameter in every instance's defaults (e.g. ANGLE_MAX=4500)")
    ap.add_argument("--arducopter", default=os.environ.get("MAVSWARM_ARDUCOPTER"),
                    help="the build (default $MAVSWARM_ARDUCOPTER)")
    ap.add_argument("--netns", default=None)
    ap.add_argument("--wind-speed", type=float, default=6.0)
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--direction", type=float, default=45.0)
    ap.add_argument("--calm-s", type=float, default=40.0)
    ap.add_argument("--wind-s", type=float, default=60.0)
    ap.add_argument("--csv", default=None)
    ap.add_argument("--out", default="/tmp/mavswarm-wind")
    args = ap.parse_args(argv)
    if not args.arducopter or not Path(args.arducopter).is_file():
        print(f"bench/wind_sitl.py: --arducopter {args.arducopter}: no such file", file=sys.stderr)
        return 2
    sb = bench_sitl()
    if not sb.only_loopback():
        if not args.netns:
            print("bench/wind_sitl.py: run inside a loopback-only network namespace (--netns NAME)", file=sys.stderr)
            return 2
        sb.enter_netns(args.netns)  # re-runs this script (sys.argv) inside it
    print(json.dumps(station(args) if args.what == "station" else formation(args), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
