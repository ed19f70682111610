"""`mavswarm sitl` and `mavswarm fly --sitl` without SITL builds: a stand-in autopilot the test writes.

The stand-in (:data:`STANDIN`) is an executable laid out like an ArduPilot tree's
``build/sitl/bin/arducopter`` (with ``Tools/autotest/default_params/copter.parm``) that takes the
command line the supervisor gives ArduCopter, listens on 127.0.0.1 at its ``--base-port`` and sends
HEARTBEATs from its ``--sysid``; it records its pid (and its child's) in ``standin.json`` in its
working directory. Environment: ``STANDIN_CRASH_INSTANCE=i`` + ``STANDIN_CRASH_AFTER_S=x`` make
instance i exit 3 after x s; ``STANDIN_CHILD=1`` starts a child process (which must die with it);
``STANDIN_IGNORE_TERM=1`` ignores SIGTERM; ``STANDIN_MOCK=1`` serves a whole sitl_mock vehicle
instead (so ``fly --sitl`` flies; the crash variables work there too). Every port is picked free (``--base-port``), on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

from mavswarm.cli import build_parser, main
from mavswarm.config import load_scenario, load_scenario_text
from mavswarm.sitl_instances import (SitlError, plan_swarm, takeoff_grid_ne_m, vehicles_yaml,
                                     with_instances)
from mavswarm.sitl_launcher import SitlOptions, Supervisor
from mockutil import OutputLines, free_port_block, stop_process, wait_for

REPO = Path(__file__).resolve().parents[1]

STANDIN = textwrap.dedent('''\
    """A stand-in autopilot for tests/test_sitl_launcher.py (ArduCopter SITL's command line)."""
    import json, os, signal, socket, subprocess, sys, time

    args = sys.argv[1:]

    def opt(name, default=None):
        return args[args.index(name) + 1] if name in args else default

    number = int(opt("-I", "0"))
    sysid = int(opt("--sysid", str(number + 1)))
    port = int(opt("--base-port", str(5760 + 10 * number)))
    child = None
    if os.environ.get("STANDIN_CHILD") == "1":
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    with open("standin.json", "w") as fh:
        json.dump({"pid": os.getpid(), "child": child.pid if child else None, "argv": args, "port": port,
                   "sysid": sysid}, fh)
    if os.environ.get("STANDIN_IGNORE_TERM") == "1":
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print(f"standin: instance {number} sysid {sysid} on tcp {port}", flush=True)
    print("standin: a line on stderr", file=sys.stderr, flush=True)

    crash_at = None
    if os.environ.get("STANDIN_CRASH_INSTANCE") == str(number):
        crash_at = time.monotonic() + float(os.environ.get("STANDIN_CRASH_AFTER_S", "1"))

    if os.environ.get("STANDIN_MOCK") == "1":  # a whole mock vehicle: fly --sitl flies it
        if crash_at is not None:
            import threading

            def fault():
                time.sleep(max(crash_at - time.monotonic(), 0.0))
                print("standin: simulated fault, exiting 3", flush=True)
                os._exit(3)

            threading.Thread(target=fault, daemon=True).start()
        from sitl_mock import Fleet, UdpFleetServer, WallClock
        lat, lon, alt = (float(x) for x in opt("--home").split(",")[:3])
        fleet = Fleet(count=1, personality="ardupilot", clock=WallClock(speedup=float(opt("--speedup", "1"))),
                      home=(lat, lon, alt))
        v = fleet.vehicles[0]
        v.sysid = v._next_sysid = sysid  # as SYSID_THISMAV set and a reboot would make it
        v.boot(fleet.clock.now())
        server = UdpFleetServer(fleet, base_port=0, tcp_base_port=port)
        server.open()
        signal.signal(signal.SIGTERM, lambda *a: server.request_stop())
        signal.signal(signal.SIGINT, lambda *a: server.request_stop())
        server.serve_forever()
        server.close()
        sys.exit(0)

    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    mav = mavlink.MAVLink(None, sysid, 1)
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(4)
    srv.settimeout(0.2)
    clients = []
    while True:
        if crash_at is not None and time.monotonic() >= crash_at:
            print("standin: simulated fault, exiting 3", flush=True)
            sys.exit(3)
        try:
            clients.append(srv.accept()[0])
        except socket.timeout:
            pass
        hb = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3).pack(mav)
        for c in list(clients):
            try:
                c.sendall(hb)
            except OSError:
                clients.remove(c)
''')

FIVE = """\
extends: {paper}
formation:
  followers:
    - {{id: 2, offset_m: [3.0, 4.0], gains: {{a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}}}
    - {{id: 3, offset_m: [4.0, 3.0], gains: {{a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}}}
    - {{id: 4, offset_m: [6.0, 8.0], gains: {{a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}}}
    - {{id: 5, offset_m: [8.0, 6.0], gains: {{a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}}}
"""


@pytest.fixture
def standin(tmp_path) -> Path:
    """The stand-in, where an ArduPilot tree keeps arducopter (its copter.parm beside it, as the tree has)."""
    tree = tmp_path / "ardupilot"
    exe = tree / "build" / "sitl" / "bin" / "arducopter"
    exe.parent.mkdir(parents=True)
    exe.write_text(f"#!{sys.executable}\n{STANDIN}")
    exe.chmod(0o755)
    parm = tree / "Tools" / "autotest" / "default_params" / "copter.parm"
    parm.parent.mkdir(parents=True)
    parm.write_text("# stand-in defaults\n")
    return exe


@pytest.fixture
def five(tmp_path) -> Path:
    p = tmp_path / "five.yaml"
    p.write_text(FIVE.format(paper=REPO / "configs" / "paper-triangle.yaml"))
    return p


def sitl_args(config, binary, workdir, base_port, *extra) -> list[str]:
    return [sys.executable, "-m", "mavswarm.cli", "sitl", str(config), "--autopilot", "ardupilot", "--binary",
            str(binary), "--workdir", str(workdir), "--base-port", str(base_port), "--any-interface", *extra]


def spawn(args, env=None) -> subprocess.Popen:
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})


def standin_pids(workdir: Path) -> list[int]:
    """Every stand-in's pid and its child's, from the records they wrote."""
    pids = []
    for rec in sorted(workdir.glob("*/standin.json")):
        d = json.loads(rec.read_text())
        pids += [d["pid"]] + ([d["child"]] if d["child"] else [])
    return pids


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def read_vehicles(proc: subprocess.Popen, count: int, timeout_s: float = 60.0) -> str:
    """The vehicles: section the supervisor prints on stdout once every instance is up."""
    lines = OutputLines(proc.stdout)
    want = 6 + (count - 1)
    got: list[str] = []
    for line in lines.new_lines(timeout_s):
        got.append(line)
        if len(got) == want:
            return "".join(got)
    raise AssertionError(f"no vehicles section within {timeout_s} s: {''.join(got)!r}; stderr "
                         f"{proc.stderr.read() if proc.poll() is not None else '(running)'}")


def heartbeat_from(port: int, sysid: int, timeout_s: float = 10.0) -> bool:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.settimeout(timeout_s)
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for m in mav.parse_buffer(s.recv(4096)) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid:
                    return True
    return False


# ------------------------------------------------------------------------------------------ the plan
def test_ardupilot_plan_instance_numbers_sysids_ports_homes_and_command_lines(standin, five, tmp_path):
    sc = load_scenario(five)
    base = free_port_block(5, tcp=True)
    plan = plan_swarm(sc, "ardupilot", standin, tmp_path / "w", base_port=base, first_instance=3, spacing_m=3.0)
    assert [i.role for i in plan.instances] == ["leader", "follower2", "follower3", "follower4", "follower5"]
    assert [i.number for i in plan.instances] == [3, 4, 5, 6, 7]
    assert [i.system_id for i in plan.instances] == [4, 5, 6, 7, 8]
    assert [i.port for i in plan.instances] == [base + 10 * k for k in range(5)]
    assert [i.connection for i in plan.instances] == [f"tcp:127.0.0.1:{base + 10 * k}" for k in range(5)]
    a = plan.instances[1].argv
    parm = standin.parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm"
    assert a[a.index("-I") + 1] == "4" and a[a.index("--sysid") + 1] == "5"
    assert a.index("--base-port") > a.index("-I")  # after -I: the port exactly, not shifted by 10 i
    assert a[a.index("--base-port") + 1] == str(base + 10)
    assert a[a.index("--serial0") + 1] == "tcp:0" and "-w" in a and a[a.index("--model") + 1] == "+"
    assert a[a.index("--defaults") + 1] == f"{parm.resolve()},{plan.instances[1].directory / 'instance.parm'}"
    assert plan.instances[1].files == {"instance.parm": "MAV_SYSID 5\n"}
    # the take-off grid: 3 m apart, the leader at ArduPilot's default home
    assert takeoff_grid_ne_m(5, 3.0) == [(0.0, 0.0), (0.0, 3.0), (0.0, 6.0), (-3.0, 0.0), (-3.0, 3.0)]
    lat0, lon0, _ = plan.instances[0].home
    assert (lat0, lon0) == pytest.approx((-35.363261, 149.165230))
    import math
    for inst, (n, e) in zip(plan.instances, takeoff_grid_ne_m(5, 3.0)):
        dn = math.radians(inst.home[0] - lat0) * 6378137.0
        de = math.radians(inst.home[1] - lon0) * 6378137.0 * math.cos(math.radians(lat0))
        assert (dn, de) == pytest.approx((n, e), abs=1e-3)
        home = a if inst is plan.instances[1] else inst.argv
        assert home[home.index("--home") + 1].endswith(",584.00,0")
    # the vehicles: section connects to them, and the scenario with it loads
    text = vehicles_yaml(plan, sc)
    doc = yaml.safe_load(text)["vehicles"]
    assert doc["leader"] == {"connection": f"tcp:127.0.0.1:{base}", "system_id": 4}
    assert [f["id"] for f in doc["followers"]] == [2, 3, 4, 5]
    merged = load_scenario_text(f"extends: {five}\n{text}", "x.yaml")
    assert merged.vehicles.dialect == "ardupilot" and merged.vehicles.followers[3].system_id == 8
    assert with_instances(sc, plan).vehicles == merged.vehicles


def test_px4_plan_environment_ports_and_limits(tmp_path, five):
    tree = tmp_path / "px4" / "build" / "px4_sitl_default"
    exe = tree / "bin" / "px4"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    (tree / "etc").mkdir()
    sc = load_scenario(five)
    plan = plan_swarm(sc, "px4", exe, tmp_path / "w", first_instance=4, speedup=2.0)
    assert [i.number for i in plan.instances] == [4, 5, 6, 7, 8]
    assert [i.system_id for i in plan.instances] == [5, 6, 7, 8, 9]  # PX4's MAV_SYS_ID = instance + 1
    assert [i.connection for i in plan.instances] == [f"udpin:127.0.0.1:{14544 + k}" for k in range(5)]
    i = plan.instances[2]
    assert i.argv == (str(exe.resolve()), "-i", "6", "-d", "-w", str(i.directory), str((tree / "etc").resolve()))
    assert {k: i.env[k] for k in ("PX4_SYS_AUTOSTART", "PX4_SIMULATOR", "PX4_SIM_MODEL", "PX4_SIM_SPEED_FACTOR")} \
        == {"PX4_SYS_AUTOSTART": "10040", "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx",
            "PX4_SIM_SPEED_FACTOR": "2"}
    assert float(i.env["PX4_HOME_LAT"]) == pytest.approx(i.home[0]) and i.env["PX4_HOME_ALT"] == "489.40"
    with pytest.raises(SitlError, match="shared API port"):  # instances 6..10: PX4 has one port above 9
        plan_swarm(sc, "px4", exe, tmp_path / "w", first_instance=6)
    with pytest.raises(SitlError, match="--base-port is ArduPilot's"):
        plan_swarm(sc, "px4", exe, tmp_path / "w", base_port=20000)


def test_a_running_px4_instance_is_skipped_or_refused_by_its_lock(tmp_path, five, monkeypatch):
    """PX4 instance i holds a POSIX lock (fcntl F_SETLK, not flock) on /tmp/px4_lock-i while it runs (in every
    namespace): the automatic block starts after it, and a --first-instance that includes it is one clear error.
    The lock is held by another process, as PX4's is (a process never conflicts with its own POSIX locks)."""
    from mavswarm import sitl_instances

    monkeypatch.setattr(sitl_instances, "PX4_LOCK_PREFIX", str(tmp_path / "px4_lock"))
    tree = tmp_path / "px4" / "build" / "px4_sitl_default"
    (tree / "bin").mkdir(parents=True)
    (tree / "etc").mkdir()
    exe = tree / "bin" / "px4"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    sc = load_scenario(REPO / "configs" / "px4-sitl.yaml")
    (tmp_path / "px4_lock-0").write_text("")  # a stale lock (no process holds it) does not count
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time\n"
                               f"f = open({str(tmp_path / 'px4_lock-1')!r}, 'a')\n"
                               "fcntl.lockf(f, fcntl.LOCK_EX)  # what PX4's set_server_running does\n"
                               "print('held', flush=True)\ntime.sleep(120)\n"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SitlError, match="PX4 instance 1 is already running"):
            plan_swarm(sc, "px4", exe, tmp_path / "w", first_instance=0)
        auto = plan_swarm(sc, "px4", exe, tmp_path / "w")
        assert auto.instances[0].number >= 2
    finally:
        stop_process(holder)
    assert plan_swarm(sc, "px4", exe, tmp_path / "w", first_instance=0).instances[1].number == 1


@pytest.mark.parametrize("change, fragment", [
    (dict(binary="MISSING"), "no such file"),
    (dict(binary="NOEXEC"), "not executable"),
    (dict(binary=None), "give --binary PATH or set MAVSWARM_ARDUCOPTER"),
    (dict(base_port=65530), "need TCP ports up to 65550 (> 65535)"),
    (dict(first_instance=253), "system ids up to 256"),
    (dict(defaults="NODEFAULTS"), "no such file"),
    (dict(speedup=0.0), "--speedup must be in (0, 100]"),
])
def test_bad_plans_are_one_clear_sitl_error(change, fragment, standin, tmp_path, monkeypatch):
    monkeypatch.delenv("MAVSWARM_ARDUCOPTER", raising=False)
    noexec = tmp_path / "noexec"
    noexec.write_text("x")
    subs = {"MISSING": str(tmp_path / "nothing"), "NOEXEC": str(noexec), "NODEFAULTS": str(tmp_path / "none.parm")}
    kw = dict(binary=str(standin))
    kw.update({k: subs.get(v, v) if isinstance(v, str) else v for k, v in change.items()})
    binary = kw.pop("binary")
    with pytest.raises(SitlError) as info:
        plan_swarm(load_scenario(REPO / "configs" / "ardupilot-sitl.yaml"), "ardupilot", binary, tmp_path / "w",
                   **kw)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_options_rebuild_the_command_line_run_inside_a_namespace(tmp_path):
    """--netns re-runs `mavswarm sitl` inside the namespace from SitlOptions.argv(): every option survives."""
    argv = ["sitl", str(tmp_path / "c.yaml"), "--autopilot", "px4", "--binary", str(tmp_path / "px4"),
            "--netns", "sup", "--speedup", "2.5", "--workdir", str(tmp_path / "w"), "--first-instance", "3",
            "--home", "47.1,8.2,400", "--spacing", "4", "--defaults", str(tmp_path / "etc"),
            "--ready-timeout", "30", "--duration", "9", "--any-interface"]
    a = build_parser().parse_args(argv)
    opts = SitlOptions(a.config, a.autopilot, a.binary, a.netns, a.speedup, a.workdir, a.first_instance,
                       a.base_port, a.home, a.spacing, a.defaults, a.ready_timeout, a.duration, a.any_interface)
    b = build_parser().parse_args(opts.argv())
    assert b.netns is None
    assert {k: v for k, v in vars(b).items() if k != "netns"} == {k: v for k, v in vars(a).items() if k != "netns"}


# ------------------------------------------------------------------------------------------ mavswarm sitl
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_five_instances_start_are_up_print_their_vehicles_and_a_signal_stops_every_one(sig, standin, five, tmp_path):
    base = free_port_block(5, tcp=True)
    work = tmp_path / "w"
    proc = spawn(sitl_args(five, standin, work, base), env={"STANDIN_CHILD": "1"})
    try:
        text = read_vehicles(proc, 5)
        doc = yaml.safe_load(text)["vehicles"]
        conns = [doc["leader"]["connection"]] + [f["connection"] for f in doc["followers"]]
        assert conns == [f"tcp:127.0.0.1:{base + 10 * k}" for k in range(5)]
        assert doc["dialect"] == "ardupilot" and [f["id"] for f in doc["followers"]] == [2, 3, 4, 5]
        # each instance is up: a heartbeat from its system id where the section says
        for k in range(5):
            assert heartbeat_from(base + 10 * k, k + 1), k
        pids = standin_pids(work)
        assert len(pids) == 10 and all(alive(p) for p in pids)
        # every instance's output, stdout and stderr, in its own log
        log = (work / "follower4.log").read_text()
        assert "standin: instance 3 sysid 4" in log and "a line on stderr" in log
        proc.send_signal(sig)
        assert proc.wait(20) == 0  # a signal is the supervisor's normal end
        err = proc.stderr.read()
        assert "stopped 5 ArduCopter instances" in err and "Traceback" not in err
        assert "follower5 (ArduCopter instance 4, sysid 5" in err and "up after" in err
        wait_for(lambda: not any(alive(p) for p in pids), 5.0, "every instance and child gone")
    finally:
        if proc.poll() is None:
            stop_process(proc)


def test_duration_ends_normally_and_stops_every_instance(standin, tmp_path):
    base = free_port_block(3, tcp=True)
    work = tmp_path / "w"
    r = subprocess.run(sitl_args(REPO / "configs" / "ardupilot-sitl.yaml", standin, work, base, "--duration", "1"),
                       capture_output=True, text=True, timeout=60, env={**os.environ, "STANDIN_CHILD": "1"})
    assert r.returncode == 0, r.stderr
    assert yaml.safe_load(r.stdout)["vehicles"]["ready_timeout_s"] == 120  # the config's own timeouts
    pids = standin_pids(work)
    assert len(pids) == 6
    wait_for(lambda: not any(alive(p) for p in pids), 5.0, "every instance and child gone")


def test_a_crashed_instance_is_reported_and_the_others_stopped(standin, five, tmp_path):
    base = free_port_block(5, tcp=True)
    work = tmp_path / "w"
    proc = spawn(sitl_args(five, standin, work, base),
                 env={"STANDIN_CRASH_INSTANCE": "2", "STANDIN_CRASH_AFTER_S": "1.5", "STANDIN_CHILD": "1"})
    try:
        read_vehicles(proc, 5)  # up first, then instance 2 (follower3) fails
        assert proc.wait(30) == 1
        err = proc.stderr.read()
        assert "follower3 (ArduCopter instance 2, sysid 3" in err and "exited with status 3" in err, err
        assert "standin: simulated fault, exiting 3" in err  # its last lines
        assert "stopped 5 ArduCopter instances" in err and "Traceback" not in err
        wait_for(lambda: not any(alive(p) for p in standin_pids(work)), 5.0, "every instance and child gone")
    finally:
        if proc.poll() is None:
            stop_process(proc)


def test_an_instance_that_dies_while_starting_is_reported(standin, tmp_path):
    base = free_port_block(3, tcp=True)
    r = subprocess.run(sitl_args(REPO / "configs" / "ardupilot-sitl.yaml", standin, tmp_path / "w", base),
                       capture_output=True, text=True, timeout=60,
                       env={**os.environ, "STANDIN_CRASH_INSTANCE": "1", "STANDIN_CRASH_AFTER_S": "0"})
    assert r.returncode == 1 and r.stdout == ""
    assert "follower2 (ArduCopter instance 1, sysid 2" in r.stderr and "exited with status 3" in r.stderr
    assert not any(alive(p) for p in standin_pids(tmp_path / "w"))


def test_sigkill_after_the_stop_timeout_for_an_instance_that_ignores_sigterm(standin, tmp_path, monkeypatch):
    monkeypatch.setenv("STANDIN_IGNORE_TERM", "1")
    monkeypatch.setenv("STANDIN_CHILD", "1")
    plan = plan_swarm(load_scenario(REPO / "configs" / "ardupilot-sitl.yaml"), "ardupilot", standin,
                      tmp_path / "w", base_port=free_port_block(3, tcp=True))
    said: list[str] = []
    with Supervisor(plan, said.append, stop_timeout_s=0.5) as sup:
        sup.start()
        assert sup.wait_ready(30.0)
        pids = standin_pids(tmp_path / "w")
    t0 = time.monotonic()
    assert all(p.returncode == -signal.SIGKILL for p in sup.procs)
    assert not any(alive(p) for p in pids) and time.monotonic() - t0 < 5
    assert said[-1] == "stopped 3 ArduCopter instances"


def test_instances_die_with_a_supervisor_killed_outright(standin, tmp_path):
    """SIGKILL leaves the supervisor no say: the kernel sends its instances SIGTERM (PR_SET_PDEATHSIG)."""
    base = free_port_block(3, tcp=True)
    work = tmp_path / "w"
    proc = spawn(sitl_args(REPO / "configs" / "ardupilot-sitl.yaml", standin, work, base))
    try:
        read_vehicles(proc, 3)
        pids = [json.loads(p.read_text())["pid"] for p in sorted(work.glob("*/standin.json"))]
        assert len(pids) == 3 and all(alive(p) for p in pids)
        proc.kill()
        proc.wait(10)
        wait_for(lambda: not any(alive(p) for p in pids), 10.0, "the instances of a killed supervisor gone")
    finally:
        if proc.poll() is None:
            stop_process(proc)


def test_a_port_in_use_is_exit_2_and_nothing_starts(standin, tmp_path):
    base = free_port_block(3, tcp=True)
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", base + 10))
        squatter.listen(1)
        r = subprocess.run(sitl_args(REPO / "configs" / "ardupilot-sitl.yaml", standin, tmp_path / "w", base),
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and f"127.0.0.1:{base + 10}" in r.stderr and "in use" in r.stderr
    assert "Traceback" not in r.stderr and not list(tmp_path.glob("w/*/standin.json"))


@pytest.mark.parametrize("extra, fragment", [
    (["--binary", "/no/such/arducopter"], "no such file"),
    (["--base-port", "65530"], "(> 65535)"),
    (["--ready-timeout", "0"], "--ready-timeout must be > 0"),
    (["--autopilot", "inav"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(extra, fragment, standin, tmp_path):
    args = sitl_args(REPO / "configs" / "ardupilot-sitl.yaml", standin, tmp_path / "w", 20000)
    for flag, value in zip(extra[::2], extra[1::2]):
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
    r = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert fragment in r.stderr and "Traceback" not in r.stderr
    assert not list(tmp_path.glob("w/*/standin.json"))


def test_netns_without_root_is_exit_2(standin, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    code = main(["sitl", str(REPO / "configs" / "ardupilot-sitl.yaml"), "--autopilot", "ardupilot", "--binary",
                 str(standin), "--netns", "sup", "--workdir", str(tmp_path / "w")])
    err = capsys.readouterr().err
    assert code == 2 and "--netns sup needs root" in err and err.count("\n") == 1


def test_outside_a_loopback_only_namespace_sitl_is_refused_unless_accepted(standin, tmp_path, monkeypatch, capsys):
    from mavswarm import sitl_launcher

    monkeypatch.setattr(sitl_launcher, "only_loopback", lambda: False)
    monkeypatch.delenv("MAVSWARM_SITL_ANY_INTERFACE", raising=False)
    code = main(["sitl", str(REPO / "configs" / "ardupilot-sitl.yaml"), "--autopilot", "ardupilot", "--binary",
                 str(standin), "--workdir", str(tmp_path / "w")])
    assert code == 2 and "SITL listens on every interface" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ fly --sitl
# fly --sitl picks the lowest free block of instances itself (ArduPilot: TCP 5760 + 10 i, outside the ranges
# free ports are drawn from): the tests that fly it share one worker, so no two race for the same block
def _fly_config(tmp_path) -> Path:
    """configs/mock.yaml flown as ArduPilot (fly --sitl takes the autopilot from vehicles.dialect)."""
    text = (REPO / "configs" / "mock.yaml").read_text().replace("dialect: auto", "dialect: ardupilot")
    text = text.replace("extends: paper-triangle.yaml", f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}")
    # the followers' heights staggered as the real profiles fly them: at --speedup 5 on a loaded machine the
    # run-up came within 0.85 m of the leader on the paper's 1.41-m slots (what is tested here is the launcher)
    if "formation_layer_m" not in text:  # (configs/mock.yaml has it now)
        text = text.replace("  min_separation_m: 1.0\n", "  min_separation_m: 1.0\n  formation_layer_m: 1.5\n")
    assert "formation_layer_m" in text
    cfg = tmp_path / "fly.yaml"
    cfg.write_text(text)
    return cfg


@pytest.mark.xdist_group("sitl-default-ports")
def test_fly_sitl_starts_flies_and_stops_the_swarm_in_one_command(standin, tmp_path):
    """The instances are stand-ins serving a sitl_mock vehicle each at the launcher's ports, sysids and homes:
    fly --sitl rewrites the config's endpoints to them, flies the formation to convergence, and stops them."""
    env = {**os.environ, "STANDIN_MOCK": "1", "MAVSWARM_SITL_ANY_INTERFACE": "1"}
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(_fly_config(tmp_path)), "--sitl",
                        str(standin), "--speedup", "3", "--duration", "30", "--log-dir", str(tmp_path / "runs")],
                       capture_output=True, text=True, timeout=240, env=env)
    # at 3x, not 5x: over TCP the wall clock's latency counts three times on the calibrated dead time, and at 5x
    # a late telemetry blip on a 2-core CI machine left the last tick outside the band once
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "converged" in r.stdout
    run = next((tmp_path / "runs").iterdir())
    assert json.loads((run / "summary.json").read_text())["converged"] is True
    recs = [json.loads(p.read_text()) for p in sorted((run / "sitl").glob("*/standin.json"))]
    assert sorted(d["sysid"] for d in recs) == [1, 2, 3]
    assert all(d["argv"][d["argv"].index("--speedup") + 1] == "3" for d in recs)
    assert "stopped 3 ArduCopter instances" in r.stderr
    assert not any(alive(d["pid"]) for d in recs)


@pytest.mark.xdist_group("sitl-default-ports")
def test_fly_sitl_reports_an_instance_that_dies_in_flight_and_fails(standin, tmp_path):
    env = {**os.environ, "STANDIN_MOCK": "1", "MAVSWARM_SITL_ANY_INTERFACE": "1", "STANDIN_CRASH_INSTANCE": "2",
           "STANDIN_CRASH_AFTER_S": "6"}
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(_fly_config(tmp_path)), "--sitl",
                        str(standin), "--speedup", "5", "--duration", "30", "--log-dir", str(tmp_path / "runs")],
                       capture_output=True, text=True, timeout=180, env=env)
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-3000:]
    assert re.search(r"follower3 \(ArduCopter instance \d+, sysid \d+, tcp:127\.0\.0\.1:\d+\) exited with status 3 "
                     r"after \d+\.\d s; the last lines of ", r.stderr), r.stderr
    assert "standin: simulated fault, exiting 3" in r.stderr and "Traceback" not in r.stderr
    assert "stopped 3 ArduCopter instances" in r.stderr
    run = next((tmp_path / "runs").iterdir())
    assert not json.loads((run / "summary.json").read_text())["converged"]
    assert not any(alive(p) for p in standin_pids(run / "sitl"))


def test_fly_sitl_needs_an_autopilot_dialect_and_a_loopback_only_namespace(standin, tmp_path):
    cfg = tmp_path / "auto.yaml"
    cfg.write_text(_fly_config(tmp_path).read_text().replace("dialect: ardupilot", "dialect: auto"))
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--sitl", str(standin),
                        "--log-dir", str(tmp_path / "runs")], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "MAVSWARM_SITL_ANY_INTERFACE": "1"})
    assert r.returncode == 2 and "vehicles.dialect: fly --sitl starts the autopilot it names" in r.stderr
    env = {k: v for k, v in os.environ.items() if k != "MAVSWARM_SITL_ANY_INTERFACE"}
    if sorted(os.listdir("/sys/class/net")) != ["lo"]:
        r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(_fly_config(tmp_path)), "--sitl",
                            str(standin), "--log-dir", str(tmp_path / "runs")], capture_output=True, text=True,
                           timeout=60, env=env)
        assert r.returncode == 2 and "SITL listens on every interface" in r.stderr
    assert not (tmp_path / "runs").exists()  # bad input: no run folder either


# ------------------------------------------------------------------------------------------ swarms by shape (issue 21)
SHAPE_V = """\
extends: {config}
formation: {{shape: v, count: {count}, spacing_m: 6.0, gains: {{a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}}}
"""


def shape_config(tmp_path: Path, autopilot: str, count: int) -> Path:
    """A V of ``count`` extending configs/AUTOPILOT-sitl.yaml, whose vehicles: has only the triangle's two followers."""
    p = tmp_path / f"v{count}-{autopilot}.yaml"
    p.write_text(SHAPE_V.format(config=REPO / "configs" / f"{autopilot}-sitl.yaml", count=count))
    return p


def px4_standin(tmp_path: Path) -> Path:
    """A PX4 build's layout (bin/px4 beside etc/) whose px4 leaves a mark if it is ever run."""
    tree = tmp_path / "px4" / "build" / "px4_sitl_default"
    exe = tree / "bin" / "px4"
    exe.parent.mkdir(parents=True)
    exe.write_text(f"#!/bin/sh\ntouch {tmp_path / 'px4-ran'}\nsleep 600\n")
    exe.chmod(0o755)
    (tree / "etc").mkdir()
    return exe


def test_a_plan_takes_the_take_off_spots_it_is_given_and_one_rule_for_the_endpoints(standin, five, tmp_path):
    from mavswarm.sitl_instances import block_busy, block_endpoints, instance_ports, max_instances

    sc = load_scenario(five)
    spots = [(0.0, 0.0), (-6.0, -2.0), (-2.0, -7.0), (4.5, 1.0), (-9.0, 3.0)]
    plan = plan_swarm(sc, "ardupilot", standin, tmp_path / "w", first_instance=10, spots_ne_m=spots)
    import math
    lat0, lon0, _ = plan.instances[0].home
    for inst, (n, e) in zip(plan.instances, spots):
        dn = math.radians(inst.home[0] - lat0) * 6378137.0
        de = math.radians(inst.home[1] - lon0) * 6378137.0 * math.cos(math.radians(lat0))
        assert (dn, de) == pytest.approx((n, e), abs=1e-3)
    # the instance rule, one place: vehicle k is instance K + k, system id K + k + 1, on the default ports
    ends = block_endpoints("ardupilot", 10, 5)
    assert [(i.number, i.system_id, i.port, i.connection) for i in plan.instances] == ends
    assert ends[1] == (11, 12, 5870, "tcp:127.0.0.1:5870")
    assert block_endpoints("px4", 3, 2) == [(3, 4, 14543, "udpin:127.0.0.1:14543"), (4, 5, 14544, "udpin:127.0.0.1:14544")]
    assert instance_ports("px4", 0, 10)[-1] == 14549 and max_instances("px4") == 10
    assert "at most 2 from instance 8" in block_busy("px4", 8, 5)  # out of range is an answer too
    with pytest.raises(SitlError, match="2 take-off spots for 5 vehicles"):
        plan_swarm(sc, "ardupilot", standin, tmp_path / "w", first_instance=10, spots_ne_m=spots[:2])


def test_sitl_prints_the_endpoints_of_a_shape_whose_config_has_fewer(standin, tmp_path):
    """`mavswarm sitl` on a 5-vehicle V extending configs/ardupilot-sitl.yaml (whose vehicles: name two followers):
    the swarm's endpoints are what it prints, so the config's own are not needed; its dialect and timeouts stay."""
    base = free_port_block(5, tcp=True)
    proc = spawn(sitl_args(shape_config(tmp_path, "ardupilot", 5), standin, tmp_path / "w", base))
    try:
        doc = yaml.safe_load(read_vehicles(proc, 5))["vehicles"]
        assert [f["id"] for f in doc["followers"]] == [2, 3, 4, 5]
        assert doc["ready_timeout_s"] == 120 and doc["dialect"] == "ardupilot"  # configs/ardupilot-sitl.yaml's
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            stop_process(proc)
    assert not any(alive(p) for p in standin_pids(tmp_path / "w"))


def test_a_swarm_scenario_fills_in_only_missing_endpoints(tmp_path):
    from mavswarm.config import ConfigError
    from mavswarm.sitl_instances import swarm_scenario

    sc = swarm_scenario(shape_config(tmp_path, "px4", 5))
    assert sc.vehicles.dialect == "px4" and sc.vehicles.ready_timeout_s == 60  # configs/px4-sitl.yaml's
    assert [e.role for e in sc.vehicles.followers] == ["follower2", "follower3", "follower4", "follower5"]
    assert swarm_scenario(REPO / "configs" / "px4-sitl.yaml") == load_scenario(REPO / "configs" / "px4-sitl.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text(shape_config(tmp_path, "px4", 5).read_text().replace("spacing_m: 6.0", "spacing_m: -1"))
    with pytest.raises(ConfigError, match="spacing_m"):  # any other error stands
        swarm_scenario(bad)


def test_more_px4_instances_than_its_ports_allow_is_exit_2_and_nothing_starts(tmp_path):
    """Eleven PX4 vehicles: PX4 pushes every instance above 9 to one API port. One line, exit 2, no instance run,
    from `mavswarm sitl` and from `fly --sitl` alike (TMPDIR: PX4's lock files are this test's)."""
    exe = px4_standin(tmp_path)
    cfg = shape_config(tmp_path, "px4", 11)
    env = {**os.environ, "TMPDIR": str(tmp_path), "MAVSWARM_SITL_ANY_INTERFACE": "1"}
    eleven = tmp_path / "v11-endpoints.yaml"  # fly needs every vehicle's endpoint in the config
    eleven.write_text(cfg.read_text() + "vehicles:\n  leader: {connection: 'udpin:127.0.0.1:14540', system_id: 1}\n"
                      "  followers:\n" + "".join(f"    - {{id: {i}, connection: 'udpin:127.0.0.1:{14539 + i}', "
                                                 f"system_id: {i}}}\n" for i in range(2, 12)))
    for args in (["sitl", str(cfg), "--autopilot", "px4", "--binary", str(exe), "--workdir", str(tmp_path / "w")],
                 ["fly", str(eleven), "--sitl", str(exe), "--log-dir", str(tmp_path / "runs")]):
        r = subprocess.run([sys.executable, "-m", "mavswarm.cli", *args], capture_output=True, text=True, timeout=60,
                           env=env)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr, r.stderr
        assert "11 PX4 instances" in r.stderr and "at most 10 from instance 0" in r.stderr, r.stderr
    assert not (tmp_path / "px4-ran").exists() and not (tmp_path / "runs").exists()


def test_fly_sitl_takes_a_shape_whose_config_names_fewer_endpoints(tmp_path):
    """`fly --sitl` loads the config as `mavswarm sitl` does (sitl_instances.swarm_scenario): a V of 11 extending
    configs/px4-sitl.yaml, whose vehicles: names two followers, is not refused for its missing endpoints
    ("no endpoint for follower(s)") but planned for 11 instances, and then refused for PX4's port limit."""
    exe = px4_standin(tmp_path)
    env = {**os.environ, "TMPDIR": str(tmp_path), "MAVSWARM_SITL_ANY_INTERFACE": "1"}
    cfg = shape_config(tmp_path, "px4", 11)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--log-dir", str(tmp_path / "runs")],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "no endpoint for follower" in r.stderr, r.stderr  # without --sitl it stands
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--sitl", str(exe), "--log-dir",
                        str(tmp_path / "runs")], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "no endpoint for follower" not in r.stderr, r.stderr
    assert "11 PX4 instances" in r.stderr and "at most 10 from instance 0" in r.stderr, r.stderr
    assert not (tmp_path / "px4-ran").exists() and not (tmp_path / "runs").exists()


@pytest.mark.xdist_group("sitl-default-ports")
def test_fly_sitl_flies_a_shape_whose_config_names_fewer_endpoints(standin, tmp_path):
    """A line of 4 extending the mock config (whose vehicles: names two followers): fly --sitl starts 4 stand-ins
    serving a sitl_mock vehicle each, flies all four (sysids 1-4) to convergence and stops them."""
    cfg = tmp_path / "line4.yaml"
    cfg.write_text(f"extends: {_fly_config(tmp_path)}\n"
                   "formation: {shape: line, count: 4, spacing_m: 4.0, gains: {a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}}\n")
    env = {**os.environ, "STANDIN_MOCK": "1", "MAVSWARM_SITL_ANY_INTERFACE": "1"}
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--sitl", str(standin), "--speedup",
                        "5", "--duration", "40", "--log-dir", str(tmp_path / "runs")], capture_output=True, text=True,
                       timeout=240, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    run = next((tmp_path / "runs").iterdir())
    assert json.loads((run / "summary.json").read_text())["converged"] is True
    recs = [json.loads(p.read_text()) for p in sorted((run / "sitl").glob("*/standin.json"))]
    assert sorted(d["sysid"] for d in recs) == [1, 2, 3, 4]
    assert "stopped 4 ArduCopter instances" in r.stderr
    assert not any(alive(d["pid"]) for d in recs)


def test_a_px4_port_in_use_is_exit_2_and_nothing_starts(tmp_path):
    exe = px4_standin(tmp_path)
    env = {**os.environ, "TMPDIR": str(tmp_path), "MAVSWARM_SITL_ANY_INTERFACE": "1"}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        from mavswarm.sitl_instances import block_busy

        first = next(k for k in range(8) if not block_busy("px4", k, 3))  # no other PX4 run holds them
        squatter.bind(("127.0.0.1", 14541 + first))
        r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "sitl", str(REPO / "configs" / "px4-sitl.yaml"),
                            "--autopilot", "px4", "--binary", str(exe), "--first-instance", str(first), "--workdir",
                            str(tmp_path / "w")], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert f"UDP 127.0.0.1:{14541 + first} (PX4 instance {first + 1}'s API link) is in use" in r.stderr, r.stderr
    assert not (tmp_path / "px4-ran").exists()


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_fly_sitl_with_a_missing_binary_is_one_line_and_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "fly", str(_fly_config(tmp_path)), "--sitl",
                        str(tmp_path / "no-arducopter"), "--log-dir", str(tmp_path / "runs")], capture_output=True,
                       text=True, timeout=60, env={**os.environ, "MAVSWARM_SITL_ANY_INTERFACE": "1"})
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr, r.stderr
    assert f"ArduCopter SITL binary {tmp_path / 'no-arducopter'}: no such file" in r.stderr
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------------------------ real SITL (-m sitl)
def _children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _udp_heartbeat(port: int, sysid: int, timeout_s: float = 10.0) -> bool:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(timeout_s)
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for m in mav.parse_buffer(s.recv(65536)) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid:
                    return True
    return False


@pytest.mark.sitl
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_real_sitl_five_instances_come_up_through_mavswarm_sitl(autopilot, five, tmp_path):
    """`mavswarm sitl` on the real builds: five instances up (a heartbeat from each where the printed section
    says), their time to readiness and CPU printed (-s), every one stopped by SIGTERM."""
    from mavswarm.sitl_instances import BINARY_ENV
    from mavswarm.sitl_launcher import only_loopback

    binary = os.environ.get(BINARY_ENV[autopilot])
    if not binary or not Path(binary).is_file():
        pytest.skip(f"not run: no SITL build ({BINARY_ENV[autopilot]} names none)")
    if not only_loopback():
        pytest.skip("not run: SITL must run in a loopback-only network namespace (ip netns exec NAME ...)")
    work = tmp_path / "w"
    t0 = time.monotonic()
    proc = spawn([sys.executable, "-m", "mavswarm.cli", "sitl", str(five), "--autopilot", autopilot,
                  "--workdir", str(work), "--ready-timeout", "120"])
    try:
        doc = yaml.safe_load(read_vehicles(proc, 5, timeout_s=150))["vehicles"]
        ready_s = time.monotonic() - t0
        eps = [doc["leader"]] + doc["followers"]
        for ep in eps:
            port = int(ep["connection"].rsplit(":", 1)[1])
            up = heartbeat_from(port, ep["system_id"]) if autopilot == "ardupilot" else \
                _udp_heartbeat(port, ep["system_id"])
            assert up, ep
        pids = _children(proc.pid)
        assert len(pids) == 5
        c0, w0 = sum(_cpu_s(p) for p in pids), time.monotonic()
        wait_for(lambda: time.monotonic() - w0 > 10.0, 15.0, "10 s of the swarm idling on the ground")
        cpu = (sum(_cpu_s(p) for p in pids) - c0) / (time.monotonic() - w0)
        print(f"\n{autopilot}: 5 instances up {ready_s:.1f} s after the command; {100 * cpu:.0f} % of one core "
              f"for the five on the ground ({os.cpu_count()} cores)")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        wait_for(lambda: not any(alive(p) for p in pids), 10.0, "every instance gone")
    finally:
        if proc.poll() is None:
            stop_process(proc)
        print(proc.stderr.read() if proc.stderr else "")
