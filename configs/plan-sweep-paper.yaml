# A sweep of the paper's plan over follower spacing and interferer density:
#   mavswarm plan configs/plan-sweep-paper.yaml --out runs/sweep-paper
# (docs/plans-at-scale.md: the worked example, and how to run it on a Dask cluster)
extends: plan-paper.yaml
sweep:
  spacing_m: [1.41, 2.83, 4.24, 5.66]    # the paper's 1.41 m follower spacing, x2, x3, x4
  density_per_m2: [0.01, 0.05, 0.1]      # the paper's three interferer densities
  mode: grid
  monte_carlo_runs: 200                  # per point: 12 points x 200 runs
  convergence_target: 0.99
