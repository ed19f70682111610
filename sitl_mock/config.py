"""Configuration of the mock vehicles (:class:`MockConfig`) and its loader."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["MockConfig", "ConfigError", "load_config"]


#: fields whose default (None) is the personality's calibrated value (or, with ``ideal``, the ideal one)
RESPONSE_FIELDS = ("velocity_tau_s", "velocity_tau_z_s", "accel_max_m_s2", "accel_max_z_m_s2", "climb_speed_m_s",
                   "xy_fast_gain", "xy_creep_tau_s", "gps_noise_m", "gps_noise_tau_s", "velocity_noise_m_s",
                   "velocity_noise_tau_s", "velocity_wobble", "velocity_wobble_tau_s",
                   "velocity_delay_s", "velocity_bias_m_s", "velocity_bias_tau_s", "velocity_wobble_onset_m_s",
                   "xy_catchup_p_1_s", "xy_catchup_i_1_s2", "wind_drag_linear_1_s", "wind_drag_quadratic_1_m",
                   "wind_reject_p_1_s", "wind_reject_i_1_s2", "wind_reject_lag_s", "tilt_max_deg",
                   "wind_reject_d_s", "gps_glitch_reset_s", "altitude_noise_m", "altitude_noise_tau_s",
                   "altitude_noise_step_m")

#: response fields a personality (or the ideal vehicle) may leave out of its calibrated values: then these
OPTIONAL_RESPONSE = {"wind_reject_d_s": 0.0, "altitude_noise_m": 0.0, "altitude_noise_tau_s": 0.0,
                     "altitude_noise_step_m": 0.0}


class ConfigError(ValueError):
    """A configuration value or file is invalid (message is one clear line)."""


@dataclass
class MockConfig:
    """Behaviour of every mock vehicle in a fleet.

    All quantities are SI; names carry units.  Defaults reproduce what was
    measured on ArduCopter SITL / PX4 SIH on this project's machine (the
    response and noise fields per personality, fitted to the step responses
    of ``tests/data``), except
    ``ekf_ready_delay_s`` which defaults small for tests (real ArduCopter
    SITL: about 43 s).

    Parameters
    ----------
    velocity_tau_s : float or None
        Time constant of the first-order lag from commanded to actual
        horizontal velocity.  ``None`` (the default, like every response and
        noise field below): the personality's calibrated value
        (:data:`sitl_mock.ardupilot.CALIBRATED`, :data:`sitl_mock.px4.CALIBRATED`),
        or with ``ideal`` the ideal vehicle's (:data:`sitl_mock.dynamics.IDEAL`).
    velocity_tau_z_s : float or None
        The same for vertical velocity.
    accel_max_m_s2 : float or None
        Horizontal acceleration limit.
    accel_max_z_m_s2 : float or None
        Vertical acceleration limit.
    climb_speed_m_s : float or None
        Vertical speed limit up (WPNAV_SPEED_UP / MPC_Z_VEL_MAX_UP).
    xy_fast_gain : float or None
        Fraction of a horizontal velocity set-point the fast loop delivers
        (1: all of it, and no integrator).  Otherwise a slow integrator with
        time constant ``xy_creep_tau_s`` makes up the difference: below 1,
        PX4 SIH's steady-state shortfall and slow stop (it holds 4.4 of 5 m/s
        after 10 s and takes > 8 s to stop).  With the catch-up below, the
        fraction of the shaped target flown at once (ArduCopter: 0.86).
    xy_creep_tau_s : float or None
        Time constant of that integrator.
    xy_catchup_p_1_s, xy_catchup_i_1_s2 : float or None
        Instead of the integrator (when either is > 0): the rate-limited lag shapes a target velocity, and
        the vehicle flies ``xy_fast_gain`` of it plus these gains times its position error against the
        target's track (m/s per m) and that error's integral (m/s per m s): ArduCopter's position
        controller following its kinematic shaping, which falls behind in a step and catches up by
        overshooting (SITL: 5.14 m/s at 5 s of a 5 m/s step, 5.03 by 8 s, -0.09 m/s after the stop).
        0 (the default elsewhere): off.  See :mod:`sitl_mock.dynamics`.
    gps_noise_m, gps_noise_tau_s : float or None
        Standard deviation and correlation time of the noise on the reported
        position (first-order Gauss-Markov, seeded; vertical sd 1.5 times the
        horizontal; tau 0: white).
    velocity_noise_m_s, velocity_noise_tau_s : float or None
        The same for the reported velocity.
    altitude_noise_m, altitude_noise_tau_s, altitude_noise_step_m : float or None
        The reported altitude above home's own error (GLOBAL_POSITION_INT.relative_alt
        only; its alt, LOCAL_POSITION_NED, the GPS fix and the velocities keep
        theirs): stationary sd, correlation time, and the smallest of its
        excursions (:class:`sitl_mock.noise.AltitudeNoise`; step 0: a smooth
        Gauss-Markov error).  PX4 SIH's steps by 1.0-2.5 m for 0.1-0.5 s at a
        time, about once a second (the PX4 personality's values); ArduPilot and
        the ideal vehicle: 0, none.
    velocity_bias_m_s, velocity_bias_tau_s : float or None
        The velocity *estimate*'s slow error: a Gauss-Markov offset on the
        reported horizontal velocity only, not on the position (the EKF's
        velocity drifting from its own position track).  PX4 SIH: 0.1-0.3 m/s
        sd over 5-s windows, about 3 s correlated, in hover and cruise, while its
        positions agree with the GPS fixes; ArduCopter SITL: 0.01 m/s.
    velocity_wobble, velocity_wobble_tau_s, velocity_wobble_onset_m_s : float or None
        True motion, not telemetry: a Gauss-Markov disturbance on the speed the
        vehicle's loop tracks, along its horizontal velocity, with a standard
        deviation of ``velocity_wobble`` times the horizontal speed above
        ``velocity_wobble_onset_m_s`` (none below it).  PX4 SIH wobbles like
        this in cruise, along the track: at (5, 5) m/s (7.1 m/s, tilt 35°)
        0.14-0.31 m/s along and 0.06-0.08 across, while holding a 5 m/s step
        (4.4 m/s) it shows 0.025 along, the telemetry's noise alone
        (``tests/data/px4-cruise-leader.csv``, ``step-px4.csv``); ArduCopter
        SITL does not wobble.
    velocity_delay_s : float or None
        Dead time between a horizontal set-point and the velocity loop's first
        response (PX4 SIH: 0.22 s identified, its attitude loop; ArduCopter
        SITL: 0.29 ± 0.14 s identified, its position controller and EKF path).
    ideal : bool
        The ideal vehicle: every response and noise field left at ``None``
        takes the ideal value (a first-order lag of 0.6 s with a 1.6 m/s²
        limit, no shortfall, no noise).  For tests that need a vehicle kinder
        than the real ones, each saying why.
    speed_max_m_s : float
        Horizontal speed limit (WPNAV_SPEED / MPC_XY_VEL_MAX).
    descent_speed_m_s : float
        Vertical speed limit down (WPNAV_SPEED_DN, MPC_Z_VEL_MAX_DN).
    land_speed_m_s : float
        Final descent speed when landing (LAND_SPEED / MPC_LAND_SPEED).
    land_slow_alt_m : float
        Below this height the final ``land_speed_m_s`` applies (LAND_ALT_LOW).
    position_gain_1_s : float
        Proportional gain of the position loop (m/s per m of error); 0.5 with
        ``velocity_tau_s = 0.6`` gives a damping ratio of 0.9 (no visible overshoot).
    takeoff_alt_m : float
        Default takeoff height when a command gives none (PX4 MIS_TAKEOFF_ALT).
    rtl_alt_m : float
        Return altitude above home (RTL_ALT).
    boot_delay_s : float
        Seconds after (re)boot before the autopilot sends or hears anything
        (ArduCopter SITL: first HEARTBEAT about 1 s after start).
    ekf_ready_delay_s : float
        Seconds after boot until the estimator has a GPS position: before it,
        arming and position modes are refused and GPS_RAW_INT has no 3-D fix.
    guided_timeout_s : float
        ArduPilot GUID_TIMEOUT: velocity/acceleration targets older than this
        are dropped and the vehicle brakes to a stop.
    offboard_loss_timeout_s : float
        PX4 COM_OF_LOSS_T.
    offboard_loss_action : int
        PX4 COM_OBL_RC_ACT: 0 position (with no RC: descend and land), 1 altitude,
        2 manual (both like 0), 3 return, 4 land, 5 hold, 6 terminate, 7 disarm.
    offboard_min_rate_hz : float
        Set-point rate that counts as a live offboard stream (PX4: 2 Hz).
    disarm_delay_s : float
        Auto-disarm when armed on the ground without taking off (DISARM_DELAY,
        COM_DISARM_PRFLT).
    land_disarm_delay_s : float
        Disarm this long after touchdown (PX4 COM_DISARM_LAND; ArduPilot 0).
    instance_offset_ned_m : tuple of float
        Home of instance ``i`` is the fleet home moved by ``i`` times this.
    gps_glitch_reset_s : float or None
        After a GPS jump (:meth:`MockVehicle.gps_jump`), how long the
        estimator rejects the fix before it resets its position to it.
        None: the personality's (ArduPilot EKF3 ``posRetryTimeUseVel_ms``
        10 s; PX4 EKF2 ``reset_timeout_max`` 7 s).
    reboot_ready_delay_s : float or None
        ``ekf_ready_delay_s`` of every boot after the first (a reboot): how
        long a rebooted autopilot refuses to arm.  None: ``ekf_ready_delay_s``.
        The real times are :data:`sitl_mock.ardupilot.READY_AFTER_BOOT_S`
        (ArduCopter SITL ≈ 41 s) and :data:`sitl_mock.px4.READY_AFTER_BOOT_S`
        (PX4 SIH ≈ 5.5 s); the dry runs of a plan use them.
    wind_speed_m_s, wind_direction_deg, wind_turbulence_m_s : float
        The wind as ArduPilot SITL takes it (``SIM_WIND_SPD``, ``SIM_WIND_DIR``:
        where it blows *from*, degrees true, default 180; ``SIM_WIND_TURB``: the
        gusts' sd); the ArduPilot personality takes PARAM_SET of all three.
        See :mod:`sitl_mock.wind`.
    wind_turbulence_model : str
        ``"dryden"`` (MIL-F-8785C, default) or ``"sitl"`` (ArduPilot SITL's own
        nearly white gusts).
    wind_profile, wind_full_alt_m : str, float
        ``"sqrt"`` (SITL's ``SIM_WIND_T`` default: the mean scaled by
        sqrt(h / wind_full_alt_m) below it, 60 m) or ``"none"`` (the same
        wind at every height).
    wind_turbulence_alt_m : float
        The height the Dryden scales are taken at (10 m).
    wind_change_tc_s : float
        ``SIM_WIND_TC``: a change of the mean slews in through a low-pass of
        cut-off 1/tc Hz (5 s: a 0.8 s time constant).
    wind_ned_m_s : tuple of float
        A constant wind (the air's velocity, NED) added to the mean; the
        vertical component is ignored.
    wind_drag_linear_1_s, wind_drag_quadratic_1_m : float or None
        The airframe's drag per mass, ``(c1 + c2 |V_x|) V_x`` along each body
        axis at airspeed V (ArduPilot SITL's quad, SIM_Frame: 0.25 /s and 0.033 /m).
    wind_reject_p_1_s, wind_reject_i_1_s2, wind_reject_lag_s : float or None
        The velocity loop's P and I on the velocity error the wind leaves, and
        the lag its correction takes (the attitude loop).  See
        :class:`sitl_mock.dynamics.WindResponse`.
    wind_reject_d_s : float or None
        The velocity loop's D on that error (PSC_VELXY_D 0.5, MPC_XY_VEL_D_ACC 0.2),
        through a 5 Hz filter.
    tilt_max_deg : float or None
        The largest lean (ANGLE_MAX 30 degrees, MPC_TILTMAX_AIR 45): the thrust that
        holds the motion against the drag passes no further (in wind only).
    battery_capacity_mah, hover_current_a : float
        Battery model: linear discharge at the hover current while armed.
    physics_dt_s : float
        Largest physics sub-step.
    telemetry_rates_hz : dict
        Overrides of default stream rates, by message name (e.g.
        ``{"GLOBAL_POSITION_INT": 50}``); 0 disables.
    rx_queue_limit_bytes : int
        Input bytes buffered per link between steps; excess is dropped and
        counted (flood protection).
    peer_timeout_s : float
        A UDP peer silent for this long (wall clock) stops receiving telemetry.
    faults : list of dict
        Failure injection scheduled from the fleet's start, per vehicle index:
        ``{kind: gps_jump, vehicle: 1, at_s: 60, offset_ned_m: [3, 0, 0],
        reset_after_s: 0}``; ``{kind: burst_loss, vehicle: 2, mean_good_s: 10,
        mean_bad_s: 0.8, min_bad_s: 0.3, max_bad_s: 2, seed: 1, uplink: true}``
        (a Gilbert–Elliott channel); ``{kind: outage, vehicle: 2, at_s: 60,
        duration_s: 1.5, period_s: 20, count: 3}``; ``{kind: reboot, vehicle: 1,
        at_s: 60}`` (:meth:`Fleet.restart`, then ``reboot_ready_delay_s`` until
        armable). See :mod:`sitl_mock.faults`.
    """

    velocity_tau_s: float | None = None
    velocity_tau_z_s: float | None = None
    accel_max_m_s2: float | None = None
    accel_max_z_m_s2: float | None = None
    climb_speed_m_s: float | None = None
    xy_fast_gain: float | None = None
    xy_creep_tau_s: float | None = None
    gps_noise_m: float | None = None
    gps_noise_tau_s: float | None = None
    velocity_noise_m_s: float | None = None
    velocity_noise_tau_s: float | None = None
    velocity_wobble: float | None = None
    velocity_wobble_tau_s: float | None = None
    velocity_delay_s: float | None = None
    velocity_bias_m_s: float | None = None
    velocity_bias_tau_s: float | None = None
    velocity_wobble_onset_m_s: float | None = None
    xy_catchup_p_1_s: float | None = None
    xy_catchup_i_1_s2: float | None = None
    altitude_noise_m: float | None = None
    altitude_noise_tau_s: float | None = None
    altitude_noise_step_m: float | None = None
    ideal: bool = False
    speed_max_m_s: float = 10.0
    descent_speed_m_s: float = 1.5
    land_speed_m_s: float = 0.5
    land_slow_alt_m: float = 10.0
    position_gain_1_s: float = 0.5
    takeoff_alt_m: float = 2.5
    rtl_alt_m: float = 15.0
    boot_delay_s: float = 0.0
    ekf_ready_delay_s: float = 2.0
    guided_timeout_s: float = 3.0
    offboard_loss_timeout_s: float = 1.0
    offboard_loss_action: int = 0
    offboard_min_rate_hz: float = 2.0
    disarm_delay_s: float = 10.0
    land_disarm_delay_s: float = 2.0
    instance_offset_ned_m: tuple = (0.0, 5.0, 0.0)
    gps_glitch_reset_s: float | None = None
    reboot_ready_delay_s: float | None = None
    wind_speed_m_s: float = 0.0
    wind_direction_deg: float = 180.0
    wind_turbulence_m_s: float = 0.0
    wind_turbulence_model: str = "dryden"
    wind_profile: str = "sqrt"
    wind_full_alt_m: float = 60.0
    wind_turbulence_alt_m: float = 10.0
    wind_change_tc_s: float = 5.0
    wind_ned_m_s: tuple = (0.0, 0.0, 0.0)
    wind_drag_linear_1_s: float | None = None
    wind_drag_quadratic_1_m: float | None = None
    wind_reject_p_1_s: float | None = None
    wind_reject_i_1_s2: float | None = None
    wind_reject_lag_s: float | None = None
    wind_reject_d_s: float | None = None
    tilt_max_deg: float | None = None
    battery_capacity_mah: float = 5000.0
    hover_current_a: float = 15.0
    physics_dt_s: float = 0.02
    telemetry_rates_hz: dict = field(default_factory=dict)
    rx_queue_limit_bytes: int = 65536
    peer_timeout_s: float = 10.0
    faults: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check every field; raise :class:`ConfigError` naming the first bad one."""
        positive = ("velocity_tau_s", "velocity_tau_z_s", "accel_max_m_s2", "accel_max_z_m_s2", "speed_max_m_s",
                    "climb_speed_m_s", "xy_fast_gain", "xy_creep_tau_s", "descent_speed_m_s", "land_speed_m_s", "position_gain_1_s",
                    "takeoff_alt_m", "guided_timeout_s", "offboard_loss_timeout_s",
                    "offboard_min_rate_hz", "battery_capacity_mah", "physics_dt_s", "peer_timeout_s",
                    "wind_full_alt_m", "wind_turbulence_alt_m", "wind_change_tc_s")
        non_negative = ("land_slow_alt_m", "rtl_alt_m", "boot_delay_s", "ekf_ready_delay_s", "disarm_delay_s",
                        "land_disarm_delay_s", "gps_noise_m", "gps_noise_tau_s", "gps_glitch_reset_s",
                        "velocity_noise_m_s", "velocity_noise_tau_s", "velocity_wobble", "velocity_wobble_tau_s",
                        "velocity_delay_s", "velocity_bias_m_s", "velocity_bias_tau_s",
                        "hover_current_a", "velocity_wobble_onset_m_s", "xy_catchup_p_1_s", "xy_catchup_i_1_s2",
                        "reboot_ready_delay_s", "wind_speed_m_s", "wind_turbulence_m_s", "wind_drag_linear_1_s",
                        "wind_drag_quadratic_1_m", "wind_reject_p_1_s", "wind_reject_i_1_s2", "wind_reject_lag_s",
                        "wind_reject_d_s", "altitude_noise_m", "altitude_noise_tau_s", "altitude_noise_step_m")
        if self.tilt_max_deg is not None and (isinstance(self.tilt_max_deg, bool)
                                              or not isinstance(self.tilt_max_deg, (int, float))
                                              or not 5.0 <= self.tilt_max_deg <= 80.0):
            raise ConfigError(f"tilt_max_deg: expected a lean of 5..80 degrees, got {self.tilt_max_deg!r}")
        if not isinstance(self.ideal, bool):
            raise ConfigError(f"ideal: expected true or false, got {self.ideal!r}")
        for name in positive + non_negative:
            v = getattr(self, name)
            if v is None and (name in RESPONSE_FIELDS or name == "reboot_ready_delay_s"):
                continue  # the personality's calibrated value (or the ideal one)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{name}: expected a finite number, got {v!r}")
            if name in positive and v <= 0:
                raise ConfigError(f"{name}: expected > 0, got {v!r}")
            if v < 0:
                raise ConfigError(f"{name}: expected >= 0, got {v!r}")
            setattr(self, name, float(v))
        if self.xy_fast_gain is not None and self.xy_fast_gain > 1.5:
            raise ConfigError(f"xy_fast_gain: expected a gain in (0, 1.5], got {self.xy_fast_gain!r}")
        from .wind import PROFILES, TURBULENCE_MODELS
        d = self.wind_direction_deg
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d):
            raise ConfigError(f"wind_direction_deg: expected a finite number of degrees, got {d!r}")
        self.wind_direction_deg = float(d) % 360.0
        if self.wind_speed_m_s > 100.0 or self.wind_turbulence_m_s > 50.0:
            raise ConfigError(f"wind_speed_m_s / wind_turbulence_m_s: expected at most 100 / 50 m/s, got "
                              f"{self.wind_speed_m_s!r} / {self.wind_turbulence_m_s!r}")
        if self.wind_turbulence_model not in TURBULENCE_MODELS:
            raise ConfigError(f"wind_turbulence_model: expected one of {', '.join(TURBULENCE_MODELS)}, "
                              f"got {self.wind_turbulence_model!r}")
        if self.wind_profile not in PROFILES:
            raise ConfigError(f"wind_profile: expected one of {', '.join(PROFILES)}, got {self.wind_profile!r}")
        if self.physics_dt_s > 0.1:
            raise ConfigError(f"physics_dt_s: expected <= 0.1, got {self.physics_dt_s!r}")
        if isinstance(self.offboard_loss_action, bool) or self.offboard_loss_action not in range(8):
            raise ConfigError(f"offboard_loss_action: expected an integer 0..7, got {self.offboard_loss_action!r}")
        for name in ("instance_offset_ned_m", "wind_ned_m_s"):
            v = getattr(self, name)
            if (not isinstance(v, (list, tuple)) or len(v) != 3
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
                raise ConfigError(f"{name}: expected three finite numbers [n, e, d], got {v!r}")
            setattr(self, name, tuple(float(x) for x in v))
        if isinstance(self.rx_queue_limit_bytes, bool) or not isinstance(self.rx_queue_limit_bytes, int) \
                or self.rx_queue_limit_bytes < 280:
            raise ConfigError(f"rx_queue_limit_bytes: expected an integer >= 280, got {self.rx_queue_limit_bytes!r}")
        if not isinstance(self.telemetry_rates_hz, dict):
            raise ConfigError(f"telemetry_rates_hz: expected a mapping of message name to Hz, got {self.telemetry_rates_hz!r}")
        from .vehicle import TELEMETRY_MESSAGES  # local import: vehicle imports config
        for k, v in self.telemetry_rates_hz.items():
            if k not in TELEMETRY_MESSAGES:
                raise ConfigError(f"telemetry_rates_hz.{k}: unknown message; expected one of {', '.join(sorted(TELEMETRY_MESSAGES))}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or v > 1000:
                raise ConfigError(f"telemetry_rates_hz.{k}: expected a rate 0..1000 Hz, got {v!r}")

        from .faults import check_fault
        if not isinstance(self.faults, (list, tuple)):
            raise ConfigError(f"faults: expected a list of fault mappings, got {self.faults!r}")
        try:
            self.faults = [check_fault(k, f) for k, f in enumerate(self.faults)]
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    def resolved(self, calibrated: dict) -> "MockConfig":
        """A copy with every response/noise field left at ``None`` filled in.

        Parameters
        ----------
        calibrated : dict
            The personality's calibrated values (used unless ``ideal``).

        Returns
        -------
        MockConfig
            ``ideal``: the :data:`sitl_mock.dynamics.IDEAL` values, else ``calibrated``.
        """
        from .dynamics import IDEAL
        base = IDEAL if self.ideal else calibrated
        return dataclasses.replace(self, **{k: base[k] if k in base else OPTIONAL_RESPONSE[k]
                                            for k in RESPONSE_FIELDS if getattr(self, k) is None})

    def replace(self, **changes: Any) -> "MockConfig":
        """Return a copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)


def load_config(path: str | Path) -> MockConfig:
    """Load a :class:`MockConfig` from a YAML, JSON or TOML file.

    The file holds a mapping of :class:`MockConfig` field names, either at the
    top level or under a ``sitl_mock`` key.

    Parameters
    ----------
    path : str or Path
        File to read; the suffix selects the format (``.yaml``/``.yml``,
        ``.json``, ``.toml``).

    Returns
    -------
    MockConfig

    Raises
    ------
    ConfigError
        Unreadable file, bad syntax, unknown key or bad value; the message
        names the file and the key.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config file ({e.strerror or e})") from None
    suffix = p.suffix.lower()
    try:
        if suffix in (".yaml", ".yml"):
            import yaml
            data = yaml.safe_load(text)
        elif suffix == ".json":
            data = json.loads(text)
        elif suffix == ".toml":
            try:
                import tomllib
            except ImportError:  # Python 3.10
                raise ConfigError(f"{p}: TOML config files need Python >= 3.11; use YAML or JSON") from None
            data = tomllib.loads(text)
        else:
            raise ConfigError(f"{p}: unknown config format {suffix!r}; expected .yaml, .yml, .json or .toml")
    except ConfigError:
        raise
    except Exception as e:  # parser errors of three libraries
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ConfigError(f"{p}: syntax error: {first}") from None
    if data is None:
        data = {}
    if isinstance(data, dict) and "sitl_mock" in data:
        data = data["sitl_mock"]
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of settings at the top level")
    names = {f.name for f in dataclasses.fields(MockConfig)}
    for k in data:
        if k not in names:
            raise ConfigError(f"{p}: {k}: unknown setting; expected one of {', '.join(sorted(names))}")
    try:
        return MockConfig(**data)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None
