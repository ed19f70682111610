"""Recorded data and the docs name no directory of the machine they were made on.

A header such as ``# ArduCopter SITL (/work/sitl/ardupilot, ...)`` tells a reader nothing they can reproduce; the
upstream commit, the build target, the parameters and the command do (with placeholders: ``ARDUPILOT/build/sitl/bin/
arducopter``, ``PX4/build/px4_sitl_default/bin/px4``, ``$MAVSWARM_ARDUCOPTER``, ``DIR``).

Scanned: every text file (UTF-8, no NUL byte; the figures' PNGs are skipped) under ``tests/data`` and ``docs``, and
``README.md``. Flagged: an absolute path under a machine's own directories — ``/work/``, ``/root/``, ``/home/``,
``/tmp/``, ``/Users/``, ``/opt/``, ``/mnt/``, ``/var/folders/`` (macOS' temporary files) — or a Windows drive
(``C:\\``, ``D:/``). Not flagged, on purpose:

* system paths every reader's machine has the same: ``/dev/ttyACM0`` (a serial device), ``/usr/bin/chromium`` (where
  Debian installs the browser), ``/etc/...``, ``/proc/...``;
* the same words inside a URL or a relative path (``http://127.0.0.1:8000/tmp/x``, ``build/tmp/``): a prefix only
  counts at the start of a path, i.e. not right after a letter, digit, ``.``, ``_``, ``-`` or ``~``
  (``file:///tmp/x`` is flagged: that is a local file).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCANNED = ["tests/data", "docs", "README.md"]

MACHINE_PATH = re.compile(
    r"(?<![\w.~-])(?:/work/|/root/|/home/|/tmp/|/Users/|/opt/|/mnt/|/var/folders/)"  # a Unix machine's own dirs
    r"|(?<![A-Za-z0-9])[A-Za-z]:\\"  # C:\...
    r"|(?<![A-Za-z0-9])[A-Z]:/")  # C:/... (upper case: "http://" is not a drive)


def text_files(root: Path) -> list[Path]:
    """The scanned files under ``root`` that are text (UTF-8 without NUL bytes), sorted."""
    out = []
    for name in SCANNED:
        p = root / name
        for f in sorted([p] if p.is_file() else p.rglob("*")):
            if not f.is_file():
                continue
            raw = f.read_bytes()
            if b"\0" in raw:
                continue
            try:
                raw.decode("utf-8")
            except UnicodeDecodeError:
                continue
            out.append(f)
    return out


def machine_paths(root: Path) -> list[str]:
    """Every line naming a machine's directory, as ``path:line: text``."""
    hits = []
    for f in text_files(root):
        for k, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if MACHINE_PATH.search(line):
                hits.append(f"{f.relative_to(root)}:{k}: {line.strip()[:160]}")
    return hits


@pytest.mark.parametrize("text", [
    "# ArduCopter SITL 4.7.0-dev (/work/sitl/ardupilot, upstream 90700977c5)",
    "    /work/sitl/px4/build/px4_sitl_default/bin/px4 -i 5 -d -w /tmp/px4-5 etc",
    "work (`/work/main`) and after it", "see /root/.cache/x", "/home/me/ardupilot", "open file:///tmp/report.html",
    "/Users/me/px4", "/opt/sitl/bin/px4", r"C:\Users\me\px4", "D:/sitl/px4.exe", "/var/folders/xy/T/run",
])
def test_the_rule_flags_a_machines_directories(text):
    assert MACHINE_PATH.search(text), text


@pytest.mark.parametrize("text", [
    "ARDUPILOT/build/sitl/bin/arducopter -I 3", "$MAVSWARM_PX4 -i 3 -d -w DIR PX4/build/px4_sitl_default/etc",
    "connect serial:/dev/ttyACM0:57600", "apt-get install chromium (/usr/bin/chromium)", "http://127.0.0.1:8000/tmp/x",
    "https://github.com/home/x", "runs/tmp/ticks.csv", "~/tmp/x", "udpin:127.0.0.1:14543", "tcp:127.0.0.1:5790",
    "https://docs.px4.io/main/en/", "a ratio 3:/4", "time_boot_ms / 1000",
])
def test_the_rule_leaves_what_a_reader_has_too(text):
    assert not MACHINE_PATH.search(text), text


def test_recorded_data_and_docs_name_no_local_directory():
    files = text_files(REPO)
    names = {str(f.relative_to(REPO)) for f in files}
    # the scan reaches what it is meant to: the recordings' headers, the data's README, the docs, the README
    assert {"README.md", "tests/data/README.md", "tests/data/step-ardupilot.csv", "tests/data/step-px4.csv",
            "tests/data/identify-arducopter.fit.json", "docs/vehicle-response.md"} <= names, sorted(names)
    assert not any(n.endswith(".png") for n in names)
    hits = machine_paths(REPO)
    assert not hits, ("these lines name a directory of the machine they were written on; say what a reader can "
                      "reproduce instead (upstream commit, build target, parameters, the command, with placeholders "
                      "such as ARDUPILOT/... or $MAVSWARM_ARDUCOPTER):\n  " + "\n  ".join(hits))
