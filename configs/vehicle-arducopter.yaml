extends: ardupilot-sitl.yaml   # the ArduCopter SITL profile, with its identified velocity response:
# mavswarm identify: tcp:127.0.0.1:5810 (ardupilot)
# structure lag+accel (lowest BIC of lag, lag+accel, lag+slow, lag+accel+slow); RMS residual 0.0593 m/s; held-out step predicted within 1.5 % RMS
# `mavswarm analyze` this file, or paste the section into a scenario
vehicle_model:
  lag_s: 0.497    # ± 0.1 (95 %)
  delay_s: 0.29    # ± 0.14 (95 %)
  gain: 1.02    # ± 0.024 (95 %)
  accel_max_m_s2: 2.473    # ± 0.071 (95 %)
  noise_m_s: 0
  source: "tcp:127.0.0.1:5810 (ardupilot)"
# the bridge's set-point rule assumes a first-order lag of velocity_time_constant_s;
# matching it to the identified lag: bridge: {velocity_time_constant_s: 0.497}
