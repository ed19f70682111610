# The paper's plan in wind and with faults, swept over the mean wind: the largest wind for which it is still GO.
#   mavswarm plan configs/plan-wind-paper.yaml --out runs/wind-paper
# (docs/plans-at-scale.md: the figure and the number; sitl_mock.wind: the wind model)
extends: plan-paper.yaml
bridge:
  on_reboot: rejoin            # a rebooted follower is flown back (ArduCopter: armable 41 s after its boot)
  on_position_jump: accept     # a GPS jump is taken once it stays (after the confirmation window)
plan:
  monte_carlo_runs: 24         # per point: a prefix per wind direction, then each run on from it
  wind:
    mean_m_s: 6                # at the flight altitude
    gust_m_s: 1                # Dryden (MIL-F-8785C) sigma_u = sigma_v; the sweep keeps gust / mean = 1/6
    direction_deg: random      # run k: one of 4 directions 90 deg apart (a random offset from the seed)
    direction_sets: 4
    model: dryden
  faults:                      # per run, on one follower drawn at random, in the formation's first 15 s
    reboot: 0.02
    gps_glitch: 0.02
    gps_glitch_m: 3
    telemetry_loss: 0.05
    telemetry_loss_s: 2
sweep:
  spacing_m: [1.41, 2.0]       # the paper's spacing, and 2 m (its links still meet the target)
  wind_m_s: [0, 1, 2, 3, 4, 5, 6]
  convergence_target: 0.95
