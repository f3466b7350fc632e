"""Rollouts: every repetition's episodes step together in one vector env.

One call plays exactly one complete episode in each of R*f envs, all with the weights of
this moment, and returns a typed record shaped [R, f, T, ...]. Steps after an env's episode
ended (including Gymnasium's autoreset step) are masked out and never reach the loss.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from pgservice.engine.envs import seed_for
from pgservice.engine.policy import explore_probabilities, sample_actions, softmax_numpy


@dataclass
class Rollout:
    """One update's trajectories. obs has T+1 steps: obs[..., L, :] is the final observation."""

    obs: np.ndarray  # [R, f, T+1, obs_dim] float32
    actions: np.ndarray  # [R, f, T] int64
    rewards: np.ndarray  # [R, f, T] float32
    lengths: np.ndarray  # [R, f] int64
    terminated: np.ndarray  # [R, f] bool: ended by termination (False: truncation)

    @property
    def mask(self) -> np.ndarray:
        return np.arange(self.rewards.shape[-1]) < self.lengths[..., None]

    @property
    def returns(self) -> np.ndarray:
        """[R, f] undiscounted episode returns."""
        return np.where(self.mask, self.rewards, 0.0).sum(-1)

    @property
    def steps(self) -> int:
        return int(self.lengths.sum())


# policy(obs [R, N, obs_dim]) -> action probabilities [R, N, A]
ProbabilityFn = Callable[[np.ndarray], np.ndarray]


DRAW_CHUNK = 64  # steps of random numbers drawn per call; fixed, so runs are reproducible


class _Draws:
    """Exploration noise and sampling uniforms, drawn DRAW_CHUNK steps at a time."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, ...], n_actions: int, sigma) -> None:
        self.rng, self.shape, self.n_actions = rng, shape, n_actions
        self.sigma = sigma  # [R, 1, 1] or None
        self.i = DRAW_CHUNK

    def next(self) -> tuple[np.ndarray | None, np.ndarray]:
        if self.i == DRAW_CHUNK:
            self.i = 0
            self.noise = None
            if self.sigma is not None:
                # sigma scales the standard normal once per chunk: g ~ N(0, sigma).
                self.noise = self.rng.standard_normal((DRAW_CHUNK, *self.shape, self.n_actions))
                self.noise *= self.sigma
            self.uniform = self.rng.random((DRAW_CHUNK, *self.shape))
        i = self.i
        self.i += 1
        return (None if self.noise is None else self.noise[i]), self.uniform[i]


def play(
    env: gym.vector.VectorEnv,
    logits_fn: ProbabilityFn,
    repetitions: int,
    per_repetition: int,
    rng: np.random.Generator,
    sigma: np.ndarray | None = None,
    greedy: bool = False,
    record: bool = True,
) -> Rollout:
    """Play one episode in each of repetitions*per_repetition envs of `env`.

    logits_fn maps obs [R, N, d] to logits [R, N, A]. With sigma ([R]) the report's
    exploration rule applies (noise on probabilities, then sample); without it actions are
    sampled from the clean policy, or taken greedily. Steps continue until every env has
    finished its first episode; what an env does after that is never recorded as valid.
    """
    n = repetitions * per_repetition
    shape = (repetitions, per_repetition)
    assert env.num_envs == n, (env.num_envs, n)
    obs, _ = env.reset(seed=seed_for(rng))
    obs_dim = obs.shape[-1]
    cap = 512
    obs_buf = np.empty((cap + 1, n, obs_dim), dtype=np.float32) if record else None
    act_buf = np.empty((cap, n), dtype=np.int64) if record else None
    rew_buf = np.empty((cap, n), dtype=np.float32)
    done_buf = np.empty((cap, n), dtype=bool)
    term_buf = np.empty((cap, n), dtype=bool)
    ever_done = np.zeros(n, dtype=bool)
    sig = None if sigma is None else np.asarray(sigma, dtype=np.float64).reshape(-1, 1, 1)
    n_actions = int(env.single_action_space.n)
    draws = _Draws(rng, shape, n_actions, sig)
    if record:
        obs_buf[0] = obs
    t = 0
    while True:
        if t == cap:
            cap *= 2
            rew_buf, done_buf, term_buf = (_grow(b, cap) for b in (rew_buf, done_buf, term_buf))
            if record:
                obs_buf = _grow(obs_buf, cap + 1)
                act_buf = _grow(act_buf, cap)
        logits = logits_fn(obs.reshape(repetitions, per_repetition, obs_dim))
        if greedy:
            actions = logits.argmax(-1).reshape(n)
        else:
            noise, uniform = draws.next()
            if n_actions == 2:
                actions = _two_action_step(logits, noise, uniform).reshape(n)
            else:
                probs = softmax_numpy(logits)
                if noise is not None:
                    probs = explore_probabilities(probs, 1.0, noise)
                actions = sample_actions(probs, uniform).reshape(n)
        obs, reward, term, trunc, _ = env.step(actions)
        rew_buf[t] = reward
        term_buf[t] = term
        np.logical_or(term, trunc, out=done_buf[t])
        ever_done |= done_buf[t]
        if record:
            act_buf[t] = actions
            obs_buf[t + 1] = obs  # at t+1 = L sits the final observation of an episode of length L
        t += 1
        if ever_done.all():
            break
    horizon = t
    # An env's episode ends at its first done step; everything after is masked out.
    first_done = done_buf[:horizon].argmax(axis=0)
    lengths = first_done + 1
    terminated = term_buf[first_done, np.arange(n)]
    if record:
        obs_out = obs_buf[: horizon + 1].transpose(1, 0, 2).reshape(*shape, horizon + 1, obs_dim)
        act_out = act_buf[:horizon].T.reshape(*shape, horizon)
    else:
        obs_out = np.zeros((*shape, 0, obs_dim), dtype=np.float32)
        act_out = np.zeros((*shape, 0), dtype=np.int64)
    return Rollout(
        obs=obs_out,
        actions=act_out,
        rewards=rew_buf[:horizon].T.reshape(*shape, horizon),
        lengths=lengths.reshape(shape),
        terminated=terminated.reshape(shape),
    )


def _two_action_step(logits: np.ndarray, noise: np.ndarray | None, uniform: np.ndarray) -> np.ndarray:
    """The exploration rule and sampling of policy.py, unrolled for two actions (CartPole).

    noise is g ~ N(0, sigma) of shape [R, N, 2] (None: the clean policy). The same rule and
    the same draws as the general path; the two may differ in the last floating-point bits,
    so an action on a knife's edge may differ between them. Deterministic either way.
    """
    p1 = 1.0 / (1.0 + np.exp(logits[..., 0] - logits[..., 1]))
    p0 = 1.0 - p1
    if noise is None:
        return (uniform >= p0).astype(np.int64)
    w0 = np.maximum(p0 + noise[..., 0], 0.0)
    w1 = np.maximum(p1 + noise[..., 1], 0.0)
    total = w0 + w1
    if total.min() <= 0.0:  # every weight clipped: fall back to the clean probabilities
        dead = total <= 0.0
        w0 = np.where(dead, p0, w0)
        total = np.where(dead, 1.0, total)
    return (uniform * total >= w0).astype(np.int64)


def _grow(buf: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros((size, *buf.shape[1:]), dtype=buf.dtype)
    out[: buf.shape[0]] = buf
    return out
