"""Field plans with weather and faults: plan.wind and plan.faults are validated, drawn per run as stated, flown by
the dry runs through sitl_mock's wind and faults, and a sweep over the wind finds the largest wind still GO."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mavswarm.config import ConfigError, Node, PlanFaults, PlanWind, parse_plan_faults, parse_plan_wind
from mavswarm.plan import PlanSettings, load_plan, monte_carlo_spec
from mavswarm.sweep import SweepReport, SweepSettings, point_scenario, wind_rule

REPO = Path(__file__).resolve().parents[1]


def _plan(tmp_path, plan: dict, bridge: dict | None = None) -> Path:
    d = {"extends": str(REPO / "configs" / "plan-paper.yaml"), "plan": plan}
    if bridge:
        d["bridge"] = bridge
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump(d))
    return f


# --------------------------------------------------------------------------- the sections


def test_wind_and_faults_sections_parse():
    w = parse_plan_wind(Node({"mean_m_s": 6, "turbulence_m_s": 1, "direction_deg": -90}, "p.yaml", "plan.wind"))
    assert w == PlanWind(mean_m_s=6.0, gust_m_s=1.0, direction_deg=270.0)
    w = parse_plan_wind(Node({"mean_m_s": 3}, "p.yaml", "plan.wind"))
    assert w.direction_deg is None and w.gust_m_s == 0.0 and w.model == "dryden"
    f = parse_plan_faults(Node({"reboot": 0.1, "telemetry_loss_s": 10, "telemetry_loss": 0.5}, "p.yaml",
                               "plan.faults"))
    assert f == PlanFaults(reboot=0.1, telemetry_loss=0.5, telemetry_loss_s=10.0)
    assert parse_plan_wind(Node(None, "p.yaml", "plan.wind")) is None


@pytest.mark.parametrize("plan, message", [
    ({"wind": {"gust_m_s": 1}}, "plan.wind.mean_m_s: required key is missing"),
    ({"wind": {"mean_m_s": 40}}, "plan.wind.mean_m_s: expected a number"),
    ({"wind": {"mean_m_s": 6, "direction_deg": "north"}}, "plan.wind.direction_deg: expected a direction in degrees"),
    ({"wind": {"mean_m_s": 6, "gust_m_s": 1, "turbulence_m_s": 1}}, "plan.wind.turbulence_m_s: give gust_m_s or"),
    ({"wind": {"mean_m_s": 6, "model": "karman"}}, "plan.wind.model: expected one of dryden, sitl"),
    ({"wind": {"mean_m_s": 6, "speed": 2}}, "plan.wind.speed: unknown key"),
    ({"faults": {"reboot": 1.5}}, "plan.faults.reboot: expected a number"),
    ({"faults": {"rebot": 0.1}}, "plan.faults.rebot: unknown key"),
    ({"faults": {"gps_glitch_m": 3}}, "plan.faults: expected at least one fault"),
    ({"faults": [0.1]}, "plan.faults: expected a mapping"),
])
def test_bad_wind_or_faults_name_the_file_and_key(tmp_path, plan, message):
    f = _plan(tmp_path, plan)
    with pytest.raises(ConfigError, match=message) as e:
        load_plan(f)
    assert str(f) in str(e.value)
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "plan", str(f)], capture_output=True, text=True,
                       timeout=120) if message.startswith("plan.wind.model") else None
    if r is not None:  # once through the CLI: one line, exit 2
        assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


# --------------------------------------------------------------------------- the draws

def _spec(tmp_path, plan: dict):
    sc, st = load_plan(_plan(tmp_path, plan))
    return monte_carlo_spec(sc, st)


def test_the_wind_is_drawn_per_run_from_direction_sets(tmp_path):
    from mavswarm.montecarlo import run_job, run_wind

    spec = _spec(tmp_path, {"wind": {"mean_m_s": 6, "gust_m_s": 1, "direction_sets": 4}, "monte_carlo_runs": 8})
    dirs = [run_wind(spec, k)[2] for k in range(8)]
    assert dirs[:4] == dirs[4:] and len(set(dirs)) == 4  # run k: set k % 4
    steps = sorted((d - dirs[0]) % 360.0 for d in dirs[:4])
    assert steps == pytest.approx([0.0, 90.0, 180.0, 270.0])
    assert run_wind(spec, 0) == (6.0, 1.0, dirs[0], "dryden") and run_job(spec, 1).wind == run_wind(spec, 1)
    # the initial errors do not depend on the wind (a stream of its own)
    calm = _spec(tmp_path, {"monte_carlo_runs": 8})
    assert run_job(spec, 3).scenario.simulation == run_job(calm, 3).scenario.simulation
    assert run_wind(calm, 3) is None and spec.fingerprint() != calm.fingerprint()
    fixed = _spec(tmp_path, {"wind": {"mean_m_s": 6, "direction_deg": 45}})
    assert {run_wind(fixed, k)[2] for k in range(5)} == {45.0}


def test_faults_are_drawn_per_run_with_their_probabilities(tmp_path):
    from mavswarm.montecarlo import run_faults

    every = _spec(tmp_path, {"faults": {"reboot": 1, "gps_glitch": 1, "telemetry_loss": 1, "within_s": 10,
                                        "gps_glitch_m": 4, "telemetry_loss_s": 3}, "monte_carlo_runs": 50})
    for k in range(50):
        fs = [dict(f) for f in run_faults(every, k)]
        assert [f["kind"] for f in fs] == ["reboot", "gps_jump", "outage"]
        assert all(1 <= f["vehicle"] <= 3 and 0.0 <= f["at_s"] <= 10.0 for f in fs)
        assert math.hypot(*fs[1]["offset_ned_m"][:2]) == pytest.approx(4.0) and fs[2]["duration_s"] == 3.0
    some = _spec(tmp_path, {"faults": {"reboot": 0.2, "telemetry_loss": 1}, "monte_carlo_runs": 400})
    reboots = sum(any(dict(f)["kind"] == "reboot" for f in run_faults(some, k)) for k in range(400))
    assert 50 <= reboots <= 110  # 20 % of 400, binomial sd 8
    # the outage of run k is the same whatever the other kinds' probabilities
    only = _spec(tmp_path, {"faults": {"telemetry_loss": 1}, "monte_carlo_runs": 400})
    assert [run_faults(only, k)[-1] for k in range(20)] == [run_faults(some, k)[-1] for k in range(20)]


# --------------------------------------------------------------------------- flown

def test_a_dry_run_in_wind_holds_its_slots_less_tightly():
    """At three times the paper's spacing (clear of the separation guard), the same run in 4 m/s wind with
    0.7 m/s Dryden gusts leaves larger spacing errors than in calm air."""
    from mavswarm.dryrun import dry_run

    sc, st = load_plan(REPO / "configs" / "plan-paper.yaml")
    sc, st = point_scenario(sc, st, {"spacing_m": 4.24})
    calm = dry_run(sc, 1, None, 20.0, st.runup_s, "ardupilot", record=True)
    windy = dry_run(sc, 1, None, 20.0, st.runup_s, "ardupilot", wind=(4.0, 0.7, 30.0, "dryden"), record=True)
    assert calm.converged

    def late_rms_m(r):  # the spacing errors' RMS over the last 8 s of the formation
        t, err = r.trajectory["t_s"], r.trajectory["err"]
        late = t > t[-1] - 8.0
        return float(np.sqrt((err[late][..., :2] ** 2).sum(-1).mean()))
    e_calm, e_wind = late_rms_m(calm), late_rms_m(windy)
    assert e_wind > 2.0 * e_calm and e_wind > 0.05, (e_calm, e_wind)


def test_a_rebooted_follower_in_a_dry_run_takes_arducopter_s_re_arm_time(tmp_path):
    """plan.faults' reboot on the ArduCopter personality: the follower is armable again 41 s after its boot
    (sitl_mock.ardupilot.READY_AFTER_BOOT_S), so its rejoin takes longer than that."""
    from mavswarm.dryrun import dry_run

    sc, st = load_plan(_plan(tmp_path, {}, bridge={"on_reboot": "rejoin", "rejoin_timeout_s": 120}))
    fault = (("kind", "reboot"), ("vehicle", 2), ("at_s", 3.0))
    r = dry_run(sc, 1, None, 20.0, st.runup_s, "ardupilot", faults=(fault,))
    events = [(e["t_s"], e["event"]) for e in r.summary["events"]]
    t_engaged = next(t for t, e in events if e == "formation engaged")
    t_seen = next(t for t, e in events if e.startswith("follower3 rebooted mid-flight"))
    t_armed = next(t for t, e in events if e.startswith("follower3: ready and armed on its new boot"))
    assert t_seen - (t_engaged + 3.0) < 1.5  # seen by its first position of the new boot
    assert 41.0 < t_armed - (t_engaged + 3.0) < 45.0, (t_engaged, t_armed)
    assert "follower3 rejoined its slot" in [e for _, e in events]
    assert r.summary["counters"]["follower3"]["reboots"] == 1


# --------------------------------------------------------------------------- the sweep over the wind

def test_a_wind_point_scales_the_gusts_with_the_mean():
    sc, st = load_plan(REPO / "configs" / "plan-wind-paper.yaml")
    _, p = point_scenario(sc, st, {"wind_m_s": 3.0})
    assert p.wind.mean_m_s == 3.0 and p.wind.gust_m_s == pytest.approx(0.5) and p.wind.direction_deg is None
    _, calm = point_scenario(sc, dataclasses.replace(st, wind=None), {"wind_m_s": 2.0})
    assert calm.wind == PlanWind(mean_m_s=2.0)


def test_the_largest_go_wind_is_the_end_of_the_go_run_from_calm():
    def row(w, verdict, rate):
        return {"wind_m_s": w, "verdict": verdict, "convergence_rate": rate, "spacing_m": 1.41,
                "density_per_m2": None, "gain_scale": 1.0, "delay_requirement_s": 0.0182, "personality": "ardupilot"}
    rep = SweepReport(None, PlanSettings(), SweepSettings(wind_m_s=(0.0, 2.0, 4.0, 6.0), convergence_target=0.95),
                      rows=[row(0, "GO", 1.0), row(2, "GO", 0.97), row(4, "NO-GO", 0.9), row(6, "GO", 0.96)])
    (d,) = wind_rule(rep)
    # 6 m/s passed by chance after 4 failed: the plan is GO up to 2 m/s, not 6
    assert d["largest_wind_m_s_go"] == 2 and d["largest_wind_m_s_meeting_convergence"] == 6
    rep.rows[0]["verdict"] = "NO-GO"
    assert wind_rule(rep)[0]["largest_wind_m_s_go"] is None


def test_a_run_in_wind_with_faults_replays_bit_for_bit(tmp_path):
    """The Monte Carlo's way (the direction set's prefix flown once, each run from a copy at the branch point)
    and the replay (the run flown alone from the start) fly the same run: wind and faults included."""
    from mavswarm.montecarlo import fly_jobs, replay_run, run_job

    spec = _spec(tmp_path, {"wind": {"mean_m_s": 3, "gust_m_s": 0.5, "direction_sets": 2},
                            "faults": {"gps_glitch": 1, "telemetry_loss": 1, "within_s": 5},
                            "monte_carlo_runs": 4, "dry_run_s": 12, "monte_carlo_hold_s": 2})
    jobs = [run_job(spec, k) for k in (1, 3)]  # one direction set: one prefix
    assert jobs[0].wind == jobs[1].wind and jobs[0].faults
    flown = fly_jobs(spec.base, jobs, spec.horizon_s, spec.runup_s, spec.personality, spec.seed, spec.hold_s)
    again = replay_run(spec, 3, record=False)
    assert flown[1].summary == again.summary
    assert flown[0].summary != flown[1].summary


def test_a_leader_into_a_wind_beyond_its_airspeed_ceiling_is_said_to_fall_short():
    """Into an 8 m/s headwind the paper's leader (7.07 m/s over ground) would need 15 m/s through the air, past the
    ArduPilot personality's airspeed ceiling (the drag law's, 10.4-10.7 m/s as ArduCopter SITL flew): it makes the
    ceiling less the wind over ground, and the run's verdict says so; in calm air and with the same wind behind
    it, it makes its target and the verdict says nothing of it."""
    from types import SimpleNamespace

    from mavswarm.bridge.records import RunSummary
    from mavswarm.dryrun import dry_run
    from sitl_mock.ardupilot import CALIBRATED
    from sitl_mock.dynamics import WindResponse

    sc, st = load_plan(REPO / "configs" / "plan-paper.yaml")
    sc, st = point_scenario(sc, st, {"spacing_m": 4.24})
    target = math.hypot(*sc.formation.leader_velocity_at(0.0))
    ceiling = WindResponse(SimpleNamespace(**CALIBRATED)).airspeed_max_m_s()
    head = dry_run(sc, 1, None, 20.0, st.runup_s, "ardupilot", wind=(8.0, 0.0, 45.0, "dryden")).summary
    assert head["leader_speed_fraction"] == pytest.approx((ceiling - 8.0) / target, abs=0.05), (ceiling, head)
    said = [e["event"] for e in head["events"] if e["event"].startswith("the leader made ")]
    assert said and f"{head['leader_speed_fraction']:.0%} of its target speed" in said[0]
    line = RunSummary(**{k: head[k] for k in ("outcome", "leader_speed_fraction")}).headline()
    assert line.endswith(f"; the leader made only {head['leader_speed_fraction']:.0%} of its target speed")
    for wind in (None, (8.0, 0.0, 225.0, "dryden")):
        s = dry_run(sc, 1, None, 20.0, st.runup_s, "ardupilot", wind=wind).summary
        assert s["leader_speed_fraction"] == pytest.approx(1.0, abs=0.02), (wind, s["leader_speed_fraction"])
        assert not any(e["event"].startswith("the leader made ") for e in s["events"])
        assert "the leader made" not in RunSummary(leader_speed_fraction=s["leader_speed_fraction"]).headline()


def test_the_plan_says_in_how_many_runs_the_leader_fell_short(tmp_path):
    """A plan in an 8 m/s wind from ahead of the leader: its Monte Carlo check counts the runs whose leader made
    less than 90 % of its target speed, and the NO-GO's reason says so; the same plan in calm air counts none."""
    from mavswarm.plan import run_plan

    plan = {"dry_run_s": 15, "runup_s": 12, "monte_carlo_runs": 2, "monte_carlo_hold_s": 2, "workers": 1,
            "wind": {"mean_m_s": 8, "gust_m_s": 0, "direction_deg": 45}}
    for wind, short in ((True, 2), (False, 0)):
        p = dict(plan) if wind else {k: v for k, v in plan.items() if k != "wind"}
        sc, st = load_plan(_plan(tmp_path, p, {"formation_layer_m": 3.0}))
        rep = run_plan(sc, st, figures=False)
        mc = rep.mc_stats()
        assert mc["leader_short_of_target_runs"] == short, mc
        (detail,) = [d for name, _, d in rep.checks if name == "Monte Carlo convergence rate"]
        said = "the leader made less than 90% of its target speed"
        assert (f"in {short} {said}" in detail) == wind, detail
        assert any(said in r for r in rep.reasons) == wind, rep.reasons
