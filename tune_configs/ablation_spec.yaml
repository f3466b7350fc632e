# The ablation of report §3 with SPEC.md's learning rates (Adam 1e-3 for both networks, the
# value the authors' code comments name): reading (a) of the fidelity study. The default plan,
# tune_configs/ablation.yaml, carries the rates the study chose.
repetitions: 20
fixed:
  env: CartPole-v1
  budget: 10000
  lr_actor: 0.001
  lr_critic: 0.001
variants:
  reinforce: {algo: reinforce, sigma: 0.0671, gamma: 0.9975, update_every: 10}
  ac-baseline: {algo: actor-critic, bootstrap: false, baseline: true, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100}
  ac-bootstrap: {algo: actor-critic, bootstrap: true, baseline: false, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100}
  ac-full: {algo: actor-critic, bootstrap: true, baseline: true, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100}
