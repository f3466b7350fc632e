"""Actor and critic losses against hand computation, and their gradients."""

import torch

from pgservice.engine.losses import actor_loss, critic_loss, log_probs


def test_log_probs_are_the_clean_softmax():
    logits = torch.tensor([[[0.0, 1.0], [2.0, 0.0]]])
    actions = torch.tensor([[1, 0]])
    lp = log_probs(logits, actions)
    expected = torch.log(torch.softmax(logits, -1)).gather(-1, actions[..., None])[..., 0]
    torch.testing.assert_close(lp, expected)


def test_actor_loss_is_minus_mean_over_trajectories_of_sums():
    # R=1, f=2, T=3; trajectory 2 has length 2
    logp = torch.tensor([[[-0.1, -0.2, -0.3], [-1.0, -2.0, -9.0]]])
    w = torch.tensor([[[3.0, 2.0, 1.0], [5.0, 4.0, 7.0]]])
    mask = torch.tensor([[[1.0, 1, 1], [1, 1, 0]]])
    loss = actor_loss(logp, w, mask)
    l1 = 3 * -0.1 + 2 * -0.2 + 1 * -0.3
    l2 = 5 * -1.0 + 4 * -2.0
    torch.testing.assert_close(loss, torch.tensor([-(l1 + l2) / 2]))


def test_critic_loss_is_mean_over_trajectories_of_squared_error_sums():
    v = torch.tensor([[[1.0, 2.0], [0.0, 5.0]]])
    target = torch.tensor([[[2.0, 2.0], [3.0, 100.0]]])
    mask = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])
    torch.testing.assert_close(critic_loss(v, target, mask), torch.tensor([(1.0 + 0.0 + 9.0) / 2]))


def test_actor_gradient_matches_hand_derivative():
    # one step, two actions: d/dz of -w log softmax(z)_a = -w (onehot(a) - softmax(z))
    z = torch.tensor([[[[0.3, -0.2]]]], requires_grad=True)
    a = torch.tensor([[[1]]])
    w = torch.tensor([[[2.5]]])
    loss = actor_loss(log_probs(z, a), w, torch.ones(1, 1, 1)).sum()
    loss.backward()
    p = torch.softmax(z.detach(), -1)[0, 0, 0]
    expected = -2.5 * (torch.tensor([0.0, 1.0]) - p)
    torch.testing.assert_close(z.grad[0, 0, 0], expected)


def test_targets_and_weights_are_detached():
    v = torch.tensor([[[1.0]]], requires_grad=True)
    target = v * 3  # a target built from V must not carry gradient
    critic_loss(v, target, torch.ones(1, 1, 1)).sum().backward()
    torch.testing.assert_close(v.grad, torch.tensor([[[2 * (1.0 - 3.0)]]]))


def test_gradcheck_in_double():
    logits = torch.randn(2, 2, 3, 2, dtype=torch.float64, requires_grad=True)
    actions = torch.randint(0, 2, (2, 2, 3))
    w = torch.randn(2, 2, 3, dtype=torch.float64)
    mask = torch.ones(2, 2, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda z: actor_loss(log_probs(z, actions), w, mask), (logits,))
    v = torch.randn(2, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: critic_loss(x, w, mask), (v,))


def test_repetitions_get_independent_gradients():
    from pgservice.engine.policy import BatchedMLP

    net = BatchedMLP((4, 8, 2), seeds=[0, 1], stream=1)
    x = torch.randn(2, 5, 4)
    a = torch.randint(0, 2, (2, 5))
    w = torch.randn(2, 1, 5)
    loss = actor_loss(log_probs(net.forward(x).reshape(2, 1, 5, 2), a.reshape(2, 1, 5)), w, torch.ones(2, 1, 5))
    loss.sum().backward()
    g_batched = [p.grad[0].clone() for p in net.params]
    # repetition 0 alone gives the same gradient on its slice
    for p in net.params:
        p.grad = None
    loss0 = actor_loss(log_probs(net.forward(x).reshape(2, 1, 5, 2), a.reshape(2, 1, 5)), w, torch.ones(2, 1, 5))[0]
    loss0.backward()
    for g, p in zip(g_batched, net.params):
        torch.testing.assert_close(g, p.grad[0])
        assert (p.grad[1] == 0).all()


def test_two_action_log_probs_equal_log_softmax():
    logits = torch.randn(3, 7, 2, dtype=torch.float64)
    actions = torch.randint(0, 2, (3, 7))
    ref = torch.log_softmax(logits, -1).gather(-1, actions[..., None])[..., 0]
    torch.testing.assert_close(log_probs(logits, actions), ref)
    three = torch.randn(3, 7, 3, dtype=torch.float64)
    a3 = torch.randint(0, 3, (3, 7))
    torch.testing.assert_close(log_probs(three, a3), torch.log_softmax(three, -1).gather(-1, a3[..., None])[..., 0])
