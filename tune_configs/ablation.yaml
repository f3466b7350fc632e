# The ablation of report §3: the four variants with the selected sets, 20 repetitions each.
repetitions: 20
fixed:
  env: CartPole-v1
  budget: 10000
variants:
  reinforce: {algo: reinforce, sigma: 0.0671, gamma: 0.9975, update_every: 10}
  ac-baseline: {algo: actor-critic, bootstrap: false, baseline: true, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100}
  ac-bootstrap: {algo: actor-critic, bootstrap: true, baseline: false, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100}
  ac-full: {algo: actor-critic, bootstrap: true, baseline: true, sigma: 0.0449, gamma: 0.995, update_every: 10, depth: 100}
