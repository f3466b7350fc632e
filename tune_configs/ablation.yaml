# The ablation of report §3: the four variants with the selected sets, 20 repetitions each.
# Learning rates from evidence (issue 14, README "Fidelity"): `reproduce-ablation --study
# fidelity` chose lr_actor 3e-3 and lr_critic 3e-2 by its rule (the ac-full cell with the
# fewest episodes to the criterion among those validating 20/20), REINFORCE lr_actor 3e-3 by
# the same rule; this plan is that study's reading (b). SPEC.md's 1e-3 for both networks:
# tune_configs/ablation_spec.yaml (reading (a)).
repetitions: 20
fixed:
  env: CartPole-v1
  budget: 10000
variants:
  reinforce: {algo: reinforce, sigma: 0.0671, gamma: 0.9975, update_every: 10, lr_actor: 0.003}
  ac-baseline: {algo: actor-critic, bootstrap: false, baseline: true, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100, lr_actor: 0.003, lr_critic: 0.03}
  ac-bootstrap: {algo: actor-critic, bootstrap: true, baseline: false, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100, lr_actor: 0.003, lr_critic: 0.03}
  ac-full: {algo: actor-critic, bootstrap: true, baseline: true, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100, lr_actor: 0.003, lr_critic: 0.03}
