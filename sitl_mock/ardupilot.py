"""The ArduCopter personality of the mock: modes, arming, GUIDED set-points, GUID_TIMEOUT, stream groups."""

from __future__ import annotations

import math
from typing import Any

from .vehicle import TELEMETRY_MESSAGES, M, MockVehicle, _AP_STREAMS, _FORCE_MAGIC, _ival, _latlon_from_params, _wrap_pi

__all__ = ["ArduPilotVehicle", "CALIBRATED", "READY_AFTER_BOOT_S"]

#: ArduCopter SITL from boot to armable (its EKF3 using GPS): ≈ 41 s measured (docs/bridge.md), after a reboot too.
READY_AFTER_BOOT_S = 41.0


#: The response and noise this personality reproduces (ArduCopter SITL 4.7-dev: the step response and the
#: identified closed-loop model in tests/data, see tests/data/README.md and docs/sitl-mock.md).  MockConfig
#: fields left at None take these.  Horizontal: 0.29 s of dead time (its position controller and EKF path,
#: as identified: 0.29 ± 0.14 s; 0.26 s flew the recorded formations' tails better damped than ArduCopter and
#: settled the campaign's draws in 9.75 s where it took 12.1 s), then a target velocity shaped by a 0.28 s lag
#: limited to 2.65 m/s², flown at 86 % at once and caught up by the position error against the target's track (P 0.9 /s, I 0.22 /s²).
CALIBRATED = {
    "velocity_tau_s": 0.28, "velocity_tau_z_s": 0.6, "accel_max_m_s2": 2.65, "accel_max_z_m_s2": 2.5,
    "climb_speed_m_s": 2.5, "xy_fast_gain": 0.86, "xy_creep_tau_s": 3.0,
    "xy_catchup_p_1_s": 0.9, "xy_catchup_i_1_s2": 0.22,
    "gps_noise_m": 0.0, "gps_noise_tau_s": 0.0, "velocity_noise_m_s": 0.0007, "velocity_noise_tau_s": 0.45,
    "velocity_wobble": 0.0, "velocity_wobble_tau_s": 0.0, "velocity_wobble_onset_m_s": 0.0,
    "velocity_delay_s": 0.29,
    "velocity_bias_m_s": 0.0, "velocity_bias_tau_s": 0.0,
    # wind: SITL's quad frame's drag (SIM_Frame: momentum drag 0.2, area drag from 45 deg at 15.08 m/s);
    # AC_PosControl's velocity loop (PSC_VELXY_P 2, PSC_VELXY_I 1, PSC_VELXY_D 0.5) behind the attitude loop
    "wind_drag_linear_1_s": 0.25, "wind_drag_quadratic_1_m": 0.033,
    "wind_reject_p_1_s": 2.0, "wind_reject_i_1_s2": 1.0, "wind_reject_lag_s": 0.15, "wind_reject_d_s": 0.5,
    # EKF3: a rejected GPS is reset to after posRetryTimeUseVel_ms
    "gps_glitch_reset_s": 10.0,
    # the lean that holds the motion against the drag: ANGLE_MAX is 30 deg; 32.5 here gives the airspeed ceiling
    # SITL flew into a 6 m/s wind (10.4-10.7 m/s, tests/data/wind-arducopter-formation-6*.csv) with this drag law
    "tilt_max_deg": 32.5,
}


class ArduPilotVehicle(MockVehicle):
    """ArduCopter personality.

    Copter flight modes (custom_mode numbers): STABILIZE 0, ALT_HOLD 2,
    GUIDED 4, LOITER 5, RTL 6, LAND 9, BRAKE 17.  Streams nothing but
    HEARTBEAT until a client asks (REQUEST_DATA_STREAM / SET_MESSAGE_INTERVAL),
    like Copter with SRx_ parameters at 0.
    """

    personality = "ardupilot"
    calibrated = CALIBRATED
    autopilot_type = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
    MODE_NAMES = {v: k for k, v in MODES.items()}
    _NEEDS_POSITION = ("GUIDED", "LOITER", "RTL", "BRAKE")
    _ARMABLE = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER")

    def _drag_heading_rad(self) -> float:
        """ArduCopter given no yaw faces where it is going (WP_YAW_BEHAVIOR's default; in GUIDED the position
        controller's yaw follows its target velocity once that passes 5 % of WPNAV_SPEED, 0.5 m/s) and holds its
        heading below; a commanded yaw or yaw rate it flies.  The mock's reported yaw does not follow (calm air
        unchanged): this is the heading the drag sees, kept by the wind's response."""
        wr = self.wind_response
        if self.yaw_target_rad is not None or self.yaw_rate_rad_s:
            wr.heading_rad = self.yaw_rad
        else:
            tn, te = self.response.tn, self.response.te
            if tn * tn + te * te > 0.25:
                wr.heading_rad = math.atan2(te, tn)
            elif wr.heading_rad is None:
                wr.heading_rad = self.yaw_rad
        return wr.heading_rad

    def initial_mode(self) -> str:
        """Flight mode after boot."""
        return "STABILIZE"

    def default_rates_hz(self) -> dict[str, float]:
        """Telemetry streamed without any request, by message name -> Hz."""
        return {}

    def _define_params(self) -> None:
        def set_sysid(v: float) -> None:
            self._next_sysid = int(v)  # takes effect at reboot, as on Copter
        self._next_sysid = self.sysid
        self._add_param("SYSID_THISMAV", M.MAV_PARAM_TYPE_INT16, lambda: self._next_sysid, set_sysid, 1, 255)
        self._add_param("FRAME_CLASS", M.MAV_PARAM_TYPE_INT8, lambda: 1.0, lambda v: None, 1, 1)
        self._add_param("ARMING_CHECK", M.MAV_PARAM_TYPE_INT32, lambda: self._arming_check,
                        lambda v: setattr(self, "_arming_check", int(v)), 0, 0x7FFFFFFF)
        self._arming_check = 1
        self._cfg_param("GUID_TIMEOUT", "guided_timeout_s", lo=0.1, hi=5.0)
        self._cfg_param("WPNAV_SPEED", "speed_max_m_s", 0.01, lo=10, hi=2000)
        self._cfg_param("WPNAV_SPEED_UP", "climb_speed_m_s", 0.01, lo=10, hi=1000)
        self._cfg_param("WPNAV_SPEED_DN", "descent_speed_m_s", 0.01, lo=10, hi=500)
        self._cfg_param("LAND_SPEED", "land_speed_m_s", 0.01, M.MAV_PARAM_TYPE_INT16, lo=30, hi=200)
        self._cfg_param("LAND_ALT_LOW", "land_slow_alt_m", 0.01, M.MAV_PARAM_TYPE_INT16, lo=100, hi=10000)
        self._cfg_param("RTL_ALT", "rtl_alt_m", 0.01, M.MAV_PARAM_TYPE_INT32, lo=0, hi=800000)
        self._cfg_param("DISARM_DELAY", "disarm_delay_s", 1.0, M.MAV_PARAM_TYPE_INT8, lo=0, hi=127)
        self._cfg_param("MOCK_VEL_TAU", "velocity_tau_s", lo=0.01, hi=10)
        self._cfg_param("MOCK_ACCEL_MAX", "accel_max_m_s2", lo=0.1, hi=50)
        # SITL's wind (SIM_WIND_SPD m/s, SIM_WIND_DIR deg from, SIM_WIND_TURB m/s; SIM_WIND_T 0 sqrt, 1 none)
        self._cfg_param("SIM_WIND_SPD", "wind_speed_m_s", lo=0, hi=100)
        self._cfg_param("SIM_WIND_DIR", "wind_direction_deg", lo=-360, hi=360)
        self._cfg_param("SIM_WIND_TURB", "wind_turbulence_m_s", lo=0, hi=50)
        self._cfg_param("SIM_WIND_T_ALT", "wind_full_alt_m", lo=1, hi=10000)
        self._cfg_param("SIM_WIND_TC", "wind_change_tc_s", lo=0.1, hi=1000)
        self._add_param("SIM_WIND_T", M.MAV_PARAM_TYPE_INT8, lambda: 0.0 if self.cfg.wind_profile == "sqrt" else 1.0,
                        lambda v: setattr(self.cfg, "wind_profile", "sqrt" if int(v) == 0 else "none"), 0, 2)
        # SR0_* stream rates (Hz) of the one link: the same groups as REQUEST_DATA_STREAM
        for pname, stream in (("SR0_RAW_SENS", M.MAV_DATA_STREAM_RAW_SENSORS),
                              ("SR0_EXT_STAT", M.MAV_DATA_STREAM_EXTENDED_STATUS),
                              ("SR0_RC_CHAN", M.MAV_DATA_STREAM_RC_CHANNELS),
                              ("SR0_RAW_CTRL", M.MAV_DATA_STREAM_RAW_CONTROLLER),
                              ("SR0_POSITION", M.MAV_DATA_STREAM_POSITION),
                              ("SR0_EXTRA1", M.MAV_DATA_STREAM_EXTRA1),
                              ("SR0_EXTRA2", M.MAV_DATA_STREAM_EXTRA2),
                              ("SR0_EXTRA3", M.MAV_DATA_STREAM_EXTRA3)):
            self._add_param(pname, M.MAV_PARAM_TYPE_INT16,
                            (lambda st=stream: self._stream_group_hz(st)),
                            (lambda v, st=stream: self._set_stream_group(st, v)), 0, 50)

    def _stream_group_hz(self, stream: int) -> float:
        names = _AP_STREAMS.get(stream, ())
        if not names:
            return float(self._empty_group_hz.get(stream, 0))
        iv = self._stream_interval_s.get(TELEMETRY_MESSAGES[names[0]], 0.0)
        return float(round(1.0 / iv)) if iv > 0 else 0.0

    def _set_stream_group(self, stream: int, hz: float) -> None:
        names = _AP_STREAMS.get(stream, ())
        if not names:
            self._empty_group_hz[stream] = int(hz)
        for name in names:
            self._set_interval(TELEMETRY_MESSAGES[name], 1.0 / hz if hz > 0 else 0.0)

    def boot(self, t_s: float) -> None:
        self._empty_group_hz: dict[int, int] = {}
        if getattr(self, "_next_sysid", None) is not None:
            self.sysid = self._next_sysid
        super().boot(t_s)
        self._missions[0] = self._empty_mission(0)

    def _empty_mission(self, mission_type: int) -> list:
        if mission_type != 0:
            return []
        h = self.home
        return [{"frame": M.MAV_FRAME_GLOBAL, "command": M.MAV_CMD_NAV_WAYPOINT, "params": (0.0, 0.0, 0.0, 0.0),
                 "x": int(round(h.lat_deg * 1e7)), "y": int(round(h.lon_deg * 1e7)), "z": h.alt_m}]

    def heartbeat_modes(self) -> tuple[int, int]:
        """Return ``(base_mode, custom_mode)`` for HEARTBEAT (armed flag added by the caller)."""
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in ("GUIDED", "LOITER", "RTL", "BRAKE"):
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        return base, self.MODES[self.mode]

    def global_position_not_ready(self, hdg: int) -> Any:
        # Copter streams GLOBAL_POSITION_INT with a zero position until the EKF has an origin.
        return self.mav.global_position_int_encode(self.time_boot_ms, 0, 0, 0, 0, 0, 0, 0, hdg)

    def on_ready(self) -> None:
        self.statustext(M.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")

    def _msg_autopilot_version(self) -> Any:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
        version = (4 << 24) | (5 << 16) | (7 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
        return self.mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0x1209, 0x5740, 0x4D4F434B00000000 | self.sysid)

    # ---- modes
    def set_mode(self, name: str) -> tuple[bool, str]:
        """Try to switch flight mode; return (ok, reason)."""
        if name not in self.MODES:
            return False, "Unknown mode"
        if name == self.mode:  # Copter::set_mode returns early: the current target is kept
            return True, ""
        if name in self._NEEDS_POSITION and not self.ready:
            return False, f"Mode change to {name} failed: requires position"
        self.mode = name
        if name == "GUIDED":
            self._ctl = ("hold", self.pn, self.pe, self.pd) if not self.landed else ("idle",)
        elif name == "LOITER":
            self._ctl = ("hold", self.pn, self.pe, self.pd) if not self.landed else ("idle",)
        elif name == "BRAKE":
            self._ctl = ("brake",) if not self.landed else ("idle",)
        elif name == "LAND":
            self._ctl = ("land", self.pn, self.pe) if not self.landed else ("idle",)
        elif name == "RTL":
            if self.landed:
                self._ctl = ("idle",)
            else:
                self._ctl = ("rtl", "climb", min(self.pd, -self.cfg.rtl_alt_m))
        else:  # STABILIZE / ALT_HOLD without sticks: hover in place
            self._ctl = ("brake",) if not self.landed else ("idle",)
        return True, ""

    def _cmd_do_set_mode(self, p: tuple, frame: Any, m: Any) -> Any:
        if not _ival(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        return self._mode_result(_ival(p[1]))

    def _mode_result(self, number: int) -> int:
        name = self.MODE_NAMES.get(number)
        if name is None:
            self.statustext(M.MAV_SEVERITY_WARNING, f"Mode change to {number} failed: unknown mode")
            return M.MAV_RESULT_FAILED
        ok, reason = self.set_mode(name)
        if not ok:
            self.statustext(M.MAV_SEVERITY_WARNING, reason)
            # ArduPilot's _set_mode_common answers FAILED when set_mode() refuses.
            return M.MAV_RESULT_FAILED
        return M.MAV_RESULT_ACCEPTED

    def _h_set_mode(self, m: Any) -> None:
        # Copter acks the SET_MODE *message* with COMMAND_ACK.command = 11 (its message id)
        if m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = self._mode_result(int(m.custom_mode))
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        self._ack(m, M.MAVLINK_MSG_ID_SET_MODE, result)

    def _cmd_arm_disarm(self, p: tuple, frame: Any, m: Any) -> Any:
        force = _ival(p[1]) == _FORCE_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not force:
                if self.mode not in self._ARMABLE:
                    self.statustext(M.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                    return M.MAV_RESULT_FAILED
                if not self.ready and self._arming_check:
                    self.statustext(M.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
                    return M.MAV_RESULT_FAILED
                if not self.ready and self.mode in self._NEEDS_POSITION:
                    self.statustext(M.MAV_SEVERITY_CRITICAL, "Arm: Mode requires position")
                    return M.MAV_RESULT_FAILED
            self.arm()
            self.statustext(M.MAV_SEVERITY_INFO, "Arming motors")
            return M.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if not self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not self.landed and not force:
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Disarm: not landed")
                return M.MAV_RESULT_FAILED
            self.disarm("gcs")
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_DENIED

    def disarm(self, reason: str = "") -> None:
        was = self.armed
        super().disarm(reason)
        if was:
            self.statustext(M.MAV_SEVERITY_INFO, "Disarming motors")

    def _cmd_takeoff(self, p: tuple, frame: Any, m: Any) -> Any:
        alt = p[6]
        if self.mode != "GUIDED" or not self.armed or not self.landed or not math.isfinite(alt) or alt <= 0:
            # Copter: do_user_takeoff() false -> MAV_RESULT_FAILED
            return M.MAV_RESULT_FAILED
        self._ctl = ("takeoff", self.pn, self.pe, -float(alt))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_land(self, p: tuple, frame: Any, m: Any) -> Any:
        return self._mode_result(self.MODES["LAND"])

    def _cmd_rtl(self, p: tuple, frame: Any, m: Any) -> Any:
        return self._mode_result(self.MODES["RTL"])

    def _cmd_change_speed(self, p: tuple, frame: Any, m: Any) -> Any:
        if p[1] > 0:
            self.cfg.speed_max_m_s = float(p[1])
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_FAILED

    def _cmd_condition_yaw(self, p: tuple, frame: Any, m: Any) -> Any:
        if self.mode != "GUIDED":
            return M.MAV_RESULT_FAILED
        angle = math.radians(p[0])
        if p[3]:
            angle = self.yaw_rad + angle * (-1.0 if p[2] < 0 else 1.0)
        self.yaw_target_rad = _wrap_pi(angle)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_reposition(self, p: tuple, frame: Any, m: Any) -> Any:
        if self.mode != "GUIDED" or not self.armed or self.landed:
            return M.MAV_RESULT_FAILED
        lat, lon = _latlon_from_params(p, frame)
        n, e, d = self.home.to_ned(lat, lon, self.home.alt_m + p[6] if math.isfinite(p[6]) else self.alt_m)
        self._ctl = ("hold", n, e, d)
        return M.MAV_RESULT_ACCEPTED

    def _h_request_data_stream(self, m: Any) -> None:
        rate = m.req_message_rate if m.start_stop else 0
        streams = list(_AP_STREAMS) if m.req_stream_id == M.MAV_DATA_STREAM_ALL else [m.req_stream_id]
        for st in streams:
            if st in _AP_STREAMS:
                self._set_stream_group(st, rate)

    # ---- set-points and timeouts
    def on_setpoint(self, use_pos: bool, use_vel: bool, use_acc: bool, pos: tuple, vel: tuple, acc: tuple,
                    yaw_t: float | None, yaw_r: float | None) -> None:
        """Act on a decoded SET_POSITION_TARGET_* (already converted to local NED)."""
        if self.mode != "GUIDED" or not self.armed or self.landed:
            self.counters["setpoint_ignored"] += 1
            return
        self._last_setpoint_s = self.t_s
        self._apply_setpoint(use_pos, use_vel, use_acc, pos, vel, acc, yaw_t, yaw_r)

    def _logic(self) -> None:
        c = self._ctl
        if (c[0] == "vel" or c[0] == "posvel") and self.t_s - c[-1] > self.cfg.guided_timeout_s:
            # GUID_TIMEOUT: velocity / acceleration target dropped, brake to a stop and hover
            if c[0] == "vel":
                self._ctl = ("brake",)
            else:
                _, n, e, d, vn, ve, vd, _t0 = c
                t = self.cfg.guided_timeout_s
                self._ctl = ("hold", n + vn * t, e + ve * t, d + vd * t)
            self.counters["guided_timeouts"] += 1
        super()._logic()


ArduPilotVehicle._handlers = {**MockVehicle._handlers, "SET_MODE": ArduPilotVehicle._h_set_mode,
                              "REQUEST_DATA_STREAM": ArduPilotVehicle._h_request_data_stream}
ArduPilotVehicle._commands = {
    **MockVehicle._commands,
    M.MAV_CMD_DO_SET_MODE: ArduPilotVehicle._cmd_do_set_mode,
    M.MAV_CMD_COMPONENT_ARM_DISARM: ArduPilotVehicle._cmd_arm_disarm,
    M.MAV_CMD_NAV_TAKEOFF: ArduPilotVehicle._cmd_takeoff,
    M.MAV_CMD_NAV_LAND: ArduPilotVehicle._cmd_land,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: ArduPilotVehicle._cmd_rtl,
    M.MAV_CMD_DO_CHANGE_SPEED: ArduPilotVehicle._cmd_change_speed,
    M.MAV_CMD_CONDITION_YAW: ArduPilotVehicle._cmd_condition_yaw,
    M.MAV_CMD_DO_REPOSITION: ArduPilotVehicle._cmd_reposition,
}
