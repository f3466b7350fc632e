# Actor-critic (report §2.2, Algorithm 2) with bootstrapping and baseline subtraction.
# Search space: Table 1 on SPEC.md's 5-point grids, plus the depth n. Learning rates from the
# fidelity study (issue 14, README "Fidelity"); SPEC.md's 1e-3: tune_configs/actor_critic_spec.yaml.
algo: actor-critic
fixed:
  env: CartPole-v1
  budget: 10000
  bootstrap: true
  baseline: true
  lr_actor: 0.003
  lr_critic: 0.03
selected:
  sigma: 0.0449
  gamma: 0.995
  update_every: 10
  depth: 100
space:
  sigma: {grid: [0.03, 0.0449, 0.0671, 0.1003, 0.15]}
  gamma: {grid: [0.99, 0.9925, 0.995, 0.9975, 1.0]}
  update_every: {grid: [10, 15, 20]}
  depth: {grid: [50, 100, 150]}
