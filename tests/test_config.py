"""Scenario config: the paper's scenario loads exactly; every malformed file gets a clear error."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mavswarm.config import ConfigError, default_scenario_path, load_scenario, load_scenario_text

REPO = Path(__file__).resolve().parents[1]


def test_paper_scenario_is_table1_and_section4(paper):
    f2, f3 = paper.formation.followers
    assert (f2.id, f3.id) == (2, 3)
    for f in (f2, f3):
        for g in (f.gains_x, f.gains_y):
            assert (g.a, g.b, g.a_hat, g.b_hat) == (1.0, 1.0, 1.5, 1.5)
    assert f2.offset_m == (3.0, 4.0) and f3.offset_m == (4.0, 3.0)
    assert paper.formation.pair_target_m(2, 3) == (1.0, -1.0)
    assert paper.formation.leader_velocity_m_s == (5.0, 5.0)
    assert paper.stability.k == 1.01 and paper.stability.delay_requirement_s == 0.0182
    w = paper.wireless.link
    assert (w.nakagami_m, w.path_loss_exponent, w.packet_size_bits, w.bandwidth_hz) == (3, 3.0, 3200, 20e6)
    assert w.noise_w_per_hz == pytest.approx(10 ** (-204 / 10))
    assert paper.wireless.interferer_densities_per_m2 == (1e-2, 5e-2, 1e-1)


def test_repo_config_is_the_embedded_default():
    assert (REPO / "configs" / "paper-triangle.yaml").read_bytes() == default_scenario_path().read_bytes()
    assert load_scenario(REPO / "configs" / "paper-triangle.yaml") == load_scenario()


def _paper_dict():
    return yaml.safe_load(default_scenario_path().read_text())


def _mutate(path, value):
    d = _paper_dict()
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if value is KeyError:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return yaml.safe_dump(d)


def _with_bridge(**keys):
    d = _paper_dict()
    d["bridge"] = keys
    return yaml.safe_dump(d)


BAD = [
    # (description, YAML text, fragments that must all appear in the message)
    ("on_reboot", _with_bridge(on_reboot="retry"), ["bridge.on_reboot", "expected one of abort, rejoin", "'retry'"]),
    ("on_position_jump", _with_bridge(on_position_jump="ignore"),
     ["bridge.on_position_jump", "expected one of abort, accept"]),
    ("zero jump", _with_bridge(position_jump_m=0), ["bridge.position_jump_m", "> 0"]),
    ("rejoin timeout", _with_bridge(rejoin_timeout_s="soon"), ["bridge.rejoin_timeout_s", "expected a number"]),
    ("not YAML", "formation: [1, 2\n", ["bad.yaml", "invalid YAML", "line"]),
    ("empty", "", ["empty"]),
    ("top level list", "- 1\n- 2\n", ["expected a mapping at the top level"]),
    ("missing section", _mutate(["stability"], KeyError), ["stability", "required key is missing"]),
    ("unknown key", _mutate(["wireless", "bandwith_hz"], 2e7), ["wireless.bandwith_hz", "unknown key"]),
    ("negative bandwidth", _mutate(["wireless", "bandwidth_hz"], -2), ["wireless.bandwidth_hz", "> 0", "-2"]),
    ("string gain", _mutate(["formation", "followers", 0, "gains", "a"], "one"),
     ["formation.followers[0].gains.a", "expected a number", "'one'"]),
    ("zero gain", _mutate(["formation", "followers", 1, "gains", "b_hat"], 0),
     ["formation.followers[1].gains.b_hat", "> 0"]),
    ("k not above 1", _mutate(["stability", "k"], 1.0), ["stability.k", "> 1"]),
    ("vector of 3", _mutate(["formation", "leader_velocity_m_s"], [1, 2, 3]),
     ["formation.leader_velocity_m_s", "list of 2 numbers"]),
    ("inconsistent x23", _mutate(["formation", "pair_targets_m", "2,3"], [2.0, -1.0]),
     ["formation.pair_targets_m.2,3", "inconsistent", "x̄23"]),
    ("x32 not -x23", _mutate(["formation", "pair_targets_m", "3,2"], [1.0, -1.0]),
     ["formation.pair_targets_m.3,2", "inconsistent"]),
    ("bad pair key", _mutate(["formation", "pair_targets_m", "two-three"], [1.0, -1.0]),
     ["pair_targets_m.two-three", "'j,i'"]),
    ("non-integer Nakagami", _mutate(["wireless", "nakagami_m"], 2.5), ["wireless.nakagami_m", "integer"]),
    ("alpha <= 2", _mutate(["wireless", "path_loss_exponent"], 2.0), ["wireless.path_loss_exponent", "> 2"]),
    ("one follower", _mutate(["formation", "followers"], [_paper_dict()["formation"]["followers"][0]]),
     ["formation.followers", "at least 2"]),
    ("duplicate follower id", _mutate(["formation", "followers", 1, "id"], 2), ["followers[1].id", "duplicate"]),
    ("bool as number", _mutate(["stability", "delay_requirement_s"], True),
     ["stability.delay_requirement_s", "expected a number", "True"]),
    ("target out of range", _mutate(["reliability", "target"], 1.5), ["reliability.target", "< 1"]),
    ("empty densities", _mutate(["wireless", "interferer_densities_per_m2"], []),
     ["interferer_densities_per_m2", "at least one"]),
    ("unknown neighbour", _mutate(["formation", "followers", 0, "neighbours"], [7]),
     ["followers[0].neighbours", "found 7"]),
    ("nan", _mutate(["wireless", "tx_power_dbm"], float("nan")), ["wireless.tx_power_dbm", "finite"]),
    ("duplicate key", "name: a\nname: b\n", ["invalid YAML", "duplicate key 'name'"]),
    ("initial condition for a stranger", _mutate(["simulation", "initial_conditions", 0, "id"], 9),
     ["simulation.initial_conditions[0].id", "found 9"]),
    ("negative settle floor", _with_bridge(settle_floor_k=-1), ["bridge.settle_floor_k", "-1"]),
    ("absurd velocity base", _with_bridge(velocity_base_s=600), ["bridge.velocity_base_s", "600"]),
    ("velocity base as text", _with_bridge(velocity_base_s="slow"), ["bridge.velocity_base_s", "expected a number"]),
    ("negative fusion time", _with_bridge(velocity_fusion_s=-0.5), ["bridge.velocity_fusion_s", "-0.5"]),
    ("absurd leader gain", _with_bridge(leader_velocity_gain=50), ["bridge.leader_velocity_gain", "50"]),
    ("drift feed-forward above 1", _with_bridge(drift_feedforward=1.5), ["bridge.drift_feedforward", "1.5"]),
    ("settle floor as text", _with_bridge(settle_floor_m_s="loud"), ["bridge.settle_floor_m_s", "expected a number"]),
]


@pytest.mark.parametrize("desc, text, fragments", BAD, ids=[b[0] for b in BAD])
def test_malformed_configs_give_a_clear_error(tmp_path, desc, text, fragments):
    f = tmp_path / "bad.yaml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load_scenario(f)
    msg = str(exc.value)
    assert msg.startswith(str(f)), msg
    for frag in fragments:
        assert frag in msg, (frag, msg)
    assert "\n" not in msg


def test_unstable_gains_are_rejected_with_the_eigenvalue():
    """Positive gains can still make M1 + M2 unstable (heterogeneous followers)."""
    import numpy as np

    from mavswarm.control import FollowerGains, error_matrices

    g2 = {"a": 21.125, "b": 1.089, "a_hat": 0.288, "b_hat": 52.423}
    g3 = {"a": 0.229, "b": 0.079, "a_hat": 20.922, "b_hat": 12.166}
    m1, m2 = error_matrices([FollowerGains(**g2), FollowerGains(**g3)])
    assert np.linalg.eigvals(m1 + m2).real.max() > 0.2  # precondition of this test
    d = _paper_dict()
    stable = {"a": 1.0, "b": 1.0, "a_hat": 1.5, "b_hat": 1.5}
    d["formation"]["followers"][0]["gains"] = {"x": stable, "y": g2}
    d["formation"]["followers"][1]["gains"] = {"x": stable, "y": g3}
    with pytest.raises(ConfigError) as exc:
        load_scenario_text(yaml.safe_dump(d), "unstable.yaml")
    msg = str(exc.value)
    assert "unstable formation even without delay" in msg and "axis y" in msg
    assert msg.startswith("unstable.yaml: formation.followers:")


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="directory"):
        load_scenario(tmp_path)


def test_yaml12_floats_are_numbers():
    d = default_scenario_path().read_text().replace("bandwidth_hz: 20.0e6", "bandwidth_hz: 2e7")
    assert "2e7" in d
    assert load_scenario_text(d).wireless.link.bandwidth_hz == 2e7


def test_per_axis_gains_and_three_followers():
    d = _paper_dict()
    d["formation"]["followers"].append(
        {"id": 4, "offset_m": [5.0, 6.0], "gains": {"a": 1.0, "b": 1.0, "a_hat": 1.5, "b_hat": 1.5},
         "neighbours": [3]}
    )
    d["formation"]["followers"][0]["gains"] = {
        "x": {"a": 1.0, "b": 1.0, "a_hat": 1.5, "b_hat": 1.5},
        "y": {"a": 2.0, "b": 1.0, "a_hat": 1.5, "b_hat": 1.5},
    }
    s = load_scenario_text(yaml.safe_dump(d))
    assert s.formation.followers[0].gains_y.a == 2.0 and s.formation.followers[0].gains_x.a == 1.0
    assert s.formation.followers[2].neighbours == (3,)
    m1, m2 = s.axis_matrices()["x"]
    assert m1.shape == (6, 6)
    assert s.printed_axis_matrices() is None


@pytest.mark.parametrize("desc, text, fragments", BAD[:12], ids=[b[0] for b in BAD[:12]])
def test_cli_prints_one_line_and_exits_2(tmp_path, desc, text, fragments):
    f = tmp_path / "bad.yaml"
    f.write_text(text, encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "mavswarm.cli", "analyze", str(f)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mavswarm: config error: ")
    assert r.stdout == ""


def test_fault_reactions_default_to_the_safe_choice_and_parse():
    d = load_scenario().bridge
    assert (d.on_reboot, d.on_position_jump, d.position_jump_m, d.position_jump_confirm_s, d.rejoin_timeout_s) == \
        ("abort", "abort", 1.0, 2.0, 120.0)
    b = load_scenario_text(_with_bridge(on_reboot="rejoin", on_position_jump="accept", position_jump_m=2.5,
                                        position_jump_confirm_s=3, rejoin_timeout_s=60)).bridge
    assert (b.on_reboot, b.on_position_jump, b.position_jump_m, b.position_jump_confirm_s, b.rejoin_timeout_s) == \
        ("rejoin", "accept", 2.5, 3.0, 60.0)
