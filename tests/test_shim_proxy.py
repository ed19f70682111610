"""The standalone MAVLink delay proxy (``mavswarm shim``), on the wire.

A pymavlink "vehicle" (HEARTBEAT + GLOBAL_POSITION_INT at 50 Hz, answers
COMMAND_LONG with COMMAND_ACK) and a pymavlink "GCS" talk through the proxy,
which runs as a subprocess exactly as a user would start it. Delays are
measured on the wire (send and receive time stamps on the shared monotonic
clock) and compared with the delays the proxy says it requested (its
``--log-csv``). The vehicle is generic: point ``forward`` at sitl_mock or a
SITL instead and the GCS side still works.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from mavswarm.shim_proxy import split_frames
from mockutil import free_udp_port, stop_process, wait_for

REPO = Path(__file__).resolve().parents[1]
LAT0, LON0 = 47.397742, 8.545594


class Proxy:
    """``mavswarm shim`` in a subprocess; reads its stderr in a thread."""

    def __init__(self, tmp_path: Path, model_yaml: str, *extra: str, listen_port: int | None = None,
                 forward_port: int | None = None):
        self.listen_port = listen_port or free_udp_port()
        self.forward_port = forward_port or free_udp_port()
        self.model = tmp_path / "model.yaml"
        self.model.write_text(model_yaml)
        self.log = tmp_path / "packets.csv"
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.p = subprocess.Popen(
            [sys.executable, "-m", "mavswarm.cli", "shim", "--listen", f"127.0.0.1:{self.listen_port}",
             "--forward", f"127.0.0.1:{self.forward_port}", "--model", str(self.model),
             "--log-csv", str(self.log), "--stats-interval-s", "0.5", "--json", *extra],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        self.err_lines: list[str] = []
        threading.Thread(target=self._read_err, daemon=True).start()
        wait_for(lambda: any("listening on" in x for x in self.err_lines) or self.p.poll() is not None,
                 30, "the proxy to start")
        assert self.p.poll() is None, "".join(self.err_lines)

    def _read_err(self):
        for line in self.p.stderr:
            self.err_lines.append(line)

    def stop(self, sig=signal.SIGTERM) -> dict:
        self.p.send_signal(sig)
        out, _ = self.p.communicate(timeout=20)
        assert self.p.returncode == 0, (self.p.returncode, "".join(self.err_lines))
        return json.loads(out)

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)

    def packets(self) -> list[dict]:
        with open(self.log) as fh:
            return list(csv.DictReader(fh))


class Endpoint(threading.Thread):
    """A pymavlink endpoint on a UDP socket that stamps every frame it sends and receives.

    ``role="vehicle"``: binds ``port``, answers COMMAND_LONG with COMMAND_ACK, and
    streams HEARTBEAT + GLOBAL_POSITION_INT at ``rate_hz`` to whoever talked to it.
    ``role="gcs"``: sends to ``port``: HEARTBEAT, COMMAND_LONG (and its own
    GLOBAL_POSITION_INT if ``position`` is set) at ``rate_hz``.
    """

    def __init__(self, role: str, port: int, sysid: int, rate_hz: float = 50.0, position=(LAT0, LON0, 100.0)):
        super().__init__(daemon=True)
        self.role, self.rate_hz, self.position = role, rate_hz, position
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if role == "vehicle":
            self.sock.bind(("127.0.0.1", port))
            self.peer = None
        else:
            self.sock.bind(("127.0.0.1", 0))
            self.peer = ("127.0.0.1", port)
        self.sock.settimeout(0.002)
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1 if role == "vehicle" else 190)
        self.mav.robust_parsing = True
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.sent: dict[int, float] = {}  # seq -> perf_counter at sendto
        self.recv: list[tuple[float, object]] = []
        self.raw: list[bytes] = []
        self.acks: list[int] = []
        self.stop_flag = False
        self.n_sent = 0

    def send(self, msg):
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256  # pack() does not advance it (send() does)
        self.sent[buf[4]] = time.perf_counter()
        self.sock.sendto(buf, self.peer)
        self.n_sent += 1

    def send_raw(self, data: bytes):
        self.sock.sendto(data, self.peer)

    def _periodic(self, k: int):
        m = self.mav
        if self.role == "vehicle":
            if k % 10 == 0:
                self.send(m.heartbeat_encode(2, 3, 0, 0, 4))
            else:
                lat, lon, alt = self.position
                self.send(m.global_position_int_encode(k * 20, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3),
                                                       10000, 0, 0, 0, 0))
        else:
            if k % 10 == 0:
                self.send(m.heartbeat_encode(6, 8, 0, 0, 4))
            elif self.position is not None and k % 10 == 5:
                lat, lon, alt = self.position
                self.send(m.global_position_int_encode(k * 20, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3),
                                                       0, 0, 0, 0, 0))
            else:
                self.send(m.command_long_encode(1, 1, 400, k % 250, 1, 0, 0, 0, 0, 0, 0))

    def run(self):
        period = 1.0 / self.rate_hz
        t_next = time.perf_counter()
        k = 0
        while not self.stop_flag:
            try:
                data, addr = self.sock.recvfrom(65535)
                t = time.perf_counter()
                self.raw.append(data)
                if self.role == "vehicle":
                    self.peer = addr
                for msg in self.parser.parse_buffer(data) or []:
                    self.recv.append((t, msg))
                    if self.role == "vehicle" and msg.get_type() == "COMMAND_LONG":
                        self.send(self.mav.command_ack_encode(msg.command, 0))
                    elif msg.get_type() == "COMMAND_ACK":
                        self.acks.append(msg.command)
            except (socket.timeout, BlockingIOError):
                pass
            now = time.perf_counter()
            if self.peer is not None and self.rate_hz > 0 and now >= t_next:
                self._periodic(k)
                k += 1
                t_next += period
                if t_next < now:
                    t_next = now + period

    def close(self):
        self.stop_flag = True
        self.join(5)
        self.sock.close()


def _one_way(sender: Endpoint, receiver: Endpoint, packets: list[dict], link: str, types: set[str]):
    """(applied, requested) pairs for one direction, matched by MAVLink sequence number."""
    req = {int(p["seq"]): float(p["requested_delay_s"]) for p in packets if p["link"] == link}
    pairs = []
    for t_rx, msg in receiver.recv:
        if msg.get_type() not in types:
            continue
        seq = msg.get_seq()
        if seq in sender.sent and seq in req:
            pairs.append((t_rx - sender.sent[seq], req[seq]))
    return np.array(pairs)


@pytest.fixture
def session(tmp_path):
    made = []

    def start(model_yaml: str, *extra: str, gcs_position=None, vehicle_position=(LAT0, LON0, 100.0)):
        px = Proxy(tmp_path, model_yaml, *extra)
        veh = Endpoint("vehicle", px.forward_port, sysid=1, position=vehicle_position)
        gcs = Endpoint("gcs", px.listen_port, sysid=255, position=gcs_position)
        made.extend([gcs, veh, px])
        veh.start()
        gcs.start()
        return px, gcs, veh

    yield start
    for obj in made:
        if isinstance(obj, Proxy):
            obj.kill()
        else:
            obj.close()


def test_proxy_applies_the_requested_delays_both_ways(session):
    px, gcs, veh = session("shim:\n  mode: uniform\n  uniform_max_s: 0.03\n  preserve_order: false\n  seed: 5\n")
    wait_for(lambda: len(gcs.acks) >= 60, 20, "60 COMMAND_ACKs back through the proxy")
    gcs.close()
    veh.close()
    summary = px.stop()
    packets = px.packets()
    up = _one_way(gcs, veh, packets, "up/255", {"COMMAND_LONG", "HEARTBEAT"})
    down = _one_way(veh, gcs, packets, "down/1", {"GLOBAL_POSITION_INT", "HEARTBEAT"})
    assert len(up) >= 50 and len(down) >= 50
    for pairs in (up, down):
        applied, requested = pairs[:, 0], pairs[:, 1]
        assert requested.min() > 0 and requested.max() <= 0.03 and requested.std() > 0.005  # really uniform
        err = applied - requested
        assert err.min() > -5e-5, "delivered before the requested delay"
        # loopback + Python endpoints on a shared 2-core machine (MAVProxy starting in another test can
        # stall the event loop for tens of ms): bounds on the bulk, not the tail; bench/shim.py measures
        # the proxy's fidelity, tail included
        assert np.percentile(err, 50) < 1.0e-3 and np.percentile(err, 90) < 5e-3, np.percentile(err, [50, 90])
    assert set(gcs.acks) == {400}
    s_up = summary["links"]["up/255"]
    assert s_up["count"] == s_up["delivered"] and s_up["dropped_total"] == 0
    assert summary["counters"]["garbage_bytes"] == 0
    assert any("up/255" in line for line in px.err_lines)  # live statistics were printed


def test_proxy_tracks_the_distance_from_global_position_int(session):
    # the GCS side reports a position 30 m north of the vehicle
    north = (LAT0 + 30.0 / 111_194.9, LON0, 100.0)
    px, gcs, veh = session("shim:\n  mode: model\n  density_per_m2: 0.001\n  policy: drop_late\n  seed: 1\n",
                           gcs_position=north)
    wait_for(lambda: len(gcs.acks) >= 40, 20, "COMMAND_ACKs")
    gcs.close()
    veh.close()
    summary = px.stop()
    dist = [float(p["distance_m"]) for p in px.packets() if p["link"] == "down/1"]
    assert dist[0] == pytest.approx(2 ** 0.5, rel=1e-3)  # fixed distance before both positions are known
    assert dist[-1] == pytest.approx(30.0, abs=0.2)
    link = summary["links"]["down/1"]
    assert link["lemma1"] is not None and 0 <= link["observed_reliability"] <= 1
    # drop_late: what was not delivered was dropped late, superseded by a newer message of its kind (an ordered
    # line, overtaken: drop), or was still on its way when the proxy stopped
    assert (link["dropped"]["late"] + link["dropped"]["superseded"] + link["in_flight"]
            == link["count"] - link["delivered"] == link["dropped_total"] + link["in_flight"])
    assert link["dropped"]["sinr_floor"] == 0
    assert 0 <= link["in_flight"] <= 3
    assert summary["counters"]["gpi_decoded"] > 10


def test_fixed_distance_overrides_positions(session):
    px, gcs, veh = session("shim:\n  mode: model\n  seed: 1\n", "--distance-m", "7.5")
    wait_for(lambda: len(gcs.acks) >= 10, 20, "COMMAND_ACKs")
    gcs.close()
    veh.close()
    px.stop()
    assert {float(p["distance_m"]) for p in px.packets()} == {7.5}


@pytest.mark.parametrize("policy", ["forward", "drop"])
def test_garbage_survives_and_is_counted(session, policy):
    px, gcs, veh = session("shim:\n  mode: constant\n  constant_delay_s: 0.005\n", "--garbage", policy)
    wait_for(lambda: len(gcs.acks) >= 5, 20, "first ACKs")
    good = gcs.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs.mav)
    absurd = gcs.mav.global_position_int_encode(0, 2**31 - 1, 2**31 - 1, 2**31 - 1, 0, 0, 0, 0, 0).pack(gcs.mav)
    junk = [b"\x00" * 7, b"hello world", b"\xfd\xff\x00", b"\xfe", bytes(range(256)), b"\xfd" * 300,
            b"xx" + good + b"yy", good[:-3], absurd, absurd[:-2] + b"\x00\x00"]
    for j in junk:
        gcs.send_raw(j)
    n_acks = len(gcs.acks)
    wait_for(lambda: len(gcs.acks) >= n_acks + 10, 20, "ACKs after the garbage")  # still alive
    gcs.close()
    veh.close()
    summary = px.stop()
    c = summary["counters"]
    # 0xFD/0xFE runs frame as (bogus) MAVLink by length alone; the rest is counted as garbage
    assert c["garbage_bytes"] > 300 and c["garbage_datagrams"] >= 6
    assert c["gpi_bad"] == 2  # a CRC-valid absurd position and a bad CRC: counted, not used
    raw = veh.raw
    if policy == "forward":
        assert b"hello world" in raw and b"xx" + good + b"yy" in raw
    else:
        assert b"hello world" not in raw and good in raw and c["garbage_datagrams_dropped"] >= 5


# --------------------------------------------------------------------------- #
# CLI behaviour
# --------------------------------------------------------------------------- #


def _run_cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "mavswarm.cli", "shim", *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--listen", "nohost", "--forward", "127.0.0.1:5"], "--listen: expected HOST:PORT"),
        (["--listen", "127.0.0.1:99999", "--forward", "127.0.0.1:5"], "port must be in 0..65535"),
        (["--listen", "127.0.0.1:0", "--forward", "127.0.0.1:x"], "--forward: expected a port number"),
        (["--listen", "127.0.0.1:0", "--forward", "127.0.0.1:5", "--model", "/nonexistent.yaml"], "no such file"),
        (["--listen", "127.0.0.1:0", "--forward", "127.0.0.1:5", "--distance-m", "-1"], "--distance-m must be > 0"),
    ],
)
def test_bad_cli_input_is_one_clear_line_and_exit_2(args, needle):
    r = _run_cli(*args)
    assert r.returncode == 2
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_port_in_use_is_a_clear_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        r = _run_cli("--listen", f"127.0.0.1:{s.getsockname()[1]}", "--forward", "127.0.0.1:9")
    finally:
        s.close()
    assert r.returncode == 2 and "already in use" in r.stderr and "Traceback" not in r.stderr


def test_bad_model_file_names_file_and_key(tmp_path):
    m = tmp_path / "m.yaml"
    m.write_text("shim:\n  mode: laggy\n")
    r = _run_cli("--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--model", str(m))
    assert r.returncode == 2 and f"{m}: shim.mode: expected one of" in r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_prints_the_summary_and_exits_cleanly(tmp_path, sig):
    px = Proxy(tmp_path, "shim:\n  mode: constant\n  constant_delay_s: 0.001\n")
    try:
        summary = px.stop(sig)
    finally:
        px.kill()
    assert summary["counters"]["datagrams_in"] == 0 and summary["config"]["mode"] == "constant"


@pytest.mark.parametrize("delay_s, delivered", [(0.6, True), (3.0, False)])
def test_a_stopped_proxy_delivers_what_it_already_took(tmp_path, delay_s, delivered):
    """SIGTERM while a message is in its delay: it arrives when due (within the 1-s grace), not early, not lost;
    one due later stays ``in_flight`` in the summary and the proxy still exits promptly."""
    px = Proxy(tmp_path, f"shim:\n  mode: constant\n  constant_delay_s: {delay_s}\n", "--stats-interval-s", "0.02")
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        veh.bind(("127.0.0.1", px.forward_port))
        veh.settimeout(5.0)
        gcs.bind(("127.0.0.1", 0))
        m = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        frame = m.heartbeat_encode(6, 8, 0, 0, 4).pack(m)
        t_sent = time.perf_counter()
        gcs.sendto(frame, ("127.0.0.1", px.listen_port))
        wait_for(lambda: any("up/255: n 1" in x for x in px.err_lines), 5, "the proxy to take the message")
        t_stop = time.perf_counter()
        summary = px.stop(signal.SIGTERM)
        t_exit = time.perf_counter()
        link = summary["links"]["up/255"]
        if delivered:
            data, _ = veh.recvfrom(2048)
            t_rx = time.perf_counter()
            assert data == frame and t_rx - t_sent >= delay_s - 1e-3
            assert link["delivered"] == 1 and link["in_flight"] == 0
        else:
            assert link["delivered"] == 0 and link["in_flight"] == 1
            assert t_exit - t_stop < 3.0  # the grace (1 s) and the interpreter's exit, not the 3-s delay
    finally:
        px.kill()
        veh.close()
        gcs.close()


# --------------------------------------------------------------------------- #
# Framing
# --------------------------------------------------------------------------- #


def _frames_v1_v2():
    m2 = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    v2 = m2.global_position_int_encode(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(m2)
    from pymavlink.dialects.v10 import common as mavlink1

    m1 = mavlink1.MAVLink(None, srcSystem=9, srcComponent=1)
    v1 = m1.heartbeat_encode(1, 2, 3, 4, 5).pack(m1)
    m2s = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    m2s.signing.secret_key = bytes(32)
    m2s.signing.sign_outgoing = True
    signed = m2s.heartbeat_encode(1, 2, 3, 4, 5).pack(m2s)
    return v1, v2, signed


def test_split_frames_v1_v2_signed_and_garbage():
    v1, v2, signed = _frames_v1_v2()
    assert signed[2] & 0x01
    frames, garbage = split_frames(b"ab" + v1 + v2 + signed + b"\xfd\x09")
    assert garbage == 4
    assert [(f.version, f.sysid, f.msgid) for f in frames] == [(1, 9, 0), (2, 7, 33), (2, 3, 0)]
    assert frames[2].end - frames[2].start == len(signed)
    # a truncated frame at the end is garbage (framing checks lengths, not CRCs: a
    # truncated frame followed by more bytes swallows them; the endpoint's CRC rejects it)
    frames, garbage = split_frames(v1 + v2[:-4])
    assert [f.msgid for f in frames] == [0] and garbage == len(v2) - 4


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_split_frames_never_raises_and_accounts_for_every_byte(data):
    frames, garbage = split_frames(data)
    assert garbage + sum(f.end - f.start for f in frames) == len(data)
    assert all(0 <= f.start < f.end <= len(data) for f in frames)


def test_duration_and_text_summary(tmp_path):
    m = tmp_path / "m.yaml"
    m.write_text("shim:\n  mode: constant\n  constant_delay_s: 0.001\n")
    r = _run_cli("--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9", "--model", str(m),
                 "--duration-s", "0.3", "--stats-interval-s", "0.1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("shim summary:") and "scheduler lateness" in r.stdout
    assert "[shim" in r.stderr  # live statistics


@pytest.mark.interop
def test_mavproxy_session_through_the_proxy(session, tmp_path):
    """MAVProxy as the GCS: it sees the vehicle and its arm command gets acknowledged, 50 ms each way."""
    import MAVProxy  # noqa: F401 - installed by the test extra; a missing client is a failure, not a skip
    px, gcs, veh = session("shim:\n  mode: constant\n  constant_delay_s: 0.05\n")
    gcs.close()  # MAVProxy replaces the pymavlink GCS
    state = tmp_path / "mavproxy"
    state.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{px.listen_port}",
         "--state-basedir", str(state), "--default-modules=arm,cmdlong,mode"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, cwd=str(state))
    lines: list[str] = []
    threading.Thread(target=lambda: [lines.append(x) for x in proc.stdout], daemon=True).start()
    try:
        wait_for(lambda: any("Detected vehicle 1:1" in x for x in lines), 30, "MAVProxy to detect the vehicle")
        proc.stdin.write("arm throttle\n")
        proc.stdin.flush()
        wait_for(lambda: any(m.get_type() == "COMMAND_LONG" and m.command == 400 for _, m in veh.recv), 10,
                 "the arm command at the vehicle")
        wait_for(lambda: any("ACCEPTED" in x for x in lines), 10, "MAVProxy to show the COMMAND_ACK")
    finally:
        stop_process(proc)
    veh.close()
    px.stop()
    pk = px.packets()
    up = [p for p in pk if p["link"].startswith("up/")]
    down = [p for p in pk if p["link"].startswith("down/")]
    assert up and down
    assert all(abs(float(p["requested_delay_s"]) - 0.05) < 1e-9 for p in pk)
    applied = np.array([float(p["sent_s"]) - float(p["arrival_s"]) for p in pk])
    # never early; the bulk on time (MAVProxy's own start-up competes for the 2 cores: not the tail)
    assert applied.min() >= 0.05 and np.percentile(applied, 50) < 0.051 and np.percentile(applied, 90) < 0.055
