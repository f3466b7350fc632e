"""Rollouts: exactly one complete episode per env, masks, final observations, determinism."""

import gymnasium as gym
import numpy as np

from pgservice.engine.envs import VectorEnvPool
from pgservice.engine.rollout import play


def constant_policy(action_logits):
    def fn(obs):
        logits = np.asarray(action_logits, dtype=np.float32)
        return np.broadcast_to(logits, (*obs.shape[:-1], len(action_logits))).copy()

    return fn


def test_one_episode_per_env_with_masked_tail():
    pool = VectorEnvPool("CartPole-v1")
    env = pool.get(6)
    roll = play(env, constant_policy([0.0, 0.0]), 2, 3, np.random.default_rng(0), sigma=np.array([0.1, 0.1]))
    assert roll.actions.shape[:2] == (2, 3)
    assert roll.obs.shape[2] == roll.actions.shape[2] + 1
    # CartPole pays 1 per step: an episode's return is its length, padding excluded
    np.testing.assert_array_equal(roll.returns, roll.lengths)
    assert roll.mask.sum() == roll.lengths.sum() == roll.steps
    assert roll.terminated.all()  # random play never survives 500 steps
    pool.close()


def test_replaying_actions_in_a_single_env_gives_the_same_episode():
    """The recorded obs, actions and final observation are the env's own trajectory."""
    pool = VectorEnvPool("CartPole-v1")
    env = pool.get(4)
    roll = play(env, constant_policy([0.0, 0.3]), 1, 4, np.random.default_rng(5))
    single = gym.make("CartPole-v1").unwrapped
    for i in range(4):
        L = roll.lengths[0, i]
        single.reset()
        single.state = roll.obs[0, i, 0].astype(np.float64)
        for t in range(L):
            np.testing.assert_allclose(single.state, roll.obs[0, i, t], rtol=1e-5, atol=1e-6)
            obs, r, term, trunc, _ = single.step(int(roll.actions[0, i, t]))
        np.testing.assert_allclose(obs, roll.obs[0, i, L], rtol=1e-5, atol=1e-6)
        assert term
    pool.close()


def test_truncation_is_recorded_and_not_terminal():
    pool = VectorEnvPool("CartPole-v1")
    env = pool.get(2)

    def balancing(obs):  # push the cart towards where the pole falls: survives 500 steps
        theta, omega = obs[..., 2], obs[..., 3]
        push_right = (theta + 0.5 * omega) > 0
        logits = np.stack([np.where(push_right, -50.0, 50.0), np.where(push_right, 50.0, -50.0)], -1)
        return logits.astype(np.float32)

    roll = play(env, balancing, 1, 2, np.random.default_rng(0), greedy=True)
    assert (roll.lengths == 500).all()
    assert not roll.terminated.any()
    pool.close()


def test_same_seed_same_rollout():
    pool = VectorEnvPool("CartPole-v1")
    env = pool.get(20)
    a = play(env, constant_policy([0.1, 0.0]), 4, 5, np.random.default_rng(9), sigma=np.full(4, 0.05))
    b = play(env, constant_policy([0.1, 0.0]), 4, 5, np.random.default_rng(9), sigma=np.full(4, 0.05))
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.obs, b.obs)
    pool.close()


def test_general_action_count_env():
    pool = VectorEnvPool("Acrobot-v1")
    env = pool.get(3)
    roll = play(env, constant_policy([0.0, 0.0, 0.0]), 1, 3, np.random.default_rng(0), sigma=np.array([0.1]))
    assert set(np.unique(roll.actions[roll.mask])) <= {0, 1, 2}
    assert (roll.lengths <= 500).all()
    pool.close()
