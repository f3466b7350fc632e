"""Reward-to-go, n-step targets and the four variants' weights against hand computation."""

import numpy as np
import pytest

from pgservice.engine.returns import actor_weights_and_critic_targets, n_step_targets, reward_to_go

G = 0.9


def test_reward_to_go_by_hand_with_padding():
    rewards = np.array([[1.0, 2.0, 3.0, 99.0]])  # the 99 is padding past length 3
    out = reward_to_go(rewards, np.array([3]), G)
    expected = [1 + G * 2 + G * G * 3, 2 + G * 3, 3.0, 0.0]
    np.testing.assert_allclose(out[0], expected)


def test_reward_to_go_batched_leading_axes():
    rewards = np.ones((2, 3, 5))
    lengths = np.array([[5, 1, 3], [2, 4, 5]])
    out = reward_to_go(rewards, lengths, 1.0)
    for r in range(2):
        for f in range(3):
            L = lengths[r, f]
            np.testing.assert_allclose(out[r, f, :L], np.arange(L, 0, -1))
            assert (out[r, f, L:] == 0).all()


def _values(*v):
    return np.array([list(v)], dtype=np.float64)


def test_n_step_inside_episode_bootstraps_gamma_n_v():
    # length 5, n = 2: R_2(t) = r_t + G r_{t+1} + G^2 V(s_{t+2}) while t+2 < 5
    r = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]])
    v = _values(10, 20, 30, 40, 50, 60)  # V(s_0..s_5); s_5 is the final observation
    out = n_step_targets(r, v, np.array([5]), np.array([True]), G, 2)
    assert out[0, 0] == pytest.approx(1 + G * 2 + G**2 * 30)
    assert out[0, 2] == pytest.approx(3 + G * 4 + G**2 * 50)
    # t = 3: t+n = 5 = L reaches the end; terminated, so nothing is bootstrapped
    assert out[0, 3] == pytest.approx(4 + G * 5)
    assert out[0, 4] == pytest.approx(5.0)


def test_n_step_truncation_bootstraps_final_observation_by_default():
    r = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]])
    v = _values(10, 20, 30, 40, 50, 60)
    out = n_step_targets(r, v, np.array([5]), np.array([False]), G, 2)
    assert out[0, 2] == pytest.approx(3 + G * 4 + G**2 * 50)  # inside: unchanged
    assert out[0, 3] == pytest.approx(4 + G * 5 + G**2 * 60)  # t+n = L: gamma^n V(s_L)
    assert out[0, 4] == pytest.approx(5 + G * 60)  # t+n > L: gamma^(L-t) V(s_L)


def test_n_step_truncation_cut_is_the_authors_reading():
    r = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]])
    v = _values(10, 20, 30, 40, 50, 60)
    out = n_step_targets(r, v, np.array([5]), np.array([False]), G, 2, bootstrap_truncation=False)
    assert out[0, 3] == pytest.approx(4 + G * 5)
    assert out[0, 4] == pytest.approx(5.0)


def test_n_longer_than_episode_is_monte_carlo_at_termination():
    r = np.array([[1.0, 1.0, 1.0, 0.0, 0.0]])  # length 3, padded to 5
    v = _values(7, 7, 7, 7, 7, 7)
    out = n_step_targets(r, v, np.array([3]), np.array([True]), G, 100)
    np.testing.assert_allclose(out[0], [1 + G + G * G, 1 + G, 1, 0, 0])
    mc = reward_to_go(r, np.array([3]), G)
    np.testing.assert_allclose(out, mc)


def test_n_longer_than_episode_truncated_bootstraps_from_end():
    r = np.array([[1.0, 1.0, 1.0]])
    v = _values(0, 0, 0, 8)
    out = n_step_targets(r, v, np.array([3]), np.array([False]), G, 100)
    np.testing.assert_allclose(out[0], [1 + G + G * G + G**3 * 8, 1 + G + G * G * 8, 1 + G * 8])


def test_n_equals_one_is_td0():
    r = np.array([[1.0, 2.0, 3.0]])
    v = _values(5, 6, 7, 8)
    out = n_step_targets(r, v, np.array([3]), np.array([True]), G, 1)
    np.testing.assert_allclose(out[0], [1 + G * 6, 2 + G * 7, 3])


@pytest.mark.parametrize("variant", ["reinforce", "ac-baseline", "ac-bootstrap", "ac-full"])
def test_variant_weights_and_targets(variant):
    r = np.array([[[1.0, 1.0, 1.0, 0.0]]])
    v = np.array([[[2.0, 3.0, 4.0, 5.0, 6.0]]])
    lengths = np.array([[3]])
    term = np.array([[True]])
    w, target = actor_weights_and_critic_targets(variant, r, v if variant != "reinforce" else None, lengths, term, G, 2)
    mc = np.array([1 + G + G * G, 1 + G, 1, 0])
    nstep = np.array([1 + G + G * G * 4, 1 + G, 1, 0])  # s_2 has V = 4; t=1,2 reach the end
    vt = np.array([2.0, 3.0, 4.0, 0.0])
    expected = {
        "reinforce": (mc, None),
        "ac-baseline": (mc - vt, mc),
        "ac-bootstrap": (nstep, nstep),
        "ac-full": (nstep - vt, nstep),
    }[variant]
    np.testing.assert_allclose(w[0, 0], expected[0])
    if expected[1] is None:
        assert target is None
    else:
        np.testing.assert_allclose(target[0, 0], expected[1])
