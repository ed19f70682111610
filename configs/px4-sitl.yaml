# The paper's scenario on three PX4 SITL instances (SIH quadrotor; see docs/bridge.md).
#   instance i pushes its offboard/API link to UDP 14540 + i; MAV_SYS_ID = i + 1
extends: paper-triangle.yaml
vehicles:
  dialect: px4
  heartbeat_timeout_s: 15
  ready_timeout_s: 60
  leader: {connection: "udpin:127.0.0.1:14540", system_id: 1}
  followers:
    - {id: 2, connection: "udpin:127.0.0.1:14541", system_id: 2}
    - {id: 3, connection: "udpin:127.0.0.1:14542", system_id: 3}
bridge:
  rate_hz: 20                       # OFFBOARD needs > 2 Hz; the bridge streams before the switch
  velocity_time_constant_s: 0.57
  accel_max_m_s2: 1.6
  min_separation_m: 1.0
  # 1.41 m slots against a 1 m guard: PX4 SIH's positions wander 0.15-0.35 m and its altitude estimates
  # 0.4-0.56 m (sd, whether the bridge or PX4 holds the altitude): with a 1.5 m layer three of ten
  # campaign draws met the guard at 0.98-1.00 m; the layer is the guard plus 3 sd of two altitudes
  formation_layer_m: 2.5
  lost_link_timeout_s: 0.5          # PX4's own offboard-loss failsafe fires after COM_OF_LOSS_T = 1 s
  lost_link_abort_s: 3.0
  geofence_radius_m: 1000
  runup_s: 25
  # PX4 SIH's velocity loop is a P gain (MPC_XY_VEL_P_ACC 1.8) against the airframe's drag (SIH_KDV 1 N
  # per m/s on 1 kg) with a slow integrator: identified here, 70 % of a set-point change is realised
  # with a lag of 0.35 s after 0.22 s, the other 30 % over 5.9 s (a (5, 5) m/s set-point held 3 m/s for
  # 3 s on the leader). The bridge divides the change out (bridge/setpoint.py), T = lag + delay; the
  # slow shortfall bias stays gentle (it fights the integrator otherwise).
  velocity_gain: 0.70
  velocity_gain_tau_s: 5.9
  shortfall_gain_1_s: 0.3
  # PX4 SIH wobbles in cruise (±0.18 m/s at (5, 5) m/s, tilt 35 ± 4°: true motion) and its inner loops
  # answer 0.22 s late: the set-point's base velocity follows the measured one over 2 s only, so PX4's own
  # loop rejects the wobble instead of being handed it back (docs/bridge.md)
  velocity_base_s: 2.0
  # PX4 SIH's EKF2 velocity drifts from its own position track (0.1-0.3 m/s over 5-s windows, ~3 s
  # correlated; its positions agree with the GPS fixes) and its loop flies that estimate: the law uses a
  # velocity that follows the position track slower than 0.25 s (bridge/estimate.py), and the bridge holds
  # the leader at v̄ on it in the formation (docs/bridge.md, "The velocity the law uses"). 0.25 s: on the
  # recorded tracks it leaves 0.02/0.04 m/s of the drift (0.5 s: 0.03/0.07) for 13 % more tick-to-tick
  # noise (0.2 s: 30 %, 0.1 s: 4.6x, the positions' own noise)
  velocity_fusion_s: 0.25
  # ... and since PX4 holds the *estimate* on the set-point, it truly flies set-point + (fused - reported):
  # every set-point of the tick subtracts that (docs/bridge.md, "The velocity the law uses")
  drift_feedforward: 1.0
  leader_velocity_gain: 1.0
  # the settle rule's band is at least 3 x the floor that wobble sets (docs/bridge.md): sigma of the leader's
  # 2-s mean velocity on a constant (5, 5) m/s set-point, the median of the four recorded boots
  # (tests/data/px4-cruise-leader.csv: 0.042-0.135 m/s); 2-s means, because the wobble swings at 0.5-0.7 Hz
  # (a 2-s mean cancels 0.5 Hz); identified, because 15 s of one run-up measured 0.06-0.3 m/s from boot to
  # boot while the formation's late errors did not follow it
  settle_floor_k: 3.0
  settle_floor_m_s: 0.096
  settle_window_s: 2.0
  on_exit: hold                     # AUTO.LOITER
