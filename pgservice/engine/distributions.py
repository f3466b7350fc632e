"""Action distributions: one place that owns how an actor's output becomes actions.

Each distribution answers four questions for the rest of the engine:

- in a rollout, which action to take (`step_actor`: with the exploration noise when
  training, the clean policy or its mode when validating) and what the env is sent
  (`to_env`: a Box action is clipped to the bounds only there);
- in the update, the log-probability of the recorded action (`log_prob`);
- what the exported model outputs (`softmax`: action probabilities, else the raw output,
  which for a Box is the unclipped mean action).

Categorical (Discrete(n)): the report's rule (SPEC.md, "Exploration"): g ~ N(0, sigma)
added to the softmax probabilities, negatives clipped to 0, the action sampled from the
renormalised weights; the loss on the clean softmax. Two actions take the logit-gap fast
path of rollout.TwoActionSampler, n actions the general one.

DiagonalGaussian (Box(low, high, (A,))): a ~ N(mu(s), std^2) with std = sigma * scale per
dimension, scale half the Box range (or the preset's `action_scale` where the Box is
unbounded); sigma is annealed by the trainer as for the categorical. The loss uses the
Gaussian log-density of the unclipped sample; validation acts with the mean (clipped the
same way). With `action_std: learned`, std = exp(log_std), a state-independent parameter
of the actor initialised at log(sigma0 * scale) and trained by its Adam; sigma's anneal then
no longer drives exploration.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.special import expit

from pgservice.engine.envs import action_scale
from pgservice.engine.losses import gaussian_log_prob, log_probs, noisy_log_probs
from pgservice.engine.policy import NumpyPolicy, explore_probabilities, sample_actions, softmax_numpy

DRAW_CHUNK = 64  # steps of random numbers drawn per call; fixed, so runs are reproducible


class Categorical:
    """Discrete(n) actions with the report's noise on probabilities."""

    kind = "categorical"
    softmax = True
    action_shape: tuple[int, ...] = ()
    action_dtype = np.int64

    def __init__(self, n: int, start: int = 0) -> None:
        self.n = int(n)
        self.out_dim = self.n
        self.start = int(start)  # Discrete(n, start): the env's actions are start .. start+n-1
        self.transforms = self.start != 0

    def step_actor(self, policy: NumpyPolicy, rng: np.random.Generator, shape: tuple[int, int], mode: str,
                   sigma: np.ndarray | None = None, record_noise: bool = False) -> StepActor:
        """mode: 'explore' (the report's rule with sigma [R]), 'sample' (the clean policy) or
        'greedy' (its most probable action). record_noise (explore): the actor keeps each
        step's noise g for the rollout's record (log_prob: noisy), on the general path."""
        sig = None if mode != "explore" or sigma is None else np.asarray(sigma, np.float64).reshape(-1, 1, 1)
        if self.n == 2 and not (record_noise and sig is not None):
            return _TwoActions(policy, rng, shape, sig, greedy=mode == "greedy")
        return _NActions(policy, rng, shape, self.n, sig, greedy=mode == "greedy",
                         record_noise=record_noise and sig is not None)

    def to_env(self, actions: np.ndarray) -> np.ndarray:
        return actions + self.start

    def log_prob(self, logits: torch.Tensor, actions: torch.Tensor, std: torch.Tensor | None = None,
                 noise: torch.Tensor | None = None) -> torch.Tensor:
        """log pi(a_t|s_t) of the clean softmax (SPEC.md: the noise does not enter the loss), or
        with the step's recorded noise g ([..., n]) log of the clipped, renormalised weights the
        action was sampled from (log_prob: noisy, the authors' code)."""
        if noise is not None:
            return noisy_log_probs(logits, actions, noise)
        return log_probs(logits, actions)


class DiagonalGaussian:
    """Box actions: N(mu(s), diag(std^2)), std = sigma * scale (annealed) or learned."""

    kind = "gaussian"
    softmax = False
    action_dtype = np.float32

    def __init__(self, low: np.ndarray, high: np.ndarray, scale: np.ndarray, learned_std: bool = False) -> None:
        self.low = np.asarray(low, np.float32).reshape(-1)
        self.high = np.asarray(high, np.float32).reshape(-1)
        self.scale = np.asarray(scale, np.float64).reshape(-1)
        self.out_dim = int(self.low.size)
        self.action_shape = (self.out_dim,)
        self.learned_std = bool(learned_std)
        self.transforms = True

    def std(self, sigma: float) -> np.ndarray:
        """[A]: the exploration std per dimension for an annealed sigma."""
        return sigma * self.scale

    def step_actor(self, policy: NumpyPolicy, rng: np.random.Generator, shape: tuple[int, int], mode: str,
                   std: np.ndarray | None = None, record_noise: bool = False) -> StepActor:
        """mode 'explore' samples around the mean with std ([R, A] or [A]); any other mode
        acts with the mean (SPEC.md: validation acts with the mean)."""
        if mode != "explore":
            std = None
        return _GaussianActions(policy, rng, shape, self.out_dim, std)

    def to_env(self, actions: np.ndarray) -> np.ndarray:
        """Clipped to the Box bounds (only what the env is sent; the rollout keeps the sample)."""
        return np.clip(actions, self.low, self.high)

    def log_prob(self, mean: torch.Tensor, actions: torch.Tensor, std: torch.Tensor | None = None,
                 noise: torch.Tensor | None = None) -> torch.Tensor:
        """log N(a; mean, diag(std^2)) of the unclipped sample, summed over the action dimensions."""
        return gaussian_log_prob(mean, actions, std)


ActionDistribution = Categorical | DiagonalGaussian


def distribution_for(env: Any, config: Any) -> ActionDistribution:
    """The distribution of an env's action space (env: envs.EnvInfo, config: TrainConfig).

    A Box's scale is half its range per dimension, or config.action_scale (one value for
    every dimension, or one per dimension); an unbounded Box needs action_scale. The checks
    are envs.action_scale's, which a command runs before it loads torch (envs.check_env)."""
    scale = action_scale(env, config)
    if scale is None:
        return Categorical(env.n_actions, env.action_start)
    low, high = np.asarray(env.action_low, np.float64), np.asarray(env.action_high, np.float64)
    return DiagonalGaussian(low, high, scale, learned_std=config.action_std == "learned")


# -- per-rollout actors: called once per vector-env step ------------------------------------
class StepActor(ABC):
    """Writes one step's actions for the inputs x [R, N, d+1] (a column of ones last) into out."""

    @abstractmethod
    def __call__(self, x: np.ndarray, out: np.ndarray) -> None:
        """One vector-env step's actions, written into out."""


@dataclass
class _TwoActions(StepActor):
    policy: NumpyPolicy
    rng: np.random.Generator
    shape: tuple[int, int]
    sigma: np.ndarray | None
    greedy: bool

    def __post_init__(self) -> None:
        self.sampler = None if self.greedy else TwoActionSampler(self.rng, self.shape, self.sigma)

    def __call__(self, x: np.ndarray, out: np.ndarray) -> None:
        gap = self.policy.gap(x)
        if self.sampler is None:
            np.greater(gap, 0.0, out=out.reshape(self.shape), casting="unsafe")
        else:
            self.sampler(gap, out.reshape(self.shape))


class _NActions(StepActor):
    """Softmax, the exploration rule and inverse-CDF sampling for any number of actions."""

    def __init__(self, policy: NumpyPolicy, rng: np.random.Generator, shape: tuple[int, int], n: int,
                 sigma: np.ndarray | None, greedy: bool, record_noise: bool = False) -> None:
        self.policy, self.rng, self.shape, self.n, self.sigma, self.greedy = policy, rng, shape, n, sigma, greedy
        self.i = DRAW_CHUNK
        self.records_noise = record_noise  # rollout.play keeps step_noise, the g of the last step, [R, N, n]
        self.step_noise: np.ndarray | None = None

    def __call__(self, x: np.ndarray, out: np.ndarray) -> None:
        logits = self.policy.logits(x)
        if self.greedy:
            np.copyto(out, logits.argmax(-1).reshape(out.shape))
            return
        if self.i == DRAW_CHUNK:
            self.i = 0
            self.noise = None
            if self.sigma is not None:
                self.noise = self.rng.standard_normal((DRAW_CHUNK, *self.shape, self.n))
                self.noise *= self.sigma
            self.uniform = self.rng.random((DRAW_CHUNK, *self.shape))
        i = self.i
        self.i += 1
        probs = softmax_numpy(np.array(logits, dtype=np.float64))
        if self.noise is not None:
            probs = explore_probabilities(probs, 1.0, self.noise[i])
            self.step_noise = self.noise[i]
        np.copyto(out, sample_actions(probs, self.uniform[i]).reshape(out.shape))


class _GaussianActions(StepActor):
    """a = mu + std * z, z standard normal drawn DRAW_CHUNK steps at a time; without std, mu."""

    def __init__(self, policy: NumpyPolicy, rng: np.random.Generator, shape: tuple[int, int], dim: int,
                 std: np.ndarray | None) -> None:
        self.policy, self.rng, self.shape, self.dim = policy, rng, shape, dim
        self.std = None if std is None else np.asarray(std, np.float64).reshape(-1, 1, dim)  # [R or 1, 1, A]
        self.i = DRAW_CHUNK

    def __call__(self, x: np.ndarray, out: np.ndarray) -> None:
        mean = self.policy.logits(x)  # [R, N, A]
        view = out.reshape(*self.shape, self.dim)
        if self.std is None:
            np.copyto(view, mean)
            return
        if self.i == DRAW_CHUNK:
            self.i = 0
            self.noise = self.rng.standard_normal((DRAW_CHUNK, *self.shape, self.dim))
            self.noise *= self.std
        np.add(mean, self.noise[self.i], out=view, casting="unsafe")
        self.i += 1


# -- the two-action fast path (CartPole) ---------------------------------------------------
def two_action_actions(
    gap: np.ndarray, one_plus_g0: np.ndarray | None, g1: np.ndarray | None, uniform: np.ndarray
) -> np.ndarray:
    """The exploration rule and sampling of policy.py, unrolled for two actions (CartPole).

    With p1 = sigmoid(l1 - l0) and g ~ N(0, sigma): w0 = max(1 - p1 + g0, 0),
    w1 = max(p1 + g1, 0), action 1 iff u * (w0 + w1) >= w0 (inverse-CDF sampling from the
    unnormalised weights); without noise (one_plus_g0 None) the clean policy. Where both
    weights clip to zero the clean probabilities are used, as in explore_probabilities.
    The same rule as the general path; the two may differ in the last floating-point bits.
    """
    p1 = expit(gap)
    if one_plus_g0 is None:
        return (uniform >= 1.0 - p1).astype(np.int64)
    w0 = np.maximum(one_plus_g0 - p1, 0.0)
    w1 = np.maximum(p1 + g1, 0.0)
    total = w0 + w1
    dead = total <= 0.0
    if dead.any():
        w0 = np.where(dead, 1.0 - p1, w0)
        total = np.where(dead, 1.0, total)
    return (uniform * total >= w0).astype(np.int64)


class TwoActionSampler:
    """two_action_actions for one rollout's shape [R, N], as one comparison per step.

    For fixed draws (g0, g1, u) and weights that cannot both clip (1 + g0 + g1 > 0), the
    rule picks action 1 exactly when p1 >= thr = 1 + g0 - u (1 + g0 + g1): where w1 clips
    thr > p1, where w0 clips thr <= p1, and in between it is u (w0 + w1) >= w0 solved for
    p1. With p1 = sigmoid(gap) that is gap >= logit(thr), so each chunk of DRAW_CHUNK steps
    turns its draws into thresholds on the logit gap and a step costs one comparison. A
    chunk where both weights can clip (large sigma) takes the explicit rule instead.
    Without noise the clean policy is gap >= logit(1 - u). Decisions agree with
    two_action_actions except within rounding of a threshold (test_policy.py).
    """

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], sigma: np.ndarray | None) -> None:
        self.rng, self.shape, self.sigma = rng, shape, sigma  # sigma [R, 1, 1] or None
        self.i = DRAW_CHUNK

    def _draw(self) -> None:
        self.i = 0
        self.explicit = None
        if self.sigma is None:
            self.threshold = _logit(1.0 - self.rng.random((DRAW_CHUNK, *self.shape)))
            return
        noise = self.rng.standard_normal((DRAW_CHUNK, *self.shape, 2))
        noise *= self.sigma  # g ~ N(0, sigma), one sigma per repetition
        uniform = self.rng.random((DRAW_CHUNK, *self.shape))
        one_plus_g0 = noise[..., 0] + 1.0
        g1 = noise[..., 1]
        total = one_plus_g0 + g1
        if total.min() <= 0.0:  # both weights may clip somewhere in this chunk
            self.explicit = (one_plus_g0, g1, uniform)
            return
        total *= uniform
        np.subtract(one_plus_g0, total, out=total)
        np.clip(total, 0.0, 1.0, out=total)
        self.threshold = _logit(total)

    def __call__(self, gap: np.ndarray, out: np.ndarray) -> None:
        """Write the actions for the logit gaps [R, N] into out (integer, [R, N])."""
        if self.i == DRAW_CHUNK:
            self._draw()
        i = self.i
        self.i += 1
        if self.explicit is not None:
            one_plus_g0, g1, uniform = self.explicit
            out[...] = two_action_actions(gap, one_plus_g0[i], g1[i], uniform[i])
        else:
            np.greater_equal(gap, self.threshold[i], out=out, casting="unsafe")


def _logit(p: np.ndarray) -> np.ndarray:
    """log(p / (1 - p)) in place, -inf at 0 and inf at 1 (scipy's logit is 10x slower here)."""
    with np.errstate(divide="ignore"):
        q = np.subtract(1.0, p)
        np.divide(p, q, out=p)
        return np.log(p, out=p)
