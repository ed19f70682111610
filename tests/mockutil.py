"""Test helpers for sitl_mock: a tiny pymavlink client over a memory link, free ports, waiting."""

from __future__ import annotations

import os
import queue
import socket
import subprocess
import threading
import time
from typing import Any, Callable, Iterator

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_mock import Fleet, MockConfig, VirtualClock

M = mavlink


class MemClient:
    """A GCS (sysid 255, compid 190) talking to one vehicle over ``fleet.memory_link(i)``.

    Every received message is kept in :attr:`log` (with the virtual time of the
    step that delivered it) so tests can assert on whole exchanges.
    """

    def __init__(self, fleet: Fleet, i: int = 0, sysid: int = 255, compid: int = 190,
                 signing_key: bytes | None = None) -> None:
        self.fleet = fleet
        self.i = i
        self.link = fleet.memory_link(i)
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = 1
        self.log: list[tuple[float, Any]] = []
        self.target = fleet.vehicles[i].sysid

    # sending -----------------------------------------------------------
    def send(self, msg: Any) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.link.write(buf)
        return buf

    def raw(self, data: bytes) -> None:
        self.link.write(data)

    def command_long(self, command: int, *params: float, target: int | None = None) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(self.target if target is None else target, 1, command, 0, *p))

    def command_int(self, command: int, frame: int, p1: float = 0, p2: float = 0, p3: float = 0, p4: float = 0,
                    x: int = 0, y: int = 0, z: float = 0) -> None:
        self.send(self.mav.command_int_encode(self.target, 1, frame, command, 0, 0, p1, p2, p3, p4, x, y, z))

    def velocity(self, vn: float, ve: float, vd: float, frame: int = M.MAV_FRAME_LOCAL_NED,
                 mask: int = 0x0DC7) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(0, self.target, 1, frame, mask, 0, 0, 0,
                                                                vn, ve, vd, 0, 0, 0, 0, 0))

    # receiving ---------------------------------------------------------
    def pump(self) -> list[Any]:
        msgs = self.mav.parse_buffer(self.link.read()) or []
        t = self.fleet.clock.now()
        msgs = [m for m in msgs if m.get_type() != "BAD_DATA"]
        self.log.extend((t, m) for m in msgs)
        return msgs

    def step(self, dt_s: float, n: int = 1) -> list[Any]:
        out = []
        for _ in range(n):
            self.fleet.step(dt_s)
            out.extend(self.pump())
        return out

    def of_type(self, mtype: str) -> list[Any]:
        return [m for _, m in self.log if m.get_type() == mtype]

    def wait(self, mtype: str, cond: Callable[[Any], bool] = lambda m: True, timeout_s: float = 5.0,
             dt_s: float = 0.02) -> Any:
        """Step the virtual clock until a matching message arrives; fail after ``timeout_s`` simulated."""
        t_end = self.fleet.clock.now() + timeout_s
        while self.fleet.clock.now() <= t_end:
            for m in self.step(dt_s):
                if m.get_type() == mtype and cond(m):
                    return m
        raise AssertionError(f"no {mtype} matching condition within {timeout_s} s (virtual)")

    def ack(self, command: int, timeout_s: float = 1.0) -> int:
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout_s).result

    def run_until(self, cond: Callable[[], bool], timeout_s: float, dt_s: float = 0.02) -> float:
        """Step until ``cond()``; return the virtual time it took.  Fails on timeout."""
        t0 = self.fleet.clock.now()
        while not cond():
            if self.fleet.clock.now() - t0 > timeout_s:
                raise AssertionError(f"condition not met within {timeout_s} s (virtual)")
            self.step(dt_s)
        return self.fleet.clock.now() - t0


def make_fleet(count: int = 1, personality: str = "ardupilot", **cfg: Any) -> tuple[Fleet, VirtualClock]:
    clock = VirtualClock()
    fleet = Fleet(count=count, personality=personality, clock=clock, config=MockConfig(**cfg))
    return fleet, clock


def ready_vehicle(personality: str = "ardupilot", **cfg: Any) -> tuple[Fleet, MemClient]:
    """A fleet of one whose estimator is ready (boot delay elapsed)."""
    fleet, _ = make_fleet(1, personality, **cfg)
    c = MemClient(fleet)
    c.step(0.1, int(fleet.config.ekf_ready_delay_s / 0.1) + 2)
    return fleet, c


def ap_set_mode(c: MemClient, name: str) -> int:
    from sitl_mock import ArduPilotVehicle
    c.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ArduPilotVehicle.MODES[name])
    return c.ack(M.MAV_CMD_DO_SET_MODE)


def px4_set_mode(c: MemClient, name: str) -> int:
    from sitl_mock import px4_custom_mode
    cm = px4_custom_mode(name)
    c.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
    return c.ack(M.MAV_CMD_DO_SET_MODE)


def ap_airborne(alt_m: float = 10.0, **cfg: Any) -> tuple[Fleet, MemClient]:
    """ArduPilot vehicle in GUIDED, armed, hovering at ``alt_m``."""
    fleet, c = ready_vehicle("ardupilot", **cfg)
    assert ap_set_mode(c, "GUIDED") == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
    assert c.ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    v = fleet.vehicles[0]
    c.run_until(lambda: v._ctl[0] == "hold" and abs(v.vd) < 0.05, 30.0)
    return fleet, c


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def free_tcp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def stop_process(proc: Any, timeout_s: float = 5.0) -> None:
    """Terminate a client subprocess, killing it if it does not exit within ``timeout_s``."""
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout_s)


def wait_for(cond: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.01) -> Any:
    """Poll ``cond`` on the wall clock until truthy; fail with ``what`` after ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while True:
        r = cond()
        if r:
            return r
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


def free_port_block(count: int, step: int = 10, tcp: bool = False) -> int:
    """A base port such that ``base + step*i`` is free (UDP, and TCP if asked) for ``i < count``."""
    import random
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 60000 - step * count)
        socks = []
        try:
            for i in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + step * i))
                if tcp:
                    t = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                    socks.append(t)
                    t.bind(("127.0.0.1", base + step * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


class UdpPeer:
    """A raw UDP MAVLink client (no mavutil): send to a port, parse what comes back."""

    def __init__(self, port: int | None = None, bind_port: int = 0, sysid: int = 255, compid: int = 190,
                 signing_key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.settimeout(0.05)
        self.addr = ("127.0.0.1", port) if port else None
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = 1
        self.received: list[Any] = []

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(buf, self.addr)

    def poll(self) -> list[Any]:
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (socket.timeout, BlockingIOError):
                break
            if self.addr is None:
                self.addr = addr
            out.extend(m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
            self.sock.settimeout(0.0)
        self.sock.settimeout(0.05)
        self.received.extend(out)
        return out

    def wait(self, mtype: str, cond: Callable[[Any], bool] = lambda m: True, timeout_s: float = 5.0,
             heartbeat: bool = True) -> Any:
        """Wait (wall clock) for a matching message; send a GCS heartbeat every 0.5 s meanwhile."""
        t_end = time.monotonic() + timeout_s
        next_hb = 0.0
        while time.monotonic() < t_end:
            if heartbeat and self.addr is not None and time.monotonic() >= next_hb:
                self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
                next_hb = time.monotonic() + 0.5
            for m in self.poll():
                if m.get_type() == mtype and cond(m):
                    return m
        raise AssertionError(f"no {mtype} within {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


class OutputLines:
    """A subprocess's output lines, collected in a thread (:attr:`all`); :meth:`new_lines` yields the ones
    that arrive within a timeout. ``MOCK_DEBUG=1`` echoes them with a timestamp."""

    def __init__(self, stream: Any) -> None:
        self.q: queue.Queue = queue.Queue()
        self.all: list[str] = []
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream: Any) -> None:
        for line in stream:
            self.q.put(line)

    def new_lines(self, timeout_s: float) -> Iterator[str]:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            try:
                line = self.q.get(timeout=0.1)
            except queue.Empty:
                continue
            self.all.append(line)
            if os.environ.get("MOCK_DEBUG"):
                print(f"{time.monotonic():.2f} {line.rstrip()}")
            yield line


def local_dask_cluster():
    """A Dask LocalCluster of 2 worker processes (one thread each) on 127.0.0.1, with the plan's worker
    configuration; the caller closes it (``cl.close(timeout=20)``)."""
    import dask
    import distributed

    from mavswarm.executors import WORKER_CONFIG

    with dask.config.set(WORKER_CONFIG):
        return distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                        dashboard_address="127.0.0.1:0", worker_dashboard_address=None,
                                        silence_logs=40)


def paper_plan_dict() -> dict:
    """configs/paper-triangle.yaml with configs/plan-paper.yaml's bridge section (the followers 1.5 m apart in
    height: with ArduCopter's dead time the paper's 1.41-m slots come within 1 m of each other at one height)."""
    from pathlib import Path

    import yaml

    configs = Path(__file__).resolve().parents[1] / "configs"
    d = yaml.safe_load((configs / "paper-triangle.yaml").read_text())
    d["bridge"] = yaml.safe_load((configs / "plan-paper.yaml").read_text())["bridge"]
    return d
