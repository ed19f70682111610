"""bench/sitl.py without a SITL: its analysis (a mock flight's records against the reference simulator,
``--reanalyse``), and its draws dispatched by the plan's executors (a stand-in flies each draw: a row computed
from its spots) to the same campaign on this process, a local pool and a Dask cluster."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavswarm.config import load_scenario
from test_bridge import in_memory
from test_sitl import campaign_module

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def px4_mock_run(tmp_path_factory):
    """One flight of configs/px4-sitl.yaml on the calibrated PX4 mock (wobble, drift), its records in a run
    directory laid out as bench/sitl.py's draws are."""
    run = tmp_path_factory.mktemp("draw-00") / "runs" / "fly-mock"
    run.mkdir(parents=True)
    sc = load_scenario(REPO / "configs" / "px4-sitl.yaml")
    _, _, bridge, tlog = in_memory("px4", sc, run, seed=0, homes_ned_m=[(0, 0, 0), (-6, -2, 0), (-2, -7, 0)])
    bridge.setup()
    bridge.run(40.0)
    tlog.close()
    return run


def test_the_smoothed_rms_takes_the_wobble_out_not_the_trajectory(px4_mock_run):
    """The logged errors carry PX4's wobble, which no simulator run reproduces sample by sample; compared as
    the settle rule sees them (2-s means) the distance from the reference shrinks — and a trajectory that
    is wrong stays wrong (the reference from another engagement state is far in both)."""
    mod = campaign_module()
    sc = load_scenario(REPO / "configs" / "px4-sitl.yaml")
    ticks = mod.read_ticks(px4_mock_run / "ticks.csv")
    raw = mod.reference_rms(sc, ticks, mod.RESPONSE["px4"])
    smooth = mod.reference_rms(sc, ticks, mod.RESPONSE["px4"], sc.bridge.settle_window_s)
    assert 0.0 < smooth < 0.75 * raw, (smooth, raw)
    # a reference engaged with other initial errors: the spacing error flipped at the first formation tick
    first = next(i for i, r in enumerate(ticks) if r["phase"] == "formation")
    wrong = [dict(r) for r in ticks]
    for nm in ("follower2", "follower3"):
        for c in ("n_m", "e_m"):
            lead = float(wrong[first][f"leader_{c}"])
            wrong[first][f"{nm}_{c}"] = str(2 * lead - float(wrong[first][f"{nm}_{c}"]))
    assert mod.reference_rms(sc, wrong, mod.RESPONSE["px4"], sc.bridge.settle_window_s) > 3 * smooth


def test_moving_mean_is_causal_and_exact():
    mod = campaign_module()
    t = np.arange(10) * 0.5
    x = np.arange(10, dtype=float)[:, None]
    m = mod._moving_mean(t, x, 1.0)  # the rows of the last second: this one and the one before
    assert m[0, 0] == 0.0 and m[1, 0] == 0.5 and m[5, 0] == 4.5


def test_reanalyse_recomputes_a_campaign_from_its_run_directories(px4_mock_run, tmp_path):
    campaign = {"machine": {}, "px4": {"binary": "px4", "rows": [
        {"spots_ne_m": [[0, 0], [-6, -2], [-2, -7]], "joins_cross": True, "exit": 0, "wall_s": 1.0,
         "outcome": "stale", "run_dir": str(px4_mock_run)},
        {"spots_ne_m": [[0, 0], [1, 1], [2, 2]], "outcome": "not flown: busy"}]}}
    src = tmp_path / "campaign.json"
    src.write_text(json.dumps(campaign))
    r = subprocess.run([sys.executable, str(REPO / "bench" / "sitl.py"), "--reanalyse", str(src)],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)["px4"]
    flown, unflown = out["rows"]
    summary = json.loads((px4_mock_run / "summary.json").read_text())
    assert flown["outcome"] == summary["outcome"] != "stale" and flown["joins_cross"] is True
    assert 0.0 < flown["reference_rms_smoothed"] < flown["reference_rms"]
    assert unflown["outcome"] == "not flown: busy"
    assert out["draws"] == 2 and out["converged"] == (summary["outcome"] == "converged")


def test_reanalyse_of_a_missing_or_garbled_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "garbled.json"
    bad.write_text("{not json")
    for path in (tmp_path / "absent.json", bad):
        r = subprocess.run([sys.executable, str(REPO / "bench" / "sitl.py"), "--reanalyse", str(path)],
                           capture_output=True, text=True, timeout=60, cwd=REPO)
        assert r.returncode == 2 and "--reanalyse" in r.stderr and "Traceback" not in r.stderr, r.stderr


# ---------------------------------------------------------------------------- draws on executors
SCRIPT = REPO / "bench" / "sitl.py"
PER_MACHINE = ("wall_s", "run_dir", "machine", "executor")


@pytest.fixture
def bench(monkeypatch):
    """bench/sitl.py as a module a forked pool worker finds again (pickled functions are looked up by name)."""
    spec = importlib.util.spec_from_file_location("bench_sitl_dispatch", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_sitl_dispatch", mod)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def dask_cluster():
    """A Dask LocalCluster of 2 worker processes (one thread each) on 127.0.0.1."""
    from mockutil import local_dask_cluster

    cl = local_dask_cluster()
    try:
        yield cl
    finally:
        cl.close(timeout=20)


def content(doc):
    """A campaign's JSON without what is per machine (wall times, run directories, the machine, the executor)."""
    if isinstance(doc, dict):
        return {k: content(v) for k, v in doc.items() if k not in PER_MACHINE}
    if isinstance(doc, list):
        return [content(v) for v in doc]
    return doc


STAND_IN = ["--stand-in", "0.3", "--draws", "4", "--seed", "3", "--autopilot", "ardupilot", "px4"]


def start_script(tmp_path, name, *args) -> tuple[subprocess.Popen, Path]:
    """The campaign script with stand-in draws, started."""
    out = tmp_path / name
    slots = tmp_path / "tmp"  # the slot locks (stand-ins have their own anyway: never a real draw's slot)
    slots.mkdir(exist_ok=True)
    p = subprocess.Popen([sys.executable, str(SCRIPT), *STAND_IN, "--out", str(out), *args], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "TMPDIR": str(slots)})
    return p, out


def script_result(p: subprocess.Popen, out: Path):
    """Its JSON, the (autopilot, draw) pairs in the order they finished, and each draw's slot."""
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    done = [(d["autopilot"], d["draw"]) for d in map(json.loads, (ln for ln in stderr.splitlines()
                                                                  if ln.startswith('{"autopilot"')))]
    return json.loads(stdout), done, slots_of(out, done)


def slots_of(out: Path, done) -> dict:
    return {(a, k): json.loads((out / a / f"draw-{k:02d}" / "draw.json").read_text())["slot"] for a, k in done}


def test_a_pool_and_a_dask_cluster_give_the_sequential_campaign(tmp_path, bench, dask_cluster, monkeypatch):
    """The draws as tasks: one at a time here, two at once in a local pool (the script's --workers 2), on a Dask
    cluster's two workers (--scheduler). Whatever order they finish in, the rows come back in draw order and the
    JSON is the same in content (the even draws take longer, so the odd ones overtake them)."""
    import tempfile

    from mavswarm.executors import InProcess

    pool_run = start_script(tmp_path, "pool", "--workers", "2")
    dask_run = start_script(tmp_path, "dask", "--scheduler", dask_cluster.scheduler_address)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the slot locks
    seq_done: list = []
    args = bench.parse_args([*STAND_IN, "--out", str(tmp_path / "seq")])
    with InProcess() as ex:
        seq = bench.run_campaign(args, executor=ex, progress=lambda a, k, _row: seq_done.append((a, k)))
    seq = json.loads(json.dumps(seq))  # as printed
    (pool, pool_done, pool_slots), (dask, dask_done, _) = script_result(*pool_run), script_result(*dask_run)
    assert seq["executor"].startswith("1 process") and pool["executor"] == "2 processes"
    assert "Dask cluster at" in dask["executor"]
    assert content(pool) == content(seq) and content(dask) == content(seq)
    assert seq_done == sorted(seq_done) and set(slots_of(tmp_path / "seq", seq_done).values()) == {0}
    assert pool_done != sorted(pool_done) and sorted(dask_done) == sorted(seq_done)  # out of draw order ...
    rng = np.random.default_rng(3)
    spots = [[[round(a, 2), round(b, 2)] for a, b in bench.draw_spots(rng)] for _ in range(4)]
    for a in ("ardupilot", "px4"):  # ... and put back in it, with the totals counted from the rows
        got = seq[a]
        assert [r["spots_ne_m"] for r in got["rows"]] == spots and got["draws"] == 4
        assert got["converged"] + got["aborted"] == 4 and 0 < got["converged"] < 4, got
        assert got["min_separation_m"] == min(r["min_separation_m"] for r in got["rows"])
    # two draws at once on this machine took two slots: disjoint instance numbers (0-2 and 3-5)
    assert set(pool_slots.values()) == {0, 1}


def test_a_draw_that_raises_is_an_error_row_not_a_crash(tmp_path, bench, monkeypatch):
    import tempfile

    from mavswarm.executors import InProcess, LocalPool

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the slot locks

    real = bench.stand_in_flight

    def flaky(autopilot, k, spots, run_dir, opts):
        if k == 1:
            raise RuntimeError("the stand-in broke")
        return real(autopilot, k, spots, run_dir, opts)

    monkeypatch.setattr(bench, "stand_in_flight", flaky)  # before the pool forks: its workers have it too
    args = bench.parse_args(["--stand-in", "0", "--draws", "3", "--autopilot", "px4", "--out", str(tmp_path)])
    docs = []
    for ex in (InProcess(), LocalPool(2)):
        with ex:
            docs.append(bench.run_campaign(args, executor=ex, progress=lambda *_a: None))
    for doc in docs:
        rows = doc["px4"]["rows"]
        assert rows[1]["outcome"].startswith("error: RuntimeError: the stand-in broke"), rows[1]
        assert rows[1]["spots_ne_m"] and "error" not in rows[0]["outcome"] + rows[2]["outcome"]
        assert doc["px4"]["draws"] == 3 and doc["px4"]["converged"] + doc["px4"]["aborted"] == 2
    assert content(docs[0]) == content(docs[1])


def test_a_worker_outside_a_loopback_only_namespace_flies_nothing(tmp_path, bench, monkeypatch):
    """The draw checks where it runs: no build on the worker, or no loopback-only namespace, is a row that
    says so, and nothing is started."""
    def must_not_fly(*_a, **_k):
        raise AssertionError("flew")

    monkeypatch.setattr(bench, "fly_draw", must_not_fly)
    monkeypatch.setattr(bench, "draw_slot", must_not_fly)
    monkeypatch.setattr(bench, "only_loopback", lambda: False)
    monkeypatch.delenv("MAVSWARM_ARDUCOPTER", raising=False)
    settings = bench.draw_settings(bench.parse_args(["--out", str(tmp_path)]))
    build = tmp_path / "arducopter"
    build.write_text("")
    spots = [(0.0, 0.0), (-6.0, -2.0), (-2.0, -7.0)]
    row = bench.run_draw("ardupilot", str(build), 0, spots, settings)
    assert row["outcome"].startswith("not flown: worker on ") and "loopback-only" in row["outcome"], row
    assert row["spots_ne_m"] == [[0.0, 0.0], [-6.0, -2.0], [-2.0, -7.0]]
    row = bench.run_draw("ardupilot", str(tmp_path / "absent"), 0, spots, settings)
    assert row["outcome"].startswith(f"not flown: no SITL build at {tmp_path / 'absent'}"), row
    monkeypatch.setenv("MAVSWARM_ARDUCOPTER", str(build))  # the worker's own build, when the path is not there
    assert bench.resolve_binary("ardupilot", str(tmp_path / "absent")) == build


def test_concurrent_draws_take_disjoint_slots_and_configs_that_match(tmp_path, bench):
    """A slot is a lock on this machine: the next draw takes the next slot (instances 3 s .. 3 s + 2), skips a
    slot whose instances another SITL holds, and PX4 has 3 (it ends at instance 9)."""
    d = str(tmp_path)
    with bench.draw_slot("px4", slot_dir=d, busy=lambda *_a: "") as s0, \
            bench.draw_slot("px4", slot_dir=d, busy=lambda *_a: "") as s1, \
            bench.draw_slot("px4", slot_dir=d, busy=lambda a, n, first: "held" if first == 6 else "") as s2:
        assert (s0, s1, s2) == (0, 1, None)  # slot 2's instances 6-8 are someone else's
    with bench.draw_slot("ardupilot", slot_dir=d, busy=lambda *_a: "") as s0:
        assert s0 == 0  # free again
    run = tmp_path / "draw"
    run.mkdir()
    for autopilot, first, conns in (("ardupilot", 3, ["tcp:127.0.0.1:5790", "tcp:127.0.0.1:5800", "tcp:127.0.0.1:5810"]),
                                    ("px4", 3, ["udpin:127.0.0.1:14543", "udpin:127.0.0.1:14544", "udpin:127.0.0.1:14545"]),
                                    ("px4", 0, ["udpin:127.0.0.1:14540", "udpin:127.0.0.1:14541", "udpin:127.0.0.1:14542"])):
        cfg = bench.draw_config(autopilot, run, ["accel_max_m_s2=1.2"], config_text=bench.CONFIGS[autopilot].read_text(),
                                first_instance=first)
        sc, base = load_scenario(cfg), load_scenario(bench.CONFIGS[autopilot])
        ends = [sc.vehicles.leader, *sc.vehicles.followers]
        assert [e.connection for e in ends] == conns and [e.system_id for e in ends] == [first + 1, first + 2, first + 3]
        assert sc.formation == base.formation and sc.bridge.accel_max_m_s2 == 1.2
        assert sc.vehicles.dialect == base.vehicles.dialect
        if first == 0:  # slot 0: the autopilot config's own endpoints
            assert ends == [base.vehicles.leader, *base.vehicles.followers]


def test_bad_dispatch_options_are_one_line_and_exit_2(tmp_path):
    for opts, says in ((["--scheduler", "127.0.0.1:8786"], "--scheduler: expected tcp://HOST:PORT"),):
        r = subprocess.run([sys.executable, str(SCRIPT), "--stand-in", "0", *opts], capture_output=True, text=True,
                           timeout=60, cwd=tmp_path)
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_swarm_override_draws_its_vehicles_spots_and_instances(tmp_path, bench, monkeypatch):
    """--override with a shape of 10 (configs/v-10.yaml): every draw has 10 take-off spots, flies instances
    10 s .. 10 s + 9 of its slot (ArduCopter has 2 such slots, PX4 1), and its config's endpoints are
    mavswarm.sitl_instances' (one rule with `mavswarm sitl`)."""
    import tempfile

    from mavswarm.executors import InProcess
    from mavswarm.sitl_instances import block_endpoints

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the slot locks
    args = bench.parse_args(["--stand-in", "0", "--draws", "2", "--autopilot", "ardupilot", "--out",
                             str(tmp_path / "out"), "--override", str(REPO / "configs" / "v-10.yaml"),
                             "--bridge", "formation_layer_m=0"])
    with InProcess() as ex:
        doc = bench.run_campaign(args, executor=ex, progress=lambda *_a: None)
    rows = doc["ardupilot"]["rows"]
    assert [len(r["spots_ne_m"]) for r in rows] == [10, 10] and doc["ardupilot"]["vehicles"] == 10
    rng = np.random.default_rng(1)
    assert rows[0]["spots_ne_m"] == [[round(a, 2), round(b, 2)] for a, b in bench.draw_spots(rng, 10)]
    assert bench.slots("ardupilot", 10) == 2 and bench.slots("px4", 10) == 1 and bench.slots("px4", 5) == 2
    assert bench.SLOTS == {"ardupilot": 8, "px4": 3}  # three vehicles, as before
    draw = tmp_path / "out" / "ardupilot" / "draw-00"
    assert json.loads((draw / "draw.json").read_text())["instances"] == list(range(10))
    sc = load_scenario(draw / "config.yaml")
    assert len(sc.formation.followers) == 9 and sc.formation.shape.name == "v" and sc.bridge.formation_layer_m == 0
    ends = [sc.vehicles.leader, *sc.vehicles.followers]
    assert [(e.system_id, e.connection) for e in ends] == [(s, c) for _n, s, _p, c in block_endpoints("ardupilot", 0, 10)]
    assert sc.vehicles.dialect == "ardupilot"
    gains = {"a": 1.0, "b": 1.0, "a_hat": 1.5, "b_hat": 1.5}
    cfg = bench.draw_config("px4", tmp_path, [],
                            override_doc={"formation": {"shape": "v", "count": 5, "spacing_m": 6.0, "gains": gains}},
                            config_text=bench.CONFIGS["px4"].read_text(), first_instance=5)
    px4 = load_scenario(cfg)  # px4-sitl.yaml names two followers: the draw's endpoints are the formation's four
    assert [e.connection for e in px4.vehicles.followers] == [f"udpin:127.0.0.1:{14546 + k}" for k in range(4)]
    assert [e.system_id for e in px4.vehicles.followers] == [7, 8, 9, 10]


def test_assembly_time_is_take_off_to_assembled_and_the_totals_carry_it(bench):
    events = [{"t_s": 100.0, "event": "assignment (least total path...)"}, {"t_s": 110.0, "event": "armed; climbing to 10 m"},
              {"t_s": 134.5, "event": "assembled at hover (separation kept: climb 2.9 m); running up for 25 s"}]
    assert bench.assembly_s({"events": events}) == pytest.approx(24.5)
    assert bench.assembly_s({"events": events[:2]}) is None  # never assembled
    rows = [{"outcome": "converged", "settling_time_s": t, "assembly_s": a, "min_separation_m": 2.0,
             "spots_ne_m": [[0, 0]] * 10} for t, a in ((12.0, 24.0), (13.0, 61.0), (11.0, 25.0))]
    rows.append({"outcome": "aborted: minimum separation", "assembly_s": None, "min_separation_m": 0.9,
                 "spots_ne_m": [[0, 0]] * 10})
    tot = bench.summarise(rows, "x", 1.0)
    assert tot["assembly_s_max"] == 61.0 and tot["assembled_within_60_s"] == 2 and tot["vehicles"] == 10
    assert tot["settling_s_median"] == 12.0 and tot["settling_s_p90"] == pytest.approx(12.8)
    assert tot["converged"] == 3 and tot["aborted"] == 1 and tot["min_separation_m"] == 0.9
