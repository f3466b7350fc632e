"""Batched networks, the noise-then-sample exploration rule and the exported modules."""

import numpy as np
import pytest
import torch

from pgservice.engine.policy import BatchedMLP, explore_probabilities, sample_actions, softmax_numpy
from pgservice.engine.rollout import TwoActionSampler, two_action_actions


def test_numpy_forward_equals_torch_forward_and_exported_module():
    net = BatchedMLP((4, 64, 2), seeds=[3, 4, 5], stream=1)
    x = np.random.default_rng(0).standard_normal((3, 7, 4)).astype(np.float32)
    with torch.no_grad():
        ref = net.forward(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(net.numpy_policy().logits(x), ref, rtol=1e-5, atol=1e-6)
    mod = net.module(1, softmax=True)
    with torch.no_grad():
        probs = mod(torch.from_numpy(x[1])).numpy()
    np.testing.assert_allclose(probs, softmax_numpy(ref[1].copy()), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("hidden", [(64,), (16, 8), ()])
def test_rollout_policy_gap_equals_the_torch_logit_difference(hidden):
    """NumpyPolicy.gap, on plain inputs and on the rollout's inputs with a ones column
    (first bias folded in), is l1 - l0 of the torch forward; logits() likewise."""
    net = BatchedMLP((4, *hidden, 2), seeds=[3, 4, 5], stream=1)
    x = np.random.default_rng(0).standard_normal((3, 7, 4)).astype(np.float32)
    with torch.no_grad():
        ref = net.forward(torch.from_numpy(x)).numpy()
    ones = np.concatenate([x, np.ones((3, 7, 1), np.float32)], axis=2)
    for rows in (slice(None), slice(1, 2)):
        policy = net.numpy_policy(rows)
        want = (ref[..., 1] - ref[..., 0])[rows]
        np.testing.assert_allclose(policy.gap(x[rows]), want, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(policy.gap(ones[rows]), want, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(policy.logits(ones[rows]), ref[rows], rtol=1e-5, atol=1e-5)


def test_initial_weights_depend_on_the_repetition_seed_only():
    a = BatchedMLP((4, 8, 2), seeds=[0, 1, 2], stream=1)
    b = BatchedMLP((4, 8, 2), seeds=[2, 9], stream=1)
    for pa, pb in zip(a.params, b.params):
        torch.testing.assert_close(pa[2], pb[0])
        assert not torch.equal(pa[0], pa[1])


def test_keep_drops_rows_and_finite_flags_nan():
    net = BatchedMLP((4, 8, 2), seeds=[0, 1, 2], stream=1)
    row2 = [p.detach()[2].clone() for p in net.params]
    with torch.no_grad():
        net.params[0][1, 0, 0] = float("nan")
    assert net.finite().tolist() == [True, False, True]
    net.keep([0, 2])
    assert net.repetitions == 2
    for p, ref in zip(net.params, row2):
        torch.testing.assert_close(p.detach()[1], ref)
    assert net.finite().all()


def test_exploration_adds_noise_to_probabilities_and_clips():
    probs = np.array([[0.9, 0.1]])
    noise = np.array([[0.05, -0.3]])
    out = explore_probabilities(probs, 1.0, noise)
    np.testing.assert_allclose(out, [[0.95, 0.0]])
    # all clipped: fall back to the clean probabilities
    np.testing.assert_allclose(explore_probabilities(probs, 1.0, np.array([[-2.0, -2.0]])), probs)


def test_inverse_cdf_sampling_frequencies():
    rng = np.random.default_rng(1)
    w = np.tile(np.array([0.2, 0.0, 0.6]), (100_000, 1))  # unnormalised: 0.25 / 0 / 0.75
    a = sample_actions(w, rng.random(100_000))
    counts = np.bincount(a, minlength=3) / a.size
    np.testing.assert_allclose(counts, [0.25, 0.0, 0.75], atol=0.01)


def test_two_action_fast_path_matches_the_general_rule():
    rng = np.random.default_rng(2)
    logits = rng.standard_normal((3, 50_000, 2))
    noise = 0.1 * rng.standard_normal((3, 50_000, 2))
    u = rng.random((3, 50_000))
    gap = logits[..., 1] - logits[..., 0]
    general = sample_actions(explore_probabilities(softmax_numpy(logits.copy()), 1.0, noise), u)
    fast = two_action_actions(gap, 1.0 + noise[..., 0], noise[..., 1], u)
    assert (general != fast).mean() < 1e-4
    clean = two_action_actions(gap, None, None, u)
    assert (sample_actions(softmax_numpy(logits.copy()), u) != clean).mean() < 1e-4
    # both weights clipped: the clean probabilities decide
    dead = two_action_actions(np.array([0.0, 0.0]), np.array([-1.0, -1.0]), np.array([-1.0, -1.0]),
                              np.array([0.2, 0.7]))
    assert dead.tolist() == [0, 1]


@pytest.mark.parametrize("sigmas,explicit", [([0.03, 0.0449, 0.0671, 0.1], False), ([0.05, 0.2, 0.5, 2.0], True)])
def test_rollout_sampler_takes_the_reference_rules_decisions(sigmas, explicit):
    """The rollout's sampler (thresholds on the logit gap, or the explicit rule where both
    weights can clip) against two_action_actions on the same draws, step by step."""
    shape = (4, 2500)
    sigma = np.array(sigmas).reshape(-1, 1, 1)
    sampler = TwoActionSampler(np.random.default_rng(7), shape, sigma)
    ref_rng = np.random.default_rng(7)
    noise = ref_rng.standard_normal((64, *shape, 2)) * sigma
    u = ref_rng.random((64, *shape))
    gaps = (np.random.default_rng(8).standard_normal((64, *shape)) * 3).astype(np.float32)
    differ = 0
    got = np.empty(shape, dtype=np.int64)
    for i in range(64):
        sampler(gaps[i], got)
        want = two_action_actions(gaps[i], 1.0 + noise[i, ..., 0], noise[i, ..., 1], u[i])
        differ += int((got != want).sum())
    assert (sampler.explicit is not None) is explicit
    assert differ <= 2  # only where a draw sits within rounding of the threshold
    # the clean policy (no noise), decision by decision: action 1 iff u >= 1 - p1
    clean = TwoActionSampler(np.random.default_rng(3), shape, None)
    clean_u = np.random.default_rng(3).random((64, *shape))
    for i in range(64):
        clean(gaps[i], got)
        want = two_action_actions(gaps[i], None, None, clean_u[i])
        assert int((got != want).sum()) <= 2
    assert 0.3 < got.mean() < 0.7
