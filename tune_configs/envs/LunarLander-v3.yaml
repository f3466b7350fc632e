# LunarLander-v3 (Box2D: pgservice[box2d]; 4 actions; episodes of at most 1000 steps).
# Gymnasium's reward_threshold is 200; this preset validates at 100 (a soft landing most of
# the time), which the report's scheme reaches within its budget; 200 is the stretch. The
# criterion sits above the threshold, as CartPole's 485 above 475: with the earlier set, at a
# criterion of 100 all five repetitions reached it and four failed four validations at 86-94
# (benchmarks/RESULTS.md, session 6).
env: LunarLander-v3
fixed:
  criterion: 120.0
  validation_threshold: 100.0
  hidden: [64]
  budget: 10000
actor-critic:
  # the best set (by the sweep's objective) of `pgservice tune --env LunarLander-v3 --algo actor-critic
  # --search optuna --num-samples 16 --repetitions 3 --budget 3000 --validation-episodes 100 --scheduler asha`
  # (13.5 min on 2 cores, 2026-12-15): 3/3 validated at 1150 episodes; under the full protocol
  # (benchmarks/learning.py, budget 10 000, 1000-episode validations) 5/5 on seeds 0-4 and on 5-9.
  selected: {sigma: 0.01, gamma: 0.98, update_every: 2, depth: 50, lr_actor: 0.0037302282778860787, lr_critic: 0.018675193870585763}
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
