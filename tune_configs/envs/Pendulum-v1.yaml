# Pendulum-v1 (continuous torque in [-2, 2]; 200 steps; returns about -1500 to -150; Gymnasium
# sets no reward_threshold). The protocol here: train until the last-100 mean reaches -200,
# validate (mean action) at -400 (the issue's stretch). The report's scheme learns slowly
# with an annealed std; a learned state-independent log-std and one episode per update work.
env: Pendulum-v1
fixed:
  criterion: -200.0
  validation_threshold: -400.0
  hidden: [64]
  budget: 10000
actor-critic:
  selected: {sigma: 0.5, gamma: 0.95, update_every: 1, depth: 20, lr_actor: 0.001, lr_critic: 0.01,
             action_std: learned}
  space:
    sigma: {grid: [0.25, 0.5, 1.0]}
    gamma: {grid: [0.9, 0.95, 0.98]}
    update_every: {grid: [1, 2, 5]}
    depth: {grid: [10, 20, 50]}
    lr_actor: {loguniform: [0.0003, 0.003]}
    lr_critic: {loguniform: [0.003, 0.03]}
    action_std: {grid: [annealed, learned]}
reinforce:
  selected: {sigma: 0.5, gamma: 0.95, update_every: 1, lr_actor: 0.001, action_std: learned}
  space:
    sigma: {grid: [0.25, 0.5, 1.0]}
    gamma: {grid: [0.9, 0.95, 0.98]}
    update_every: {grid: [1, 2, 5]}
    lr_actor: {loguniform: [0.0003, 0.003]}
    action_std: {grid: [annealed, learned]}
