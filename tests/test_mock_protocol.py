"""Protocol services shared by both personalities: commands, params, missions, time, bad input, signing."""

import os

import pytest

from mockutil import M, MemClient, make_fleet, ready_vehicle

from sitl_mock import Fleet, MockConfig, VirtualClock, signing_key_from_text

PERSONALITIES = ["ardupilot", "px4"]


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_every_command_long_and_int_gets_an_ack(personality):
    fleet, c = ready_vehicle(personality)
    cases = [
        (M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_HOME_POSITION,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_REQUEST_MESSAGE, (397,), M.MAV_RESULT_UNSUPPORTED),  # COMPONENT_INFORMATION
        (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_GET_HOME_POSITION, (), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_ATTITUDE, 100000), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, (9999, 100000), M.MAV_RESULT_FAILED),
        (M.MAV_CMD_GET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_ATTITUDE,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_DO_SET_SERVO, (1, 1500), M.MAV_RESULT_UNSUPPORTED),
        (31999, (), M.MAV_RESULT_UNSUPPORTED),
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (0,), M.MAV_RESULT_ACCEPTED),  # already disarmed
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (1,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1,), M.MAV_RESULT_TEMPORARILY_REJECTED),  # armed
    ]
    for cmd, params, expected in cases:
        c.command_long(cmd, *params)
        assert c.ack(cmd) == expected, (cmd, params)
    c.command_int(M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert c.ack(M.MAV_CMD_REQUEST_MESSAGE) == M.MAV_RESULT_ACCEPTED
    c.command_int(31999, 0)
    assert c.ack(31999) == M.MAV_RESULT_UNSUPPORTED
    acks = c.of_type("COMMAND_ACK")
    assert len(acks) == len(cases) + 2  # exactly one ACK per command
    assert all(a.target_system == 255 and a.target_component == 190 for a in acks)
    assert c.of_type("MESSAGE_INTERVAL")[-1].interval_us == 100000
    assert c.of_type("HOME_POSITION")


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_autopilot_version_capabilities(personality):
    fleet, c = ready_vehicle(personality)
    c.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    av = c.wait("AUTOPILOT_VERSION")
    for bit in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                M.MAV_PROTOCOL_CAPABILITY_MISSION_INT, M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT, M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT):
        assert av.capabilities & bit, bit
    assert av.uid != 0


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_set_message_interval_changes_rate(personality):
    fleet, c = ready_vehicle(personality)
    c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20000)  # 50 Hz
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_ACCEPTED
    c.log.clear()
    c.step(0.02, 100)  # 2 s
    assert 99 <= len(c.of_type("GLOBAL_POSITION_INT")) <= 101
    c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1)
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_ACCEPTED
    c.log.clear()
    c.step(0.1, 20)
    assert not c.of_type("GLOBAL_POSITION_INT")
    c.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0)  # default
    c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL)
    c.log.clear()
    c.step(0.1, 20)
    assert len(c.of_type("GLOBAL_POSITION_INT")) == (0 if personality == "ardupilot" else 10)


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_param_list_read_set(personality):
    fleet, c = ready_vehicle(personality)
    c.send(c.mav.param_request_list_encode(1, 1))
    c.step(0.02)
    pvs = c.of_type("PARAM_VALUE")
    assert pvs and len(pvs) == pvs[0].param_count
    assert sorted(p.param_index for p in pvs) == list(range(len(pvs)))
    names = {p.param_id for p in pvs}
    assert ("SYSID_THISMAV" if personality == "ardupilot" else "MAV_SYS_ID") in names
    assert ("GUID_TIMEOUT" if personality == "ardupilot" else "COM_OF_LOSS_T") in names
    # read by index
    c.send(c.mav.param_request_read_encode(1, 1, b"", 2))
    pv = c.wait("PARAM_VALUE", lambda m: m.param_index == 2)
    assert pv.param_id == pvs[[p.param_index for p in pvs].index(2)].param_id
    # unknown name: no reply (like the real autopilots), counted
    n = len(c.of_type("PARAM_VALUE"))
    c.send(c.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    c.step(0.02, 5)
    assert len(c.of_type("PARAM_VALUE")) == n
    assert fleet.vehicles[0].counters["param_unknown"] == 1
    # set: speed limit, echo with the new value, behaviour changes
    name = b"WPNAV_SPEED" if personality == "ardupilot" else b"MPC_XY_VEL_MAX"
    value = 450.0 if personality == "ardupilot" else 4.5
    c.send(c.mav.param_set_encode(1, 1, name, value, M.MAV_PARAM_TYPE_REAL32))
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == name.decode())
    assert pv.param_value == pytest.approx(value)
    assert fleet.vehicles[0].cfg.speed_max_m_s == pytest.approx(4.5)
    # out of range: rejected, echo keeps the old value
    c.send(c.mav.param_set_encode(1, 1, name, -5.0, M.MAV_PARAM_TYPE_REAL32))
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == name.decode())
    assert pv.param_value == pytest.approx(value)


def test_params_are_per_vehicle():
    fleet, clock = make_fleet(2, "ardupilot")
    c0, c1 = MemClient(fleet, 0), MemClient(fleet, 1)
    c0.send(c0.mav.param_set_encode(1, 1, b"GUID_TIMEOUT", 1.5, M.MAV_PARAM_TYPE_REAL32))
    c0.step(0.02)
    assert fleet.vehicles[0].cfg.guided_timeout_s == 1.5
    assert fleet.vehicles[1].cfg.guided_timeout_s == 3.0
    c1.send(c1.mav.param_request_read_encode(2, 1, b"SYSID_THISMAV", -1))
    pv = c1.wait("PARAM_VALUE")
    assert pv.param_value == 2.0 and pv.param_type == M.MAV_PARAM_TYPE_INT16


@pytest.mark.parametrize("personality,count", [("ardupilot", 1), ("px4", 0)])
def test_mission_download_clear_and_upload(personality, count):
    fleet, c = ready_vehicle(personality)
    c.send(c.mav.mission_request_list_encode(1, 1, 0))
    mc = c.wait("MISSION_COUNT")
    assert mc.count == count  # ArduPilot always holds home as item 0
    if count:
        c.send(c.mav.mission_request_int_encode(1, 1, 0, 0))
        it = c.wait("MISSION_ITEM_INT")
        assert it.seq == 0 and it.x == int(round(fleet.vehicles[0].home.lat_deg * 1e7))
    c.send(c.mav.mission_request_int_encode(1, 1, 5, 0))
    assert c.wait("MISSION_ACK").type == M.MAV_MISSION_INVALID_SEQUENCE
    for mt in (1, 2):  # fence, rally
        c.send(c.mav.mission_request_list_encode(1, 1, mt))
        assert c.wait("MISSION_COUNT", lambda m: m.mission_type == mt).count == 0
    c.send(c.mav.mission_clear_all_encode(1, 1, 0))
    assert c.wait("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    # upload two items
    c.send(c.mav.mission_count_encode(1, 1, 2, 0))
    for seq in range(2):
        req = c.wait("MISSION_REQUEST_INT")
        assert req.seq == seq
        c.send(c.mav.mission_item_int_encode(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                             0, 1, 0, 0, 0, 0, -353632610 + seq, 1491652300, 10.0, 0))
    assert c.wait("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    c.send(c.mav.mission_request_list_encode(1, 1, 0))
    assert c.wait("MISSION_COUNT").count == 2


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_timesync_and_system_time(personality):
    fleet, c = ready_vehicle(personality)
    c.send(c.mav.timesync_encode(0, 123456789))
    ts = c.wait("TIMESYNC")
    assert ts.ts1 == 123456789
    assert ts.tc1 == pytest.approx((fleet.clock.now() - 0.0) * 1e9, rel=0.05)
    c.send(c.mav.timesync_encode(5, 99))  # a reply from the GCS is not answered
    c.step(0.02, 3)
    assert len(c.of_type("TIMESYNC")) == 1
    c.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYSTEM_TIME)
    st = c.wait("SYSTEM_TIME")
    assert st.time_unix_usec == pytest.approx((fleet.clock.unix_epoch_s + fleet.clock.now()) * 1e6, abs=1e5)
    assert st.time_boot_ms == pytest.approx(fleet.clock.now() * 1000, abs=25)


def test_messages_for_other_systems_are_ignored():
    fleet, c = ready_vehicle("ardupilot")
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7)
    c.send(c.mav.param_set_encode(7, 1, b"GUID_TIMEOUT", 1.0, M.MAV_PARAM_TYPE_REAL32))
    c.send(c.mav.command_long_encode(1, 42, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    c.step(0.02, 5)
    v = fleet.vehicles[0]
    assert not v.armed and not c.of_type("COMMAND_ACK") and v.cfg.guided_timeout_s == 3.0
    assert v.counters["other_sysid"] == 2 and v.counters["other_component"] == 1
    # broadcast (target 0) is accepted
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=0)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED


def test_garbage_bad_crc_truncated_unknown_and_flood_are_counted_and_dropped():
    fleet, c = ready_vehicle("ardupilot")
    v = fleet.vehicles[0]
    good = c.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0).pack(c.mav)
    rnd = os.urandom(2000).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
    c.raw(rnd)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    c.raw(bytes(bad_crc))
    c.raw(good[:7])  # truncated: header only, then a new frame starts
    # unknown message id 0xABCDE with a valid-looking frame (CRC cannot be checked without the extra byte)
    c.raw(bytes([0xFD, 4, 0, 0, 9, 255, 190, 0xDE, 0xBC, 0x0A, 1, 2, 3, 4, 0x11, 0x22]))
    c.step(0.02)
    # like the C parser, pymavlink swallows the bytes a truncated frame claimed; the link recovers
    # within a couple of frames
    for _ in range(3):
        c.raw(good)
        c.step(0.02)
    assert c.of_type("AUTOPILOT_VERSION"), "valid frames after garbage must still be handled"
    assert v.counters["bad_data"] >= 3
    assert v.counters["bad_crc"] >= 1
    assert v.counters["unknown_msgid"] >= 1
    # flood: far more than the input queue, in one step: bounded, counted, vehicle keeps flying its loop
    for _ in range(100):
        c.raw(rnd * 4)
    c.step(0.02)
    assert v.counters["flood_dropped_bytes"] > 0
    c.command_long(M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert c.ack(M.MAV_CMD_REQUEST_MESSAGE) == M.MAV_RESULT_ACCEPTED
    assert len(c.of_type("HEARTBEAT")) >= 2


def test_fuzz_random_frames_never_crash():
    import random
    rng = random.Random(1)
    fleet, c = ready_vehicle("px4")
    v = fleet.vehicles[0]
    templates = [c.mav.command_long_encode(1, 1, cmd, 0, *[rng.uniform(-1e9, 1e9) for _ in range(7)]).pack(c.mav)
                 for cmd in (400, 176, 22, 21, 511, 512, 246, 192)]
    templates.append(c.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0, *[float("nan")] * 11).pack(c.mav))
    for _ in range(300):
        t = bytearray(rng.choice(templates))
        for _ in range(rng.randint(0, 3)):
            t[rng.randrange(len(t))] = rng.randrange(256)
        c.raw(bytes(t))
        c.step(0.01)
    assert v.counters["handler_errors"] == 0 and v.counters["parse_errors"] == 0
    assert v.alive


def test_signing_rejects_unsigned_and_wrongly_signed():
    key = signing_key_from_text("correct horse battery staple")
    assert len(key) == 32 and signing_key_from_text("ab" * 32) == bytes.fromhex("ab" * 32)
    clock = VirtualClock()
    fleet = Fleet(1, "ardupilot", clock=clock, config=MockConfig(), signing_key=key)
    good = MemClient(fleet, signing_key=key)
    wrong = MemClient(fleet, signing_key=signing_key_from_text("wrong"))
    plain = MemClient(fleet)
    good.step(0.1, 25)
    v = fleet.vehicles[0]
    plain.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    wrong.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    good.step(0.02, 3)
    assert not v.armed
    assert v.counters["unsigned_rejected"] == 1 and v.counters["bad_signature"] == 1
    good.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert good.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    assert v.armed
    # outgoing frames are signed (MAVLink 2 incompat flag 0x01)
    hb = good.of_type("HEARTBEAT")[-1]
    assert hb._signed
