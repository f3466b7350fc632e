"""Actor and critic losses (Algorithms 1 and 2), one value per repetition.

Shapes: [R, f, T] with R repetitions, f trajectories per update, T steps. Each loss is the
mean over the f trajectories of the per-trajectory sum over steps (SPEC.md); summing the
returned [R] vector and back-propagating gives every repetition its own gradient, because
each repetition owns its slice of the batched parameters.
"""

from __future__ import annotations

import math

import torch

LOG_2PI = math.log(2.0 * math.pi)


def log_probs(logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log pi(a_t|s_t) of the clean softmax (SPEC.md: the noise does not enter the loss).

    With two actions, log softmax(l)_a = -softplus((1 - 2a)(l_1 - l_0)): the same value,
    computed over [..] instead of [.., 2] (log_softmax over a last axis of 2 is slow on CPU).
    """
    if logits.shape[-1] == 2:
        sign = 1.0 - 2.0 * actions.to(logits.dtype)
        return -torch.nn.functional.softplus(sign * (logits[..., 1] - logits[..., 0]))
    return torch.log_softmax(logits, dim=-1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def noisy_log_probs(logits: torch.Tensor, actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """log q(a_t|s_t) of the distribution the action was sampled from: w = max(softmax(l) + g, 0),
    q = w / sum(w), with the step's noise g ([..., n], already times sigma); where every weight
    clipped to zero the clean softmax was used (policy.explore_probabilities). The gradient
    flows through the softmax; a clipped weight has none."""
    p = torch.softmax(logits, dim=-1)
    w = torch.clamp(p + noise.to(p.dtype), min=0.0)
    total = w.sum(-1, keepdim=True)
    dead = total <= 0.0
    w = torch.where(dead, p, w)
    total = torch.where(dead, torch.ones_like(total), total)
    chosen = w.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    return torch.log(chosen.clamp_min(torch.finfo(p.dtype).tiny)) - torch.log(total.squeeze(-1))


def gaussian_log_prob(mean: torch.Tensor, actions: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(a; mean, diag(std^2)) summed over the last (action) axis: [..., A] -> [...].

    std broadcasts against mean (one per repetition and dimension, [R, 1, A]); it carries a
    gradient when it is learned (DiagonalGaussian, action_std: learned).
    """
    z = (actions - mean) / std
    return (-0.5 * z * z - torch.log(std) - 0.5 * LOG_2PI).sum(-1)


def _per_repetition_mean(x: torch.Tensor, trajectories: int | None) -> torch.Tensor:
    """Sum over every axis but the first, divided by the number of trajectories.

    For [R, f, T] inputs that is mean_f sum_t; a packed [R, S] input (each repetition's f
    trajectories laid end to end, see trainer) passes trajectories=f and gets the same value.
    """
    n = x.shape[1] if trajectories is None else trajectories
    return x.reshape(x.shape[0], -1).sum(-1) / n


def actor_loss(
    logp: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor, trajectories: int | None = None
) -> torch.Tensor:
    """-mean_f sum_t w_t log pi(a_t|s_t); weights are detached constants. Returns [R]."""
    return -_per_repetition_mean(weights.detach() * logp * mask, trajectories)


def critic_loss(
    values: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, trajectories: int | None = None
) -> torch.Tensor:
    """mean_f sum_t (target_t - V(s_t))^2, the squared error against detached targets. Returns [R]."""
    return _per_repetition_mean((targets.detach() - values) ** 2 * mask, trajectories)
