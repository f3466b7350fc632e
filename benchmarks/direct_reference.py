"""The report's REINFORCE loop written directly (Algorithm 1): one env, one forward per step.

This is the reference the engine is measured against in benchmarks/throughput.py. It keeps
the authors' structure on purpose: a single `gym.make` env, the actor called on one
observation per step with autograd on, Gaussian noise on the probabilities, the loss built
per trajectory and averaged over f trajectories before one Adam step, then sigma annealed.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch
from torch import nn


def run_direct(
    trajectories: int,
    sigma: float = 0.0671,
    gamma: float = 0.9975,
    update_every: int = 10,
    anneal: float = 0.996,
    lr: float = 1e-3,
    seed: int = 0,
    env_id: str = "CartPole-v1",
) -> dict[str, float]:
    """Train for `trajectories` episodes; return steps, seconds and the mean return."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = gym.make(env_id)
    n_obs = env.observation_space.shape[0]
    box = isinstance(env.action_space, gym.spaces.Box)
    if box:  # SPEC.md's Gaussian: N(mu, (sigma * half range)^2), clipped only when sent to the env
        low, high = env.action_space.low, env.action_space.high
        scale = torch.as_tensor((high - low) / 2.0, dtype=torch.float32)
        n_act = env.action_space.shape[0]
        actor = nn.Sequential(nn.Linear(n_obs, 64), nn.ReLU(), nn.Linear(64, n_act))
    else:
        n_act = env.action_space.n
        actor = nn.Sequential(nn.Linear(n_obs, 64), nn.ReLU(), nn.Linear(64, n_act), nn.Softmax(dim=-1))
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    losses: list[torch.Tensor] = []
    steps = 0
    returns: list[float] = []
    started = time.perf_counter()
    for trajectory in range(1, trajectories + 1):
        obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
        log_probs: list[torch.Tensor] = []
        rewards: list[float] = []
        done = False
        while not done and box:
            mean = actor(torch.as_tensor(obs, dtype=torch.float32))
            std = sigma * scale
            action = mean.detach() + std * torch.as_tensor(rng.standard_normal(n_act), dtype=torch.float32)
            log_probs.append(torch.distributions.Normal(mean, std).log_prob(action).sum())
            obs, reward, terminated, truncated, _ = env.step(np.clip(action.numpy(), low, high))
            rewards.append(float(reward))
            done = terminated or truncated
            steps += 1
        while not done:
            probs = actor(torch.as_tensor(obs, dtype=torch.float32))
            noisy = probs.detach().numpy() + rng.normal(0.0, sigma, n_act)
            noisy = np.clip(noisy, 0.0, None)
            noisy = noisy / noisy.sum() if noisy.sum() > 0 else probs.detach().numpy()
            action = int(rng.choice(n_act, p=noisy))
            log_probs.append(torch.log(probs[action]))
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
            steps += 1
        big_r = 0.0
        loss = torch.zeros(())
        for t in range(len(rewards) - 1, -1, -1):
            big_r = rewards[t] + gamma * big_r
            loss = loss + big_r * log_probs[t]
        losses.append(loss)
        returns.append(sum(rewards))
        if trajectory % update_every == 0:
            opt.zero_grad()
            (-torch.stack(losses).mean()).backward()
            opt.step()
            losses.clear()
            sigma *= anneal
    seconds = time.perf_counter() - started
    env.close()
    return {"steps": steps, "seconds": seconds, "mean_return": float(np.mean(returns))}


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser()
    ap.add_argument("--trajectories", type=int, default=200)
    ap.add_argument("--env", default="CartPole-v1")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(json.dumps(run_direct(args.trajectories, env_id=args.env)))
