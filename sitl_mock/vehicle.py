"""One mock vehicle: point-mass physics, autopilot logic and the MAVLink endpoint.

A vehicle never touches a socket.  Transports feed it bytes with
:meth:`MockVehicle.feed` and collect the encoded frames it produces from
:attr:`MockVehicle.outbox`; time only moves when :meth:`MockVehicle.advance_to`
is called.  The same pymavlink encoder/decoder is used whatever the
transport (memory link, UDP or TCP).

This module holds what both personalities share: the physics, telemetry
scheduling and the protocol services.  The personalities are
:class:`sitl_mock.ardupilot.ArduPilotVehicle` (ArduCopter conventions) and
:class:`sitl_mock.px4.PX4Vehicle` (PX4 multicopter conventions);
:func:`sitl_mock.personalities.make_vehicle` picks one by name.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
import random
import struct
import types
from typing import Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

import mavwire

from .dynamics import IDEAL, VelocityResponse, WindResponse
from .geo import LocalFrame
from .noise import AltitudeNoise, GaussMarkov3
from .wind import Wind

__all__ = ["MockVehicle", "TELEMETRY_MESSAGES"]

M = mavlink
G_M_S2 = 9.80665

#: Telemetry messages the mock can stream, by name -> message id.
TELEMETRY_MESSAGES = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "SYSTEM_TIME": M.MAVLINK_MSG_ID_SYSTEM_TIME,
    "GPS_RAW_INT": M.MAVLINK_MSG_ID_GPS_RAW_INT,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "VFR_HUD": M.MAVLINK_MSG_ID_VFR_HUD,
    "BATTERY_STATUS": M.MAVLINK_MSG_ID_BATTERY_STATUS,
    "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "EKF_STATUS_REPORT": M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
}
_NAME_BY_ID = {v: k for k, v in TELEMETRY_MESSAGES.items()}

# ArduPilot REQUEST_DATA_STREAM groups (GCS_Common stream tables, reduced to what the mock has).
_AP_STREAMS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    M.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    M.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    M.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    M.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME", "BATTERY_STATUS", "EKF_STATUS_REPORT", "EXTENDED_SYS_STATE"),
    M.MAV_DATA_STREAM_RAW_SENSORS: (),
    M.MAV_DATA_STREAM_RC_CHANNELS: (),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: (),
}

_FORCE_MAGIC = 21196
_EPS_S = 1e-6
#: the smoothing of the velocity estimate's error (velocity_bias_m_s), s
BIAS_SMOOTH_S = 1.0

# SET_POSITION_TARGET type_mask bits
_POS_IGNORE = 0x007
_VEL_IGNORE = 0x038
_ACC_IGNORE = 0x1C0
_YAW_IGNORE = 0x400
_YAW_RATE_IGNORE = 0x800

_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
_NOT_READY_BAD = M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK


def _f32_from_i32(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _i32_from_f32(v: float) -> int:
    return struct.unpack("<i", struct.pack("<f", v))[0]


def _ival(x: float) -> int:
    """int() of a command parameter; NaN / inf (unused parameters) give 0."""
    try:
        return int(round(x)) if math.isfinite(x) else 0
    except (TypeError, ValueError):
        return 0


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _copy_closure(f: Callable, memo: dict) -> Callable:
    """``f`` bound to copies of what it captured (``copy.deepcopy`` shares functions as they are)."""
    if not getattr(f, "__closure__", None):
        return f
    cells = []
    for c in f.__closure__:
        try:
            cells.append(types.CellType(copy.deepcopy(c.cell_contents, memo)))
        except ValueError:  # a cell not filled yet
            cells.append(types.CellType())
    g = types.FunctionType(f.__code__, f.__globals__, f.__name__, f.__defaults__, tuple(cells))
    g.__kwdefaults__ = f.__kwdefaults__
    return g


@dataclasses.dataclass
class _Param:
    name: str
    ptype: int
    get: Callable[[], float]
    set: Callable[[float], None]
    lo: float = -math.inf
    hi: float = math.inf

    def __deepcopy__(self, memo: dict) -> "_Param":
        # a copied vehicle (a dry run resumed from a copy) reads and writes its own parameters
        return _Param(self.name, self.ptype, _copy_closure(self.get, memo), _copy_closure(self.set, memo),
                      self.lo, self.hi)


class MockVehicle:
    """Base class: physics, telemetry scheduling, protocol services.

    Parameters
    ----------
    index : int
        Instance number in the fleet (0-based).
    sysid : int
        MAVLink system id (component id is always 1).
    home : LocalFrame
        Home and local origin of this vehicle.
    config : MockConfig
        Behaviour; the vehicle keeps its own copy (parameters change it).
    clock : VirtualClock or WallClock
        Source of time, read only for ``unix_epoch_s`` (time is passed to
        :meth:`advance_to`).
    seed : int
        Seed of this vehicle's noise generator.
    signing_key : bytes or None
        32-byte MAVLink 2 signing secret; when given, unsigned or wrongly
        signed input is rejected and counted, and output is signed.
    """

    personality = "base"
    autopilot_type = M.MAV_AUTOPILOT_GENERIC
    #: response and noise values this personality reproduces (see :mod:`sitl_mock.dynamics`)
    calibrated: dict = IDEAL

    def __init__(self, index: int, sysid: int, home: LocalFrame, config: Any, clock: Any,
                 seed: int = 0, signing_key: bytes | None = None, t_s: float = 0.0) -> None:
        self.index = int(index)
        self.sysid = int(sysid)
        self.compid = 1
        self.home = home
        self.cfg = config.resolved(self.calibrated)
        self.clock = clock
        self.seed = int(seed)
        self.signing_key = signing_key
        self.alive = True
        self.outbox: list[bytes] = []
        self.counters: dict[str, int] = collections.defaultdict(int)
        #: message types received but not acted upon (e.g. GCS HEARTBEAT), with counts
        self.ignored_types: dict[str, int] = collections.Counter()
        self._parsers: "collections.OrderedDict[Any, mavlink.MAVLink]" = collections.OrderedDict()
        self._params: dict[str, _Param] = {}
        self._param_order: list[str] = []
        self._define_params()
        self.boot(t_s)

    # ------------------------------------------------------------------ state
    def boot(self, t_s: float) -> None:
        """(Re)start the autopilot at time ``t_s``: new boot, state reset, same sysid."""
        self.t_s = float(t_s)
        self.t_boot_s = float(t_s)
        self.ready_seen = False
        rb = self.cfg.reboot_ready_delay_s
        # a reboot (not the first boot) may take the real autopilot's time to be armable again
        self._ready_delay_s = self.cfg.ekf_ready_delay_s if rb is None or not self.counters["boots"] else rb
        self.mav = mavwire.MAVLink(None, self.sysid, self.compid)
        self.mav.robust_parsing = True
        if self.signing_key is not None:
            self.mav.signing.secret_key = self.signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = self._signing_timestamp()
        self._parsers.clear()
        self.response = VelocityResponse(self.cfg)
        self.wind_response = WindResponse(self.cfg)
        self.reseed(self.seed)
        self.pn = self.pe = self.pd = 0.0
        self.vn = self.ve = self.vd = 0.0
        self.an = self.ae = self.ad = 0.0
        self.yaw_rad = 0.0
        self.yaw_target_rad: float | None = None
        self.yaw_rate_rad_s = 0.0
        self.armed = False
        self.landed = True
        self.has_flown = False
        self._landed_since_s = self.t_s
        self._armed_at_s = self.t_s
        self._cmd_line: collections.deque = collections.deque()  # horizontal set-points (velocity_delay_s)
        self._climb_commanded = False
        self.consumed_mah = 0.0
        self.mode = self.initial_mode()
        self._ctl: tuple = ("idle",)
        self._last_setpoint_s = -math.inf
        self._setpoint_times: collections.deque = collections.deque(maxlen=4)
        self._missions: dict[int, list] = {0: [], 1: [], 2: []}
        self._upload: dict | None = None
        self._ready_announced = False
        self._failsafe = False
        self._pending_reboot_s: float | None = None
        # GPS jump injection (see gps_jump): offsets of the GPS fix and of the EKF output from the truth
        self.gps_offset_ned_m = (0.0, 0.0, 0.0)
        self.ekf_offset_ned_m = (0.0, 0.0, 0.0)
        self._glitch_reset_at_s: float | None = None
        self._stream_interval_s: dict[int, float] = {}
        self._next_due_s: dict[int, float] = {}
        self._soonest_due_s = -math.inf  # earliest _next_due_s (-inf: recompute)
        self._generators: dict[int, Callable[[], Any]] = {
            TELEMETRY_MESSAGES["HEARTBEAT"]: self._msg_heartbeat,
            TELEMETRY_MESSAGES["SYS_STATUS"]: self._msg_sys_status,
            TELEMETRY_MESSAGES["SYSTEM_TIME"]: self._msg_system_time,
            TELEMETRY_MESSAGES["GPS_RAW_INT"]: self._msg_gps_raw_int,
            TELEMETRY_MESSAGES["ATTITUDE"]: self._msg_attitude,
            TELEMETRY_MESSAGES["LOCAL_POSITION_NED"]: self._msg_local_position_ned,
            TELEMETRY_MESSAGES["GLOBAL_POSITION_INT"]: self._msg_global_position_int,
            TELEMETRY_MESSAGES["VFR_HUD"]: self._msg_vfr_hud,
            TELEMETRY_MESSAGES["BATTERY_STATUS"]: self._msg_battery_status,
            TELEMETRY_MESSAGES["HOME_POSITION"]: self._msg_home_position,
            TELEMETRY_MESSAGES["EXTENDED_SYS_STATE"]: self._msg_extended_sys_state,
            TELEMETRY_MESSAGES["EKF_STATUS_REPORT"]: self._msg_ekf_status_report,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._msg_autopilot_version,
        }
        rates = dict(self.default_rates_hz())
        rates["HEARTBEAT"] = 1.0
        rates.update(self.cfg.telemetry_rates_hz)
        for name, hz in rates.items():
            self._set_interval(TELEMETRY_MESSAGES[name], 1.0 / hz if hz > 0 else 0.0)
        self.counters["boots"] += 1

    # -------------------------------------------------------- introspection
    @property
    def position_ned_m(self) -> tuple[float, float, float]:
        """Position in this vehicle's own local NED frame (origin = its home), metres."""
        return (self.pn, self.pe, self.pd)

    @property
    def velocity_ned_m_s(self) -> tuple[float, float, float]:
        """Velocity over ground, NED, m/s."""
        return (self.vn, self.ve, self.vd)

    @property
    def lat_deg(self) -> float:
        """Latitude of the true position, degrees."""
        return self.home.to_geodetic(self.pn, self.pe, self.pd)[0]

    @property
    def lon_deg(self) -> float:
        """Longitude of the true position, degrees."""
        return self.home.to_geodetic(self.pn, self.pe, self.pd)[1]

    @property
    def alt_m(self) -> float:
        """Altitude (AMSL) of the true position, metres."""
        return self.home.to_geodetic(self.pn, self.pe, self.pd)[2]

    @property
    def ready(self) -> bool:
        """True once the estimator has a GPS position (``ekf_ready_delay_s`` after boot, ``reboot_ready_delay_s``
        after a reboot)."""
        return self.t_s - self.t_boot_s >= self._ready_delay_s - _EPS_S

    @property
    def time_boot_ms(self) -> int:
        """Milliseconds since (re)boot, simulated time."""
        return int((self.t_s - self.t_boot_s) * 1000.0) & 0xFFFFFFFF

    def message_rates_hz(self) -> dict[str, float]:
        """Current stream rates by message name (0 = off)."""
        return {_NAME_BY_ID[k]: (1.0 / v if v > 0 else 0.0) for k, v in self._stream_interval_s.items()
                if k in _NAME_BY_ID}

    def get_param(self, name: str) -> float:
        """Return the current value of parameter ``name``."""
        return self._params[name].get()

    # -------------------------------------------------------------- personality hooks
    def initial_mode(self) -> str:  # pragma: no cover - overridden
        """Flight mode after boot."""
        raise NotImplementedError

    def default_rates_hz(self) -> dict[str, float]:  # pragma: no cover - overridden
        """Telemetry streamed without any request, by message name -> Hz."""
        raise NotImplementedError

    def _define_params(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    # -------------------------------------------------------------- params
    def _add_param(self, name: str, ptype: int, get: Callable[[], float], set_: Callable[[float], None],
                   lo: float = -math.inf, hi: float = math.inf) -> None:
        self._params[name] = _Param(name, ptype, get, set_, lo, hi)
        self._param_order.append(name)

    def _cfg_param(self, name: str, attr: str, scale: float = 1.0, ptype: int = M.MAV_PARAM_TYPE_REAL32,
                   lo: float = 0.0, hi: float = math.inf) -> None:
        def get() -> float:
            return getattr(self.cfg, attr) / scale

        def set_(v: float) -> None:
            setattr(self.cfg, attr, float(v) * scale)

        self._add_param(name, ptype, get, set_, lo, hi)

    def _encode_param_value(self, p: _Param) -> float:
        v = p.get()
        if p.ptype == M.MAV_PARAM_TYPE_REAL32:
            return float(v)
        return float(int(round(v)))

    def _decode_param_value(self, p: _Param, raw: float) -> float:
        if p.ptype == M.MAV_PARAM_TYPE_REAL32:
            return float(raw)
        return float(int(round(raw)))

    # ------------------------------------------------------------------- I/O
    def _signing_timestamp(self) -> int:
        # 10 us units since 2015-01-01, from the injected clock
        return max(0, int((self.clock.unix_epoch_s + self.t_s - 1420070400.0) * 1e5))

    def _parser(self, channel: Any) -> mavlink.MAVLink:
        p = self._parsers.get(channel)
        if p is None:
            p = mavwire.MAVLink(None, 255, 0)
            p.robust_parsing = True
            if self.signing_key is not None:
                p.signing.secret_key = self.signing_key
                p.signing.timestamp = self._signing_timestamp()
                p.signing.allow_unsigned_callback = _allow_unsigned
            self._parsers[channel] = p
            while len(self._parsers) > 64:
                self._parsers.popitem(last=False)
        return p

    def feed(self, data: bytes, channel: Any = "mem") -> None:
        """Parse bytes received from a client and act on every complete message.

        Parameters
        ----------
        data : bytes
            Raw bytes (any framing; garbage is counted and dropped).
        channel : hashable
            Identifies the byte stream (one parser per peer / connection).
        """
        if not self.alive or not data:
            return
        if self.t_s - self.t_boot_s < self.cfg.boot_delay_s - _EPS_S:
            self.counters["rx_dropped_booting"] += len(data)
            return
        self.counters["rx_bytes"] += len(data)
        parser = self._parser(channel)
        try:
            msgs = parser.parse_buffer(data)
        except Exception:  # pymavlink should not raise in robust mode; never let it crash us
            self.counters["parse_errors"] += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            return
        if not msgs:
            return
        for m in msgs:
            self._dispatch(m)

    def _dispatch(self, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            reason = getattr(m, "reason", "") or ""
            self.counters["bad_data"] += 1
            if "signature" in reason:
                raw = bytes(getattr(m, "data", b"") or b"")
                if len(raw) > 2 and raw[0] == 0xFD and raw[2] & 0x01:
                    self.counters["bad_signature"] += 1
                else:
                    self.counters["unsigned_rejected"] += 1
            elif "CRC" in reason:
                self.counters["bad_crc"] += 1
            elif "unknown MAVLink message ID" in reason or "msgId" in reason and "unknown" in reason:
                self.counters["unknown_msgid"] += 1
            return
        if mtype.startswith("UNKNOWN_"):
            self.counters["unknown_msgid"] += 1
            return
        self.counters["rx_msgs"] += 1
        ts = getattr(m, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            self.counters["other_sysid"] += 1
            return
        tc = getattr(m, "target_component", None)
        if tc is not None and tc not in (0, self.compid) and mtype not in ("TIMESYNC",):
            self.counters["other_component"] += 1
            return
        handler = self._handlers.get(mtype)
        if handler is None:
            self.counters["ignored_msgs"] += 1
            self.ignored_types[mtype] += 1
            return
        try:
            handler(self, m)
        except Exception:  # a malformed field must not kill the vehicle
            self.counters["handler_errors"] += 1

    def send(self, msg: Any) -> None:
        """Encode one message with this vehicle's MAVLink 2 encoder and queue it."""
        if not self.alive:
            return
        mav = self.mav
        self.outbox.append(mav.pack(msg))
        mav.seq = (mav.seq + 1) & 0xFF
        self.counters["tx_msgs"] += 1

    def take_output(self) -> list[bytes]:
        """Return and clear the frames produced since the last call."""
        out = self.outbox
        self.outbox = []
        return out

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT (truncated to 50 characters)."""
        self.send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    # -------------------------------------------------------------- streams
    def _set_interval(self, msgid: int, interval_s: float) -> None:
        if interval_s > 0:
            self._stream_interval_s[msgid] = interval_s
            self._next_due_s[msgid] = self.t_s
        else:
            self._stream_interval_s[msgid] = 0.0
            self._next_due_s.pop(msgid, None)
        self._active = [(k, v, self._generators[k]) for k, v in self._stream_interval_s.items() if v > 0]
        self._soonest_due_s = -math.inf

    def _run_streams(self) -> None:
        t = self.t_s + _EPS_S
        if t < self._soonest_due_s:  # nothing due in this sub-step
            return
        due = self._next_due_s
        soonest = math.inf
        for msgid, interval, gen in self._active:
            d = due[msgid]
            if t >= d:
                msg = gen()
                if msg is not None:
                    self.send(msg)
                d += interval
                if d < t:
                    d = self.t_s + interval
                due[msgid] = d
            if d < soonest:
                soonest = d
        self._soonest_due_s = soonest

    # -------------------------------------------------------------- time
    def advance_to(self, t_s: float) -> None:
        """Run physics, timers and telemetry up to time ``t_s`` in sub-steps of at most ``physics_dt_s``."""
        if not self.alive:
            self.t_s = max(self.t_s, t_s)
            return
        max_dt = self.cfg.physics_dt_s
        streams_from_s = self.t_boot_s + self.cfg.boot_delay_s - _EPS_S
        physics, logic, streams = self._physics, self._logic, self._run_streams
        while self.t_s < t_s - 1e-9:
            dt = t_s - self.t_s
            if dt > max_dt:
                dt = max_dt
            self.t_s += dt
            physics(dt)
            logic()
            if not self.alive:
                return
            if self.t_s >= streams_from_s:
                streams()

    def _physics(self, dt: float) -> None:
        cfg = self.cfg
        cd = 0.0
        if not self.armed:
            self._unpowered(dt)
        else:
            cn, ce, cd = self._commanded_velocity()
            # horizontal: speed limit, first-order lag, acceleration limit
            sh = math.hypot(cn, ce)
            if sh > cfg.speed_max_m_s:
                k = cfg.speed_max_m_s / sh
                cn *= k
                ce *= k
            cd = _clamp(cd, -cfg.climb_speed_m_s, cfg.descent_speed_m_s)
            if not self.landed and cfg.velocity_wobble > 0.0:
                # the airframe's own wobble in cruise (true motion): along the track, growing with the speed
                # above an onset
                s = math.hypot(self.vn, self.ve)
                amp = cfg.velocity_wobble * (s - cfg.velocity_wobble_onset_m_s)
                if amp > 0.0:
                    w = self.wobble.sample(self.t_s)[0] * amp / s
                    cn += w * self.vn
                    ce += w * self.ve
            if not self.landed and self.velocity_bias.sd > 0.0:
                # the velocity loop flies its estimate to the set-point: truly off by the estimate's error
                bn, be = self._velocity_bias_now()
                cn -= bn
                ce -= be
            if cfg.velocity_delay_s > 0.0:
                cn, ce = self._delayed(cn, ce)
            wr = self.wind_response
            un, ue = wr.un, wr.ue  # the wind's part of the velocity (0 in calm air)
            windy = not self.landed and self.wind.active
            if windy:
                wn, we = self.wind.step(dt, -self.pd)
                heading = self._drag_heading_rad()
                # the airspeed ceiling (the drag takes all the lean there is): no faster through the air
                cn, ce = wr.ceiling(cn, ce, wn, we, dt, heading)
            dvn, dve, dvd = self.response.step(cn, ce, cd, self.vn - un, self.ve - ue, self.vd, dt, un, ue)
            if windy:
                # the wind's drag, rejected by the velocity loop: its error rides on the response
                un2, ue2 = wr.step(wn, we, self.vn, self.ve, dt, heading)
                dvn += un2 - un
                dve += ue2 - ue
            self.an, self.ae, self.ad = dvn / dt, dve / dt, dvd / dt
            self.vn += dvn
            self.ve += dve
            self.vd += dvd
            if self.landed and cd >= -0.1:
                self.vn = self.ve = self.vd = 0.0
                self.an = self.ae = self.ad = 0.0
                self.response.reset()
                wr.reset()
                self._cmd_line.clear()
        self.pn += self.vn * dt
        self.pe += self.ve * dt
        self.pd += self.vd * dt
        climbing = self.armed and cd < -0.1
        self._climb_commanded = climbing
        if self.pd >= 0.0:
            self.pd = 0.0
            if self.vd > 0.0:
                self.vd = 0.0
            if not self.landed and not climbing:
                self.landed = True
                self._landed_since_s = self.t_s
                self.vn = self.ve = self.vd = 0.0
        elif self.landed and self.pd < -0.05:
            self.landed = False
            self.has_flown = True
        # yaw
        if self.yaw_target_rad is not None:
            err = _wrap_pi(self.yaw_target_rad - self.yaw_rad)
            step = math.radians(90.0) * dt
            self.yaw_rad = _wrap_pi(self.yaw_rad + _clamp(err, -step, step))
        elif self.yaw_rate_rad_s:
            self.yaw_rad = _wrap_pi(self.yaw_rad + self.yaw_rate_rad_s * dt)
        if self.armed:
            self.consumed_mah += cfg.hover_current_a * dt / 3.6

    def _drag_heading_rad(self) -> float:
        """The heading the airframe's drag acts in (in wind only; its drag is per body axis): the vehicle's
        yaw (PX4 holds it under OFFBOARD velocity set-points that leave it out)."""
        return self.yaw_rad

    def _unpowered(self, dt: float) -> None:
        """Disarmed: fall when in the air, else stand still; the wind's loop state is gone."""
        if self.pd < 0.0:  # unpowered in the air: fall
            self.vn *= 0.99
            self.ve *= 0.99
            self.vd += G_M_S2 * dt
        else:
            self.vn = self.ve = self.vd = 0.0
        wr = self.wind_response
        if wr.un or wr.ue or wr.zn or wr.ze:
            wr.reset()

    def _delayed(self, cn: float, ce: float) -> tuple[float, float]:
        """The dead time of the inner loops: the velocity loop acts on the set-point of ``velocity_delay_s`` ago."""
        line = self._cmd_line
        line.append((self.t_s, cn, ce))
        cut = self.t_s - self.cfg.velocity_delay_s + 1e-9
        while len(line) > 1 and line[1][0] <= cut:
            line.popleft()
        _, cn, ce = line[0]
        return cn, ce

    def _hold_velocity(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        k = self.cfg.position_gain_1_s
        return ((n - self.pn) * k, (e - self.pe) * k, (d - self.pd) * k)

    def _commanded_velocity(self) -> tuple[float, float, float]:
        """Velocity set-point of the current controller state ``self._ctl``."""
        c = self._ctl
        kind = c[0]
        if kind == "vel":
            _, vn, ve, vd, an, ae, ad, t0 = c
            if an or ae or ad:
                dt = self.t_s - t0
                return (vn + an * dt, ve + ae * dt, vd + ad * dt)
            return (vn, ve, vd)
        if kind == "hold":
            return self._hold_velocity(c[1], c[2], c[3])
        if kind == "posvel":
            _, n, e, d, vn, ve, vd, t0 = c
            dt = self.t_s - t0
            hn, he, hd = self._hold_velocity(n + vn * dt, e + ve * dt, d + vd * dt)
            return (vn + hn, ve + he, vd + hd)
        if kind == "takeoff":
            hn, he, hd = self._hold_velocity(c[1], c[2], c[3])
            return (hn, he, min(hd, -0.3) if self.pd > c[3] + 0.3 else hd)
        if kind == "land":
            hn, he, _ = self._hold_velocity(c[1], c[2], 0.0)
            height = -self.pd
            vdown = self.cfg.descent_speed_m_s if height > self.cfg.land_slow_alt_m else self.cfg.land_speed_m_s
            return (hn, he, vdown)
        if kind == "rtl":
            _, phase, alt_d = c
            if phase == "climb":
                return (0.0, 0.0, (alt_d - self.pd) * self.cfg.position_gain_1_s - 0.3)
            if phase == "return":
                return self._hold_velocity(0.0, 0.0, alt_d)
        if kind == "brake":
            return (0.0, 0.0, 0.0)
        return (0.0, 0.0, 0.0)

    def _logic(self) -> None:
        """Per-step state machines common to both personalities."""
        if not self.ready_seen and self.ready:
            self.ready_seen = True
            self.on_ready()
        c = self._ctl
        kind = c[0]
        if kind == "idle" or kind == "vel" or kind == "hold":
            pass
        elif kind == "takeoff":
            if self.pd <= c[3] + 0.1:
                self.on_takeoff_complete()
        elif kind == "rtl":
            _, phase, alt_d = c
            if phase == "climb" and self.pd <= alt_d + 0.2:
                self._ctl = ("rtl", "return", alt_d)
            elif phase == "return" and math.hypot(self.pn, self.pe) < 0.5:
                self._ctl = ("land", 0.0, 0.0)
        elif kind == "brake" and self.armed and math.hypot(self.vn, self.ve) < 0.05:
            self._ctl = ("hold", self.pn, self.pe, self.pd)
        # auto-disarm on the ground (not while a climb is commanded: throttle is up)
        if self.armed and self.landed and not self._climb_commanded:
            if self.has_flown and self._touchdown_disarms(kind):
                if self.t_s - self._landed_since_s >= self.cfg.land_disarm_delay_s - _EPS_S:
                    self.disarm("landed")
            elif self.t_s - max(self._landed_since_s, self._armed_at_s) >= self.cfg.disarm_delay_s - _EPS_S:
                self.disarm("auto disarm")
        if self._glitch_reset_at_s is not None and self.t_s >= self._glitch_reset_at_s - _EPS_S:
            self._ekf_reset_to_gps()
        if self._pending_reboot_s is not None and self.t_s >= self._pending_reboot_s:
            self._pending_reboot_s = None
            self.boot(self.t_s)

    ready_seen = False

    def _touchdown_disarms(self, kind: str) -> bool:
        """Whether a touchdown after flight disarms after ``land_disarm_delay_s`` (else ``disarm_delay_s``)."""
        return kind == "land"

    def on_ready(self) -> None:
        """Called once when the estimator becomes ready."""

    def on_takeoff_complete(self) -> None:
        """Called when a takeoff climb reaches its altitude."""
        c = self._ctl
        self._ctl = ("hold", c[1], c[2], c[3])

    def arm(self) -> None:
        """Arm the motors (no checks)."""
        self.armed = True
        self._armed_at_s = self.t_s
        self._landed_since_s = self.t_s
        self.has_flown = not self.landed

    def disarm(self, reason: str = "") -> None:
        """Disarm the motors."""
        self.armed = False
        self._ctl = ("idle",)
        self.has_flown = False

    def reseed(self, seed: int) -> None:
        """Restart the noise generator (GPS and velocity noise) from ``seed``."""
        self.seed = int(seed)
        self.rng = random.Random(self.seed * 1000003 + self.index)
        cfg = self.cfg
        self.position_noise = GaussMarkov3(self.rng, cfg.gps_noise_m, cfg.gps_noise_tau_s, sd_d_factor=1.5)
        self.velocity_noise = GaussMarkov3(self.rng, cfg.velocity_noise_m_s, cfg.velocity_noise_tau_s)
        # relative_alt's own error (PX4 SIH's steps), its own generator: the other draws stay as they were
        self.altitude_noise = AltitudeNoise(random.Random(self.seed * 1000003 + self.index + 0xA17),
                                            cfg.altitude_noise_m, cfg.altitude_noise_tau_s, cfg.altitude_noise_step_m)
        # its own generator: the telemetry noise draws the same numbers with or without it
        self.wobble = GaussMarkov3(random.Random(self.seed * 1000003 + self.index + 0x5EED5), 1.0,
                                   cfg.velocity_wobble_tau_s)  # unit sd: scaled by the speed where flown
        # a Gauss-Markov process smoothed once more over BIAS_SMOOTH_S (an estimator's error is no rougher than
        # what it filters), its input scaled so that the sd is velocity_bias_m_s
        tau, sm = cfg.velocity_bias_tau_s, BIAS_SMOOTH_S
        gain = math.sqrt((tau + sm) / tau) if tau > 0.0 else 1.0
        self.velocity_bias = GaussMarkov3(random.Random(self.seed * 1000003 + self.index + 0xB1A5),
                                          cfg.velocity_bias_m_s * gain, tau, sd_d_factor=0.0)
        self._bias_gain = gain
        self._bias_lp: tuple[float, float, float] | None = None  # (t, n, e) of the smoothed bias
        wind_rng = random.Random(self.seed * 1000003 + self.index + 0x3111D)
        if getattr(self, "wind", None) is None:
            self.wind = Wind(cfg, wind_rng)
        else:  # the weather goes on (through a reboot, or a Monte Carlo's branch): only the gusts are redrawn
            self.wind.reseed(wind_rng)

    def _velocity_bias_now(self) -> tuple[float, float]:
        """The velocity estimate's error (n, e) now (velocity_bias_m_s): the same at one instant for the
        telemetry and for the loop that flies the estimate."""
        xn, xe, _ = self.velocity_bias.sample(self.t_s)
        lp = self._bias_lp
        if lp is None:  # from the stationary distribution
            self._bias_lp = (self.t_s, xn / self._bias_gain, xe / self._bias_gain)
        elif self.t_s > lp[0]:
            f = 1.0 - math.exp(-(self.t_s - lp[0]) / BIAS_SMOOTH_S)
            self._bias_lp = (self.t_s, lp[1] + f * (xn - lp[1]), lp[2] + f * (xe - lp[2]))
        return self._bias_lp[1], self._bias_lp[2]

    # ------------------------------------------------------------ messages
    def _noisy_position(self, offset: tuple[float, float, float] | None = None) -> tuple[float, float, float]:
        """Reported position: the truth plus the EKF's offset (default) or another one, plus noise."""
        on, oe, od = self.ekf_offset_ned_m if offset is None else offset
        if self.position_noise.sd > 0.0:
            xn, xe, xd = self.position_noise.sample(self.t_s)
            return (self.pn + on + xn, self.pe + oe + xe, self.pd + od + xd)
        return (self.pn + on, self.pe + oe, self.pd + od)

    # ------------------------------------------------------------ GPS jumps
    @property
    def gps_glitching(self) -> bool:
        """True while the estimator rejects a GPS fix that jumped (EKF_GPS_GLITCHING)."""
        return self._glitch_reset_at_s is not None

    def gps_jump(self, offset_ned_m: tuple[float, float, float], reset_after_s: float | None = None) -> None:
        """Failure injection: the GPS fix jumps by ``offset_ned_m`` (and stays there).

        Like ArduPilot's EKF3 the estimator first rejects the jumped fix: its
        output (GLOBAL_POSITION_INT, LOCAL_POSITION_NED) stays continuous,
        EKF_STATUS_REPORT sets EKF_GPS_GLITCHING with a large position
        variance and the autopilot says "GPS Glitch or Compass error". After
        ``reset_after_s`` (default ``gps_glitch_reset_s``) it resets its
        position to the GPS: the reported position steps by the offset and it
        says "Glitch cleared". ``reset_after_s = 0`` resets at once (the step
        appears in the next GLOBAL_POSITION_INT). A second jump that brings
        the fix back to the estimate before the reset clears the glitch
        without a step. Only the reported position moves; the vehicle does not.
        """
        dn, de, dd = (float(x) for x in offset_ned_m)
        if not all(math.isfinite(x) for x in (dn, de, dd)):
            raise ValueError(f"offset_ned_m: expected three finite numbers, got {offset_ned_m!r}")
        wait = self.cfg.gps_glitch_reset_s if reset_after_s is None else float(reset_after_s)
        if not (math.isfinite(wait) and wait >= 0.0):
            raise ValueError(f"reset_after_s: expected a number >= 0, got {reset_after_s!r}")
        g = self.gps_offset_ned_m
        self.gps_offset_ned_m = (g[0] + dn, g[1] + de, g[2] + dd)
        self.counters["gps_jumps"] += 1
        if math.dist(self.gps_offset_ned_m, self.ekf_offset_ned_m) < 1e-6:
            if self.gps_glitching:  # the fix came back to the estimate
                self._glitch_reset_at_s = None
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Glitch cleared")
            return
        if wait == 0.0:
            self._ekf_reset_to_gps()
            return
        if not self.gps_glitching:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "GPS Glitch or Compass error")
        self._glitch_reset_at_s = self.t_s + wait

    def _ekf_reset_to_gps(self) -> None:
        was = self.gps_glitching
        self._glitch_reset_at_s = None
        self.ekf_offset_ned_m = self.gps_offset_ned_m
        self.counters["ekf_position_resets"] += 1
        if was:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Glitch cleared")

    def _noisy_velocity(self) -> tuple[float, float, float]:
        vn, ve, vd = self.vn, self.ve, self.vd
        if self.velocity_noise.sd > 0.0:
            xn, xe, xd = self.velocity_noise.sample(self.t_s)
            vn, ve, vd = vn + xn, ve + xe, vd + xd
        if self.velocity_bias.sd > 0.0 and not self.landed:  # the estimate's drift from its position track
            bn, be = self._velocity_bias_now()
            vn, ve = vn + bn, ve + be
        return (vn, ve, vd)

    def system_status(self) -> int:
        """MAV_STATE of the vehicle."""
        if self._failsafe and self.armed:
            return M.MAV_STATE_CRITICAL
        if not self.ready_seen:
            return M.MAV_STATE_UNINIT if self.personality == "ardupilot" else M.MAV_STATE_STANDBY
        return M.MAV_STATE_ACTIVE if self.armed and not self.landed else M.MAV_STATE_STANDBY

    def _msg_heartbeat(self) -> Any:
        base_mode, custom_mode = self.heartbeat_modes()
        if self.armed:
            base_mode |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return self.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, self.autopilot_type, base_mode,
                                         custom_mode, self.system_status(), 3)

    def heartbeat_modes(self) -> tuple[int, int]:  # pragma: no cover - overridden
        """Return ``(base_mode, custom_mode)`` for HEARTBEAT (armed flag added by the caller)."""
        raise NotImplementedError

    def _battery(self) -> tuple[int, int, int]:
        remaining = max(0.0, 1.0 - self.consumed_mah / self.cfg.battery_capacity_mah)
        voltage_mv = int(12600 - 2100 * (1.0 - remaining)) - (300 if self.armed else 0)
        current_ca = int(self.cfg.hover_current_a * 100) if self.armed else 50
        return voltage_mv, current_ca, int(round(remaining * 100))

    def _msg_sys_status(self) -> Any:
        # like ArduPilot's GCS_Common: fence not present/enabled, but "not failed" sets its health bit
        health = _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK | M.MAV_SYS_STATUS_GEOFENCE
        if not self.ready:
            health &= ~_NOT_READY_BAD
        v, c, r = self._battery()
        return self.mav.sys_status_encode(_SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK,
                                          _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK, health,
                                          200, v, c, r, 0, 0, 0, 0, 0, 0)

    def _msg_system_time(self) -> Any:
        return self.mav.system_time_encode(int((self.clock.unix_epoch_s + self.t_s) * 1e6), self.time_boot_ms)

    def _msg_gps_raw_int(self) -> Any:
        t_us = int((self.t_s - self.t_boot_s) * 1e6)
        if not self.ready:
            return self.mav.gps_raw_int_encode(t_us, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 9999, 9999, 0, 65535, 0)
        n, e, d = self._noisy_position(self.gps_offset_ned_m)
        lat, lon, alt = self.home.to_geodetic(n, e, d)
        vn, ve, _ = self._noisy_velocity()
        gs = math.hypot(vn, ve)
        cog = int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) if gs > 0.2 else 65535
        return self.mav.gps_raw_int_encode(t_us, M.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                           int(round(alt * 1000)), 70, 110, int(gs * 100), cog, 12)

    def _msg_attitude(self) -> Any:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_fwd = self.an * c + self.ae * s
        a_right = -self.an * s + self.ae * c
        return self.mav.attitude_encode(self.time_boot_ms, math.atan2(a_right, G_M_S2), -math.atan2(a_fwd, G_M_S2),
                                        self.yaw_rad, 0.0, 0.0, self.yaw_rate_rad_s)

    def _msg_local_position_ned(self) -> Any:
        if not self.ready:
            return None
        n, e, d = self._noisy_position()
        vn, ve, vd = self._noisy_velocity()
        return self.mav.local_position_ned_encode(self.time_boot_ms, n, e, d, vn, ve, vd)

    def _msg_global_position_int(self) -> Any:
        hdg = int(math.degrees(self.yaw_rad) % 360.0 * 100)
        cfg = self.cfg
        since_boot_s = self.t_s - self.t_boot_s
        if since_boot_s < self._ready_delay_s - _EPS_S:
            return self.global_position_not_ready(hdg)
        if cfg.gps_noise_m > 0.0 or cfg.velocity_noise_m_s > 0.0 or cfg.velocity_bias_m_s > 0.0:
            n, e, d = self._noisy_position()
            vn, ve, vd = self._noisy_velocity()
        else:
            on, oe, od = self.ekf_offset_ned_m
            n, e, d, vn, ve, vd = self.pn + on, self.pe + oe, self.pd + od, self.vn, self.ve, self.vd
        lat, lon, alt = self.home.to_geodetic(n, e, d)
        rel = alt - self.home.alt_m
        if self.altitude_noise.sd > 0.0:  # relative_alt's own steps (PX4 SIH's): not alt, local z nor vz
            rel += self.altitude_noise.sample(self.t_s)
        return self.mav.global_position_int_encode(int(since_boot_s * 1000.0) & 0xFFFFFFFF, round(lat * 1e7),
                                                   round(lon * 1e7), round(alt * 1000), round(rel * 1000),
                                                   round(vn * 100), round(ve * 100), round(vd * 100), hdg)

    def global_position_not_ready(self, hdg: int) -> Any:
        """GLOBAL_POSITION_INT before the estimator has a position (None = not sent)."""
        return None

    def _msg_vfr_hud(self) -> Any:
        gs = math.hypot(self.vn, self.ve)
        throttle = 0 if not self.armed else (15 if self.landed else 50)
        return self.mav.vfr_hud_encode(gs, gs, int(math.degrees(self.yaw_rad) % 360.0), throttle,
                                       self.home.alt_m - self.pd, -self.vd)

    def _msg_battery_status(self) -> Any:
        v, c, r = self._battery()
        cells = [v] + [65535] * 9
        return self.mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, cells,
                                              c, int(self.consumed_mah), -1, r)

    def _msg_home_position(self) -> Any:
        if not self.ready:
            return None
        h = self.home
        return self.mav.home_position_encode(int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)),
                                             int(round(h.alt_m * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                             0.0, 0.0, 0.0, int((self.t_s - self.t_boot_s) * 1e6))

    def landed_state(self) -> int:
        """MAV_LANDED_STATE for EXTENDED_SYS_STATE."""
        if self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        kind = self._ctl[0]
        if kind == "takeoff":
            return M.MAV_LANDED_STATE_TAKEOFF
        if kind == "land":
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _msg_extended_sys_state(self) -> Any:
        return self.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())

    def _msg_ekf_status_report(self) -> Any:
        if self.ready:
            flags = (M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_VELOCITY_VERT | M.EKF_POS_HORIZ_REL
                     | M.EKF_POS_HORIZ_ABS | M.EKF_POS_VERT_ABS | M.EKF_PRED_POS_HORIZ_REL | M.EKF_PRED_POS_HORIZ_ABS)
            if self.gps_glitching:  # GPS rejected: the position innovations fail (variance ratio > 1)
                return self.mav.ekf_status_report_encode(flags | M.EKF_GPS_GLITCHING, 0.3, 1.5, 0.1, 0.01, 0.0)
            return self.mav.ekf_status_report_encode(flags, 0.02, 0.02, 0.02, 0.01, 0.0)
        flags = M.EKF_ATTITUDE | M.EKF_VELOCITY_VERT | M.EKF_POS_VERT_ABS | M.EKF_CONST_POS_MODE
        return self.mav.ekf_status_report_encode(flags, 0.5, 1.0, 0.1, 0.05, 0.0)

    def _msg_autopilot_version(self) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    # ------------------------------------------------------------ handlers
    def _ack(self, m: Any, command: int, result: int) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _h_command_long(self, m: Any) -> None:
        params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(m, m.command, params, None)

    def _h_command_int(self, m: Any) -> None:
        params = (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z)
        self._command(m, m.command, params, m.frame)

    def _command(self, m: Any, command: int, p: tuple, frame: int | None) -> None:
        self.counters["commands"] += 1
        handler = self._commands.get(command)
        if handler is None:
            result = M.MAV_RESULT_UNSUPPORTED
            after = None
        else:
            out = handler(self, p, frame, m)
            result, after = out if isinstance(out, tuple) else (out, None)
        self._ack(m, command, result)
        if after is not None:
            after()

    def _cmd_request_message(self, p: tuple, frame: Any, m: Any) -> Any:
        msgid = _ival(p[0])
        gen = self._generators.get(msgid)
        if gen is None:
            return M.MAV_RESULT_UNSUPPORTED
        msg = gen()
        if msg is None:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        return M.MAV_RESULT_ACCEPTED, lambda: self.send(msg)

    def _cmd_autopilot_capabilities(self, p: tuple, frame: Any, m: Any) -> Any:
        return M.MAV_RESULT_ACCEPTED, lambda: self.send(self._msg_autopilot_version())

    def _cmd_get_home(self, p: tuple, frame: Any, m: Any) -> Any:
        msg = self._msg_home_position()
        if msg is None:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        return M.MAV_RESULT_ACCEPTED, lambda: self.send(msg)

    def _cmd_set_message_interval(self, p: tuple, frame: Any, m: Any) -> Any:
        msgid, interval_us = _ival(p[0]), p[1]
        if not math.isfinite(interval_us):
            return M.MAV_RESULT_DENIED
        if msgid not in self._generators or msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return M.MAV_RESULT_FAILED
        if interval_us < 0:
            self._set_interval(msgid, 0.0)
        elif interval_us == 0:
            name = _NAME_BY_ID[msgid]
            hz = {"HEARTBEAT": 1.0, **self.default_rates_hz(), **self.cfg.telemetry_rates_hz}.get(name, 0.0)
            self._set_interval(msgid, 1.0 / hz if hz > 0 else 0.0)
        else:
            self._set_interval(msgid, max(interval_us * 1e-6, 0.001))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, p: tuple, frame: Any, m: Any) -> Any:
        msgid = _ival(p[0])
        if msgid not in self._generators:
            return M.MAV_RESULT_FAILED
        iv = self._stream_interval_s.get(msgid, 0.0)
        us = int(round(iv * 1e6)) if iv > 0 else -1
        return M.MAV_RESULT_ACCEPTED, lambda: self.send(self.mav.message_interval_encode(msgid, us))

    def _cmd_reboot(self, p: tuple, frame: Any, m: Any) -> Any:
        if _ival(p[0]) not in (1, 3):
            return M.MAV_RESULT_UNSUPPORTED
        if self.armed:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self._pending_reboot_s = self.t_s + 0.2
        return M.MAV_RESULT_ACCEPTED

    def _h_request_data_stream(self, m: Any) -> None:
        self.counters["ignored_msgs"] += 1

    def _h_timesync(self, m: Any) -> None:
        if m.tc1 == 0:
            now_ns = int((self.t_s - self.t_boot_s) * 1e9)
            self.send(self.mav.timesync_encode(now_ns, m.ts1))

    def _h_ping(self, m: Any) -> None:
        if m.target_system == 0:
            self.send(self.mav.ping_encode(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))

    # params
    def _send_param(self, name: str) -> None:
        p = self._params[name]
        self.send(self.mav.param_value_encode(name.encode("ascii"), self._encode_param_value(p), p.ptype,
                                              len(self._param_order), self._param_order.index(name)))

    def _h_param_request_list(self, m: Any) -> None:
        for name in self._param_order:
            self._send_param(name)

    def _h_param_request_read(self, m: Any) -> None:
        if m.param_index >= 0:
            if m.param_index < len(self._param_order):
                self._send_param(self._param_order[m.param_index])
            else:
                self.counters["param_unknown"] += 1
            return
        name = _param_name(m.param_id)
        if name in self._params:
            self._send_param(name)
        else:
            self.counters["param_unknown"] += 1

    def _h_param_set(self, m: Any) -> None:
        name = _param_name(m.param_id)
        p = self._params.get(name)
        if p is None:
            self.counters["param_unknown"] += 1
            self.statustext(M.MAV_SEVERITY_WARNING, f"Unknown parameter {name}")
            return
        v = self._decode_param_value(p, m.param_value)
        if math.isfinite(v) and p.lo <= v <= p.hi:
            p.set(v)
        else:
            self.counters["param_rejected"] += 1
            self.statustext(M.MAV_SEVERITY_WARNING, f"Param {name} out of range")
        self._send_param(name)

    # missions
    def _mission_items(self, mission_type: int) -> list:
        return self._missions.setdefault(mission_type, [])

    def _h_mission_request_list(self, m: Any) -> None:
        mt = getattr(m, "mission_type", 0)
        self.counters["mission_downloads"] += 1
        self.send(self.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(),
                                                len(self._mission_items(mt)), mt))

    def _send_mission_item(self, m: Any, as_int: bool) -> None:
        mt = getattr(m, "mission_type", 0)
        items = self._mission_items(mt)
        if not 0 <= m.seq < len(items):
            self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(),
                                                  M.MAV_MISSION_INVALID_SEQUENCE, mt))
            return
        it = items[m.seq]
        if as_int:
            self.send(self.mav.mission_item_int_encode(m.get_srcSystem(), m.get_srcComponent(), m.seq, it["frame"],
                                                       it["command"], 0, 1, *it["params"], it["x"], it["y"], it["z"], mt))
        else:
            self.send(self.mav.mission_item_encode(m.get_srcSystem(), m.get_srcComponent(), m.seq, it["frame"],
                                                   it["command"], 0, 1, *it["params"], it["x"] * 1e-7, it["y"] * 1e-7,
                                                   it["z"], mt))

    def _h_mission_request_int(self, m: Any) -> None:
        self._send_mission_item(m, True)

    def _h_mission_request(self, m: Any) -> None:
        self._send_mission_item(m, False)

    def _h_mission_clear_all(self, m: Any) -> None:
        mt = getattr(m, "mission_type", 0)
        if mt == M.MAV_MISSION_TYPE_ALL:
            for k in list(self._missions):
                self._missions[k] = self._empty_mission(k)
        else:
            self._missions[mt] = self._empty_mission(mt)
        self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), M.MAV_MISSION_ACCEPTED, mt))

    def _empty_mission(self, mission_type: int) -> list:
        return []

    def _h_mission_count(self, m: Any) -> None:
        mt = getattr(m, "mission_type", 0)
        if m.count == 0:
            self._missions[mt] = self._empty_mission(mt)
            self._upload = None
            self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), M.MAV_MISSION_ACCEPTED, mt))
            return
        if m.count > 700:
            self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), M.MAV_MISSION_NO_SPACE, mt))
            return
        self._upload = {"type": mt, "count": m.count, "items": [], "src": (m.get_srcSystem(), m.get_srcComponent())}
        self.send(self.mav.mission_request_int_encode(m.get_srcSystem(), m.get_srcComponent(), 0, mt))

    def _h_mission_item_int(self, m: Any, as_int: bool = True) -> None:
        up = self._upload
        mt = getattr(m, "mission_type", 0)
        if up is None or mt != up["type"]:
            self.counters["mission_unexpected"] += 1
            return
        if m.seq != len(up["items"]):
            # re-request the one we want (client resend or out of order)
            self.send(self.mav.mission_request_int_encode(m.get_srcSystem(), m.get_srcComponent(), len(up["items"]), mt))
            return
        x, y = (m.x, m.y) if as_int else (int(round(m.x * 1e7)), int(round(m.y * 1e7)))
        up["items"].append({"frame": m.frame, "command": m.command, "params": (m.param1, m.param2, m.param3, m.param4),
                            "x": x, "y": y, "z": m.z})
        if len(up["items"]) == up["count"]:
            self._missions[mt] = up["items"]
            self._upload = None
            self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), M.MAV_MISSION_ACCEPTED, mt))
        else:
            self.send(self.mav.mission_request_int_encode(m.get_srcSystem(), m.get_srcComponent(), len(up["items"]), mt))

    def _h_mission_item(self, m: Any) -> None:
        self._h_mission_item_int(m, as_int=False)

    def _h_mission_ack(self, m: Any) -> None:
        pass

    # set-points
    def _h_set_position_target_local_ned(self, m: Any) -> None:
        self._setpoint(m.coordinate_frame, m.type_mask, (m.x, m.y, m.z), (m.vx, m.vy, m.vz),
                       (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate)

    def _h_set_position_target_global_int(self, m: Any) -> None:
        frame = m.coordinate_frame
        mask = m.type_mask
        pos = None
        if (mask & _POS_IGNORE) == 0:
            if frame in (M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL):
                alt = m.alt
            elif frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                           M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT):
                alt = self.home.alt_m + m.alt
            else:
                self.counters["bad_frame"] += 1
                return
            pos = self.home.to_ned(m.lat_int * 1e-7, m.lon_int * 1e-7, alt)
        elif frame not in (M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
                           M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            self.counters["bad_frame"] += 1
            return
        self._setpoint(M.MAV_FRAME_LOCAL_NED, mask, pos or (0.0, 0.0, 0.0), (m.vx, m.vy, m.vz),
                       (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate)

    def _setpoint(self, frame: int, mask: int, pos: tuple, vel: tuple, acc: tuple, yaw: float, yaw_rate: float) -> None:
        use_pos = (mask & _POS_IGNORE) == 0
        use_vel = (mask & _VEL_IGNORE) == 0
        use_acc = (mask & _ACC_IGNORE) == 0
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                         M.MAV_FRAME_BODY_OFFSET_NED):
            self.counters["bad_frame"] += 1
            return
        if not (use_pos or use_vel or use_acc):
            self.counters["setpoint_ignored"] += 1
            return
        if not all(math.isfinite(x) for x in (pos if use_pos else ()) + (vel if use_vel else ()) + (acc if use_acc else ())):
            self.counters["setpoint_ignored"] += 1
            return
        px, py, pz = pos
        vx, vy, vz = vel if use_vel else (0.0, 0.0, 0.0)
        ax, ay, az = acc if use_acc else (0.0, 0.0, 0.0)
        if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            px, py = px * c - py * s, px * s + py * c
            vx, vy = vx * c - vy * s, vx * s + vy * c
            ax, ay = ax * c - ay * s, ax * s + ay * c
        if use_pos and frame != M.MAV_FRAME_LOCAL_NED:
            px, py, pz = px + self.pn, py + self.pe, pz + self.pd
        yaw_t = None if (mask & _YAW_IGNORE) or not math.isfinite(yaw) else float(yaw)
        yaw_r = None if (mask & _YAW_RATE_IGNORE) or not math.isfinite(yaw_rate) else float(yaw_rate)
        self.counters["setpoints"] += 1
        self.on_setpoint(use_pos, use_vel, use_acc, (px, py, pz), (vx, vy, vz), (ax, ay, az), yaw_t, yaw_r)

    def _apply_setpoint(self, use_pos: bool, use_vel: bool, use_acc: bool, pos: tuple, vel: tuple, acc: tuple,
                        yaw_t: float | None, yaw_r: float | None) -> None:
        if use_pos and use_vel:
            self._ctl = ("posvel", *pos, *vel, self.t_s)
        elif use_pos:
            self._ctl = ("hold", *pos)
        elif use_vel:
            self._ctl = ("vel", *vel, *acc, self.t_s)
        else:
            # acceleration only: integrate from the current velocity
            self._ctl = ("vel", self.vn, self.ve, self.vd, *acc, self.t_s)
        if yaw_t is not None:
            self.yaw_target_rad = _wrap_pi(yaw_t)
            self.yaw_rate_rad_s = 0.0
        elif yaw_r is not None:
            self.yaw_target_rad = None
            self.yaw_rate_rad_s = yaw_r

    def on_setpoint(self, *args: Any) -> None:  # pragma: no cover - overridden
        """Act on a decoded SET_POSITION_TARGET_* (already converted to local NED)."""
        raise NotImplementedError

    _handlers: dict[str, Callable[["MockVehicle", Any], None]] = {}
    _commands: dict[int, Callable[..., Any]] = {}


def _param_name(pid: Any) -> str:
    if isinstance(pid, (bytes, bytearray)):
        pid = pid.decode("ascii", "replace")
    return str(pid).split("\x00", 1)[0].strip()


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    # Like ArduPilot: only RADIO_STATUS may arrive unsigned on a signed link.
    return msg_id in (M.MAVLINK_MSG_ID_RADIO_STATUS,)


MockVehicle._handlers = {
    "COMMAND_LONG": MockVehicle._h_command_long,
    "COMMAND_INT": MockVehicle._h_command_int,
    "REQUEST_DATA_STREAM": MockVehicle._h_request_data_stream,
    "TIMESYNC": MockVehicle._h_timesync,
    "PING": MockVehicle._h_ping,
    "PARAM_REQUEST_LIST": MockVehicle._h_param_request_list,
    "PARAM_REQUEST_READ": MockVehicle._h_param_request_read,
    "PARAM_SET": MockVehicle._h_param_set,
    "MISSION_REQUEST_LIST": MockVehicle._h_mission_request_list,
    "MISSION_REQUEST_INT": MockVehicle._h_mission_request_int,
    "MISSION_REQUEST": MockVehicle._h_mission_request,
    "MISSION_CLEAR_ALL": MockVehicle._h_mission_clear_all,
    "MISSION_COUNT": MockVehicle._h_mission_count,
    "MISSION_ITEM_INT": MockVehicle._h_mission_item_int,
    "MISSION_ITEM": MockVehicle._h_mission_item,
    "MISSION_ACK": MockVehicle._h_mission_ack,
    "SET_POSITION_TARGET_LOCAL_NED": MockVehicle._h_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": MockVehicle._h_set_position_target_global_int,
}
MockVehicle._commands = {
    M.MAV_CMD_REQUEST_MESSAGE: MockVehicle._cmd_request_message,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MockVehicle._cmd_autopilot_capabilities,
    M.MAV_CMD_GET_HOME_POSITION: MockVehicle._cmd_get_home,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: MockVehicle._cmd_set_message_interval,
    M.MAV_CMD_GET_MESSAGE_INTERVAL: MockVehicle._cmd_get_message_interval,
    M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: MockVehicle._cmd_reboot,
}


def _latlon_from_params(p: tuple, frame: Any) -> tuple[float, float]:
    if frame is None:  # COMMAND_LONG: degrees as float
        return float(p[4]), float(p[5])
    return p[4] * 1e-7, p[5] * 1e-7
