"""The SITL supervisor: starts a swarm's real SITL instances, waits until each is up, watches them, stops them all.

:class:`Supervisor` runs the :class:`~mavswarm.sitl_instances.SwarmPlan` of
:mod:`mavswarm.sitl_instances`: every instance in its own process group (its children die with
it) and working directory, its stdout and stderr merged into ``workdir/<role>.log``. It waits
until every instance is up — a HEARTBEAT from its system id on its port (ArduPilot: a TCP
connection to SERIAL0; PX4: its API link's UDP port) — within a timeout; then watches them: an
instance that exits, for whatever reason, is reported with its exit status and the last lines of
its output (never hidden), and the swarm is stopped. :meth:`Supervisor.stop` ends every
instance — SIGTERM to its process group, SIGKILL after ``stop_timeout_s`` — on a normal exit,
Ctrl-C, SIGTERM or an error alike; an instance whose supervisor is killed outright gets SIGTERM
from the kernel (``PR_SET_PDEATHSIG``).

The entry points: :func:`run_sitl` (``mavswarm sitl``: start, print the ``vehicles:`` section,
supervise until a signal, ``--duration`` or a crash) and :func:`start_swarm` with
:func:`plan_for_fly` (``mavswarm fly --sitl``: start, fly, stop). SITL listens on every
interface: both run only in a network namespace with nothing but loopback, unless told
otherwise (``--any-interface`` / ``MAVSWARM_SITL_ANY_INTERFACE=1``); ``--netns NAME`` makes one
(root) and runs the supervisor inside it.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from .clock import WallClock
from .config import ConfigError, Scenario
from .sitl_instances import (AUTOPILOTS, Instance, SitlError, SwarmPlan, plan_swarm, swarm_scenario,
                             vehicles_yaml, with_instances)

__all__ = ["Supervisor", "SitlFailed", "SitlError", "SitlOptions", "run_sitl", "start_swarm", "plan_for_fly",
           "with_instances", "only_loopback", "ANY_INTERFACE_ENV", "READY_TIMEOUT_S"]

READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 5.0
ANY_INTERFACE_ENV = "MAVSWARM_SITL_ANY_INTERFACE"
TAIL_LINES = 12
_RETRY_S = 0.25  # a refused TCP connection to a booting instance is tried again after this
_POLL_S = 0.2  # without pidfds (old kernels), exits are noticed within this


class SitlFailed(Exception):
    """An instance did not come up or exited: the swarm failed (exit status 1). The message says which."""


def only_loopback() -> bool:
    """Is this a network namespace with nothing but loopback?"""
    try:
        return sorted(os.listdir("/sys/class/net")) == ["lo"]
    except OSError:
        return False


def _check_isolated(any_interface: bool) -> None:
    if any_interface or os.environ.get(ANY_INTERFACE_ENV) == "1" or only_loopback():
        return
    raise SitlError("SITL listens on every interface: run it in a loopback-only network namespace "
                    "(--netns NAME makes one, as root; or `ip netns exec NAME ...`), or accept that with "
                    f"--any-interface / {ANY_INTERFACE_ENV}=1")


def _resolve_prctl() -> Any:
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _resolve_prctl()  # resolved here, so the child only calls it between fork and exec


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    if _PRCTL is not None:
        _PRCTL(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG: SIGTERM when the supervisor dies


# ---------------------------------------------------------------------------- readiness
class _HeartbeatProbe:
    """Is one instance up? A HEARTBEAT from its system id on its port (TCP: connect, retried while refused)."""

    def __init__(self, inst: Instance):
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self.inst = inst
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.gcs_type = mavlink.MAV_TYPE_GCS  # another client's heartbeat says nothing about the instance
        self.sock: socket.socket | None = None
        self.next_try_s = 0.0
        self.connected = False
        self.other_sysids: set[int] = set()
        if inst.transport == "udp":  # bound before the instance starts: it pushes its heartbeats here
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("127.0.0.1", inst.port))
            except OSError as exc:
                s.close()
                raise SitlError(f"UDP 127.0.0.1:{inst.port} ({inst.role}'s API link) is in use: "
                                f"{exc.strerror or exc}") from None
            s.setblocking(False)
            self.sock, self.connected = s, True

    def try_connect(self, now_s: float) -> None:
        if self.sock is not None or now_s < self.next_try_s:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.settimeout(1.0)  # loopback answers at once: accepted, or refused
        try:
            s.connect(("127.0.0.1", self.inst.port))
        except OSError:
            s.close()
            self.next_try_s = now_s + _RETRY_S
            return
        s.setblocking(False)
        self.sock, self.connected = s, True

    def read(self, now_s: float) -> bool:
        """Read what arrived; True once the instance's heartbeat did."""
        assert self.sock is not None
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            data = b""
        if not data and self.inst.transport == "tcp":  # the instance closed it: try again later
            self.close()
            self.next_try_s = now_s + _RETRY_S
            return False
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == "HEARTBEAT" and m.type != self.gcs_type:
                if m.get_srcSystem() == self.inst.system_id:
                    return True
                self.other_sysids.add(m.get_srcSystem())
        return False

    def why_not(self) -> str:
        if not self.connected:
            return f"no TCP connection to 127.0.0.1:{self.inst.port}"
        if self.other_sysids:
            return f"heartbeats from sysid {sorted(self.other_sysids)}, none from {self.inst.system_id}"
        return f"no heartbeat on {self.inst.connection}"

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


# ---------------------------------------------------------------------------- the supervisor
class Supervisor:
    """Start, watch and stop the instances of one :class:`~mavswarm.sitl_instances.SwarmPlan`.

    Parameters
    ----------
    plan : SwarmPlan
    say : callable
        Progress lines (the CLI prefixes them and prints them on stderr).
    clock : WallClock
        Time and waiting (``now``, ``wait_readable``).
    stop_timeout_s : float
        SIGTERM, then SIGKILL after this long.
    """

    def __init__(self, plan: SwarmPlan, say: Callable[[str], None] = lambda m: None, clock: Any = None,
                 stop_timeout_s: float = STOP_TIMEOUT_S):
        self.plan = plan
        self.say = say
        self.clock = clock if clock is not None else WallClock()
        self.stop_timeout_s = stop_timeout_s
        self.procs: list[subprocess.Popen] = []
        self.started_s: list[float] = []
        self.failure: str | None = None  # the report of an instance that exited while watched
        self._pidfds: list[int | None] = []
        self._logs: list[Any] = []
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._old_wakeup: int | None = None
        self._watcher: threading.Thread | None = None
        self._stopped = False

    # -- starting ---------------------------------------------------------------
    def start(self) -> None:
        """Start every instance (the plan's order). A binary that cannot be run is a SitlError."""
        if threading.current_thread() is threading.main_thread():  # a signal ends any wait at once
            self._old_wakeup = signal.set_wakeup_fd(self._wake_w, warn_on_full_buffer=False)
        for inst in self.plan.instances:
            inst.directory.mkdir(parents=True, exist_ok=True)
            for name, text in inst.files.items():
                (inst.directory / name).write_text(text)
            log = open(inst.log_path, "ab", buffering=0)
            self._logs.append(log)
            env_words = " ".join(f"{k}={v}" for k, v in inst.env.items())
            log.write(f"# mavswarm sitl: {inst.describe(self.plan.autopilot)}\n# cd {inst.directory} && "
                      f"{env_words + ' ' if env_words else ''}{' '.join(inst.argv)}\n".encode())
            try:
                p = subprocess.Popen(list(inst.argv), cwd=inst.directory, env={**os.environ, **inst.env},
                                     stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                     start_new_session=True, preexec_fn=_die_with_parent)
            except OSError as exc:
                raise SitlError(f"cannot run {inst.argv[0]}: {exc.strerror or exc}") from None
            self.procs.append(p)
            self.started_s.append(self.clock.now())
            try:
                self._pidfds.append(os.pidfd_open(p.pid))
            except (AttributeError, OSError):
                self._pidfds.append(None)

    def _exited(self) -> int | None:
        for k, p in enumerate(self.procs):
            if p.poll() is not None:
                return k
        return None

    def report(self, k: int) -> str:
        """An instance that exited: its exit status and the last lines of its output."""
        inst, p = self.plan.instances[k], self.procs[k]
        rc = p.returncode
        if rc is not None and rc < 0:
            try:
                status = f"killed by {signal.Signals(-rc).name}"
            except ValueError:
                status = f"killed by signal {-rc}"
        else:
            status = f"exited with status {rc}"
        lines = _tail(inst.log_path, TAIL_LINES)
        after = self.clock.now() - self.started_s[k]
        head = f"{inst.describe(self.plan.autopilot)} {status} after {after:.1f} s"
        if not lines:
            return f"{head}; it printed nothing ({inst.log_path})"
        return f"{head}; the last lines of {inst.log_path}:\n" + "\n".join(f"    {ln}" for ln in lines)

    def _wait(self, extra: Sequence[int], dt_s: float) -> list[int]:
        fds = [fd for fd in self._pidfds if fd is not None] + [self._wake_r, *extra]
        if any(fd is None for fd in self._pidfds):
            dt_s = min(dt_s, _POLL_S)
        ready = self.clock.wait_readable(fds, max(dt_s, 0.0))
        if self._wake_r in ready:
            try:
                while os.read(self._wake_r, 512):
                    pass
            except OSError:
                pass
        return ready

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S,
                   stop_requested: Callable[[], bool] = lambda: False) -> bool:
        """Block until every instance sent its heartbeat (True), or a stop was requested (False).

        Raises
        ------
        SitlFailed
            An instance exited, or was not up within ``timeout_s``.
        """
        probes = {k: _HeartbeatProbe(inst) for k, inst in enumerate(self.plan.instances)}
        t0 = self.clock.now()
        deadline = t0 + timeout_s
        try:
            while probes:
                now = self.clock.now()
                for pr in probes.values():
                    pr.try_connect(now)
                k = self._exited()
                if k is not None:
                    raise SitlFailed(self.report(k) + "\n(stopping the others)")
                if stop_requested():
                    return False
                if now > deadline:
                    why = "; ".join(f"{pr.inst.role}: {pr.why_not()}" for pr in probes.values())
                    raise SitlFailed(f"not up within {timeout_s:g} s: {why} (logs in {self.plan.workdir})")
                socks = {pr.sock.fileno(): k for k, pr in probes.items() if pr.sock is not None}
                retry = [pr.next_try_s for pr in probes.values() if pr.sock is None]
                wake = min([deadline + 0.01, *retry]) - now
                ready = self._wait(list(socks), wake)
                now = self.clock.now()
                for fd in ready:
                    k = socks.get(fd)
                    if k is not None and probes[k].read(now):
                        probes.pop(k).close()
                        inst = self.plan.instances[k]
                        self.say(f"{inst.describe(self.plan.autopilot)} up after {now - self.started_s[k]:.1f} s")
            return True
        finally:
            for pr in probes.values():
                pr.close()

    # -- watching -----------------------------------------------------------------
    def watch(self, until_s: float | None = None, stop_requested: Callable[[], bool] = lambda: False,
              extra_fds: Sequence[int] = ()) -> int | None:
        """Block until an instance exits (its index; :attr:`failure` holds its report), a stop is requested,
        or the clock reaches ``until_s`` (None)."""
        while True:
            k = self._exited()
            if k is not None:  # every one that has exited by now, each reported
                gone = [j for j, p in enumerate(self.procs) if p.poll() is not None]
                self.failure = "\n".join(self.report(j) for j in gone)
                return k
            if stop_requested():
                return None
            now = self.clock.now()
            if until_s is not None and now >= until_s:
                return None
            self._wait(extra_fds, 3600.0 if until_s is None else until_s - now)

    def watch_in_background(self) -> None:
        """Watch from a thread (while ``fly`` flies): an instance that exits is reported through ``say`` at once."""
        stop_r, stop_w = os.pipe()
        done = threading.Event()

        def run() -> None:
            k = self.watch(stop_requested=done.is_set, extra_fds=[stop_r])
            if k is not None:
                self.say(self.failure or "")

        self._watcher = threading.Thread(target=run, name="sitl-watch", daemon=True)
        self._watcher_stop = (done, stop_r, stop_w)
        self._watcher.start()

    # -- stopping -----------------------------------------------------------------
    def stop(self) -> None:
        """Stop every instance and its children: SIGTERM to each process group, SIGKILL after the timeout."""
        if self._stopped:
            return
        self._stopped = True
        if self._watcher is not None:
            done, stop_r, stop_w = self._watcher_stop
            done.set()
            os.write(stop_w, b"x")  # the read end stays open until the thread is gone
            self._watcher.join(timeout=5.0)
            os.close(stop_w)
            os.close(stop_r)
        for p in self.procs:
            if p.poll() is None:
                _killpg(p.pid, signal.SIGTERM)
        deadline = self.clock.now() + self.stop_timeout_s
        for p in self.procs:
            try:
                p.wait(timeout=max(deadline - self.clock.now(), 0.01))
            except subprocess.TimeoutExpired:
                _killpg(p.pid, signal.SIGKILL)
                p.wait()
        for p in self.procs:  # children that outlived their instance
            _killpg(p.pid, signal.SIGKILL)
        for fd in self._pidfds:
            if fd is not None:
                os.close(fd)
        for log in self._logs:
            log.close()
        if self._old_wakeup is not None:
            try:
                signal.set_wakeup_fd(self._old_wakeup)
            except ValueError:
                pass
        os.close(self._wake_r)
        os.close(self._wake_w)
        if self.procs:
            self.say(f"stopped {len(self.procs)} {self.plan.name} instance{'s' if len(self.procs) > 1 else ''}")

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(path: Path, n: int) -> list[str]:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(fh.tell() - 8192, 0))
            text = fh.read().decode("utf-8", "replace")
    except OSError:
        return []
    lines = [ln.rstrip() for ln in text.splitlines() if ln.strip() and not ln.startswith("# mavswarm sitl:")]
    lines = [ln for ln in lines if not ln.startswith("# cd ")]
    return lines[-n:]


# ---------------------------------------------------------------------------- mavswarm fly --sitl
def plan_for_fly(scenario: Scenario, binary: str, speedup: float, workdir: Path) -> SwarmPlan:
    """The swarm ``fly --sitl BINARY`` starts: the autopilot of the config's ``vehicles.dialect``."""
    v = scenario.vehicles
    if v is None or v.dialect not in AUTOPILOTS:
        raise ConfigError(scenario.source, "vehicles.dialect",
                          f"fly --sitl starts the autopilot it names: expected one of {', '.join(AUTOPILOTS)}, "
                          f"found {v.dialect if v else 'no vehicles section'}")
    _check_isolated(False)
    return plan_swarm(scenario, v.dialect, binary, workdir, speedup=speedup)


def start_swarm(plan: SwarmPlan, say: Callable[[str], None], stop_requested: Callable[[], bool],
                timeout_s: float = READY_TIMEOUT_S) -> Supervisor | None:
    """Start the swarm and wait until it is up; then watch it in the background. None: stopped meanwhile
    (the instances are stopped). The caller calls :meth:`Supervisor.stop`.

    Raises
    ------
    SitlError
        Bad input (a binary that cannot be run, a port taken). SitlFailed: an instance failed to come up.
        Either way every instance has been stopped.
    """
    sup = Supervisor(plan, say)
    say(f"starting {len(plan.instances)} {plan.name} SITL instances in {plan.workdir}")
    try:
        sup.start()
        if not sup.wait_ready(timeout_s, stop_requested):
            sup.stop()
            return None
    except BaseException:
        sup.stop()
        raise
    sup.watch_in_background()
    return sup


# ---------------------------------------------------------------------------- mavswarm sitl
@dataclass(frozen=True)
class SitlOptions:
    """``mavswarm sitl``'s options (also rebuilt into a command line to run inside a namespace)."""

    config: str
    autopilot: str
    binary: str | None = None
    netns: str | None = None
    speedup: float = 1.0
    workdir: str | None = None
    first_instance: int | None = None
    base_port: int | None = None
    home: tuple[float, float, float] | None = None
    spacing_m: float = 3.0
    defaults: str | None = None
    ready_timeout_s: float = READY_TIMEOUT_S
    duration_s: float | None = None
    any_interface: bool = False

    def argv(self) -> list[str]:
        """The ``mavswarm sitl`` arguments of these options without ``--netns`` (paths made absolute)."""
        out = ["sitl", str(Path(self.config).resolve()), "--autopilot", self.autopilot,
               "--speedup", repr(self.speedup), "--spacing", repr(self.spacing_m),
               "--ready-timeout", repr(self.ready_timeout_s)]
        for flag, val in (("--binary", self.binary), ("--workdir", self.workdir), ("--defaults", self.defaults)):
            if val is not None:
                out += [flag, str(Path(val).resolve())]
        for flag, num in (("--first-instance", self.first_instance), ("--base-port", self.base_port),
                          ("--duration", self.duration_s)):
            if num is not None:
                out += [flag, repr(num)]
        if self.home is not None:
            out += ["--home", ",".join(repr(x) for x in self.home)]
        if self.any_interface:
            out.append("--any-interface")
        return out


def _enter_netns(name: str, argv: list[str]) -> None:
    """Re-run ``mavswarm`` with ``argv`` inside network namespace ``name`` (made, with loopback up)."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", name):
        raise SitlError(f"--netns: expected a namespace name (letters, digits, _ . -), got {name!r}")
    if os.geteuid() != 0:
        raise SitlError(f"--netns {name} needs root (ip netns add / exec); run as root, or start the "
                        "supervisor inside a namespace yourself: ip netns exec NAME mavswarm sitl ...")
    ip = shutil.which("ip")
    if ip is None:
        raise SitlError("--netns needs the `ip` command (iproute2), which is not on PATH")
    subprocess.run([ip, "netns", "add", name], capture_output=True)  # it may exist already
    r = subprocess.run([ip, "-n", name, "link", "set", "lo", "up"], capture_output=True, text=True)
    if r.returncode != 0:
        raise SitlError(f"--netns {name}: cannot bring its loopback up: {r.stderr.strip() or r.returncode}")
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(ip, [ip, "netns", "exec", name, sys.executable, "-m", "mavswarm.cli", *argv])


def run_sitl(opts: SitlOptions, out: Any = None, err: Any = None) -> int:
    """``mavswarm sitl``: start the swarm, print its ``vehicles:`` section, supervise it until a signal,
    ``--duration`` or an instance's exit; every instance stopped at the end.

    Returns 0 (stopped by a signal or ``--duration``), 1 (an instance exited or was not up in time).

    Raises
    ------
    SitlError, ConfigError
        Bad input (nothing left running).
    """
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err

    def say(msg: str) -> None:
        print(f"mavswarm sitl: {msg}", file=err, flush=True)

    if not opts.ready_timeout_s > 0:
        raise SitlError(f"--ready-timeout must be > 0, got {opts.ready_timeout_s:g}")
    if opts.duration_s is not None and not opts.duration_s > 0:
        raise SitlError(f"--duration must be > 0, got {opts.duration_s:g}")
    sc = swarm_scenario(opts.config)  # its vehicles: are the swarm's to print (a shape may have more)
    if opts.netns is not None:
        _enter_netns(opts.netns, opts.argv())  # does not return
    _check_isolated(opts.any_interface)
    workdir = opts.workdir or str(Path("runs") / time.strftime(f"sitl-{opts.autopilot}-%Y%m%d-%H%M%S"))
    plan = plan_swarm(sc, opts.autopilot, opts.binary, workdir, speedup=opts.speedup,
                      first_instance=opts.first_instance, base_port=opts.base_port, home=opts.home,
                      spacing_m=opts.spacing_m, defaults=opts.defaults)
    got = {"signal": 0}

    def on_signal(signum: int, _frame: Any) -> None:
        got["signal"] = signum

    # SIGTERM always; SIGINT and SIGHUP unless ignored (a background job, nohup): then they stay ignored
    sigs = [s for s in (signal.SIGINT, signal.SIGHUP) if signal.getsignal(s) is not signal.SIG_IGN]
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, *sigs)}
    sup = Supervisor(plan, say)
    try:
        n = len(plan.instances)
        say(f"starting {n} {plan.name} SITL instances ({plan.instances[0].number}..{plan.instances[-1].number}) "
            f"in {plan.workdir}")
        sup.start()
        t0 = sup.clock.now()
        try:
            up = sup.wait_ready(opts.ready_timeout_s, lambda: got["signal"] != 0)
        except SitlFailed as exc:
            say(str(exc))
            return 1
        if not up:
            say(f"stopping ({signal.Signals(got['signal']).name} while starting)")
            return 0
        out.write(vehicles_yaml(plan, sc))
        out.flush()
        say(f"all {n} up after {sup.clock.now() - t0:.1f} s; "
            + (f"stopping after {opts.duration_s:g} s" if opts.duration_s else "Ctrl-C or SIGTERM stops them"))
        until = None if opts.duration_s is None else sup.clock.now() + opts.duration_s
        k = sup.watch(until, lambda: got["signal"] != 0)
        if k is not None:
            say(sup.failure + "\n(stopping the others)")
            return 1
        if got["signal"]:
            say(f"stopping ({signal.Signals(got['signal']).name})")
        return 0
    finally:
        sup.stop()
        for s, h in old.items():
            signal.signal(s, h)

