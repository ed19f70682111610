"""The standalone delay proxy between a pymavlink GCS and a real sitl_mock vehicle."""

from __future__ import annotations

import time

import numpy as np
from pymavlink import mavutil

from mavswarm.demo import start_mock
from test_shim_proxy import Proxy


def test_pymavlink_session_to_sitl_mock_through_the_proxy(tmp_path):
    mock = start_mock(1, "ardupilot", 1.0)
    px = None
    try:
        port = int(mock.connections[0].rsplit(":", 1)[1])
        delay = 0.040
        px = Proxy(tmp_path, f"shim:\n  mode: constant\n  constant_delay_s: {delay}\n", forward_port=port)
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{px.listen_port}", source_system=255)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None and hb.get_srcSystem() == 1 and hb.autopilot == 3  # ArduPilot, through the proxy
        # round trips of COMMAND_LONG -> COMMAND_ACK: two proxy legs of 40 ms each
        rtts = []
        for k in range(12):
            t0 = time.perf_counter()
            gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, k,
                                      mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack is not None and ack.command == mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE
            assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
            rtts.append(time.perf_counter() - t0)
        rtts = np.array(rtts)
        assert rtts.min() >= 2 * delay - 1e-3, rtts
        assert np.median(rtts) < 2 * delay + 0.03, rtts
        # a GUIDED mode change through the proxy
        gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 5
        mode = None
        while time.monotonic() < deadline and mode != 4:
            m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
            mode = m.custom_mode if m else None
        assert mode == 4
        gcs.close()
        summary = px.stop()
        up = [k for k in summary["links"] if k.startswith("up/")]
        down = [k for k in summary["links"] if k.startswith("down/")]
        assert up and down
        for k in up + down:
            st = summary["links"][k]
            assert st["count"] > 0 and abs(st["mean_delay_s"] - delay) < 1e-9
        px = None
    finally:
        if px is not None:
            px.kill()
        mock.stop()
