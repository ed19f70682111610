"""MAVLink 2 signing end to end: the bridge signs, the mock verifies; wrong keys and replays are rejected."""

from __future__ import annotations

import hashlib
import time

import pytest

from mavswarm.clock import VirtualClock
from mavswarm.vehicle import CommandTimeout, LinkLost, MemoryTransport, Vehicle, load_signing_key
from sitl_mock import Fleet
from sitl_mock import VirtualClock as MockClock

KEY = hashlib.sha256(b"swarm secret").digest()


def setup(vehicle_key, mock_key=KEY):
    # Signing timestamps are wall time (10 us since 2015): a virtual clock's epoch must be "now",
    # as a real autopilot takes its time from GPS; a stream a minute older than ours is refused.
    fleet = Fleet(count=1, personality="ardupilot", clock=MockClock(unix_epoch_s=time.time()), signing_key=mock_key)
    clock = VirtualClock()
    clock.on_advance(fleet.step)
    v = Vehicle("leader", MemoryTransport(fleet.memory_link(0)), clock, 1, signing_key=vehicle_key)
    return fleet, clock, v


def test_signed_session_commands_are_accepted():
    fleet, clock, v = setup(KEY)
    v.wait_heartbeat(5)
    v.request_streams(10.0)
    assert v.wait_for(lambda: v.readiness() == "", 10.0)  # signed telemetry decoded
    assert v.counters["rx_bad_signature"] == 0 and v.counters["rx_packets"] > 20
    v.set_mode("GUIDED")
    assert fleet.vehicles[0].mode == "GUIDED"
    assert fleet.vehicles[0].counters.get("bad_signature", 0) == 0


def test_wrong_key_is_rejected_both_ways_and_counted():
    fleet, clock, v = setup(hashlib.sha256(b"wrong").digest())
    with pytest.raises(LinkLost):
        v.wait_heartbeat(3)
    assert v.counters["rx_bad_signature"] >= 2  # the mock's signed heartbeats fail our check
    c = fleet.vehicles[0].counters
    assert c.get("bad_signature", 0) >= 1  # and our signed heartbeats fail the mock's


def test_unsigned_bridge_is_rejected_by_a_signing_vehicle():
    fleet, clock, v = setup(None)
    v.wait_heartbeat(5)  # without a key we cannot check its signatures, and take its frames as they are
    with pytest.raises(CommandTimeout):  # but it ignores our unsigned commands
        v.command_long(176, 1, 4, wait=True, timeout_s=0.5, retries=2)
    assert fleet.vehicles[0].counters.get("unsigned_rejected", 0) >= 2
    assert fleet.vehicles[0].mode != "GUIDED"


def test_replayed_frame_is_rejected():
    fleet, clock, v = setup(KEY)
    v.wait_heartbeat(5)
    v.request_streams(10.0)
    assert v.wait_for(lambda: v.readiness() == "", 10.0)
    sent = []
    orig = v.transport.write
    v.transport.write = lambda data: (sent.append(bytes(data)), orig(data))[1]
    v.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)  # GUIDED
    clock.sleep(0.2)
    assert fleet.vehicles[0].mode == "GUIDED"
    v.set_mode("STABILIZE")
    before = dict(fleet.vehicles[0].counters)
    v.transport.write = orig
    v.transport.write(sent[0])  # the old GUIDED command, replayed with its old timestamp
    clock.sleep(0.2)
    assert fleet.vehicles[0].mode == "STABILIZE"
    after = fleet.vehicles[0].counters
    assert after.get("bad_signature", 0) > before.get("bad_signature", 0)


def test_key_from_file_or_environment(tmp_path, monkeypatch):
    f = tmp_path / "key"
    f.write_text("swarm secret\n")
    assert load_signing_key(str(f)) == KEY
    f.write_text(KEY.hex())
    assert load_signing_key(str(f)) == KEY
    monkeypatch.setenv("SWARM_KEY", "swarm secret")
    assert load_signing_key(env="SWARM_KEY") == KEY
    with pytest.raises(ValueError, match="not set"):
        load_signing_key(env="NO_SUCH_VARIABLE_HERE")
    with pytest.raises(ValueError) as exc:
        load_signing_key(str(tmp_path / "missing"))
    assert "swarm secret" not in str(exc.value)
    f.write_text("  \n")
    with pytest.raises(ValueError, match="empty"):
        load_signing_key(str(f))
    assert load_signing_key() is None


def test_config_takes_the_key_from_a_file_or_an_environment_variable(tmp_path):
    import yaml

    from mavswarm.config import ConfigError, load_scenario

    repo = __import__("pathlib").Path(__file__).resolve().parents[1]
    d = yaml.safe_load((repo / "configs" / "mock.yaml").read_text())
    d["extends"] = str(repo / "configs" / "paper-triangle.yaml")
    d["vehicles"]["signing_key_file"] = "keys/swarm.key"
    cfg = tmp_path / "signed.yaml"
    cfg.write_text(yaml.safe_dump(d))
    assert load_scenario(cfg).vehicles.signing_key_file == tmp_path / "keys" / "swarm.key"
    d["vehicles"]["signing_key_env"] = "SWARM_KEY"
    cfg.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match="signing_key_file or signing_key_env, not both"):
        load_scenario(cfg)
    del d["vehicles"]["signing_key_file"]
    d["vehicles"]["signing_key_env"] = "not a name; rm -rf"
    cfg.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match="vehicles.signing_key_env: expected an environment variable name"):
        load_scenario(cfg)
