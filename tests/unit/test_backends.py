"""Gymnasium and EnvPool give the same dynamics.

Where Gymnasium's env can be put in the state an observation shows (Acrobot, Pendulum,
InvertedPendulum: there the observation is the whole state), every step EnvPool takes under
a probe policy is taken again by Gymnasium's env from that state with the same action: the
next observation, the reward and the termination agree to float32 precision, and the same
comparison against the env with a small physical change (PERTURBATION, 5 %) does not.

LunarLander's Box2D state (terrain, legs) is not in its observation. There: a step without
engines in the air changes the vertical velocity by gravity alone, the same in every state;
its median over some thousand such steps agrees between the backends to 0.1 % and moves by
~5 % with 5 % more gravity. And the probe policy's validation-return distributions on the two
backends do not differ (two-sample KS test, alpha 0.01), a test that at these sizes tells
them from those with 15 % more gravity (not with 5 %: p 0.36 there). The reset distributions
and time limits of the other three envs are not compared here."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.stats import ks_2samp

from pgservice.engine.config import build_config
from pgservice.engine.envs import VectorEnvPool, describe_env
from pgservice.engine.rollout import play

ALPHA = 0.01
EPISODES = 150  # per validation (LunarLander: its episodes are long and slow)
PERTURBATION = 0.05  # the small physical change: gravity (Acrobot: the second link's mass) 5 % larger
RETURNS_PERTURBATION = 0.15  # the change the LunarLander returns test is shown to see
STEP_TOLERANCE = 1e-5  # float32 observations (EnvPool's): a step from the same state agrees to ~1e-6


class Heuristic:
    """A fixed controller in NumpyPolicy's shape (inputs carry a ones column): logits for a
    Discrete env (sampled, so returns vary), the mean action for a Box env."""

    def __init__(self, env_id: str) -> None:
        self.env_id = env_id

    def logits(self, x: np.ndarray) -> np.ndarray:
        s = x[..., :-1].astype(np.float64)
        if self.env_id == "Acrobot-v1":  # pump energy: torque with the second joint's velocity
            push = np.tanh(3.0 * s[..., 5])
            return (2.0 * np.stack([-push, np.zeros_like(push), push], -1)).astype(np.float32)
        if self.env_id == "Pendulum-v1":  # energy-shaping swing-up, then a PD hold near the top
            cos, sin, vel = s[..., 0], s[..., 1], s[..., 2]
            theta = np.arctan2(sin, cos)
            energy = 0.5 * vel**2 + 10.0 * (cos - 1.0)
            swing = np.clip(-energy * vel, -2, 2)
            hold = np.clip(-10.0 * theta - 2.0 * vel, -2, 2)
            return np.where(cos > 0.9, hold, swing)[..., None].astype(np.float32)
        if self.env_id == "InvertedPendulum-v5":  # PD on the pole's angle and velocity
            return (2.0 * s[..., 1] + 0.3 * s[..., 3] + 0.1 * s[..., 0])[..., None].astype(np.float32)
        if self.env_id == "LunarLander-v3":  # Gymnasium's own heuristic, as action preferences
            angle_targ = np.clip(s[..., 0] * 0.5 + s[..., 2], -0.4, 0.4)
            hover_targ = 0.55 * np.abs(s[..., 0])
            contact = (s[..., 6] + s[..., 7]) > 0
            angle_todo = np.where(contact, 0.0, (angle_targ - s[..., 4]) * 0.5 - s[..., 5])
            hover_todo = np.where(contact, -s[..., 3] * 0.5, (hover_targ - s[..., 1]) * 0.5 - s[..., 3] * 0.5)
            logits = np.stack([np.full_like(hover_todo, 0.05), angle_todo, hover_todo, -angle_todo], -1) * 40.0
            return logits.astype(np.float32)
        raise KeyError(self.env_id)

    def gap(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - no two-action env here
        out = self.logits(x)
        return out[..., 1] - out[..., 0]


def perturb(env: gym.Env, env_id: str, size: float = PERTURBATION) -> gym.Env:
    """The env (unwrapped) with a physical change: `size` more gravity, or for Acrobot (whose
    gravity is a constant of its equations) a second link `size` heavier."""
    u = env.unwrapped
    if env_id == "Acrobot-v1":
        u.LINK_MASS_2 = 1.0 * (1 + size)
    elif env_id == "Pendulum-v1":
        u.g = 10.0 * (1 + size)
    elif env_id == "InvertedPendulum-v5":
        u.model.opt.gravity[2] *= 1 + size
    elif env_id == "LunarLander-v3":
        u.gravity = -10.0 * (1 + size)  # read when reset() builds the Box2D world
    else:
        raise KeyError(env_id)
    return env


def validation_returns(env_id: str, backend: str, seed: int, perturbed: float = 0.0) -> np.ndarray:
    """A validation's returns of the probe policy, as the trainer plays one (engine/rollout.py)."""
    from pgservice.engine.distributions import distribution_for

    cfg = build_config({"env": env_id, "env_backend": backend, "criterion": 0.0, "validation_threshold": 1.0})
    dist = distribution_for(describe_env(env_id, backend), cfg)
    pool = VectorEnvPool(env_id, backend)
    n = EPISODES
    try:
        env = pool.get(n)
        if perturbed:
            for sub in env.envs:  # Gymnasium's SyncVectorEnv: the env has no vectorised class of its own
                perturb(sub, env_id, perturbed)
        rng = np.random.default_rng(seed)
        actor = dist.step_actor(Heuristic(env_id), rng, (1, n), "sample")
        return play(env, actor, 1, n, rng, record=False, distribution=dist).returns[0]
    finally:
        pool.close()


def test_lunar_lander_returns_agree_and_the_test_sees_more_gravity():
    env_id = "LunarLander-v3"
    assert describe_env(env_id, "envpool").backend == "envpool"
    gym_returns = validation_returns(env_id, "gymnasium", 11)
    envpool_returns = validation_returns(env_id, "envpool", 12)
    assert np.unique(gym_returns).size > 20, "a probe policy whose returns barely vary proves nothing"
    same = ks_2samp(gym_returns, envpool_returns)
    assert same.pvalue > ALPHA, (same, gym_returns.mean(), envpool_returns.mean())
    # power: the same test, at the same sizes, tells EnvPool's returns from those with more gravity
    heavier = validation_returns(env_id, "gymnasium", 13, perturbed=RETURNS_PERTURBATION)
    assert ks_2samp(envpool_returns, heavier).pvalue < ALPHA, (envpool_returns.mean(), heavier.mean())


def free_fall(backend: str, perturbed: float = 0.0, n: int = 32, steps: int = 150, seed: int = 1) -> float:
    """LunarLander: the median change of the vertical velocity (observation 3) over the steps
    with no engine (action 0; the others by the probe, so the lander flies about) that start
    and end with neither leg on the ground."""
    pool = VectorEnvPool("LunarLander-v3", backend)
    rng = np.random.default_rng(seed)
    probe, changes = Heuristic("LunarLander-v3"), []
    try:
        env = pool.get(n)
        if perturbed:
            for sub in env.envs:
                perturb(sub, "LunarLander-v3", perturbed)
        obs, _ = env.reset(seed=seed)
        resetting = np.zeros(n, dtype=bool)
        for _ in range(steps):
            action = probe.logits(np.concatenate([obs, np.ones((n, 1), obs.dtype)], 1)).argmax(1)
            action = np.where(rng.random(n) < 0.5, 0, action)
            nxt, _, term, trunc, _ = env.step(action)
            falling = ~resetting & ~term & (action == 0) & (obs[:, 6:8] == 0).all(1) & (nxt[:, 6:8] == 0).all(1)
            changes.append(nxt[falling, 3] - obs[falling, 3])
            resetting = term | trunc
            obs = nxt
    finally:
        pool.close()
    changes = np.concatenate(changes)
    assert len(changes) > 1000, len(changes)
    return float(np.median(changes))


def test_lunar_lander_falls_alike():
    gym_fall, envpool_fall = free_fall("gymnasium"), free_fall("envpool")
    assert abs(envpool_fall - gym_fall) < 1e-3 * abs(gym_fall), (gym_fall, envpool_fall)
    heavier = free_fall("gymnasium", perturbed=PERTURBATION)  # the check sees 5 % more gravity
    assert heavier / gym_fall - 1 > PERTURBATION / 2, (gym_fall, heavier)


def set_state(env: gym.Env, env_id: str, obs: np.ndarray) -> None:
    """Gymnasium's env (unwrapped) put in the state `obs` shows."""
    u, o = env.unwrapped, obs.astype(np.float64)
    if env_id == "Acrobot-v1":  # [cos t1, sin t1, cos t2, sin t2, dt1, dt2] of state [t1, t2, dt1, dt2]
        u.state = np.array([math.atan2(o[1], o[0]), math.atan2(o[3], o[2]), o[4], o[5]])
    elif env_id == "Pendulum-v1":  # [cos t, sin t, dt] of state [t, dt]
        u.state = np.array([math.atan2(o[1], o[0]), o[2]])
    elif env_id == "InvertedPendulum-v5":  # [qpos, qvel]
        u.set_state(o[:2], o[2:])
    else:
        raise KeyError(env_id)


def envpool_steps(env_id: str, n: int = 16, steps: int = 100, seed: int = 1):
    """EnvPool's steps under the probe policy (its actions sampled, or its mean action with
    noise, clipped to the Box): (observation, action, next observation, reward, terminated),
    the steps that start an episode after a done (NEXT_STEP autoreset) left out."""
    pool = VectorEnvPool(env_id, "envpool")
    rng = np.random.default_rng(seed)
    probe, out = Heuristic(env_id), []
    try:
        env = pool.get(n)
        space = env.single_action_space
        obs, _ = env.reset(seed=seed)
        resetting = np.zeros(n, dtype=bool)
        for _ in range(steps):
            logits = probe.logits(np.concatenate([obs, np.ones((n, 1), obs.dtype)], 1)).astype(np.float64)
            if isinstance(space, gym.spaces.Discrete):
                p = np.exp(logits - logits.max(1, keepdims=True))
                p /= p.sum(1, keepdims=True)
                action = np.minimum((p.cumsum(1) < rng.random((n, 1))).sum(1), p.shape[1] - 1)
            else:
                action = np.clip(logits + rng.normal(0.0, 0.3, logits.shape), space.low, space.high).astype(np.float32)
            nxt, reward, term, trunc, _ = env.step(action)
            out += [(obs[i], action[i], nxt[i], reward[i], term[i]) for i in range(n) if not resetting[i]]
            resetting = term | trunc
            obs = nxt
    finally:
        pool.close()
    return out


def worst_step(env_id: str, steps, perturbed: bool = False) -> tuple[float, float, int]:
    """Gymnasium's env takes each step again from its state: the largest difference in the
    next observation and in the reward, and how many terminations differ."""
    env = gym.make(env_id)
    env.reset(seed=0)
    if perturbed:
        perturb(env, env_id)
    worst_obs = worst_reward = 0.0
    terminations = 0
    try:
        for obs, action, nxt, reward, term in steps:
            set_state(env, env_id, obs)
            mine, my_reward, my_term, _, _ = env.unwrapped.step(action)
            worst_obs = max(worst_obs, float(np.abs(np.asarray(mine, np.float64) - nxt).max()))
            worst_reward = max(worst_reward, abs(float(my_reward) - float(reward)))
            terminations += bool(my_term) != bool(term)
    finally:
        env.close()
    return worst_obs, worst_reward, terminations


@pytest.mark.parametrize("env_id", ["Acrobot-v1", "Pendulum-v1", "InvertedPendulum-v5"])
def test_each_envpool_step_is_gymnasiums_from_the_same_state(env_id):
    steps = envpool_steps(env_id)
    assert len(steps) > 1000
    worst = worst_step(env_id, steps)
    assert worst[0] < STEP_TOLERANCE and worst[1] < STEP_TOLERANCE and worst[2] == 0, (env_id, worst)
    # the comparison sees the small physical change
    changed = worst_step(env_id, steps, perturbed=True)
    assert changed[0] > 100 * STEP_TOLERANCE, (env_id, changed)
