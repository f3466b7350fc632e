"""The engine's CartPole step (engine/cartpole.py) returns Gymnasium's bits."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

from pgservice.engine.cartpole import GYMNASIUM_VECTOR_CLASS, FastCartPoleStep, make_vector_env
from pgservice.engine.envs import VectorEnvPool


def _actions(rng: np.random.Generator, obs: np.ndarray, steps: int) -> np.ndarray:
    """Random actions early, then mostly a balancing controller (episodes reach the time limit)."""
    balance = ((obs[:, 2] + 0.5 * obs[:, 3]) > 0).astype(np.int64)
    noise = rng.random(obs.shape[0]) < (0.5 if steps < 50 else 0.02)
    return np.where(noise, rng.integers(0, 2, obs.shape[0]), balance)


@pytest.mark.parametrize("env_id,num_envs,seed", [("CartPole-v1", 1, 0), ("CartPole-v1", 7, 1), ("CartPole-v1", 64, 2),
                                                  ("CartPole-v1", 200, 3), ("CartPole-v0", 33, 4)])
def test_same_bits_as_gymnasium(env_id, num_envs, seed):
    ours, theirs = make_vector_env(env_id, num_envs), gym.make_vec(env_id, num_envs=num_envs)
    assert type(ours) is FastCartPoleStep and type(theirs) is CartPoleVectorEnv
    assert ours.max_episode_steps == theirs.max_episode_steps
    rng = np.random.default_rng(seed)
    truncations = terminations = 0
    for episode_seed in (seed, seed + 100):  # a reset in between, as every rollout does
        a, _ = ours.reset(seed=episode_seed)
        b, _ = theirs.reset(seed=episode_seed)
        assert a.dtype == b.dtype and np.array_equal(a, b)
        for t in range(1200):
            act = _actions(rng, b, t)
            got, want = ours.step(act), theirs.step(act)
            for x, y in zip(got[:4], want[:4]):
                assert x.dtype == y.dtype and x.shape == y.shape
                assert np.array_equal(x, y), t
            assert got[0].tobytes() == want[0].tobytes()
            b = want[0]
            terminations += int(want[2].sum())
            truncations += int(want[3].sum())
        assert np.array_equal(ours.state, theirs.state) and np.array_equal(ours.steps, theirs.steps)
    # both ways an episode ends, and the autoresets after them, were compared
    assert terminations > 0 and truncations > 0
    # the same draws from the env's own random stream
    assert np.array_equal(ours.np_random.random(4), theirs.np_random.random(4))


def test_other_actions_take_gymnasiums_step():
    env = make_vector_env("CartPole-v1", 3)
    env.reset(seed=0)
    with pytest.raises(AssertionError):
        env.step(np.array([0.5, 0.0, 1.0]))  # floats: Gymnasium's own check refuses them


def test_only_exact_envs_are_sped_up():
    # A CartPole registered with Sutton and Barto's reward keeps Gymnasium's class.
    gym.register("pgservice-test/CartPoleSuttonBarto-v1",
                 entry_point="gymnasium.envs.classic_control.cartpole:CartPoleEnv",
                 vector_entry_point=GYMNASIUM_VECTOR_CLASS, max_episode_steps=500, kwargs={"sutton_barto_reward": True})
    try:
        env = make_vector_env("pgservice-test/CartPoleSuttonBarto-v1", 2)
        assert type(env) is CartPoleVectorEnv and env.num_envs == 2
    finally:
        gym.registry.pop("pgservice-test/CartPoleSuttonBarto-v1")
    assert type(make_vector_env("Acrobot-v1", 2)) is not FastCartPoleStep
    fast = make_vector_env("CartPole-v1", 3)
    assert type(fast) is FastCartPoleStep and fast.num_envs == 3 and fast.max_episode_steps == 500
    assert type(VectorEnvPool("CartPole-v1").get(4)) is FastCartPoleStep


def test_any_integer_action_pushes_as_gymnasiums_arithmetic_does():
    """Off the engine's path (it sends 0 and 1): any integer a pushes with sign(a - 0.5) * 10,
    as Gymnasium's step computes when its assertion is off (python -O)."""
    ours, theirs = make_vector_env("CartPole-v1", 16), gym.make_vec("CartPole-v1", num_envs=16)
    theirs.action_space.contains = lambda action: True  # Gymnasium's arithmetic without its assertion
    ours.reset(seed=5)
    theirs.reset(seed=5)
    rng = np.random.default_rng(5)
    for _ in range(300):
        act = rng.integers(-3, 4, 16)
        for x, y in zip(ours.step(act)[:4], theirs.step(act)[:4]):
            assert x.tobytes() == y.tobytes()


def test_an_action_of_another_shape_takes_gymnasiums_step():
    env = make_vector_env("CartPole-v1", 3)
    env.reset(seed=0)
    with pytest.raises(AssertionError):
        env.step(np.array([[0], [1], [1]]))  # (3, 1): Gymnasium's own check refuses it
