extends: px4-sitl.yaml   # the PX4 SITL profile, with its identified velocity response:
# mavswarm identify: udpin:127.0.0.1:14545 (px4)
# structure lag+accel+slow (lowest BIC of lag, lag+accel, lag+slow, lag+accel+slow); RMS residual 0.0619 m/s; held-out step predicted within 2.2 % RMS
# `mavswarm analyze` this file, or paste the section into a scenario
vehicle_model:
  lag_s: 0.3516    # ± 0.048 (95 %)
  delay_s: 0.2241    # ± 0.021 (95 %)
  gain: 0.9632    # ± 0.036 (95 %)
  accel_max_m_s2: 6.781    # ± 1.4 (95 %)
  slow_fraction: 0.3014    # ± 0.021 (95 %)
  slow_lag_s: 5.866    # ± 1.3 (95 %)
  noise_m_s: 0.00957
  source: "udpin:127.0.0.1:14545 (px4)"
# the bridge's set-point rule assumes a first-order lag of velocity_time_constant_s;
# matching it to the identified lag: bridge: {velocity_time_constant_s: 0.352}
