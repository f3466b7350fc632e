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
from scipy.special import expit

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


# logits(obs [R, N, obs_dim]) -> [R, N, A]; gap(obs) -> [R, N] = l1 - l0 (two actions only)
LogitsFn = Callable[[np.ndarray], np.ndarray]


DRAW_CHUNK = 64  # steps of random numbers drawn per call; fixed, so runs are reproducible
DONE_CHECK = 4  # steps between checks that every env has finished its episode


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


class _GeneralSampler:
    """Softmax, the exploration rule and inverse-CDF sampling for any number of actions."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], n_actions: int, sigma) -> None:
        self.rng, self.shape, self.n_actions, self.sigma = rng, shape, n_actions, sigma
        self.i = DRAW_CHUNK

    def __call__(self, logits: np.ndarray) -> np.ndarray:
        if self.i == DRAW_CHUNK:
            self.i = 0
            self.noise = None
            if self.sigma is not None:
                self.noise = self.rng.standard_normal((DRAW_CHUNK, *self.shape, self.n_actions))
                self.noise *= self.sigma
            self.uniform = self.rng.random((DRAW_CHUNK, *self.shape))
        i = self.i
        self.i += 1
        probs = softmax_numpy(np.array(logits, dtype=np.float64))
        if self.noise is not None:
            probs = explore_probabilities(probs, 1.0, self.noise[i])
        return sample_actions(probs, self.uniform[i])


def play(
    env: gym.vector.VectorEnv,
    logits_fn: LogitsFn,
    repetitions: int,
    per_repetition: int,
    rng: np.random.Generator,
    sigma: np.ndarray | None = None,
    greedy: bool = False,
    record: bool = True,
    gap_fn: LogitsFn | None = None,
) -> Rollout:
    """Play one episode in each of repetitions*per_repetition envs of `env`.

    logits_fn maps obs [R, N, d] to logits [R, N, A]; for two actions gap_fn, if given,
    maps obs with a column of ones appended, [R, N, d+1], to l1 - l0 [R, N] and is used
    instead (NumpyPolicy.gap). With sigma ([R]) the report's
    exploration rule applies (noise on probabilities, then sample); without it actions are
    sampled from the clean policy, or taken greedily. Steps continue until every env has
    finished its first episode; what an env does after that is never recorded as valid.
    """
    n = repetitions * per_repetition
    shape = (repetitions, per_repetition)
    assert env.num_envs == n, (env.num_envs, n)
    obs, _ = env.reset(seed=seed_for(rng))
    obs_dim = obs.shape[-1]
    n_actions = int(env.single_action_space.n)
    sig = None if sigma is None else np.asarray(sigma, dtype=np.float64).reshape(-1, 1, 1)
    two = n_actions == 2
    if two and gap_fn is None:
        def gap_fn(o: np.ndarray, _logits=logits_fn) -> np.ndarray:
            out = _logits(o[..., :-1])
            return out[..., 1] - out[..., 0]
    if greedy:
        sampler = None
    elif two:
        sampler = TwoActionSampler(rng, shape, sig)
    else:
        sampler = _GeneralSampler(rng, shape, n_actions, sig)

    cap = 512
    # obs_buf[t] is the input of step t with a column of ones appended, so the policy can
    # read it in place with its first bias folded in (policy.NumpyPolicy); without a record
    # one slot is reused.
    obs_buf = np.ones((cap + 1 if record else 1, n, obs_dim + 1), dtype=np.float32)
    act_buf = np.empty((cap if record else 1, n), dtype=np.int64)
    rew_buf = np.empty((cap, n), dtype=np.float32)
    done_buf = np.empty((cap, n), dtype=bool)
    term_buf = np.empty((cap, n), dtype=bool)
    ever_done = np.zeros(n, dtype=bool)
    obs_buf[0, :, :obs_dim] = obs
    t = 0
    while True:
        if t == cap:
            cap *= 2
            rew_buf, done_buf, term_buf = (_grow(b, cap) for b in (rew_buf, done_buf, term_buf))
            if record:
                obs_buf = _grow(obs_buf, cap + 1, fill=1.0)
                act_buf = _grow(act_buf, cap)
        slot = t if record else 0
        x = obs_buf[slot].reshape(repetitions, per_repetition, obs_dim + 1)
        actions = act_buf[slot]
        if two:
            gap = gap_fn(x)
            if greedy:
                np.greater(gap, 0.0, out=actions.reshape(shape), casting="unsafe")
            else:
                sampler(gap, actions.reshape(shape))
        elif greedy:
            np.copyto(actions, logits_fn(x[..., :obs_dim]).argmax(-1).reshape(n))
        else:
            np.copyto(actions, sampler(logits_fn(x[..., :obs_dim])).reshape(n))
        obs, reward, term, trunc, _ = env.step(actions)
        rew_buf[t] = reward
        term_buf[t] = term
        done = done_buf[t]
        np.logical_or(term, trunc, out=done)
        ever_done |= done
        # at t+1 = L sits the final observation of an episode of length L
        obs_buf[t + 1 if record else 0, :, :obs_dim] = obs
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


def _logit(p: np.ndarray) -> np.ndarray:
    """log(p / (1 - p)) in place, -inf at 0 and inf at 1 (scipy's logit is 10x slower here)."""
    with np.errstate(divide="ignore"):
        q = np.subtract(1.0, p)
        np.divide(p, q, out=p)
        return np.log(p, out=p)


def _grow(buf: np.ndarray, size: int, fill: float = 0.0) -> np.ndarray:
    out = np.full((size, *buf.shape[1:]), fill, dtype=buf.dtype)
    out[: buf.shape[0]] = buf
    return out
