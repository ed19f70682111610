# Field plan for the paper's scenario: `mavswarm plan configs/plan-paper.yaml`
extends: paper-triangle.yaml
bridge:
  # followers 1.5 m apart in height, as configs/ardupilot-sitl.yaml flies ArduCopter SITL: with ArduCopter's
  # 0.29 s dead time (the ArduPilot personality's) the paper's 1.41-m slots come within ~0.99 m of each other
  # at one height, at the 1 m separation guard (a NO-GO in calm air); the analysis is in the horizontal plane
  formation_layer_m: 1.5
plan:
  bound: time_varying        # the real link's delay varies: use the certified time-varying bound
  dry_run_s: 30              # formation seconds per dry run (after the run-up)
  runup_s: 20
  personality: ardupilot
  monte_carlo_runs: 200        # each forks from one shared take-off, assembly and run-up
  monte_carlo_hold_s: 5        # a run ends 5 s after its errors settled within tolerance
  initial_spacing_error_m: 0.5
  initial_velocity_error_m_s: 0.5
  min_convergence_rate: 0.95
  seed: 0
