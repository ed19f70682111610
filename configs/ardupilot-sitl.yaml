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
  # identified here (mavswarm identify, ArduCopter SITL 4.7-dev): lag 0.50 s, pure delay 0.29 s,
  # 2.5 m/s^2. The set-point rule v + T*u wants T = lag + delay: with T = 0.6 the reference simulator
  # on that response settles in 9.6 s and brings the followers to 0.93 m (a real flight aborted at
  # 0.99 m); with T = 0.8, 7.8 s and 1.24 m
  velocity_time_constant_s: 0.8
  accel_max_m_s2: 1.6               # measured: 0 -> 5 m/s reaches 4.9 m/s after ~4 s
  min_separation_m: 1.0
  lost_link_timeout_s: 1.0
  lost_link_abort_s: 5.0
  geofence_radius_m: 1000
  runup_s: 25
  on_exit: hold                     # BRAKE
