# LunarLander-v3 (Box2D: pgservice[box2d]; 4 actions; episodes of at most 1000 steps).
# Gymnasium's reward_threshold is 200; this preset validates at 100 (a soft landing most of
# the time), which the report's scheme reaches within its budget; 200 is the stretch.
env: LunarLander-v3
fixed:
  criterion: 100.0
  validation_threshold: 100.0
  hidden: [64]
  budget: 10000
actor-critic:
  selected: {sigma: 0.03, gamma: 0.99, update_every: 5, depth: 50, lr_actor: 0.002, lr_critic: 0.01}
  space:
    sigma: {grid: [0.01, 0.03, 0.1]}
    gamma: {grid: [0.98, 0.99, 0.995]}
    update_every: {grid: [2, 5, 10]}
    depth: {grid: [20, 50, 100]}
    lr_actor: {loguniform: [0.0005, 0.005]}
    lr_critic: {loguniform: [0.001, 0.03]}
reinforce:
  selected: {sigma: 0.03, gamma: 0.99, update_every: 5, lr_actor: 0.001}
  space:
    sigma: {grid: [0.01, 0.03, 0.1]}
    gamma: {grid: [0.98, 0.99, 0.995]}
    update_every: {grid: [2, 5, 10]}
    lr_actor: {loguniform: [0.0002, 0.003]}
