# The scenario of Zeng et al., "Wireless Communications and Control for Swarms
# of Cellular-Connected UAVs": Table I and Section IV, exactly.
# This file is the embedded default of `mavswarm analyze` (and later `demo`/`plan`);
# configs/paper-triangle.yaml is a link to it.
name: paper-triangle
description: >-
  Three UAVs in a triangle: leader at (5, 5) m/s, two followers holding the
  target spacings of Section IV with the gains of Table I.

formation:
  leader_velocity_m_s: [5.0, 5.0]       # (v̄x, v̄y)
  altitude_m: 10.0                      # all three fly at one altitude (held by the autopilot)
  followers:
    - id: 2                             # UAV 2
      offset_m: [3.0, 4.0]              # (x̄12, ȳ12): leader minus follower at target
      gains: {a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}
    - id: 3                             # UAV 3
      offset_m: [4.0, 3.0]              # (x̄13, ȳ13)
      gains: {a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}
  pair_targets_m:                       # checked: x̄23 = x̄13 − x̄12, x̄32 = −x̄23 (and y)
    "2,3": [1.0, -1.0]                  # (x̄23, ȳ23)
    "3,2": [-1.0, 1.0]                  # (x̄32, ȳ32)

stability:
  k: 1.01                               # Corollary 1 coefficient (Table I)
  # The paper states 18.2 ms from Corollary 1; its printed formula gives
  # 34.80 ms (eq. 9 M1) or 40.17 ms (printed M1). 18.2 ms stays the requirement.
  delay_requirement_s: 0.0182

wireless:
  nakagami_m: 3                         # β (Table I)
  path_loss_exponent: 3.0               # α (Table I)
  noise_dbm_per_hz: -174.0              # σ² density (Table I)
  packet_size_bits: 3200                # S (Table I)
  bandwidth_hz: 20.0e6                  # ω (Table I)
  # Not given in the paper: 23 dBm (LTE UE power class 3). The links are
  # interference-limited: every reliability and spacing quoted changes by less
  # than 1e-4 for any P_t >= -55 dBm (2e-4 at -60 dBm).
  tx_power_dbm: 23.0
  interferer_densities_per_m2: [1.0e-2, 5.0e-2, 1.0e-1]   # λ (Section IV)

reliability:
  target: 0.9                           # the 90 % design rule of Section IV
  spacings_m: [4.0, 10.0]               # the spacings Section IV quotes (λ = 5e-2)

simulation:
  duration_s: 30.0
  # Section IV: "followers initially assigned with different velocities from
  # the target velocity and random locations". One fixed draw of that, chosen
  # so that no two UAVs come closer than the followers' 1.41 m target spacing
  # (checked in tests/test_control.py), also in the 3 s before t = 0.
  initial_conditions:
    - id: 2
      spacing_error_m: [-1.7, 1.3]      # δ12 (x, y) at t = 0
      velocity_error_m_s: [0.9, -1.1]   # z2 (x, y) at t = 0
    - id: 3
      spacing_error_m: [1.1, -1.0]      # δ13
      velocity_error_m_s: [-0.4, -0.8]  # z3
