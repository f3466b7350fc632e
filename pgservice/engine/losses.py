"""Actor and critic losses (Algorithms 1 and 2), one value per repetition.

Shapes: [R, f, T] with R repetitions, f trajectories per update, T steps. Each loss is the
mean over the f trajectories of the per-trajectory sum over steps (SPEC.md); summing the
returned [R] vector and back-propagating gives every repetition its own gradient, because
each repetition owns its slice of the batched parameters.
"""

from __future__ import annotations

import torch


def log_probs(logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log pi(a_t|s_t) of the clean softmax (SPEC.md: the noise does not enter the loss)."""
    return torch.log_softmax(logits, dim=-1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def actor_loss(logp: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """-mean_f sum_t w_t log pi(a_t|s_t); weights are detached constants. Returns [R]."""
    per_trajectory = (weights.detach() * logp * mask).sum(-1)
    return -per_trajectory.mean(-1)


def critic_loss(values: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """mean_f sum_t (target_t - V(s_t))^2, the squared error against detached targets. Returns [R]."""
    per_trajectory = ((targets.detach() - values) ** 2 * mask).sum(-1)
    return per_trajectory.mean(-1)
