"""Fleet API: virtual clock, memory links, distinct homes and frames, kill/restart, noise, wind, config."""

import json
import time

import pymap3d
import pytest

from mockutil import M, MemClient, make_fleet, ready_vehicle

from sitl_mock import ConfigError, Fleet, MockConfig, VirtualClock, WallClock, load_config
from sitl_mock.geo import LocalFrame


def test_virtual_clock_and_wall_clock():
    c = VirtualClock(start_s=5.0)
    assert c.now() == 5.0
    c.advance(0.25)
    assert c.now() == 5.25
    with pytest.raises(ValueError):
        c.advance(-1.0)
    w = WallClock(speedup=1000.0)
    t0 = w.now()
    time.sleep(0.01)  # the wall clock itself is what is under test here
    assert w.now() - t0 >= 9.0
    with pytest.raises(ValueError):
        WallClock(speedup=0)


def test_step_advances_clock_and_nothing_moves_without_it():
    fleet, clock = make_fleet(1)
    link = fleet.memory_link(0)
    assert link is fleet.memory_link(0)
    assert link.read() == b""
    fleet.step(0.5)
    assert clock.now() == 0.5
    first = link.read()
    assert first and link.read() == b""
    with pytest.raises(TypeError):
        Fleet(1, clock=WallClock()).step(0.1)
    # a second, independent client of the same vehicle gets the same frames, and its own replies route back
    gcs = fleet.memory_link(0, name="gcs")
    assert gcs is not link and gcs is fleet.memory_link(0, name="gcs")
    fleet.step(1.0)
    assert link.read() == gcs.read() != b""
    with pytest.raises(IndexError):
        fleet.memory_link(1)


def test_three_vehicles_distinct_sysids_homes_and_local_frames():
    # ideal vehicle: exact kinematics, no overshoot or telemetry noise (the calibrated response is tested in test_mock_response.py)
    fleet, clock = make_fleet(3, "ardupilot", ideal=True)
    clients = [MemClient(fleet, i) for i in range(3)]
    for c in clients:
        c.send(c.mav.request_data_stream_encode(c.target, 1, M.MAV_DATA_STREAM_POSITION, 5, 1))
    clients[0].step(0.1, 40)
    for i, c in enumerate(clients):
        c.pump()
        hb = c.of_type("HEARTBEAT")[-1]
        assert hb.get_srcSystem() == i + 1 and hb.get_srcComponent() == 1
        assert {m.get_srcSystem() for _, m in c.log} == {i + 1}
    lpn = [c.of_type("LOCAL_POSITION_NED")[-1] for c in clients]
    gpi = [c.of_type("GLOBAL_POSITION_INT")[-1] for c in clients]
    # every vehicle sits at the origin of its own local frame ...
    assert all(abs(m.x) < 1e-6 and abs(m.y) < 1e-6 for m in lpn)
    # ... but GLOBAL_POSITION_INT shows them 5 m apart eastwards (instance offset)
    base = (gpi[0].lat * 1e-7, gpi[0].lon * 1e-7, gpi[0].alt * 1e-3)
    for i, m in enumerate(gpi):
        n, e, d = pymap3d.geodetic2ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, *base)
        assert n == pytest.approx(0.0, abs=0.02) and e == pytest.approx(5.0 * i, abs=0.02)
    # a custom fleet home is vehicle 0's home
    f2 = Fleet(2, clock=VirtualClock(), home=(47.0, 8.0, 400.0))
    assert f2.vehicles[0].home.lat_deg == 47.0 and f2.vehicles[1].lon_deg > 8.0


def test_kill_and_restart():
    fleet, c = ready_vehicle("ardupilot")
    v = fleet.vehicles[0]
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    fleet.kill(0)
    c.log.clear()
    c.step(0.1, 30)
    assert not c.log  # silent
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    c.step(0.1, 5)
    assert not c.log and v.armed  # deaf too
    fleet.restart(0)
    hb = c.wait("HEARTBEAT")
    assert hb.get_srcSystem() == 1
    assert not v.armed and v.mode == "STABILIZE"
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 5, 1))
    gp = c.wait("GLOBAL_POSITION_INT")
    assert gp.time_boot_ms < 1000  # new boot
    assert v.counters["boots"] == 2


def test_reboot_command_restarts_the_vehicle():
    fleet, c = ready_vehicle("px4")
    v = fleet.vehicles[0]
    c.command_long(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    assert c.ack(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) == M.MAV_RESULT_ACCEPTED
    c.step(0.1, 5)
    assert v.counters["boots"] == 2 and v.time_boot_ms < 400


def test_seeded_noise_is_reproducible_and_sized():
    def run(seed):
        fleet = Fleet(1, "px4", clock=VirtualClock(), config=MockConfig(gps_noise_m=0.5, velocity_noise_m_s=0.1),
                      seed=seed)
        c = MemClient(fleet)
        c.step(0.1, 100)
        return [(m.x, m.y, m.vx) for m in c.of_type("LOCAL_POSITION_NED")]
    a, b, other = run(3), run(3), run(4)
    assert a == b and a != other
    xs = [x for x, _, _ in a]
    sd = (sum(x * x for x in xs) / len(xs)) ** 0.5
    assert 0.3 < sd < 0.7


def test_a_constant_wind_is_pushed_against_and_taken_up():
    # ideal vehicle: exact kinematics, no overshoot or telemetry noise; the wind model is sitl_mock.wind's
    # (tests/test_mock_wind.py): its drag is a disturbance the velocity loop's integrator learns
    fleet, c = ready_vehicle("ardupilot", wind_ned_m_s=(0.0, 5.0, 0.0), ideal=True)
    from mockutil import ap_set_mode
    ap_set_mode(c, "GUIDED")
    c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
    east = []
    for _ in range(300):
        c.step(0.1)
        east.append(fleet.vehicles[0].pe)
    v = fleet.vehicles[0]
    # blown downwind (east) on the climb, then the integrator holds the drag and the hold loop brings it back
    assert max(east) > 0.2 and abs(v.pe) < 0.05 and abs(v.ve) < 0.02
    assert v.wind_response.ze == pytest.approx((0.25 + 0.033 * 5.0) * 5.0, rel=0.02)  # the drag of 5 m/s of air
    for _ in range(100):
        c.velocity(2.0, 0.0, 0.0)
        c.step(0.1)
    assert v.vn == pytest.approx(2.0, abs=0.02) and abs(v.ve) < 0.02  # no steady error left


def test_geo_matches_pymap3d():
    f = LocalFrame(-35.363261, 149.165230, 584.0)
    for n, e, d in [(0, 0, 0), (1000, -2000, -50), (-15000, 30000, 100), (3.3, 4.4, -5.5)]:
        lat, lon, alt = f.to_geodetic(n, e, d)
        lat2, lon2, alt2 = pymap3d.ned2geodetic(n, e, d, -35.363261, 149.165230, 584.0)
        assert lat == pytest.approx(lat2, abs=1e-9) and lon == pytest.approx(lon2, abs=1e-9)
        assert alt == pytest.approx(alt2, abs=1e-4)
        back = f.to_ned(lat, lon, alt)
        assert back == pytest.approx((n, e, d), abs=1e-4)


def test_config_validation_and_files(tmp_path):
    with pytest.raises(ConfigError, match="velocity_tau_s"):
        MockConfig(velocity_tau_s=0)
    with pytest.raises(ConfigError, match="telemetry_rates_hz.NOPE"):
        MockConfig(telemetry_rates_hz={"NOPE": 1})
    with pytest.raises(ConfigError, match="offboard_loss_action"):
        MockConfig(offboard_loss_action=9)
    p = tmp_path / "mock.yaml"
    p.write_text("sitl_mock:\n  ekf_ready_delay_s: 43\n  telemetry_rates_hz: {GLOBAL_POSITION_INT: 20}\n")
    cfg = load_config(p)
    assert cfg.ekf_ready_delay_s == 43.0
    fleet = Fleet(1, "ardupilot", clock=VirtualClock(), config=cfg)
    assert fleet.vehicles[0].message_rates_hz()["GLOBAL_POSITION_INT"] == pytest.approx(20.0)
    j = tmp_path / "mock.json"
    j.write_text(json.dumps({"wind_ned_m_s": [1, 2]}))
    with pytest.raises(ConfigError, match=r"mock.json: wind_ned_m_s"):
        load_config(j)
    j.write_text(json.dumps({"bogus": 1}))
    with pytest.raises(ConfigError, match=r"mock.json: bogus: unknown setting"):
        load_config(j)
    j.write_text("{not json")
    with pytest.raises(ConfigError, match="syntax error"):
        load_config(j)
    t = tmp_path / "mock.toml"
    t.write_text("guided_timeout_s = 2.5\n")
    assert load_config(t).guided_timeout_s == 2.5
    with pytest.raises(ConfigError, match="unknown config format"):
        load_config(tmp_path / "x.ini") if (tmp_path / "x.ini").write_text("") is not None else None


def test_virtual_clock_is_fast():
    """3 vehicles streaming GLOBAL_POSITION_INT at 20 Hz (what the bridge asks for), stepped at 20 Hz,
    every frame encoded by the vehicles and decoded by the clients: >= 500x real time.

    The 2-core machine is shared (another engineer's work runs on the sibling hyperthread), so raw speed
    swings by 2x from minute to minute.  Each round therefore also times pymavlink itself (encode + parse
    of GLOBAL_POSITION_INT) and scales the result to the reference speed measured on this machine when
    idle (4.6 us + 7.9 us): a slower mock still fails, a busy machine does not.  Raw figures: bench/mock.py.
    """
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    fleet, clock = make_fleet(3, "ardupilot", telemetry_rates_hz={"GLOBAL_POSITION_INT": 20}, physics_dt_s=0.05)
    clients = [MemClient(fleet, i) for i in range(3)]
    enc = mavlink.MAVLink(None, 1, 1)
    dec = mavlink.MAVLink(None, 255, 190)
    reference_s = 4.6e-6 + 7.9e-6
    best_raw = 0.0
    best_ref_s = float("inf")
    n_msgs = 0
    for _ in range(15):
        t0 = time.process_time()
        for _ in range(100):  # 5 s simulated
            fleet.step(0.05)
            for c in clients:
                n_msgs += len(c.mav.parse_buffer(c.link.read()) or [])
        raw = 5.0 / max(time.process_time() - t0, 1e-9)
        t1 = time.process_time()
        for k in range(300):
            dec.parse_buffer(enc.global_position_int_encode(k, 1, 2, 3, 4, 5, 6, 7, 8).pack(enc))
        best_ref_s = min(best_ref_s, (time.process_time() - t1) / 300)
        best_raw = max(best_raw, raw)
    assert n_msgs >= 15 * 3 * 20 * 5 * 0.99
    # least-disturbed workload run, scaled by the least-disturbed reference run
    normalized = best_raw * best_ref_s / reference_s
    assert normalized >= 500, (normalized, best_raw, best_ref_s)


def test_same_global_target_gives_different_local_positions():
    """The multi-vehicle trap: one lat/lon target, two vehicles, two different LOCAL_POSITION_NED values."""
    from mockutil import ap_set_mode
    fleet, clock = make_fleet(2, "ardupilot")
    cs = [MemClient(fleet, i) for i in range(2)]
    cs[0].step(0.1, 25)
    for c in cs:
        ap_set_mode(c, "GUIDED")
        c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
    cs[0].step(0.1, 120)
    lat, lon, _ = fleet.vehicles[0].home.to_geodetic(20.0, 20.0, 0.0)
    for c in cs:
        c.send(c.mav.set_position_target_global_int_encode(0, c.target, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DF8,
                                                           int(round(lat * 1e7)), int(round(lon * 1e7)), 5.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0))
        c.send(c.mav.request_data_stream_encode(c.target, 1, M.MAV_DATA_STREAM_POSITION, 5, 1))
    cs[0].step(0.1, 300)
    for c in cs:
        c.pump()
    g = [c.of_type("GLOBAL_POSITION_INT")[-1] for c in cs]
    loc = [c.of_type("LOCAL_POSITION_NED")[-1] for c in cs]
    assert abs(g[0].lat - g[1].lat) <= 3 and abs(g[0].lon - g[1].lon) <= 3  # same place (within ~30 cm)
    assert loc[0].x == pytest.approx(20.0, abs=0.3) and loc[0].y == pytest.approx(20.0, abs=0.3)
    assert loc[1].x == pytest.approx(20.0, abs=0.3) and loc[1].y == pytest.approx(15.0, abs=0.3)  # home 5 m east


def test_feed_arbitrary_bytes_never_raises():
    from hypothesis import given, settings, strategies as st

    fleet, c = ready_vehicle("ardupilot")
    v = fleet.vehicles[0]
    good = c.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(c.mav)

    @settings(max_examples=300, deadline=None, derandomize=True)
    @given(st.lists(st.one_of(st.binary(max_size=300), st.just(good),
                              st.builds(lambda b, i, x: b[:i] + bytes([x]) + b[i + 1:], st.just(good),
                                        st.integers(0, len(good) - 1), st.integers(0, 255))), max_size=8))
    def run(chunks):
        for chunk in chunks:
            v.feed(chunk, "fuzz")
        v.advance_to(v.t_s + 0.01)
    run()
    assert v.counters["handler_errors"] == 0 and v.counters["parse_errors"] == 0
    assert v.counters["bad_data"] > 0 and v.alive


def test_boot_delay_silences_a_booting_autopilot():
    fleet, clock = make_fleet(1, "ardupilot", boot_delay_s=1.0)
    c = MemClient(fleet)
    c.command_long(M.MAV_CMD_REQUEST_MESSAGE, 148)
    c.step(0.1, 9)
    assert not c.log and fleet.vehicles[0].counters["rx_dropped_booting"] > 0
    c.wait("HEARTBEAT", timeout_s=0.5)
    assert c.log[0][0] == pytest.approx(1.0, abs=0.11)  # first heartbeat about 1 s after start, like SITL
    c.command_long(M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert c.ack(M.MAV_CMD_REQUEST_MESSAGE) == M.MAV_RESULT_ACCEPTED


def test_a_copied_vehicle_has_its_own_parameters_and_state():
    """The plan's Monte Carlo copies the whole world at its branch point (copy.deepcopy): a copy's
    parameters, configuration, parsers, clock and state must be its own."""
    import copy

    fleet, c = ready_vehicle()
    v = fleet.vehicles[0]
    twin_fleet = copy.deepcopy(fleet)
    twin, twin_c = twin_fleet.vehicles[0], MemClient(twin_fleet)  # on the copy's link
    assert twin is not v and twin.cfg is not v.cfg and twin.mav is not v.mav and twin_fleet.clock is not fleet.clock
    twin._params["GUID_TIMEOUT"].set(1.5)
    assert twin.cfg.guided_timeout_s == 1.5 and twin._params["GUID_TIMEOUT"].get() == 1.5
    assert v.cfg.guided_timeout_s != 1.5 and v._params["GUID_TIMEOUT"].get() == v.cfg.guided_timeout_s
    # the copy answers its own client over its own link, and the original hears nothing of it
    t0, n_log = fleet.clock.now(), len(c.log)
    twin_c.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert twin_c.ack(M.MAV_CMD_REQUEST_MESSAGE) == M.MAV_RESULT_ACCEPTED
    assert twin_c.of_type("AUTOPILOT_VERSION") or twin_c.wait("AUTOPILOT_VERSION")
    assert fleet.clock.now() == t0 and len(c.log) == n_log and twin_fleet.clock.now() > t0
