# Field plan for the paper's formation on PX4 (SIH), flown the way the real-SITL campaign flies it
# (bench/sitl.py: three PX4 SITL SIH instances, `mavswarm fly configs/px4-sitl.yaml --duration 60`):
#   mavswarm plan configs/plan-px4-sitl.yaml
#   mavswarm plan configs/plan-px4-sitl.yaml --compare CAMPAIGN.json   # beside a campaign's flights
# The dry runs fly sitl_mock's px4 personality (calibrated against PX4 SIH, PX4-Autopilot 752ecd3d: the
# report's "What the verdict rests on" names the recordings) with this profile's bridge settings (velocity
# gain and fusion, drift feed-forward, settle floor, formation_layer_m, guards).
extends: px4-sitl.yaml
name: plan-px4-sitl
plan:
  personality: px4              # the mock vehicles' model: PX4 SIH's calibrated response, wobble and drift
  bound: time_varying           # the delay requirement is checked against the certified time-varying bound
  dry_run_s: 60                 # formation seconds per dry run: the campaign's --duration 60
  runup_s: 25                   # run-up before the formation engages: the profile's bridge.runup_s, as flown
  monte_carlo_runs: 40          # 4x a 10-draw campaign; --runs N overrides
  monte_carlo_hold_s: 0         # every run flies the whole 60 s, as the campaign does (PX4's wobble can take
                                # the errors out of the band again after they first settled)
  # the campaign flies the scenario's own initial conditions (configs/paper-triangle.yaml), which the run-up
  # delivers to within 0.31 m / 0.56 m/s on PX4 SIH (bench/sitl.py --seed 1, draws 0-2, first formation
  # tick: its wobble and drift); the runs draw about them by as much
  initial_errors_about: scenario  # the runs' initial errors: the scenario's own, each drawn about
  initial_spacing_error_m: 0.3  # uniform in ±0.3 m per axis and follower about the scenario's δ
  initial_velocity_error_m_s: 0.55  # uniform in ±0.55 m/s per axis and follower about the scenario's z
  shim: none                    # no delay shim between the followers: the campaign's links are SITL's own
                                # (localhost UDP); the link-reliability check still judges the planned radio
  takeoff:                      # take-off spots as bench/sitl.py draw_spots draws them
    square_m: 16                # uniform in a 16 m x 16 m square (relative to the leader's spot)
    min_apart_m: 2.5            # pairwise at least 2.5 m apart (redrawn until they are)
    spot_sets: 0                # every run its own spots, and so its own take-off, assembly and run-up
  min_convergence_rate: 0.95    # GO needs 95 % of the runs converged (the campaign's bar: 9 of 10)
  seed: 1                       # the campaign's --seed (the spots are drawn per run from it, not the same draws)
