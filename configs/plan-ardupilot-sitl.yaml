# Field plan for the paper's formation on ArduCopter, flown the way the real-SITL campaign flies it
# (bench/sitl.py: three ArduCopter SITL instances, `mavswarm fly configs/ardupilot-sitl.yaml --duration 60`):
#   mavswarm plan configs/plan-ardupilot-sitl.yaml
#   mavswarm plan configs/plan-ardupilot-sitl.yaml --compare CAMPAIGN.json   # beside a campaign's flights
# The dry runs fly sitl_mock's ardupilot personality (calibrated against ArduCopter SITL 4.7-dev, ArduPilot
# upstream 90700977c5: the report's "What the verdict rests on" names the recordings) with this profile's
# bridge settings (rate, velocity_time_constant_s, formation_layer_m, settle rule, guards).
extends: ardupilot-sitl.yaml
name: plan-ardupilot-sitl
plan:
  personality: ardupilot        # the mock vehicles' model: ArduCopter SITL's calibrated response
  bound: time_varying           # the delay requirement is checked against the certified time-varying bound
  dry_run_s: 60                 # formation seconds per dry run: the campaign's --duration 60
  runup_s: 25                   # run-up before the formation engages: the profile's bridge.runup_s, as flown
  monte_carlo_runs: 40          # 4x a 10-draw campaign; --runs N overrides
  monte_carlo_hold_s: 0         # every run flies the whole 60 s, as the campaign does (its settling time is
                                # the last entry into the band over the whole flight, not an early stop)
  # the campaign flies the scenario's own initial conditions (configs/paper-triangle.yaml), which the run-up
  # delivers to within 0.12 m / 0.03 m/s on ArduCopter SITL (bench/sitl.py --seed 1, draws 0-2, first
  # formation tick); the runs draw about them, a little wider than that
  initial_errors_about: scenario  # the runs' initial errors: the scenario's own, each drawn about
  initial_spacing_error_m: 0.15 # uniform in ±0.15 m per axis and follower about the scenario's δ
  initial_velocity_error_m_s: 0.15  # uniform in ±0.15 m/s per axis and follower about the scenario's z
  shim: none                    # no delay shim between the followers: the campaign's links are SITL's own
                                # (localhost TCP); the link-reliability check still judges the planned radio
  takeoff:                      # take-off spots as bench/sitl.py draw_spots draws them
    square_m: 16                # uniform in a 16 m x 16 m square (relative to the leader's spot)
    min_apart_m: 2.5            # pairwise at least 2.5 m apart (redrawn until they are)
    spot_sets: 0                # every run its own spots, and so its own take-off, assembly and run-up
  min_convergence_rate: 0.95    # GO needs 95 % of the runs converged (the campaign's bar: 9 of 10)
  seed: 1                       # the campaign's --seed (the spots are drawn per run from it, not the same draws)
