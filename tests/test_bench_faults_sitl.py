"""bench/faults_sitl.py without SITL: its row logic on the records of mock flights (a stand-in flies the
in-memory mock where the campaign flies SITL), and on records made incomplete or wrong on purpose."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fs():
    sys.path.insert(0, str(REPO / "bench"))
    spec = importlib.util.spec_from_file_location("bench_faults_sitl", REPO / "bench" / "faults_sitl.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses resolve their annotations through it
    spec.loader.exec_module(mod)
    return mod


SETTINGS = {"duration": 40.0, "speedup": 1.0, "bridge": []}


@pytest.fixture(scope="module")
def cut_rows(fs, tmp_path_factory):
    """The stand-in's rows: follower3's telemetry cut for 2 s and for 10 s at a random formation instant."""
    out = tmp_path_factory.mktemp("faults")
    rows = {}
    for name in ("telemetry-2s", "telemetry-10s"):
        rng = np.random.default_rng([1, 0, 0])
        rows[name] = fs.stand_in_fly("ardupilot", None, None, out / name, fs.FAULTS[name], rng, SETTINGS, 0)
    return rows


def test_a_2s_telemetry_cut_is_held_through_and_the_run_recovers(cut_rows):
    r = cut_rows["telemetry-2s"]
    assert r["observed"] == "converged" and r["as_expected"], r
    assert any("no telemetry for 1 s" in e for e in r["events"]) and any("telemetry back" in e for e in r["events"])
    assert 5.0 <= r["when"]["t_from_engagement_s"] <= 15.0  # the stand-in's random formation instant
    assert r["records_complete"] and not r["separation_breached"]
    assert r["min_separation_after_m"] > r["guard_m"]
    assert r["recover_s"] is not None and 0.0 <= r["recover_s"] < 30.0  # back inside the settle band


def test_a_10s_telemetry_cut_ends_in_a_lost_link_hold(cut_rows):
    r = cut_rows["telemetry-10s"]
    assert r["observed"] == "aborted: lost link to follower3" and r["as_expected"], r
    # the hold comes lost_link_abort_s (5 s) after the cut, give or take a tick
    assert r["recover_s"] == pytest.approx(5.0, abs=1.5)
    assert r["records_complete"]


def test_a_wrong_expectation_is_not_reported_as_expected(fs, cut_rows):
    r = cut_rows["telemetry-10s"]
    fault = fs.Fault("telemetry-10s", expected="converged")
    row = fs.judge(fault, "ardupilot", Path(r["run_dir"]), {"t_s": None}, r["final_modes"])
    assert row["as_expected"] is False
    # ... nor a hold that a vehicle did not take
    modes = {**r["final_modes"], "follower2": "STABILIZE"}
    row = fs.judge(fs.FAULTS["telemetry-10s"], "ardupilot", Path(r["run_dir"]), {"t_s": None}, modes)
    assert row["as_expected"] is False


def _copy_run(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for name in ("summary.json", "ticks.csv", "flight.tlog"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


def test_truncated_or_missing_records_are_named(fs, cut_rows, tmp_path):
    src = Path(cut_rows["telemetry-2s"]["run_dir"])
    assert fs.records_complete(src) == (True, "")
    run = _copy_run(src, tmp_path / "cut-ticks")
    text = (run / "ticks.csv").read_text()
    (run / "ticks.csv").write_text(text[: len(text) - 40])  # the last row cut mid-way (a kill before the flush)
    ok, why = fs.records_complete(run)
    assert not ok and "ticks.csv has a truncated row" in why
    run = _copy_run(src, tmp_path / "no-summary")
    (run / "summary.json").write_text('{"outcome": "conv')
    ok, why = fs.records_complete(run)
    assert not ok and "summary.json" in why
    run = _copy_run(src, tmp_path / "empty-tlog")
    (run / "flight.tlog").write_bytes(b"")
    ok, why = fs.records_complete(run)
    assert not ok and "flight.tlog" in why
    row = fs.judge(fs.FAULTS["telemetry-2s"], "ardupilot", tmp_path / "nowhere", {}, None)
    assert row["observed"] == "no records" and not row["as_expected"] and not row["records_complete"]


def test_sigterm_rows_need_the_interruption_every_hold_and_the_records(fs, tmp_path):
    rng = np.random.default_rng(3)
    r = fs.stand_in_fly("ardupilot", None, None, tmp_path / "term", fs.FAULTS["sigterm-formation"], rng, SETTINGS, 0)
    assert r["observed"].startswith("interrupted") and r["as_expected"], r
    assert r["min_separation_after_m"] is not None and r["records_complete"]
    # the same records judged for a flight whose leader was left in GUIDED by nobody: still holding (GUID_TIMEOUT);
    # one left in STABILIZE is not
    bad = fs.judge(fs.FAULTS["sigterm-formation"], "ardupilot", Path(r["run_dir"]), {"t_s": None},
                   {"leader": "STABILIZE", "follower2": "BRAKE", "follower3": "BRAKE"})
    assert not bad["as_expected"]


def test_recovery_is_measured_from_the_faults_end_to_the_band_for_good(fs):
    def row(t, e):
        return {"t_s": str(t), "phase": "formation", "follower2_dx_m": str(e), "follower2_dy_m": "0",
                "follower2_zx_m_s": "0", "follower2_zy_m_s": "0", "min_separation_m": "3"}
    ticks = [row(t, 0.5 if 10 <= t < 14 or t == 16 else 0.05) for t in np.arange(0.0, 30.0, 1.0)]
    assert fs.recovery_s(ticks, 12.0, 0.2, 0.1) == pytest.approx(5.0)  # last outside at 16 -> inside from 17
    assert fs.recovery_s(ticks + [row(30.0, 0.5)], 12.0, 0.2, 0.1) is None  # outside at the end: never recovered
    # a wobble of +-0.3 m around zero (PX4's) is outside the band tick by tick, inside it as the settle rule sees
    # it (2-s means)
    wobble = [row(t, 0.3 * (-1) ** int(t * 10)) for t in np.arange(0.0, 30.0, 0.1)]
    assert fs.recovery_s(wobble, 5.0, 0.2, 0.1) is None
    assert fs.recovery_s(wobble, 5.0, 0.2, 0.1, window_s=2.0) == pytest.approx(0.0, abs=0.11)


def test_the_campaign_writes_every_row_and_the_totals(fs, tmp_path):
    args = fs.parse_args(["--stand-in", "--autopilot", "ardupilot", "--faults", "telemetry-2s", "gcs-takeover",
                          "--draws", "1", "--duration", "5", "--out", str(tmp_path)])
    assert fs.check_args(args) == ""
    seen = []

    def fake_fly(ap, binary, spots, run_dir, fault, rng, settings, first):
        seen.append((fault.name, first))
        return {"fault": fault.name, "as_expected": fault.name == "telemetry-2s", "records_complete": True,
                "min_separation_after_m": 2.0 if fault.name == "telemetry-2s" else 1.5}
    doc = fs.run_campaign(args, fly=fake_fly, progress=lambda *_: None)
    assert [n for n, _ in seen] == ["telemetry-2s", "gcs-takeover"]
    on_disk = json.loads((tmp_path / "faults-sitl.json").read_text())
    assert on_disk["ardupilot"]["totals"] == doc["ardupilot"]["totals"]
    assert doc["ardupilot"]["totals"]["gcs-takeover"] == {"flights": 1, "as_expected": 0, "records_complete": 1,
                                                        "separation_breached": 0, "min_separation_after_m": 1.5}
    assert "no wind model" in doc["px4_wind"]


def test_bad_options_are_one_line(fs):
    assert "unknown nope" in fs.check_args(fs.parse_args(["--faults", "nope"]))
    assert "not run: no SITL build" in fs.check_args(fs.parse_args(["--arducopter", "/nonexistent", "--px4", ""]))


def test_px4_has_no_wind_rows(fs):
    assert not [f for f in fs.faults_for("px4", None) if f.name.startswith("wind") or f.name == "gusty"]
    assert {f.name for f in fs.faults_for("ardupilot", None)} == set(fs.FAULTS)


def test_rejudging_a_campaign_from_its_run_directories_gives_the_same_verdicts(fs, cut_rows, tmp_path):
    rows = [dict(cut_rows["telemetry-2s"], draw=0), dict(cut_rows["telemetry-10s"], draw=0)]
    for r in rows:  # as a flown row keeps them
        r["injected"] = {"t_s": None, "length_s": fs.FAULTS[r["fault"]].length_s}
        r["injected"].pop("t_s")
    path = tmp_path / "faults-sitl.json"
    path.write_text(json.dumps({"ardupilot": {"rows": rows}}))
    again = fs.rejudge(path)["ardupilot"]
    for old, new in zip(rows, again["rows"]):
        assert (new["observed"], new["as_expected"], new["records_complete"]) == \
            (old["observed"], old["as_expected"], old["records_complete"])
        assert new["when"]["t_from_engagement_s"] == pytest.approx(old["when"]["t_from_engagement_s"], abs=1e-6)
        assert new["min_separation_after_m"] == pytest.approx(old["min_separation_after_m"])
    assert again["totals"]["telemetry-10s"]["as_expected"] == 1


def test_a_wind_row_expects_convergence_only_where_the_airframe_can_fly_the_formation(fs):
    def need(direction_deg):
        return fs.airspeed_needed_m_s((5.0, 5.0), {"SIM_WIND_SPD": 6.0, "SIM_WIND_DIR": direction_deg})
    # headwind (the recorded 13.07 m/s, infeasible), tailwind, crosswind (converged in 29 s)
    assert need(45.0) == pytest.approx(13.07, abs=0.01)
    assert need(225.0) == pytest.approx(1.07, abs=0.01)
    assert need(135.0) == pytest.approx(9.27, abs=0.01)
    assert need(45.0) > fs.AIRSPEED_FEASIBLE_M_S > need(135.0)
