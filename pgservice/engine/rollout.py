"""Rollouts: every repetition's episodes step together in one vector env.

One call plays exactly one complete episode in each of R*f envs, all with the weights of
this moment, and returns a typed record shaped [R, f, T, ...]. Steps after an env's episode
ended (including Gymnasium's autoreset step) are masked out and never reach the loss.

The loop runs once per vector-env step, so it is written for small batches: every array it
touches per step is preallocated and written in place, random numbers are drawn DRAW_CHUNK
steps at a time, and two-action envs (CartPole) take a path that needs only the logit gap
l1 - l0 (policy.NumpyPolicy.gap, sampled by TwoActionSampler). benchmarks/RESULTS.md has
the per-step costs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from pgservice.engine.distributions import (  # noqa: F401 - TwoActionSampler, two_action_actions: re-exported
    ActionDistribution,
    Categorical,
    StepActor,
    TwoActionSampler,
    two_action_actions,
)
from pgservice.engine.envs import seed_for


@dataclass
class Rollout:
    """One update's trajectories. obs has T+1 steps: obs[..., L, :] is the final observation."""

    obs: np.ndarray  # [R, f, T+1, obs_dim] float32
    actions: np.ndarray  # [R, f, T] int64 (Discrete) or [R, f, T, A] float32 (Box, unclipped)
    rewards: np.ndarray  # [R, f, T] float32
    lengths: np.ndarray  # [R, f] int64
    terminated: np.ndarray  # [R, f] bool: ended by termination (False: truncation)
    noise: np.ndarray | None = None  # [R, f, T, n] float32: each step's exploration noise g (log_prob: noisy)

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


# logits(obs [R, N, obs_dim]) -> [R, N, A]; gap(obs) -> [R, N] = l1 - l0 (two actions only)
LogitsFn = Callable[[np.ndarray], np.ndarray]


DONE_CHECK = 4  # steps between checks that every env has finished its episode
PARTIAL_BELOW = 0.9  # an env that can step some of its envs (EnvPool) does so below this live fraction


class _FunctionPolicy:
    """A logits function (and optionally a gap function) in NumpyPolicy's shape, for play's
    callers that pass functions: logits take the observations without the ones column."""

    def __init__(self, logits_fn: LogitsFn, gap_fn: LogitsFn | None) -> None:
        self._logits, self._gap = logits_fn, gap_fn

    def logits(self, x: np.ndarray) -> np.ndarray:
        return self._logits(x[..., :-1])

    def gap(self, x: np.ndarray) -> np.ndarray:
        if self._gap is not None:
            return self._gap(x)
        out = self._logits(x[..., :-1])
        return out[..., 1] - out[..., 0]


def play(
    env: gym.vector.VectorEnv,
    actor: StepActor | LogitsFn,
    repetitions: int,
    per_repetition: int,
    rng: np.random.Generator,
    sigma: np.ndarray | None = None,
    greedy: bool = False,
    record: bool = True,
    gap_fn: LogitsFn | None = None,
    distribution: ActionDistribution | None = None,
) -> Rollout:
    """Play one episode in each of repetitions*per_repetition envs of `env`.

    `actor` is a distribution's StepActor (distributions.py), built for this rollout's
    shape [R, N] from the networks of this moment; `distribution` says what the env is sent
    (a Box action clipped to its bounds) and the recorded action's shape. A plain logits
    function is also taken, for a Discrete env: logits_fn maps obs [R, N, d] to logits
    [R, N, A] (for two actions gap_fn, if given, maps obs with a column of ones appended to
    l1 - l0), with sigma ([R]) the report's exploration rule, without it the clean policy
    (or, greedy, its most probable action). Steps continue until every env has finished its
    first episode; what an env does after that is never recorded as valid.
    """
    n = repetitions * per_repetition
    shape = (repetitions, per_repetition)
    assert env.num_envs == n, (env.num_envs, n)
    if distribution is None:
        distribution = Categorical(int(env.single_action_space.n))
    if not isinstance(actor, StepActor):
        mode = "greedy" if greedy else ("explore" if sigma is not None else "sample")
        actor = distribution.step_actor(_FunctionPolicy(actor, gap_fn), rng, shape, mode, sigma)
    obs, _ = env.reset(seed=seed_for(rng))
    obs_dim = obs.shape[-1]
    act_shape, act_dtype = distribution.action_shape, distribution.action_dtype
    clip = distribution.to_env if distribution.transforms else None

    cap = 512
    # obs_buf[t] is the input of step t with a column of ones appended, so the policy can
    # read it in place with its first bias folded in (policy.NumpyPolicy); without a record
    # one slot is reused.
    obs_buf = np.ones((cap + 1 if record else 1, n, obs_dim + 1), dtype=np.float32)
    act_buf = np.empty((cap if record else 1, n, *act_shape), dtype=act_dtype)
    keep_noise = record and getattr(actor, "records_noise", False)  # the step actor keeps its g (log_prob: noisy)
    noise_buf = np.zeros((cap, n, distribution.out_dim), dtype=np.float32) if keep_noise else None
    rew_buf = np.empty((cap, n), dtype=np.float32)
    done_buf = np.empty((cap, n), dtype=bool)
    term_buf = np.empty((cap, n), dtype=bool)
    ever_done = np.zeros(n, dtype=bool)
    obs_buf[0, :, :obs_dim] = obs
    partial = getattr(env, "partial", False)
    live = None
    t = 0
    while True:
        if t == cap:
            cap *= 2
            rew_buf, done_buf, term_buf = (_grow(b, cap) for b in (rew_buf, done_buf, term_buf))
            if record:
                obs_buf = _grow(obs_buf, cap + 1, fill=1.0)
                act_buf = _grow(act_buf, cap)
                if noise_buf is not None:
                    noise_buf = _grow(noise_buf, cap)
        slot = t if record else 0
        x = obs_buf[slot].reshape(repetitions, per_repetition, obs_dim + 1)
        actions = act_buf[slot]
        actor(x, actions)
        if noise_buf is not None:
            noise_buf[slot] = actor.step_noise.reshape(n, -1)
        sent = actions if clip is None else clip(actions)
        done = done_buf[t]
        nxt = obs_buf[t + 1 if record else 0]
        live = np.flatnonzero(~ever_done) if partial and t % DONE_CHECK == 0 else live
        if live is not None and live.size < PARTIAL_BELOW * n:
            # Only the envs still in their first episode step (EnvPool); the rest are masked.
            obs, reward, term, trunc, ids = env.step_some(sent[live], live)
            rew_buf[t] = 0.0
            rew_buf[t, ids] = reward
            done[:] = True
            term_buf[t] = True
            term_buf[t, ids] = term
            done[ids] = term | trunc
            nxt[ids, :obs_dim] = obs
        else:
            obs, reward, term, trunc, _ = env.step(sent)
            rew_buf[t] = reward
            term_buf[t] = term
            np.logical_or(term, trunc, out=done)
            # at t+1 = L sits the final observation of an episode of length L
            nxt[:, :obs_dim] = obs
        ever_done |= done
        t += 1
        if t % DONE_CHECK == 0 and ever_done.all():
            break
    # An env's episode ends at its first done step; everything after is masked out.
    first_done = done_buf[:t].argmax(axis=0)
    horizon = int(first_done.max()) + 1
    lengths = first_done + 1
    terminated = term_buf[first_done, np.arange(n)]
    if record:
        obs_out = obs_buf[: horizon + 1, :, :obs_dim].transpose(1, 0, 2).reshape(*shape, horizon + 1, obs_dim)
        act_out = act_buf[:horizon].swapaxes(0, 1).reshape(*shape, horizon, *act_shape)
    else:
        obs_out = np.zeros((*shape, 0, obs_dim), dtype=np.float32)
        act_out = np.zeros((*shape, 0, *act_shape), dtype=act_dtype)
    return Rollout(
        obs=obs_out,
        actions=act_out,
        rewards=rew_buf[:horizon].T.reshape(*shape, horizon),
        lengths=lengths.reshape(shape),
        terminated=terminated.reshape(shape),
        noise=None if noise_buf is None else noise_buf[:horizon].swapaxes(0, 1).reshape(*shape, horizon, -1),
    )


def _grow(buf: np.ndarray, size: int, fill: float = 0.0) -> np.ndarray:
    out = np.full((size, *buf.shape[1:]), fill, dtype=buf.dtype)
    out[: buf.shape[0]] = buf
    return out
