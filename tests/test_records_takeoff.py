"""Nothing lost, in every phase: a SIGTERM during the take-off, the assembly or the formation leaves every vehicle
holding and ``flight.tlog``, ``ticks.csv`` and ``summary.json`` complete and readable, the summary saying that the
run was interrupted and where (issue 22, item 1's SIGTERM row: on real SITL a stop in the take-off left no
ticks.csv)."""

from __future__ import annotations

import csv
import json
import math
import signal

import pytest
from pymavlink import mavutil

from mavswarm.bridge import records
from mavswarm.bridge.records import PHASES
from test_bridge import in_memory, mock_scenario

BRAKE, LOITER = 17, 5  # ArduCopter custom modes: the hold (bridge.on_exit: hold)


def _stop_when(clock, bridge, pred):
    """What ``fly``'s signal handler does: a flag the bridge polls (``stop_requested``), set here by SIGTERM
    arriving when ``pred()`` first holds (checked as the virtual clock advances)."""
    stop = {"signal": 0}
    bridge.stop_requested = lambda: stop["signal"] != 0

    def hook(_dt):
        if not stop["signal"] and pred():
            stop["signal"] = signal.SIGTERM
    clock.on_advance(hook)
    return stop


def _fly(tmp_path, when: str, climb_rows: bool = False):
    fleet, clock, bridge, tlog = in_memory("ardupilot", mock_scenario(), tmp_path)
    t_mark: dict = {}

    def pred():
        if when == "takeoff":  # mid-climb: every vehicle armed, the leader 2-8 m up
            return all(v.armed for v in bridge.vehicles) and 2.0 < bridge.vehicles[0].state.relative_alt_m < 8.0
        if when == "assemble":
            if bridge.summary.phase == "assemble":
                t_mark.setdefault("t", clock.now())
                return clock.now() > t_mark["t"] + 3.0
            return False
        return math.isfinite(bridge.t_engage_s) and clock.now() > bridge.t_engage_s + 4.0

    stop = _stop_when(clock, bridge, pred)
    if climb_rows:  # the climb loop's one-line hook (launch.setup polls stop_requested once per climb tick)
        polled = bridge.stop_requested

        def poll_and_record():
            if all(v.armed for v in bridge.vehicles) and not math.isfinite(bridge.t_engage_s) \
                    and bridge.loop_state is None:
                records.record_climb(bridge)
            return polled()
        bridge.stop_requested = poll_and_record
    failed = bridge.try_setup()
    if failed is None:
        bridge.run(60.0)
    tlog.close()
    assert stop["signal"] == signal.SIGTERM, "the stop never came"
    return fleet, bridge


def _check_records(run, phase: str) -> list[dict]:
    for name in ("flight.tlog", "ticks.csv", "summary.json"):
        assert (run / name).is_file(), name
    summary = json.loads((run / "summary.json").read_text())
    assert "interrupted" in summary["outcome"] and summary["phase"] == phase, (summary["outcome"], summary["phase"])
    assert summary["counters"] and set(summary["counters"]) == {"leader", "follower2", "follower3"}
    assert isinstance(summary["links"], dict)
    assert any(e["event"].startswith("hold: ") and "interrupted" in e["event"] for e in summary["events"])
    with open(run / "ticks.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert header[:2] == ["t_s", "phase"] and "min_separation_m" in header and "follower3_neighbour_delay_s" in header
    assert all(len(r) == len(header) for r in body)
    assert all(r[1] in PHASES for r in body)
    ticks = [dict(zip(header, r)) for r in body]
    m = mavutil.mavlink_connection(str(run / "flight.tlog"))
    brakes = n = 0
    while (msg := m.recv_match()) is not None:
        n += 1
        if msg.get_type() == "COMMAND_LONG" and msg.command == 176 and int(msg.param2) == BRAKE:
            brakes += 1
    m.close()
    assert n > 100 and brakes >= 3, (n, brakes)  # parses to the end; the hold commanded to every vehicle
    return ticks


@pytest.mark.parametrize("phase", ["takeoff", "assemble", "formation"])
def test_sigterm_in_each_phase_leaves_every_vehicle_holding_and_the_records_complete(phase, tmp_path):
    fleet, bridge = _fly(tmp_path, phase)
    ticks = _check_records(tmp_path, phase)
    assert all(v.mode in ("BRAKE", "LOITER") for v in bridge.vehicles), [v.mode for v in bridge.vehicles]
    if phase == "takeoff":
        assert bridge.summary.outcome.startswith("aborted: interrupted"), bridge.summary.outcome
        assert all(t["phase"] == "takeoff" for t in ticks)  # the climb's ticks, if it records any
        assert max(v.position_ned_m[2] for v in fleet.vehicles) < -1.0  # stopped in the air, not on the ground
    else:
        assert bridge.summary.outcome == "interrupted"
        assert ticks and ticks[-1]["phase"] == phase
        assert {t["phase"] for t in ticks} >= ({"assemble"} if phase == "assemble" else {"assemble", "formation"})


def test_climb_ticks_are_recorded_with_their_phase(tmp_path):
    """:func:`records.record_climb` (the climb loop's hook): rows of the header's columns, phase ``takeoff``,
    the vehicles' altitudes rising; the loop's ticks append after them in the same file."""
    _fly(tmp_path, "formation", climb_rows=True)
    ticks = _check_records(tmp_path, "formation")
    phases = [t["phase"] for t in ticks]
    k = phases.index("assemble")
    assert k > 10 and set(phases[:k]) == {"takeoff"}  # the climb first, then the loop's phases
    alt = [float(t["leader_alt_m"]) for t in ticks[:k]]
    assert alt[-1] > alt[0] + 5.0
    assert all(math.isfinite(float(t["min_separation_m"])) for t in ticks[:k])
    assert [float(t["t_s"]) for t in ticks] == sorted(float(t["t_s"]) for t in ticks)
