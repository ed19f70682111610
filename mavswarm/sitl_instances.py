"""What a swarm of real SITL instances needs: instance numbers, system ids, homes, ports, command lines.

:func:`plan_swarm` turns a scenario (N = the leader and its followers) and an autopilot build into a
:class:`SwarmPlan`: one :class:`Instance` per vehicle, with the command line, environment and files
the autopilot needs and the connection string the bridge opens. Nothing is started here (that is
:mod:`mavswarm.sitl_launcher`'s job); every problem a user can fix is a :class:`SitlError` whose one
line says what to change.

What each autopilot needs (the command lines of docs/bridge.md, "Real autopilots")
------------------------------------------------------------------------------------
ArduCopter SITL (``build/sitl/bin/arducopter``)
    ``arducopter -I i --base-port P --model + --speedup S --home LAT,LON,ALT,0 --defaults
    copter.parm,instance.parm --sysid i+1 --serial0 tcp:0 -w``: SERIAL0 listens on TCP ``P``
    (``tcp:0`` = the base port, and boots without waiting for a client); ``--base-port`` after
    ``-I`` so the port is exactly ``P``; ``-I i`` still moves the instance's other ports
    (RC in: UDP 5501 + 10 i) by 10 i. Defaults: ``Tools/autotest/default_params/copter.parm`` of
    the binary's tree. The bridge connects with ``tcp:127.0.0.1:P``.
PX4 SITL, SIH quadrotor (``build/px4_sitl_default/bin/px4``)
    ``PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx
    PX4_HOME_LAT/LON/ALT=... px4 -i i -d -w DIR ETC``, ``ETC`` the build's ``etc`` directory. PX4
    fixes its system id (``MAV_SYS_ID = i + 1``) and its ports by the instance number: the API
    (offboard) link is pushed to UDP ``14540 + i``, which the bridge opens with
    ``udpin:127.0.0.1:14540+i``; instances above 9 share 14549, so a swarm ends at instance 9.
    Instance ``i`` holds a POSIX lock on ``/tmp/px4_lock-i`` while it runs, in every network namespace.

Instance numbers and system ids
-------------------------------
Vehicle ``k`` of the swarm (0 the leader, then the followers in the formation's order) is
instance ``K + k`` with system id ``K + k + 1`` (as PX4 forces it). ``K`` (``first_instance``) is
by default the lowest for which every instance of the swarm is free on this machine (its ports
bindable on 127.0.0.1, no PX4 lock held); given, it is checked and a busy one is an error.

Take-off spots
--------------
The scenario has no take-off positions (the bridge assembles the formation from wherever the
vehicles are), so the swarm takes off from a grid ``spacing_m`` (3 m) apart: ``ceil(sqrt(N))``
vehicles per row eastwards, rows southwards, the leader at ``home`` (the autopilot's own default
home unless given: ArduPilot's CMAC field, PX4's Zurich).
"""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import ConfigError, Endpoint, Scenario, VehiclesConfig, load_scenario, load_scenario_text

__all__ = ["SitlError", "Instance", "SwarmPlan", "plan_swarm", "takeoff_grid_ne_m", "offset_home",
           "instance_busy", "block_busy", "swarm_scenario", "block_endpoints", "instance_ports", "connection_for",
           "max_instances", "vehicles_yaml",
           "with_instances", "binary_from_env", "AUTOPILOTS", "BINARY_ENV", "DEFAULT_HOMES"]

AUTOPILOTS = ("ardupilot", "px4")
NAMES = {"ardupilot": "ArduCopter", "px4": "PX4"}
#: where each autopilot's build is named when --binary is not given
BINARY_ENV = {"ardupilot": "MAVSWARM_ARDUCOPTER", "px4": "MAVSWARM_PX4"}
#: the autopilots' own default homes (lat_deg, lon_deg, alt_m)
DEFAULT_HOMES = {"ardupilot": (-35.363261, 149.165230, 584.0), "px4": (47.397742, 8.545594, 489.4)}
ARDUPILOT_BASE_PORT = 5760  # SERIAL0 of instance 0; instance i at + 10 i
ARDUPILOT_RC_IN_PORT = 5501  # UDP, + 10 i: tells whether instance i runs in this network namespace
PX4_API_PORT = 14540  # + i
PX4_LAST_INSTANCE = 9  # above, PX4 pushes every instance's API link to 14549
PX4_AIRFRAME = "10040"  # SIH quadrotor X
#: vehicles-section timeouts that suit each autopilot's boot (configs/*-sitl.yaml)
TIMEOUTS_S = {"ardupilot": (15.0, 120.0), "px4": (15.0, 60.0)}
AUTO_SEARCH = 64  # instance numbers tried for a free block


class SitlError(ValueError):
    """Bad input for a SITL swarm (a missing binary, a port in use, too many instances): one line."""


@dataclass(frozen=True)
class Instance:
    """One SITL instance of the swarm and how the bridge reaches it."""

    role: str  # leader | follower<id>
    follower_id: int | None  # None for the leader
    number: int  # the autopilot's instance number (-I i / -i i)
    system_id: int
    home: tuple[float, float, float]  # lat_deg, lon_deg, alt_m
    port: int  # TCP (ArduPilot SERIAL0) or UDP (PX4's API link) on 127.0.0.1
    connection: str  # the pymavlink connection string the bridge opens
    argv: tuple[str, ...]
    env: dict = field(default_factory=dict, compare=False)  # added to the supervisor's environment
    directory: Path = Path(".")  # its working directory
    log_path: Path = Path("sitl.log")  # its merged stdout and stderr
    files: dict = field(default_factory=dict, compare=False)  # name -> text, written into directory

    @property
    def transport(self) -> str:
        """``tcp`` or ``udp``: how its heartbeat is read."""
        return self.connection.split(":", 1)[0].replace("udpin", "udp")

    def describe(self, autopilot: str) -> str:
        """``follower3 (ArduCopter instance 2, sysid 3, tcp:127.0.0.1:5780)``."""
        return f"{self.role} ({NAMES[autopilot]} instance {self.number}, sysid {self.system_id}, {self.connection})"


@dataclass(frozen=True)
class SwarmPlan:
    """The instances of one swarm, leader first."""

    autopilot: str
    binary: Path
    workdir: Path
    speedup: float
    instances: tuple[Instance, ...]
    timeouts_s: tuple[float, float]  # the vehicles section's heartbeat_timeout_s, ready_timeout_s

    @property
    def name(self) -> str:
        return NAMES[self.autopilot]


def binary_from_env(autopilot: str) -> str | None:
    """The build named by ``MAVSWARM_ARDUCOPTER`` / ``MAVSWARM_PX4`` (None when unset)."""
    return os.environ.get(BINARY_ENV[autopilot]) or None


def takeoff_grid_ne_m(count: int, spacing_m: float) -> list[tuple[float, float]]:
    """``count`` take-off spots (north, east; m) relative to the leader's: rows of ``ceil(sqrt(count))``
    spots eastwards, ``spacing_m`` apart, rows ``spacing_m`` apart southwards."""
    cols = max(1, math.ceil(math.sqrt(count)))
    return [(-(k // cols) * spacing_m, (k % cols) * spacing_m) for k in range(count)]


def offset_home(home: tuple[float, float, float], north_m: float, east_m: float) -> tuple[float, float, float]:
    """``home`` moved ``north_m``, ``east_m`` (spherical Earth; exact to mm over a swarm's size)."""
    lat, lon, alt = home
    r = 6378137.0
    return (lat + math.degrees(north_m / r), lon + math.degrees(east_m / (r * math.cos(math.radians(lat)))), alt)


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a closed run's TIME_WAIT is no user
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                return False
            raise
    return True


#: PX4's lock file prefix (LOCK_FILE_PATH in platforms/posix/src/px4/common/main.cpp): /tmp, whatever TMPDIR says
PX4_LOCK_PREFIX = "/tmp/px4_lock"


def _px4_lock_held(number: int) -> str:
    """The lock file instance ``number`` of PX4 holds while it runs ('' when none does). PX4 takes a POSIX
    record lock on it (``fcntl(F_SETLK)``), which a ``flock`` does not see: tested with ``lockf``."""
    import fcntl

    path = Path(f"{PX4_LOCK_PREFIX}-{number}")
    if not path.exists():
        return ""
    try:
        with open(path, "a") as fh:
            fcntl.lockf(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.lockf(fh, fcntl.LOCK_UN)
    except OSError:  # held by a running instance (or another user's, which we may not start over either)
        return str(path)
    return ""


def instance_busy(autopilot: str, number: int, port: int | None) -> str:
    """What keeps instance ``number`` (and its bridge port ``port``) from starting here; '' when free."""
    if autopilot == "px4":
        lock = _px4_lock_held(number)
        if lock:
            return f"PX4 instance {number} is already running (it holds {lock})"
        if port is not None and not _port_free(port, socket.SOCK_DGRAM):
            return f"UDP 127.0.0.1:{port} (PX4 instance {number}'s API link) is in use"
        return ""
    rc_in = ARDUPILOT_RC_IN_PORT + 10 * number
    if rc_in <= 65535 and not _port_free(rc_in, socket.SOCK_DGRAM):
        return f"UDP 127.0.0.1:{rc_in} (ArduCopter instance {number}'s RC input) is in use"
    if port is not None and not _port_free(port, socket.SOCK_STREAM):
        return f"TCP 127.0.0.1:{port} (ArduCopter instance {number}'s SERIAL0) is in use"
    return ""


def instance_ports(autopilot: str, first: int, count: int, base_port: int | None = None) -> list[int]:
    """The bridge's port on 127.0.0.1 of each of instances ``first .. first + count - 1``: ArduCopter's
    SERIAL0 (TCP ``base_port`` + 10 k, default 5760 + 10 i), PX4's API link (UDP 14540 + i)."""
    if autopilot == "px4":
        return [PX4_API_PORT + first + k for k in range(count)]
    base = ARDUPILOT_BASE_PORT + 10 * first if base_port is None else base_port
    return [base + 10 * k for k in range(count)]


_ports = instance_ports


def connection_for(autopilot: str, port: int) -> str:
    """The pymavlink connection string the bridge opens for an instance on ``port``."""
    return f"{'udpin' if autopilot == 'px4' else 'tcp'}:127.0.0.1:{port}"


def block_endpoints(autopilot: str, first: int, count: int, base_port: int | None = None
                    ) -> list[tuple[int, int, int, str]]:
    """Vehicle k of a swarm from instance ``first``: ``(instance number, system id, port, connection)``,
    the leader first: instance ``first + k``, system id ``first + k + 1`` (as PX4 forces it)."""
    ports = instance_ports(autopilot, first, count, base_port)
    return [(first + k, first + k + 1, ports[k], connection_for(autopilot, ports[k])) for k in range(count)]


def max_instances(autopilot: str) -> int:
    """How many instances of ``autopilot`` one machine can run from instance 0 (PX4: 10, to instance 9;
    ArduCopter: its system ids, 1..255)."""
    return PX4_LAST_INSTANCE + 1 if autopilot == "px4" else 255


def block_busy(autopilot: str, first: int, count: int) -> str:
    """What keeps instances ``first .. first + count - 1`` (on their default ports) from starting here;
    '' when all are free. Out of range is an answer too (:class:`SitlError`'s line)."""
    try:
        _check_range(autopilot, first, count, None)
    except SitlError as exc:
        return str(exc)
    ports = instance_ports(autopilot, first, count)
    return next((b for b in (instance_busy(autopilot, first + k, ports[k]) for k in range(count)) if b), "")


def _check_range(autopilot: str, first: int, count: int, base_port: int | None) -> None:
    last = first + count - 1
    if autopilot == "px4":
        if last > PX4_LAST_INSTANCE:
            raise SitlError(f"{count} PX4 instances from instance {first} need instances up to {last}, but PX4 "
                            f"gives instances above {PX4_LAST_INSTANCE} one shared API port (14549): at most "
                            f"{PX4_LAST_INSTANCE + 1 - first} from instance {first}")
        return
    if last + 1 > 255:
        raise SitlError(f"{count} instances from instance {first} need system ids up to {last + 1} (> 255)")
    top = _ports(autopilot, first, count, base_port)[-1]
    if top > 65535:
        raise SitlError(f"{count} ArduCopter instances need TCP ports up to {top} (> 65535): "
                        f"choose a lower --base-port")


def _choose_first(autopilot: str, count: int, first: int | None, base_port: int | None) -> int:
    """The first instance number: ``first`` checked, or the lowest whose whole block is free."""
    if first is not None:
        _check_range(autopilot, first, count, base_port)
        ports = _ports(autopilot, first, count, base_port)
        for k in range(count):
            busy = instance_busy(autopilot, first + k, ports[k])
            if busy:
                raise SitlError(busy)
        return first
    if base_port is not None:  # its ports are fixed: a busy one is an error, whatever the instance numbers
        _check_range(autopilot, 0, count, base_port)
        for k, port in enumerate(_ports(autopilot, 0, count, base_port)):
            if not _port_free(port, socket.SOCK_STREAM):
                raise SitlError(f"TCP 127.0.0.1:{port} (the port of vehicle {k} from --base-port "
                                f"{base_port}) is in use")
    reason = ""
    for k0 in range(AUTO_SEARCH):
        try:
            _check_range(autopilot, k0, count, base_port)
        except SitlError as exc:
            raise SitlError(f"no free block of {count} instances: {reason or exc}") from None
        ports = _ports(autopilot, k0, count, base_port)
        busy = next((b for b in (instance_busy(autopilot, k0 + k, None if base_port is not None else ports[k])
                                 for k in range(count)) if b), "")
        if not busy:
            return k0
        reason = busy
    raise SitlError(f"no free block of {count} instances among the first {AUTO_SEARCH}: {reason}")


def _defaults_path(autopilot: str, binary: Path, defaults: str | Path | None) -> Path:
    if defaults is not None:
        p = Path(defaults)
        ok = p.is_dir() if autopilot == "px4" else p.is_file()
        if not ok:
            raise SitlError(f"--defaults {p}: no such {'directory' if autopilot == 'px4' else 'file'}")
        return p.resolve()
    real = binary.resolve()
    if autopilot == "px4":
        p = real.parent.parent / "etc"
        if not p.is_dir():
            raise SitlError(f"no etc directory beside {binary} (expected {p}): give --defaults ETC")
        return p
    parents = real.parents
    p = (parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm") if len(parents) > 3 else None
    if p is None or not p.is_file():
        raise SitlError(f"no Tools/autotest/default_params/copter.parm in the ArduPilot tree of {binary}: "
                        f"give --defaults FILE")
    return p


def _check_binary(autopilot: str, binary: str | Path | None) -> Path:
    if binary is None or not str(binary).strip():
        raise SitlError(f"no {NAMES[autopilot]} SITL binary: give --binary PATH or set {BINARY_ENV[autopilot]}")
    p = Path(binary)
    if not p.is_file():
        raise SitlError(f"{NAMES[autopilot]} SITL binary {p}: no such file")
    if not os.access(p, os.X_OK):
        raise SitlError(f"{NAMES[autopilot]} SITL binary {p}: not executable")
    return p.resolve()


def _argv_env(autopilot: str, binary: Path, defaults: Path, number: int, sysid: int, port: int,
              home: tuple[float, float, float], speedup: float, directory: Path) -> tuple[tuple, dict, dict]:
    lat, lon, alt = home
    if autopilot == "px4":
        env = {"PX4_SYS_AUTOSTART": PX4_AIRFRAME, "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx",
               "PX4_HOME_LAT": f"{lat:.8f}", "PX4_HOME_LON": f"{lon:.8f}", "PX4_HOME_ALT": f"{alt:.2f}",
               "PX4_PARAM_SDLOG_MODE": "-1"}  # no flight logs: a swarm's worth fills a disk
        if speedup != 1.0:
            env["PX4_SIM_SPEED_FACTOR"] = f"{speedup:g}"
        return (str(binary), "-i", str(number), "-d", "-w", str(directory), str(defaults)), env, {}
    files = {"instance.parm": f"MAV_SYSID {sysid}\n"}
    argv = (str(binary), "-I", str(number), "--base-port", str(port), "--model", "+", "--speedup", f"{speedup:g}",
            "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0", "--defaults", f"{defaults},{directory / 'instance.parm'}",
            "--sysid", str(sysid), "--serial0", "tcp:0", "-w")
    return argv, {}, files


def plan_swarm(scenario: Scenario, autopilot: str, binary: str | Path | None, workdir: str | Path, *,
               speedup: float = 1.0, first_instance: int | None = None, base_port: int | None = None,
               home: tuple[float, float, float] | None = None, spacing_m: float = 3.0,
               defaults: str | Path | None = None,
               spots_ne_m: list[tuple[float, float]] | None = None) -> SwarmPlan:
    """The SITL instances that fly ``scenario``: one per vehicle (the leader, then its followers).

    Parameters
    ----------
    autopilot : str
        ``ardupilot`` (ArduCopter SITL) or ``px4`` (PX4 SITL, SIH).
    binary : path
        The build (``arducopter`` / ``px4``); None: :func:`binary_from_env`'s.
    workdir : path
        Each instance runs in ``workdir/<role>`` and logs to ``workdir/<role>.log``.
    first_instance : int or None
        Instance number of the leader (None: the lowest whose whole block is free here).
    base_port : int or None
        ArduPilot only: TCP port of the leader's SERIAL0, vehicle k at + 10 k (None: 5760 + 10 K).
        PX4 fixes its ports by the instance number (choose ``first_instance``).
    home : (lat_deg, lon_deg, alt_m) or None
        The leader's take-off spot (None: the autopilot's default home); the others on a grid.
    spacing_m : float
        Distance between neighbouring take-off spots.
    spots_ne_m : list of (north_m, east_m) or None
        Each vehicle's take-off spot relative to ``home`` (the leader's first), instead of the grid.
    defaults : path or None
        ArduPilot: the defaults file (copter.parm); PX4: its ``etc`` directory. None: the build's own.

    Raises
    ------
    SitlError
        For anything the user must change: the binary, its defaults, a busy instance or port, more
        instances than the ports allow, a bad option value.
    """
    if autopilot not in AUTOPILOTS:
        raise SitlError(f"autopilot: expected one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
    if not (0 < speedup <= 100 and math.isfinite(speedup)):
        raise SitlError(f"--speedup must be in (0, 100], got {speedup:g}")
    if not (0 < spacing_m <= 1000 and math.isfinite(spacing_m)):
        raise SitlError(f"--spacing must be in (0, 1000] m, got {spacing_m:g}")
    if first_instance is not None and not 0 <= first_instance <= 254:
        raise SitlError(f"--first-instance must be in 0..254, got {first_instance}")
    if base_port is not None:
        if autopilot == "px4":
            raise SitlError("--base-port is ArduPilot's: PX4 fixes its API port at 14540 + instance "
                            "(choose --first-instance)")
        if not 1024 <= base_port <= 65535:
            raise SitlError(f"--base-port must be in 1024..65535, got {base_port}")
    home = DEFAULT_HOMES[autopilot] if home is None else tuple(float(x) for x in home)
    if len(home) != 3 or not (-90 <= home[0] <= 90 and -180 <= home[1] <= 180 and math.isfinite(home[2])):
        raise SitlError(f"--home: expected LAT,LON,ALT in range, got {home}")
    exe = _check_binary(autopilot, binary if binary is not None else binary_from_env(autopilot))
    deflt = _defaults_path(autopilot, exe, defaults)
    roles = [("leader", None)] + [(f"follower{f.id}", f.id) for f in scenario.formation.followers]
    count = len(roles)
    first = _choose_first(autopilot, count, first_instance, base_port)
    ends = block_endpoints(autopilot, first, count, base_port)
    if spots_ne_m is None:
        spots = takeoff_grid_ne_m(count, spacing_m)
    elif len(spots_ne_m) != count:
        raise SitlError(f"{len(spots_ne_m)} take-off spots for {count} vehicles")
    else:
        spots = [(float(n), float(e)) for n, e in spots_ne_m]
    work = Path(workdir).resolve()
    instances = []
    for (role, fid), (number, sysid, port, conn), (n, e) in zip(roles, ends, spots):
        spot = offset_home(home, n, e)
        d = work / role
        argv, env, files = _argv_env(autopilot, exe, deflt, number, sysid, port, spot, speedup, d)
        instances.append(Instance(role, fid, number, sysid, spot, port, conn, argv, env,
                                  d, work / f"{role}.log", files))
    return SwarmPlan(autopilot, exe, work, float(speedup), tuple(instances), TIMEOUTS_S[autopilot])


def swarm_scenario(path: str | Path) -> Scenario:
    """The scenario of ``path`` for a swarm of SITL instances, whose endpoints the swarm replaces: a config
    whose ``vehicles:`` names fewer followers than its formation has (a ``shape:`` with a ``count`` extending
    configs/ardupilot-sitl.yaml, say) is taken with stand-in endpoints for the formation's followers (the
    ``vehicles:`` section's other keys, the dialect and the timeouts, kept). Any other config error stands."""
    import yaml

    try:
        return load_scenario(path)
    except ConfigError as exc:
        if "no endpoint for follower" not in str(exc):
            raise
    src = Path(path).resolve()
    over = {"extends": str(src), "vehicles": None}
    ids = load_scenario_text(yaml.safe_dump(over), str(src), base_dir=src.parent).formation.follower_ids
    (_, lead_id, _, lead_conn), *rest = block_endpoints("ardupilot", 0, 1 + len(ids))
    over["vehicles"] = {"leader": {"connection": lead_conn, "system_id": lead_id},
                        "followers": [{"id": fid, "connection": conn, "system_id": sysid}
                                      for fid, (_, sysid, _, conn) in zip(ids, rest)]}
    return load_scenario_text(yaml.safe_dump(over), str(src), base_dir=src.parent)


def vehicles_yaml(plan: SwarmPlan, scenario: Scenario | None = None) -> str:
    """The ``vehicles:`` section that connects to the swarm (the scenario's own timeouts, when it has them)."""
    hb, ready = plan.timeouts_s
    if scenario is not None and scenario.vehicles is not None:
        hb, ready = scenario.vehicles.heartbeat_timeout_s, scenario.vehicles.ready_timeout_s
    lead, *rest = plan.instances
    lines = ["vehicles:", f"  dialect: {plan.autopilot}", f"  heartbeat_timeout_s: {hb:g}",
             f"  ready_timeout_s: {ready:g}",
             f'  leader: {{connection: "{lead.connection}", system_id: {lead.system_id}}}', "  followers:"]
    lines += [f'    - {{id: {i.follower_id}, connection: "{i.connection}", system_id: {i.system_id}}}' for i in rest]
    return "\n".join(lines) + "\n"


def with_instances(scenario: Scenario, plan: SwarmPlan) -> Scenario:
    """``scenario`` whose vehicles connect to the swarm's instances (their system ids; the rest kept)."""
    lead, *rest = plan.instances
    eps: dict[str, Any] = dict(
        dialect=plan.autopilot,
        leader=Endpoint("leader", lead.connection, lead.system_id),
        followers=tuple(Endpoint(i.role, i.connection, i.system_id) for i in rest))
    v = scenario.vehicles
    if v is None:
        hb, ready = plan.timeouts_s
        v = VehiclesConfig(plan.autopilot, eps["leader"], eps["followers"], hb, ready)
    return dataclasses.replace(scenario, vehicles=dataclasses.replace(v, **eps))
