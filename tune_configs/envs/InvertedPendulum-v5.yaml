# InvertedPendulum-v5 (MuJoCo: pgservice[mujoco]; force in [-3, 3]; +1 a step, at most 1000).
# Validation at Gymnasium's reward_threshold, 950 (mean action); training's criterion 900,
# as CartPole's 485 sits below its 475-to-500 range: exploration noise costs some episodes.
env: InvertedPendulum-v5
fixed:
  criterion: 900.0
  validation_threshold: 950.0
  hidden: [64]
  budget: 10000
actor-critic:
  selected: {sigma: 0.2, gamma: 0.99, update_every: 5, depth: 50, lr_actor: 0.003, lr_critic: 0.01}
  space:
    sigma: {grid: [0.1, 0.2, 0.4]}
    gamma: {grid: [0.98, 0.99, 0.995]}
    update_every: {grid: [2, 5, 10]}
    depth: {grid: [20, 50, 100]}
    lr_actor: {loguniform: [0.001, 0.01]}
    lr_critic: {loguniform: [0.003, 0.03]}
reinforce:
  selected: {sigma: 0.2, gamma: 0.99, update_every: 5, lr_actor: 0.003}
  space:
    sigma: {grid: [0.1, 0.2, 0.4]}
    gamma: {grid: [0.98, 0.99, 0.995]}
    update_every: {grid: [2, 5, 10]}
    lr_actor: {loguniform: [0.001, 0.01]}
