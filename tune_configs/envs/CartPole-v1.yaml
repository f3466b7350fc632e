# CartPole-v1: the report's protocol (SPEC.md) and its study. The algorithm sections are
# those of tune_configs/reinforce.yaml and tune_configs/actor_critic.yaml (a test keeps
# them equal), so CartPole behaves exactly as the report's study does.
env: CartPole-v1
fixed:
  criterion: 485.0            # last-100 training mean that starts validation
  validation_threshold: 475.0 # Gymnasium's reward_threshold, the "v2 solution"
  hidden: [64]
  budget: 10000
reinforce:
  # The report prints sigma = 0.6571, outside its own range; 0.0671 is the grid value (SPEC.md).
  selected: {sigma: 0.0671, gamma: 0.9975, update_every: 10}
  space:
    sigma: {grid: [0.03, 0.0449, 0.0671, 0.1003, 0.15]}
    gamma: {grid: [0.99, 0.9925, 0.995, 0.9975, 1.0]}
    update_every: {grid: [10, 15, 20]}
actor-critic:
  # Learning rates from the fidelity study (issue 14); SPEC.md's 1e-3: tune_configs/actor_critic_spec.yaml.
  fixed: {bootstrap: true, baseline: true, lr_actor: 0.003, lr_critic: 0.03}
  selected: {sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100}
  space:
    sigma: {grid: [0.03, 0.0449, 0.0671, 0.1003, 0.15]}
    gamma: {grid: [0.99, 0.9925, 0.995, 0.9975, 1.0]}
    update_every: {grid: [10, 15, 20]}
    depth: {grid: [50, 100, 150]}
