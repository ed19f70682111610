"""A mock flight to watch: three in-process sitl_mock vehicles on UDP and ``mavswarm fly`` flying them in a
subprocess (with ``--gcs`` / ``--view``), its output read line by line with timeouts."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

from mockutil import OutputLines
from sitl_mock import Fleet, MockConfig, UdpFleetServer, WallClock

REPO = Path(__file__).resolve().parents[1]
SPEEDUP = 4.0


class Lines(OutputLines):
    """A subprocess's output lines; wait for a regular expression with a timeout."""

    def seen(self, pattern: str, timeout_s: float = 1.0) -> re.Match | None:
        """The first matching line so far or within ``timeout_s``, else None."""
        try:
            return self.wait(pattern, timeout_s)
        except AssertionError:
            return None

    def wait(self, pattern: str, timeout_s: float = 30.0) -> re.Match:
        """The first line (so far or within ``timeout_s``) matching the regular expression ``pattern``."""
        rx = re.compile(pattern)
        for line in self.all:
            if (m := rx.search(line)):
                return m
        for line in self.new_lines(timeout_s):
            if (m := rx.search(line)):
                return m
        raise AssertionError(f"never printed {pattern!r}; output:\n{''.join(self.all[-40:])}")


class MockFlight:
    """Three mock Copters (in this process: a test can look at them) flown by ``mavswarm fly`` with ``extra``
    options, the paper's law on delayed links (the wireless model), a 10 s run-up."""

    def __init__(self, tmp_path: Path, extra: list[str], duration_s: float = 12.0):
        self.fleet = Fleet(3, "ardupilot", clock=WallClock(speedup=SPEEDUP),
                           config=MockConfig(ekf_ready_delay_s=1.0, disarm_delay_s=120.0))
        self.srv = UdpFleetServer(self.fleet, base_port=0).start()
        text = (REPO / "configs" / "mock.yaml").read_text()
        for k, port in enumerate((5760, 5770, 5780)):
            text = text.replace(f"udpout:127.0.0.1:{port}", f"udpout:127.0.0.1:{self.srv.udp_ports[k]}")
        text = text.replace("extends: paper-triangle.yaml", f"extends: {REPO / 'configs' / 'paper-triangle.yaml'}")
        text = text.replace("runup_s: 20", "runup_s: 10")
        text += "shim: {mode: model, density_per_m2: 0.05, seed: 1, preserve_order: false}\n"
        cfg = tmp_path / "fly.yaml"
        cfg.write_text(text)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mavswarm.cli", "fly", str(cfg), "--speedup", f"{SPEEDUP:g}", "--duration",
             f"{duration_s:g}", "--log-dir", str(tmp_path / "runs"), *extra],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, cwd=str(tmp_path))
        self.out = Lines(self.proc.stdout)
        self.run_dir = Path(self.out.wait(r"mavswarm fly: logs in (\S+)", 30).group(1))
        if not self.run_dir.is_absolute():
            self.run_dir = tmp_path / self.run_dir

    def wait_exit(self, timeout_s: float = 120.0) -> int:
        self.proc.wait(timeout=timeout_s)
        self.out.wait(r"report \S+report\.html", 10)
        return self.proc.returncode

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self.proc.stdout:
            self.proc.stdout.close()
        self.srv.stop()
