"""Batched networks, the noise-then-sample exploration rule and the exported modules."""

import numpy as np
import torch

from pgservice.engine.policy import BatchedMLP, explore_probabilities, sample_actions, softmax_numpy
from pgservice.engine.rollout import _two_action_step


def test_numpy_forward_equals_torch_forward_and_exported_module():
    net = BatchedMLP((4, 64, 2), seeds=[3, 4, 5], stream=1)
    x = np.random.default_rng(0).standard_normal((3, 7, 4)).astype(np.float32)
    with torch.no_grad():
        ref = net.forward(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(net.forward_numpy(x), ref, rtol=1e-5, atol=1e-6)
    mod = net.module(1, softmax=True)
    with torch.no_grad():
        probs = mod(torch.from_numpy(x[1])).numpy()
    np.testing.assert_allclose(probs, softmax_numpy(ref[1].copy()), rtol=1e-5, atol=1e-6)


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
    general = sample_actions(explore_probabilities(softmax_numpy(logits.copy()), 1.0, noise), u)
    fast = _two_action_step(logits, noise, u)
    assert (general != fast).mean() < 1e-4
    clean = _two_action_step(logits, None, u)
    assert (sample_actions(softmax_numpy(logits.copy()), u) != clean).mean() < 1e-4
