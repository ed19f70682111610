"""The PX4 multicopter personality of the mock: modes and custom_mode packing, OFFBOARD and its failsafe."""

from __future__ import annotations

import math
from typing import Any

from .vehicle import (M, MockVehicle, _EPS_S, _FORCE_MAGIC, _Param, _f32_from_i32, _i32_from_f32, _ival,
                      _latlon_from_params)

__all__ = ["PX4Vehicle", "CALIBRATED", "READY_AFTER_BOOT_S", "px4_custom_mode", "px4_mode_name"]

#: PX4 SIH from boot to armable (EKF2 with a GPS position): ≈ 5-6 s measured (docs/bridge.md).
READY_AFTER_BOOT_S = 5.5


PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}


def px4_custom_mode(name: str) -> int:
    """Pack a PX4 mode name (``"OFFBOARD"``, ``"AUTO.LOITER"`` ...) into HEARTBEAT.custom_mode.

    PX4's ``px4_custom_mode`` union: bits 16-23 main mode, bits 24-31 sub mode.
    """
    main, _, sub = name.partition(".")
    return (PX4_MAIN[main] << 16) | ((PX4_AUTO_SUB[sub] if sub else 0) << 24)


def px4_mode_name(main: int, sub: int) -> str | None:
    """Inverse of :func:`px4_custom_mode` from main and sub mode numbers (None if unknown)."""
    mains = {v: k for k, v in PX4_MAIN.items()}
    subs = {v: k for k, v in PX4_AUTO_SUB.items()}
    m = mains.get(main)
    if m is None:
        return None
    if m == "AUTO":
        s = subs.get(sub)
        return None if s is None else f"AUTO.{s}"
    return m


#: The response and noise this personality reproduces (PX4 SITL (SIH), fitted with bench/probe.py to the
#: step response in tests/data and to the identified model tests/data/identify-px4-sih.fit.json (lag 0.35 s,
#: delay 0.22 s, acceleration limit 6.8 m/s²); see tests/data/README.md and docs/sitl-mock.md).  The cruise
#: wobble grows along the track above 4.4 m/s: none while holding a 5 m/s step (4.4 m/s), 0.14-0.31 m/s
#: along at (5, 5) m/s.  MockConfig fields left at None take these.
CALIBRATED = {
    "velocity_tau_s": 0.34, "velocity_tau_z_s": 0.6, "accel_max_m_s2": 7.0, "accel_max_z_m_s2": 2.5,
    "climb_speed_m_s": 1.5, "xy_fast_gain": 0.68, "xy_creep_tau_s": 7.0,
    "gps_noise_m": 0.035, "gps_noise_tau_s": 0.7, "velocity_noise_m_s": 0.055, "velocity_noise_tau_s": 0.4,
    "velocity_wobble": 0.12, "velocity_wobble_tau_s": 0.45, "velocity_wobble_onset_m_s": 4.4,
    "velocity_delay_s": 0.22, "xy_catchup_p_1_s": 0.0, "xy_catchup_i_1_s2": 0.0,
    "velocity_bias_m_s": 0.18, "velocity_bias_tau_s": 3.0,
    # wind: SIH has none (nothing to calibrate against): the same quad airframe's drag, PX4's velocity loop
    # (MPC_XY_VEL_P_ACC 1.8, MPC_XY_VEL_I_ACC 0.4, MPC_XY_VEL_D_ACC 0.2) behind its attitude loop
    "wind_drag_linear_1_s": 0.25, "wind_drag_quadratic_1_m": 0.033,
    "wind_reject_p_1_s": 1.8, "wind_reject_i_1_s2": 0.4, "wind_reject_lag_s": 0.15, "wind_reject_d_s": 0.2,
    # EKF2: a rejected GNSS position is reset to after reset_timeout_max
    "gps_glitch_reset_s": 7.0,
    "tilt_max_deg": 45.0,  # MPC_TILTMAX_AIR 45: the lean that holds the motion against the drag
    # GLOBAL_POSITION_INT.relative_alt steps off the altitude by 1.0-2.5 m for 0.1-0.5 s about once a second
    # (the bridge's altitude hold chases it); fitted so that the bridge's recorded formations
    # (tests/data/formation-px4-*.csv) show it as flown: tests/test_px4_altitude_wobble.py
    "altitude_noise_m": 0.52, "altitude_noise_tau_s": 0.17, "altitude_noise_step_m": 1.0,
}


class PX4Vehicle(MockVehicle):
    """PX4 multicopter personality.

    Modes: MANUAL, ALTCTL, POSCTL, AUTO.{TAKEOFF, LOITER, MISSION, RTL, LAND},
    OFFBOARD; custom_mode packs main mode in bits 16-23 and sub mode in
    24-31.  Telemetry streams by default.  OFFBOARD requires a live
    set-point stream (> ``offboard_min_rate_hz``); losing it for
    COM_OF_LOSS_T triggers COM_OBL_RC_ACT.
    """

    personality = "px4"
    calibrated = CALIBRATED
    autopilot_type = M.MAV_AUTOPILOT_PX4
    MODES = ("MANUAL", "ALTCTL", "POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.MISSION", "AUTO.RTL", "AUTO.LAND",
             "OFFBOARD", "STABILIZED", "ACRO", "AUTO.READY")
    _ARMABLE = ("MANUAL", "ALTCTL", "POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.MISSION", "OFFBOARD",
                "STABILIZED", "ACRO", "AUTO.READY")
    _NEEDS_POSITION = ("POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.MISSION", "AUTO.RTL", "OFFBOARD")

    def initial_mode(self) -> str:
        """Flight mode after boot."""
        return "AUTO.LOITER"

    def default_rates_hz(self) -> dict[str, float]:
        """Telemetry streamed without any request, by message name -> Hz."""
        return {"SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "GPS_RAW_INT": 1.0, "GLOBAL_POSITION_INT": 5.0,
                "LOCAL_POSITION_NED": 5.0, "ATTITUDE": 10.0, "VFR_HUD": 4.0, "BATTERY_STATUS": 0.5,
                "HOME_POSITION": 0.5, "SYSTEM_TIME": 1.0}

    def _define_params(self) -> None:
        I32 = M.MAV_PARAM_TYPE_INT32
        self._add_param("MAV_SYS_ID", I32, lambda: self.sysid, lambda v: None, 1, 255)
        self._cfg_param("COM_OF_LOSS_T", "offboard_loss_timeout_s", lo=0.0, hi=60.0)
        self._cfg_param("COM_OBL_RC_ACT", "offboard_loss_action", ptype=I32, lo=0, hi=7)
        self._cfg_param("COM_DISARM_LAND", "land_disarm_delay_s", lo=0, hi=20)
        self._cfg_param("COM_DISARM_PRFLT", "disarm_delay_s", lo=0, hi=20)
        self._cfg_param("MIS_TAKEOFF_ALT", "takeoff_alt_m", lo=0, hi=80)
        self._cfg_param("MPC_XY_VEL_MAX", "speed_max_m_s", lo=0, hi=20)
        self._cfg_param("MPC_Z_VEL_MAX_UP", "climb_speed_m_s", lo=0.5, hi=8)
        self._cfg_param("MPC_Z_VEL_MAX_DN", "descent_speed_m_s", lo=0.5, hi=4)
        self._cfg_param("MPC_LAND_SPEED", "land_speed_m_s", lo=0.6, hi=4)
        self._cfg_param("RTL_RETURN_ALT", "rtl_alt_m", lo=0, hi=150)
        self._cfg_param("MOCK_VEL_TAU", "velocity_tau_s", lo=0.01, hi=10)
        self._cfg_param("MOCK_ACCEL_MAX", "accel_max_m_s2", lo=0.1, hi=50)

    def _cfg_param(self, name: str, attr: str, scale: float = 1.0, ptype: int = M.MAV_PARAM_TYPE_REAL32,
                   lo: float = 0.0, hi: float = math.inf) -> None:
        if ptype == M.MAV_PARAM_TYPE_INT32:
            def get() -> float:
                return float(getattr(self.cfg, attr))

            def set_(v: float) -> None:
                setattr(self.cfg, attr, int(v))
            self._add_param(name, ptype, get, set_, lo, hi)
        else:
            super()._cfg_param(name, attr, scale, ptype, lo, hi)

    # PX4 encodes integer parameters bytewise in the float field
    def _encode_param_value(self, p: _Param) -> float:
        if p.ptype == M.MAV_PARAM_TYPE_REAL32:
            return float(p.get())
        return _f32_from_i32(int(p.get()))

    def _decode_param_value(self, p: _Param, raw: float) -> float:
        if p.ptype == M.MAV_PARAM_TYPE_REAL32:
            return float(raw)
        return float(_i32_from_f32(raw))

    def heartbeat_modes(self) -> tuple[int, int]:
        """Return ``(base_mode, custom_mode)`` for HEARTBEAT (armed flag added by the caller)."""
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in ("POSCTL", "ALTCTL", "MANUAL", "STABILIZED"):
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif self.mode.startswith("AUTO") or self.mode == "OFFBOARD":
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        return base, px4_custom_mode(self.mode)

    def _msg_autopilot_version(self) -> Any:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
        version = (1 << 24) | (15 << 16) | (0 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
        return self.mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0x26AC, 0x0011, 0x50583400000000 | self.sysid)

    # ---- offboard stream
    def offboard_stream_live(self) -> bool:
        """True if the last set-point is younger than ``1 / offboard_min_rate_hz`` (0.5 s at 2 Hz).

        PX4's offboard check only looks at the age of the last set-point, so a
        client may send one set-point and switch at once while it keeps
        streaming (MAVSDK's ``set_velocity_ned(); start()`` does exactly that).
        """
        return self.t_s - self._last_setpoint_s <= 1.0 / self.cfg.offboard_min_rate_hz + _EPS_S

    def on_setpoint(self, use_pos: bool, use_vel: bool, use_acc: bool, pos: tuple, vel: tuple, acc: tuple,
                    yaw_t: float | None, yaw_r: float | None) -> None:
        """Act on a decoded SET_POSITION_TARGET_* (already converted to local NED)."""
        self._last_setpoint_s = self.t_s
        self._setpoint_times.append(self.t_s)
        self._offboard_sp = (use_pos, use_vel, use_acc, pos, vel, acc, yaw_t, yaw_r)
        if self.mode == "OFFBOARD":
            self._apply_offboard()

    def _apply_offboard(self) -> None:
        sp = getattr(self, "_offboard_sp", None)
        if sp is None:
            return
        if self.landed and self.armed:
            use_pos, use_vel, _, pos, vel, _, _, _ = sp
            climbing = (use_vel and vel[2] < -0.1) or (use_pos and pos[2] < self.pd - 0.3)
            if not climbing:
                self._ctl = ("idle",)
                return
        self._apply_setpoint(*sp)
        if self._ctl[0] == "vel":  # PX4 holds the last set-point, no GUID_TIMEOUT
            c = self._ctl
            self._ctl = (*c[:-1], self.t_s)

    # ---- modes
    def set_mode(self, name: str) -> tuple[bool, str]:
        """Try to switch flight mode; return (ok, reason)."""
        if name not in self.MODES:
            return False, "Mode not supported"
        if name == self.mode and name != "AUTO.TAKEOFF":  # no state change: keep the current target
            return True, ""
        if name in self._NEEDS_POSITION and not self.ready:
            return False, "Switching to mode failed: no valid global position"
        if name == "OFFBOARD" and not self.offboard_stream_live():
            return False, "Switching to Offboard is currently not available"
        self._enter_mode(name)
        return True, ""

    def _enter_mode(self, name: str) -> None:
        self.mode = name
        self._failsafe = False
        hold = ("hold", self.pn, self.pe, self.pd) if not self.landed else ("idle",)
        if name == "OFFBOARD":
            self._ctl = hold
            self._apply_offboard()
        elif name == "AUTO.TAKEOFF":
            alt = self._pending_takeoff_alt_m if getattr(self, "_pending_takeoff_alt_m", None) else self.cfg.takeoff_alt_m
            self._pending_takeoff_alt_m = None
            self._ctl = ("takeoff_wait", self.pn, self.pe, -alt)
            if self.armed:
                self._start_takeoff()
        elif name == "AUTO.LAND":
            self._ctl = ("land", self.pn, self.pe) if not self.landed else ("idle",)
        elif name == "AUTO.RTL":
            self._ctl = ("rtl", "climb", min(self.pd, -self.cfg.rtl_alt_m)) if not self.landed else ("idle",)
        else:
            self._ctl = hold

    def _start_takeoff(self) -> None:
        c = self._ctl
        if c[0] == "takeoff_wait":
            self._ctl = ("takeoff", c[1], c[2], c[3])

    def on_takeoff_complete(self) -> None:
        super().on_takeoff_complete()
        self.mode = "AUTO.LOITER"

    def _mode_from_numbers(self, main: int, sub: int) -> int:
        name = px4_mode_name(main, sub)
        if name is None and main == PX4_MAIN["AUTO"] and sub == 0:
            name = "AUTO.LOITER"
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED
        ok, reason = self.set_mode(name)
        if not ok:
            self.statustext(M.MAV_SEVERITY_CRITICAL, reason)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        return M.MAV_RESULT_ACCEPTED

    def _cmd_do_set_mode(self, p: tuple, frame: Any, m: Any) -> Any:
        if not _ival(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        return self._mode_from_numbers(_ival(p[1]), _ival(p[2]))

    def _h_set_mode(self, m: Any) -> None:
        # PX4 turns SET_MODE into a DO_SET_MODE vehicle command, which commander acks
        if m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            cm = int(m.custom_mode)
            result = self._mode_from_numbers((cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        self._ack(m, M.MAV_CMD_DO_SET_MODE, result)

    def _cmd_arm_disarm(self, p: tuple, frame: Any, m: Any) -> Any:
        force = _ival(p[1]) == _FORCE_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not force:
                reason = None
                if not self.ready:
                    reason = "Arming denied: Resolve system health failures first"
                elif self.mode not in self._ARMABLE:
                    reason = "Arming denied: not available in this mode"
                elif self.mode == "OFFBOARD" and not self.offboard_stream_live():
                    reason = "Arming denied: offboard signal lost"
                if reason:
                    self.statustext(M.MAV_SEVERITY_CRITICAL, reason)
                    return M.MAV_RESULT_TEMPORARILY_REJECTED
            self.arm()
            if self._ctl[0] == "takeoff_wait":
                self._start_takeoff()
            elif self.mode == "OFFBOARD":
                self._apply_offboard()
            return M.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if not self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not self.landed and not force:
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self.disarm("gcs")
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_DENIED

    def _cmd_takeoff(self, p: tuple, frame: Any, m: Any) -> Any:
        if not self.ready:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Takeoff denied: no valid global position")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if not self.landed:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        alt_amsl = p[6]
        if math.isfinite(alt_amsl):
            rel = alt_amsl - self.home.alt_m
            self._pending_takeoff_alt_m = rel if rel > 0.5 else self.cfg.takeoff_alt_m
        else:
            self._pending_takeoff_alt_m = self.cfg.takeoff_alt_m
        self._enter_mode("AUTO.TAKEOFF")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_land(self, p: tuple, frame: Any, m: Any) -> Any:
        self._enter_mode("AUTO.LAND")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p: tuple, frame: Any, m: Any) -> Any:
        ok, reason = self.set_mode("AUTO.RTL")
        return M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_TEMPORARILY_REJECTED

    def _cmd_reposition(self, p: tuple, frame: Any, m: Any) -> Any:
        if not self.ready or self.landed or not self.armed:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        lat, lon = _latlon_from_params(p, frame)
        alt = p[6] if math.isfinite(p[6]) else self.alt_m
        n, e, d = self.home.to_ned(lat, lon, alt)
        self.mode = "AUTO.LOITER"
        self._ctl = ("hold", n, e, d)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_change_speed(self, p: tuple, frame: Any, m: Any) -> Any:
        if p[1] > 0:
            self.cfg.speed_max_m_s = float(p[1])
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_DENIED

    def _logic(self) -> None:
        if self.mode == "OFFBOARD" and self.armed and not self.landed:
            if self.t_s - self._last_setpoint_s > self.cfg.offboard_loss_timeout_s:
                self._offboard_failsafe()
        super()._logic()

    def _offboard_failsafe(self) -> None:
        act = int(self.cfg.offboard_loss_action)
        self.counters["offboard_failsafes"] += 1
        self.statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe activated: No offboard signal")
        if act == 3:
            self._enter_mode("AUTO.RTL")
        elif act == 4:
            self._enter_mode("AUTO.LAND")
        elif act == 5:
            self._enter_mode("AUTO.LOITER")
        elif act in (6, 7):
            self.mode = "AUTO.LOITER"
            self.disarm("failsafe")
        else:
            # Position / Altitude / Manual with no RC sticks: PX4 descends (measured on SIH).
            self._enter_mode({0: "POSCTL", 1: "ALTCTL", 2: "MANUAL"}[act])
            self._ctl = ("land", self.pn, self.pe)
        self._failsafe = True

    def _touchdown_disarms(self, kind: str) -> bool:
        # PX4's land detector disarms COM_DISARM_LAND after any touchdown
        return True

    def landed_state(self) -> int:
        if self._ctl[0] == "takeoff_wait":
            return M.MAV_LANDED_STATE_ON_GROUND
        return super().landed_state()


PX4Vehicle._handlers = {**MockVehicle._handlers, "SET_MODE": PX4Vehicle._h_set_mode}
PX4Vehicle._commands = {
    **MockVehicle._commands,
    M.MAV_CMD_DO_SET_MODE: PX4Vehicle._cmd_do_set_mode,
    M.MAV_CMD_COMPONENT_ARM_DISARM: PX4Vehicle._cmd_arm_disarm,
    M.MAV_CMD_NAV_TAKEOFF: PX4Vehicle._cmd_takeoff,
    M.MAV_CMD_NAV_LAND: PX4Vehicle._cmd_land,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: PX4Vehicle._cmd_rtl,
    M.MAV_CMD_DO_REPOSITION: PX4Vehicle._cmd_reposition,
    M.MAV_CMD_DO_CHANGE_SPEED: PX4Vehicle._cmd_change_speed,
}
