"""One update over a rollout batch: targets, losses and one Adam step per network.

`update(batch, ...)` is the same function for every action distribution and both
algorithms: the distribution supplies the log-probability of the recorded actions
(categorical: the clean softmax; Gaussian: the density of the unclipped sample), the
variant supplies the actor's weights and the critic's targets (returns.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pgservice.engine.distributions import ActionDistribution
from pgservice.engine.learner import Learner
from pgservice.engine.losses import actor_loss, critic_loss
from pgservice.engine.returns import actor_weights_and_critic_targets
from pgservice.engine.rollout import Rollout

UPDATE_CHUNK_ROWS = 8192  # rows (repetitions x steps) per forward/backward pass of an update


@dataclass(frozen=True)
class UpdateRule:
    """What an update needs of the config: the variant and its discounting."""

    variant: str
    gamma: float
    depth: int | None
    bootstrap_truncation: bool


class Packing:
    """Each repetition's valid steps laid end to end: [R, f, T, ...] -> [R, S, ...]."""

    def __init__(self, mask: np.ndarray) -> None:
        r, f, _ = mask.shape
        self.index = np.nonzero(mask)  # (rep, trajectory, t), sorted by rep then trajectory then t
        counts = mask.reshape(r, -1).sum(1)
        self.counts = counts
        self.size = int(counts.max())
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        position = np.arange(self.index[0].size) - np.repeat(starts, counts)
        self.packed_index = (self.index[0], position)
        self._episode = self.index[0] * f + self.index[1]
        self._dst = None if (counts == self.size).all() else self.index[0] * self.size + position
        self.valid = np.zeros((r, self.size), dtype=np.float32)
        self.valid[self.packed_index] = 1.0

    def gather(self, x: np.ndarray) -> np.ndarray:
        """x [R, f, T', ...] with T' >= T (the final observation may ride along) -> [R, S, ...]."""
        r, _, horizon = x.shape[:3]
        tail = x.shape[3:]
        flat = np.ascontiguousarray(x).reshape(-1, *tail)
        taken = np.take(flat, self._episode * horizon + self.index[2], axis=0)
        if self._dst is None:  # every repetition has S steps: nothing to pad
            return taken.reshape(r, self.size, *tail)
        out = np.zeros((r * self.size, *tail), dtype=x.dtype)
        out[self._dst] = taken
        return out.reshape(r, self.size, *tail)


def _critic_values(roll: Rollout, pack: Packing, obs: torch.Tensor, critic: Learner) -> np.ndarray:
    """V at every visited state and at each trajectory's final observation s_L, as [R, f, T+1]."""
    r, f, horizon = roll.lengths.shape + (roll.rewards.shape[-1],)
    final = roll.obs[np.arange(r)[:, None], np.arange(f)[None, :], roll.lengths]  # [R, f, d]
    with torch.no_grad():
        v_np = critic.net.forward(torch.cat([obs, torch.from_numpy(final)], dim=1))[..., 0].numpy()
    values = np.zeros((r, f, horizon + 1), dtype=np.float64)
    values[pack.index] = v_np[pack.packed_index]
    values[np.arange(r)[:, None], np.arange(f)[None, :], roll.lengths] = v_np[:, pack.size:]
    return values


def update(roll: Rollout, rule: UpdateRule, dist: ActionDistribution, actor: Learner, critic: Learner | None,
           std: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Targets, losses and one Adam step per network over the update's trajectories.

    Returns each repetition's actor loss and critic loss ([R], the critic's None without
    one). `std` ([R, A] or [A]) is the Gaussian's exploration std of the rollout when it is
    annealed (a learned std comes from the actor itself).

    The networks only see the steps that belong to an episode: each repetition's f
    trajectories are packed end to end into [R, S, d] (S = the longest total length),
    which halves the work against the padded [R, f, T] record on CartPole. Each loss is
    a sum over steps, so its gradient is accumulated over chunks of about
    UPDATE_CHUNK_ROWS rows (repetitions x steps): a chunk's activations stay in cache,
    which made an update about 40% faster than one pass over [R, S, 64]. A chunk leaves
    out the repetitions whose steps have all been seen (it keeps the shorter ones' padding
    out of the arithmetic).
    """
    r, f, horizon = roll.rewards.shape
    pack = Packing(roll.mask)
    obs = torch.from_numpy(pack.gather(roll.obs))  # [R, S, d]
    valid = torch.from_numpy(pack.valid)
    values = _critic_values(roll, pack, obs, critic) if critic is not None else None
    weights, targets = actor_weights_and_critic_targets(
        rule.variant, roll.rewards, values, roll.lengths, roll.terminated, rule.gamma, rule.depth,
        bootstrap_truncation=rule.bootstrap_truncation)
    actions = torch.from_numpy(pack.gather(roll.actions))
    noise = None if roll.noise is None else torch.from_numpy(pack.gather(roll.noise))  # log_prob: noisy
    w = torch.from_numpy(pack.gather(weights.astype(np.float32)))
    target_p = None if targets is None else torch.from_numpy(pack.gather(targets.astype(np.float32)))
    if actor.log_std is not None:
        std_t = actor.log_std.exp()  # [R, 1, A], trained with the actor
    elif std is not None:
        std_t = torch.as_tensor(np.broadcast_to(np.asarray(std, np.float32).reshape(-1, 1, actions.shape[-1]),
                                                (r, 1, actions.shape[-1])).copy())
    else:
        std_t = None
    actor.zero_grad()
    if critic is not None:
        critic.zero_grad()
    a = np.zeros(r, dtype=np.float64)
    c = None if target_p is None else np.zeros(r, dtype=np.float64)
    step = max(1, UPDATE_CHUNK_ROWS // r)
    for lo in range(0, pack.size, step):
        part = slice(lo, lo + step)
        # Repetitions whose packed steps end before lo have nothing in this chunk.
        live = np.nonzero(pack.counts > lo)[0]
        rows = None if live.size == r else torch.from_numpy(live)

        def take(t: torch.Tensor, rows=rows, part=part) -> torch.Tensor:
            return t[:, part] if rows is None else t[rows, part]

        x = take(obs)
        chunk_std = None if std_t is None else (std_t if rows is None else std_t[rows])
        logp = dist.log_prob(actor.net.forward(x, rows), take(actions), chunk_std,
                             None if noise is None else take(noise))
        loss_a = actor_loss(logp, take(w), take(valid), trajectories=f)
        total = loss_a.sum()
        if c is not None:
            v = critic.net.forward(x, rows)[..., 0]
            loss_c = critic_loss(v, take(target_p), take(valid), trajectories=f)
            total = total + loss_c.sum()
            c[live] += loss_c.detach().numpy()
        a[live] += loss_a.detach().numpy()
        total.backward()
    actor.step()
    if critic is not None:
        critic.step()
    return a, c
