"""Gymnasium and EnvPool give the same dynamics: for one fixed trained policy, the two
backends' validation-return distributions do not differ (two-sample KS test, alpha 0.01);
and the test has the power to see a difference (an untrained policy against the trained one)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import ks_2samp

from pgservice.engine.config import build_config
from pgservice.engine.envs import VectorEnvPool, describe_env
from pgservice.engine.rollout import play

ALPHA = 0.01
EPISODES = {"LunarLander-v3": 150}  # episodes per validation: 300, fewer where an episode is long and slow


class Heuristic:
    """A fixed controller in NumpyPolicy's shape (inputs carry a ones column): logits for a
    Discrete env (sampled, so returns vary), the mean action for a Box env. `gain` scales it;
    gain 0 is a policy that ignores the state (the power check's other policy)."""

    def __init__(self, env_id: str, gain: float = 1.0) -> None:
        self.env_id, self.gain = env_id, gain

    def logits(self, x: np.ndarray) -> np.ndarray:
        s = x[..., :-1].astype(np.float64)
        g = self.gain
        if self.env_id == "Acrobot-v1":  # pump energy: torque with the second joint's velocity
            push = np.tanh(3.0 * s[..., 5])
            return (g * 2.0 * np.stack([-push, np.zeros_like(push), push], -1)).astype(np.float32)
        if self.env_id == "Pendulum-v1":  # energy-shaping swing-up, then a PD hold near the top
            cos, sin, vel = s[..., 0], s[..., 1], s[..., 2]
            theta = np.arctan2(sin, cos)
            energy = 0.5 * vel**2 + 10.0 * (cos - 1.0)
            swing = np.clip(-energy * vel, -2, 2)
            hold = np.clip(-10.0 * theta - 2.0 * vel, -2, 2)
            return (g * np.where(cos > 0.9, hold, swing))[..., None].astype(np.float32)
        if self.env_id == "InvertedPendulum-v5":  # PD on the pole's angle and velocity
            return (g * (2.0 * s[..., 1] + 0.3 * s[..., 3] + 0.1 * s[..., 0]))[..., None].astype(np.float32)
        if self.env_id == "LunarLander-v3":  # Gymnasium's own heuristic, as action preferences
            angle_targ = np.clip(s[..., 0] * 0.5 + s[..., 2], -0.4, 0.4)
            hover_targ = 0.55 * np.abs(s[..., 0])
            contact = (s[..., 6] + s[..., 7]) > 0
            angle_todo = np.where(contact, 0.0, (angle_targ - s[..., 4]) * 0.5 - s[..., 5])
            hover_todo = np.where(contact, -s[..., 3] * 0.5, (hover_targ - s[..., 1]) * 0.5 - s[..., 3] * 0.5)
            logits = np.stack([np.full_like(hover_todo, 0.05), angle_todo, hover_todo, -angle_todo], -1) * 40.0
            return (g * logits).astype(np.float32)
        raise KeyError(self.env_id)

    def gap(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - no two-action env here
        out = self.logits(x)
        return out[..., 1] - out[..., 0]


ENVS = ["Acrobot-v1", "Pendulum-v1", "InvertedPendulum-v5", "LunarLander-v3"]


def validation_returns(env_id: str, backend: str, seed: int, gain: float = 1.0) -> np.ndarray:
    from pgservice.engine.distributions import distribution_for

    cfg = build_config({"env": env_id, "env_backend": backend, "criterion": 0.0, "validation_threshold": 1.0})
    dist = distribution_for(describe_env(env_id, backend), cfg)
    pool = VectorEnvPool(env_id, backend)
    n = EPISODES.get(env_id, 300)
    try:
        env = pool.get(n)
        rng = np.random.default_rng(seed)
        actor = dist.step_actor(Heuristic(env_id, gain), rng, (1, n), "sample")
        return play(env, actor, 1, n, rng, record=False, distribution=dist).returns[0]
    finally:
        pool.close()


@pytest.mark.parametrize("env_id", ENVS)
def test_gymnasium_and_envpool_have_the_same_dynamics(env_id):
    assert describe_env(env_id, "envpool").backend == "envpool"
    gym_returns = validation_returns(env_id, "gymnasium", 11)
    envpool_returns = validation_returns(env_id, "envpool", 12)
    assert np.unique(gym_returns).size > 20, "a probe policy whose returns barely vary proves nothing"
    same = ks_2samp(gym_returns, envpool_returns)
    assert same.pvalue > ALPHA, (env_id, same, gym_returns.mean(), envpool_returns.mean())
    # power: the same test tells a weaker controller's returns from these
    weaker = validation_returns(env_id, "envpool", 13, gain=0.3)
    assert ks_2samp(gym_returns, weaker).pvalue < ALPHA, (env_id, gym_returns.mean(), weaker.mean())
