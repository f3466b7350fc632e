# REINFORCE (report §2.1, Algorithm 1). Search space: Table 1 on SPEC.md's 5-point grids.
# `pgservice train --config tune_configs/reinforce.yaml` trains `fixed` + `selected`;
# `pgservice tune --algo reinforce` samples `space` on top of `fixed`.
algo: reinforce
fixed:
  env: CartPole-v1
  budget: 10000
# The report prints sigma = 0.6571, outside its own range; 0.0671 is the grid value (SPEC.md).
selected:
  sigma: 0.0671
  gamma: 0.9975
  update_every: 10
space:
  sigma: {grid: [0.03, 0.0449, 0.0671, 0.1003, 0.15]}
  gamma: {grid: [0.99, 0.9925, 0.995, 0.9975, 1.0]}
  update_every: {grid: [10, 15, 20]}
