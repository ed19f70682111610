# The paper's scenario flown on three sitl_mock vehicles over UDP:
#   sitl-mock --count 3 --personality ardupilot      (UDP 5760, 5770, 5780)
#   mavswarm fly configs/mock.yaml
extends: paper-triangle.yaml
vehicles:
  dialect: auto                 # from the heartbeat; or ardupilot | px4
  heartbeat_timeout_s: 10
  ready_timeout_s: 60
  leader: {connection: "udpout:127.0.0.1:5760", system_id: 1}
  followers:
    - {id: 2, connection: "udpout:127.0.0.1:5770", system_id: 2}
    - {id: 3, connection: "udpout:127.0.0.1:5780", system_id: 3}
bridge:
  rate_hz: 20
  velocity_time_constant_s: 0.6   # sitl_mock's default MOCK_VEL_TAU
  accel_max_m_s2: 1.6             # sitl_mock's default MOCK_ACCEL_MAX (ArduCopter-like)
  min_separation_m: 1.0
  lost_link_timeout_s: 1.0
  lost_link_abort_s: 5.0
  geofence_radius_m: 1000
  runup_s: 20
  formation_layer_m: 1.5         # followers 1.5 m apart in height, as on ArduCopter SITL (configs/ardupilot-sitl.yaml):
                                 # with ArduCopter's dead time the paper's 1.41-m slots come within 1 m at one height
  on_exit: hold
