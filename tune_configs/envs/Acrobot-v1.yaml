# Acrobot-v1 (3 actions, episodes of at most 500 steps, return -500 to about -60).
# Protocol at Gymnasium's reward_threshold, -100, for both the criterion and validation.
env: Acrobot-v1
fixed:
  criterion: -100.0
  validation_threshold: -100.0
  hidden: [64]
  budget: 10000
actor-critic:
  # found by `pgservice tune --env Acrobot-v1 --algo actor-critic --search optuna --num-samples 12
  # --repetitions 3 --budget 4000` (trial 5: 3/3 validated, mean -95.3); see benchmarks/RESULTS.md
  selected: {sigma: 0.01, gamma: 0.98, update_every: 5, depth: 50, lr_actor: 0.0069, lr_critic: 0.0037}
  space:
    sigma: {grid: [0.01, 0.03, 0.1]}
    gamma: {grid: [0.98, 0.99, 0.995]}
    update_every: {grid: [5, 10, 20]}
    depth: {grid: [20, 50, 100]}
    lr_actor: {loguniform: [0.001, 0.01]}
    lr_critic: {loguniform: [0.003, 0.03]}
reinforce:
  selected: {sigma: 0.03, gamma: 0.99, update_every: 10, lr_actor: 0.003}
  space:
    sigma: {grid: [0.01, 0.03, 0.1]}
    gamma: {grid: [0.98, 0.99, 0.995]}
    update_every: {grid: [5, 10, 20]}
    lr_actor: {loguniform: [0.001, 0.01]}
