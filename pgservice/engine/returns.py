"""Returns, n-step targets and advantages (report Eqs. 5-7) as pure functions over batches.

Every array has leading batch axes (repetition, trajectory) and a time axis last. A
trajectory of length L occupies steps 0..L-1; entries at t >= L are padding and come out 0.
Values carry one more step than rewards: values[..., L] is V(s_L), the final observation.
Targets are constants for the gradient, so these work in float64 numpy.
"""

from __future__ import annotations

import numpy as np


def time_mask(lengths: np.ndarray, horizon: int) -> np.ndarray:
    """mask[..., t] = t < length: the steps that belong to each trajectory."""
    return np.arange(horizon) < np.asarray(lengths)[..., None]


def reward_to_go(rewards: np.ndarray, lengths: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_{k>=t} gamma^(k-t) r_k within each trajectory (Algorithm 1: R <- r_t + gamma R)."""
    from scipy.signal import lfilter  # here: scipy.signal's import (0.65 s) only where returns are computed

    rewards = np.where(time_mask(lengths, rewards.shape[-1]), rewards, 0.0).astype(np.float64)
    # The backward recursion y_t = r_t + gamma y_{t+1} as a first-order IIR filter run over
    # the reversed time axis (padding is zero, so it contributes nothing).
    return lfilter([1.0], [1.0, -gamma], rewards[..., ::-1], axis=-1)[..., ::-1].copy()


def n_step_targets(
    rewards: np.ndarray,
    values: np.ndarray,
    lengths: np.ndarray,
    terminated: np.ndarray,
    gamma: float,
    depth: int,
    bootstrap_truncation: bool = True,
) -> np.ndarray:
    """Eq. 6: R_n(t) = sum_{k<n} gamma^k r_{t+k} + gamma^n V(s_{t+n}).

    When t+n reaches the end L of the trajectory the sum stops at L. At a termination nothing
    is bootstrapped. At a time-limit truncation SPEC.md's default bootstraps gamma^(L-t) V(s_L)
    (time limits are not terminal states); bootstrap_truncation=False is the authors' cut.
    """
    horizon = rewards.shape[-1]
    lengths = np.asarray(lengths)
    mask = time_mask(lengths, horizon)
    g = reward_to_go(rewards, lengths, gamma)
    t = np.arange(horizon)
    ahead = t + depth  # index of s_{t+n}
    # Windowed reward sum: G_t - gamma^n G_{t+n} (G is zero at and beyond L).
    g_ahead = np.zeros_like(g)
    if depth < horizon:
        g_ahead[..., : horizon - depth] = g[..., depth:]
    g_ahead = np.where(ahead < lengths[..., None], g_ahead, 0.0)
    window = g - gamma**depth * g_ahead

    values = np.asarray(values, dtype=np.float64)
    within = ahead < lengths[..., None]
    boot_index = np.minimum(ahead, lengths[..., None])
    boot_index = np.broadcast_to(boot_index, rewards.shape)
    v_boot = np.take_along_axis(values, boot_index, axis=-1)
    truncated = ~np.asarray(terminated, dtype=bool)
    at_end = truncated[..., None] & bootstrap_truncation
    steps_to_end = (lengths[..., None] - t).clip(min=0)
    coeff = np.where(within, gamma**depth, np.where(at_end, gamma**steps_to_end, 0.0))
    return np.where(mask, window + coeff * v_boot, 0.0)


def actor_weights_and_critic_targets(
    variant: str,
    rewards: np.ndarray,
    values: np.ndarray | None,
    lengths: np.ndarray,
    terminated: np.ndarray,
    gamma: float,
    depth: int | None,
    bootstrap_truncation: bool = True,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The weight on log pi and the critic target of SPEC.md's four ablation variants.

    | variant      | actor weight       | critic target |
    | reinforce    | G_t                | none          |
    | ac-baseline  | G_t - V(s_t)       | G_t           |
    | ac-bootstrap | R_n(t)             | R_n(t)        |
    | ac-full      | R_n(t) - V(s_t)    | R_n(t)        |
    """
    mask = time_mask(lengths, rewards.shape[-1])
    if variant == "reinforce":
        return reward_to_go(rewards, lengths, gamma), None
    assert values is not None, "actor-critic variants need critic values"
    v_t = np.where(mask, np.asarray(values, dtype=np.float64)[..., :-1], 0.0)
    if variant == "ac-baseline":
        # Monte Carlo reward-to-go, as REINFORCE: no bootstrap anywhere (SPEC.md's table).
        target = reward_to_go(rewards, lengths, gamma)
        return target - v_t, target
    assert depth is not None, "bootstrapped variants need a depth n"
    target = n_step_targets(rewards, values, lengths, terminated, gamma, depth, bootstrap_truncation)
    if variant == "ac-bootstrap":
        return target, target
    if variant == "ac-full":
        return target - v_t, target
    raise ValueError(f"unknown variant {variant!r}")
