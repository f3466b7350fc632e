"""Action distributions: log-probabilities against torch.distributions, the exploration rule,
the clean action, clipping to the Box only when sent to the env, and the learned log-std."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from pgservice.engine.config import build_config
from pgservice.engine.distributions import Categorical, DiagonalGaussian, distribution_for
from pgservice.engine.envs import VectorEnvPool, describe_env
from pgservice.engine.learner import Learner
from pgservice.engine.policy import BatchedMLP
from pgservice.engine.rollout import play
from pgservice.errors import ConfigError


class ConstantPolicy:
    """A NumpyPolicy stand-in: the same output for every input (x carries a ones column)."""

    def __init__(self, out):
        self.out = np.asarray(out, dtype=np.float32)

    def logits(self, x):
        return np.broadcast_to(self.out, (*x.shape[:-1], self.out.size)).copy()

    def gap(self, x):
        o = self.logits(x)
        return o[..., 1] - o[..., 0]


def test_categorical_log_prob_is_torch_categorical():
    logits = torch.randn(3, 7, 5)
    actions = torch.randint(0, 5, (3, 7))
    ours = Categorical(5).log_prob(logits, actions)
    ref = torch.distributions.Categorical(logits=logits).log_prob(actions)
    torch.testing.assert_close(ours, ref)
    two = torch.randn(2, 4, 2)
    a2 = torch.randint(0, 2, (2, 4))
    torch.testing.assert_close(Categorical(2).log_prob(two, a2),
                               torch.distributions.Categorical(logits=two).log_prob(a2))


def test_gaussian_log_prob_is_torch_normal():
    mean = torch.randn(3, 6, 2)
    std = torch.rand(3, 1, 2) + 0.1
    actions = mean + std * torch.randn(3, 6, 2) * 3  # some far in the tails
    ours = DiagonalGaussian([-1, -2], [1, 2], [1, 2]).log_prob(mean, actions, std)
    ref = torch.distributions.Normal(mean, std.expand_as(mean)).log_prob(actions).sum(-1)
    torch.testing.assert_close(ours, ref)


def test_gaussian_exploration_is_mean_plus_sigma_times_scale():
    dist = DiagonalGaussian([-2.0, -0.5], [2.0, 0.5], [2.0, 0.5])
    mu = np.array([0.3, -0.1], dtype=np.float32)
    sigma = 0.2
    std = np.tile(dist.std(sigma), (3, 1))  # [R, A]
    actor = dist.step_actor(ConstantPolicy(mu), np.random.default_rng(0), (3, 400), "explore", std)
    out = np.empty((3 * 400, 2), dtype=np.float32)
    draws = []
    for _ in range(70):  # more than one chunk of draws
        actor(np.ones((3, 400, 5), np.float32), out)
        draws.append(out.copy())
    a = np.concatenate(draws)
    np.testing.assert_allclose(a.mean(0), mu, atol=0.01)
    np.testing.assert_allclose(a.std(0), sigma * np.array([2.0, 0.5]), rtol=0.02)
    for mode in ("sample", "greedy"):  # validation acts with the mean
        clean = dist.step_actor(ConstantPolicy(mu), np.random.default_rng(0), (3, 400), mode)
        clean(np.ones((3, 400, 5), np.float32), out)
        np.testing.assert_array_equal(out, np.broadcast_to(mu, out.shape))


def test_categorical_exploration_follows_the_noisy_probabilities():
    """N actions: clean sampling matches the softmax; with sigma the empirical frequencies
    match the report's rule (noise on probabilities, clip, renormalise) by Monte Carlo."""
    logits = np.array([0.5, -0.3, 1.2], dtype=np.float32)
    p = np.exp(logits) / np.exp(logits).sum()
    dist = Categorical(3)
    out = np.empty(2000, dtype=np.int64)
    clean = dist.step_actor(ConstantPolicy(logits), np.random.default_rng(1), (1, 2000), "sample")
    counts = np.zeros(3)
    for _ in range(20):
        clean(np.ones((1, 2000, 4), np.float32), out)
        counts += np.bincount(out, minlength=3)
    np.testing.assert_allclose(counts / counts.sum(), p, atol=0.01)
    sigma = 0.5
    noisy = dist.step_actor(ConstantPolicy(logits), np.random.default_rng(2), (1, 2000), "explore", np.array([sigma]))
    counts = np.zeros(3)
    for _ in range(20):
        noisy(np.ones((1, 2000, 4), np.float32), out)
        counts += np.bincount(out, minlength=3)
    g = np.random.default_rng(3).standard_normal((400_000, 3)) * sigma
    w = np.maximum(p + g, 0)
    ok = w.sum(1) > 0
    expected = (w[ok] / w[ok].sum(1, keepdims=True)).mean(0)
    np.testing.assert_allclose(counts / counts.sum(), expected, atol=0.01)
    assert np.abs(expected - p).max() > 0.03  # the noise changes the action frequencies
    greedy = dist.step_actor(ConstantPolicy(logits), np.random.default_rng(2), (1, 2000), "greedy")
    greedy(np.ones((1, 2000, 4), np.float32), out)
    assert (out == 2).all()


def test_box_actions_are_clipped_only_when_sent_to_the_env():
    """A mean far outside Pendulum's [-2, 2]: the rollout records the unclipped sample, the
    env is sent the clipped action (replayed in a single env with the clipped torque)."""
    info = describe_env("Pendulum-v1", "gymnasium")
    dist = distribution_for(info, build_config({"env": "Pendulum-v1", "criterion": -200, "validation_threshold": -200}))
    assert isinstance(dist, DiagonalGaussian)
    np.testing.assert_array_equal(dist.scale, [2.0])
    pool = VectorEnvPool("Pendulum-v1")
    env = pool.get(2)
    rng = np.random.default_rng(0)
    actor = dist.step_actor(ConstantPolicy([5.0]), rng, (1, 2), "explore", np.array([[0.1]]))
    roll = play(env, actor, 1, 2, rng, distribution=dist)
    assert roll.actions.shape == (1, 2, 200, 1) and roll.actions.dtype == np.float32
    assert (roll.actions > 4.0).all()  # unclipped in the record
    single = gym.make("Pendulum-v1").unwrapped
    single.reset()
    single.state = np.array([np.arctan2(roll.obs[0, 0, 0, 1], roll.obs[0, 0, 0, 0]), roll.obs[0, 0, 0, 2]])
    for t in range(5):
        obs, r, *_ = single.step(np.array([2.0], dtype=np.float32))
        np.testing.assert_allclose(obs, roll.obs[0, 0, t + 1], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(r, roll.rewards[0, 0, t], rtol=1e-5, atol=1e-5)
    pool.close()


def test_box_scale_comes_from_the_bounds_or_action_scale():
    info = describe_env("Pendulum-v1", "gymnasium")
    base = {"env": "Pendulum-v1", "criterion": -200, "validation_threshold": -200}
    dist = distribution_for(info, build_config({**base, "action_scale": [0.5]}))
    np.testing.assert_array_equal(dist.scale, [0.5])
    with pytest.raises(ConfigError, match="action_scale.*1 action dimensions"):
        distribution_for(info, build_config({**base, "action_scale": [0.5, 1.0]}))
    unbounded = describe_env("Pendulum-v1", "gymnasium").__class__(
        **{**describe_env("Pendulum-v1", "gymnasium").__dict__, "action_low": (-np.inf,), "action_high": (np.inf,)})
    with pytest.raises(ConfigError, match="unbounded"):
        distribution_for(unbounded, build_config(base))
    with pytest.raises(ConfigError, match="for Box actions"):
        distribution_for(describe_env("CartPole-v1"), build_config({"action_std": "learned"}))


def test_learned_log_std_trains_and_travels_with_the_network():
    net = BatchedMLP((3, 8, 2), seeds=[0, 1, 2], stream=1)
    learner = Learner(net, lr=0.05, log_std=np.log([0.3, 0.6]))
    np.testing.assert_allclose(learner.std(), np.tile([0.3, 0.6], (3, 1)), rtol=1e-6)
    dist = DiagonalGaussian([-1, -1], [1, 1], [1, 1], learned_std=True)
    x = torch.randn(3, 16, 3)
    actions = torch.zeros(3, 16, 2)  # the mean starts near 0: a smaller std is more likely
    for _ in range(20):
        learner.zero_grad()
        loss = -dist.log_prob(net.forward(x), actions, learner.log_std.exp()).sum()
        loss.backward()
        learner.step()
    assert (learner.std() < np.array([0.3, 0.6])).all()
    state = learner.state_dict()
    learner.keep([2, 0])
    assert learner.std().shape == (2, 2)
    np.testing.assert_allclose(learner.std(), state["log_std"][[2, 0], 0].exp().numpy())
    assert learner.opt.state[learner.log_std]["exp_avg"].shape == (2, 1, 2)
    other = Learner(BatchedMLP((3, 8, 2), seeds=[5, 6, 7], stream=1), lr=0.05, log_std=np.zeros(2))
    other.load_state_dict(state)
    np.testing.assert_allclose(other.std(), state["log_std"][:, 0].exp().numpy())

