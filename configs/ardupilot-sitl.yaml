# The paper's scenario on three ArduCopter SITL instances (see docs/bridge.md).
#   instance i: TCP 5760 + 10*i (SERIAL0), SYSID_THISMAV = i + 1
extends: paper-triangle.yaml
vehicles:
  dialect: ardupilot
  heartbeat_timeout_s: 15
  # Copter refuses GUIDED and arming until the EKF uses GPS: ~43 s after boot
  # on this project's machine (30-60 s is normal).
  ready_timeout_s: 120
  leader: {connection: "tcp:127.0.0.1:5760", system_id: 1}
  followers:
    - {id: 2, connection: "tcp:127.0.0.1:5770", system_id: 2}
    - {id: 3, connection: "tcp:127.0.0.1:5780", system_id: 3}
bridge:
  rate_hz: 20                       # well inside GUID_TIMEOUT (3 s)
  # identified here (mavswarm identify, ArduCopter SITL 4.7-dev): lag 0.50 s, pure delay 0.29 s (± 0.14),
  # 2.5 m/s^2. The reference simulator on that response prefers T = lag + delay = 0.8 s (settling 7.8 s
  # instead of 9.6 s); flown, T = 0.6 s settled twice in 11.7 and 12.6 s while the one flight at 0.8 s
  # aborted on a tighter transient: 0.6 s it stays until a campaign says otherwise
  velocity_time_constant_s: 0.6
  accel_max_m_s2: 1.6               # measured: 0 -> 5 m/s reaches 4.9 m/s after ~4 s
  min_separation_m: 1.0
  # the paper's slots are 1.41 m apart; against a 1 m guard that leaves 0.41 m for tracking errors and
  # telemetry noise, which real vehicles use up in the formation's first seconds (0.88-0.99 m seen on
  # both autopilots). Follower 3 flies 1.5 m above follower 2 (the law is planar; the height is real
  # separation)
  formation_layer_m: 1.5
  # the settle rule for real telemetry (docs/bridge.md): the band is at least 3 x the noise floor measured
  # on the flight; ArduCopter's wobble (< 0.01 m/s) leaves the nominal 0.2 m / 0.1 m/s
  settle_floor_k: 3.0
  lost_link_timeout_s: 1.0
  lost_link_abort_s: 5.0
  geofence_radius_m: 1000
  runup_s: 25
  on_exit: hold                     # BRAKE
