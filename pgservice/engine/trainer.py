"""The trainer: all repetitions of one hyperparameter set in one batch, each with its lifecycle.

    trainer = Trainer(config, reporter)
    results = trainer.run()          # or: while trainer.step(): ...  (checkpoint between steps)

One step is one update of every active repetition: a rollout of f episodes each (one vector
env), targets and losses over the [R, f, T] record, one Adam step per network, the sigma
anneal, then each repetition's lifecycle decides (train on, validate as one batch of
episodes, stop). Finished repetitions leave the batch. The trainer calls a Reporter and
knows nothing of Ray or MLflow.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any
from typing import Protocol as TypingProtocol

import numpy as np
import torch
from torch import nn

from pgservice.engine.config import TrainConfig
from pgservice.engine.envs import EnvInfo, VectorEnvPool, describe_env
from pgservice.engine.lifecycle import Decision, Lifecycle, Protocol, State
from pgservice.engine.losses import actor_loss, critic_loss, log_probs
from pgservice.engine.memory import keep_freed_memory
from pgservice.engine.policy import BatchedMLP
from pgservice.engine.results import RepetitionResult
from pgservice.engine.returns import actor_weights_and_critic_targets
from pgservice.engine.rollout import Rollout, play
from pgservice.engine.threads import limit_threads


@dataclass
class UpdateEvent:
    update: int
    rows: list[int]  # repetition indices that took part, in batch order
    first_episode: list[int]  # per row: training episode index of returns[i][0]
    returns: list[list[float]]  # per row: the update's episode returns
    recent_mean: list[float]
    states: list[str]
    sigma: list[float]
    actor_loss: list[float]
    critic_loss: list[float] | None
    steps: int


@dataclass
class ValidationEvent:
    index: int
    attempt: int
    returns: np.ndarray
    lengths: np.ndarray
    truncated: np.ndarray
    mean: float
    passed: bool
    train_episodes: int


@dataclass
class FinishEvent:
    result: RepetitionResult
    actor: nn.Module
    critic: nn.Module | None


class Reporter(TypingProtocol):
    def on_update(self, event: UpdateEvent) -> None: ...
    def on_validation(self, event: ValidationEvent) -> None: ...
    def on_finish(self, event: FinishEvent) -> None: ...


class NullReporter:
    def on_update(self, event: UpdateEvent) -> None:
        pass

    def on_validation(self, event: ValidationEvent) -> None:
        pass

    def on_finish(self, event: FinishEvent) -> None:
        pass


@dataclass
class FanOutReporter:
    reporters: list[Any] = field(default_factory=list)

    def on_update(self, event: UpdateEvent) -> None:
        for r in self.reporters:
            r.on_update(event)

    def on_validation(self, event: ValidationEvent) -> None:
        for r in self.reporters:
            r.on_validation(event)

    def on_finish(self, event: FinishEvent) -> None:
        for r in self.reporters:
            r.on_finish(event)


def protocol_of(config: TrainConfig) -> Protocol:
    return Protocol(
        budget=config.budget,
        criterion=config.criterion,
        window=config.criterion_window,
        threshold=config.validation_threshold,
        max_attempts=config.max_attempts,
        retrain_min=config.retrain_min,
        retrain_max=config.retrain_max,
    )


UPDATE_CHUNK_ROWS = 8192  # rows (repetitions x steps) per forward/backward pass of an update


class _Packing:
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


class Trainer:
    def __init__(
        self,
        config: TrainConfig,
        reporter: Reporter | None = None,
        env_info: EnvInfo | None = None,
    ) -> None:
        self.config = config
        self.reporter = reporter or NullReporter()
        self.env_info = env_info or describe_env(config.env)
        limit_threads(config.threads)
        keep_freed_memory()
        self.seeds = config.seeds()
        info = self.env_info
        self.actor = BatchedMLP((info.obs_dim, *config.hidden, info.n_actions), self.seeds, stream=1)
        self.critic = (
            BatchedMLP((info.obs_dim, *config.hidden, 1), self.seeds, stream=2)
            if config.uses_critic
            else None
        )
        self.actor_opt = torch.optim.Adam(self.actor.params, lr=config.lr_actor)
        self.critic_opt = (
            torch.optim.Adam(self.critic.params, lr=config.lr_critic) if self.critic else None
        )
        protocol = protocol_of(config)
        self.lifecycles = [Lifecycle(protocol) for _ in self.seeds]
        self.active: list[int] = list(range(len(self.seeds)))
        self.sigma = float(config.sigma)
        self.updates = 0
        self.train_steps = 0
        self.validation_steps = 0
        self.validation_seconds = 0.0
        self.elapsed = 0.0  # seconds spent in step(), carried across checkpoints
        self.results: dict[int, RepetitionResult] = {}
        self.rng = np.random.default_rng([config.seed, len(self.seeds), 0x5EED])
        self.pool = VectorEnvPool(config.env)

    # -- the loop -------------------------------------------------------------------------
    def run(self) -> list[RepetitionResult]:
        try:
            while self.step():
                pass
        finally:
            self.pool.close()
        return self.ordered_results()

    def ordered_results(self) -> list[RepetitionResult]:
        return [self.results[i] for i in sorted(self.results)]

    def step(self) -> bool:
        """One update of every active repetition. Returns False when all have finished."""
        if not self.active:
            return False
        started = time.perf_counter()
        n_eps = min(self.config.update_every, min(self.lifecycles[i].budget_left() for i in self.active))
        rows = list(self.active)
        env = self.pool.get(len(rows) * n_eps)
        sigma = np.full(len(rows), self.sigma)
        policy = self.actor.numpy_policy()
        roll = play(
            env, policy.logits, len(rows), n_eps, self.rng, sigma=sigma,
            gap_fn=policy.gap if policy.two_actions else None,
        )
        self.train_steps += roll.steps
        a_loss, c_loss = self._update(roll)
        self.sigma *= self.config.anneal  # sigma <- eps * sigma after every update (§2.1)
        self.updates += 1

        finite = self.actor.finite() & np.isfinite(a_loss)
        if self.critic is not None:
            finite &= self.critic.finite() & np.isfinite(c_loss)
        returns = roll.returns
        event = UpdateEvent(
            update=self.updates,
            rows=rows,
            first_episode=[self.lifecycles[i].episodes for i in rows],
            returns=[returns[j].tolist() for j in range(len(rows))],
            recent_mean=[],
            states=[],
            sigma=[self.sigma] * len(rows),
            actor_loss=a_loss.tolist(),
            critic_loss=None if c_loss is None else c_loss.tolist(),
            steps=roll.steps,
        )
        decisions = [
            self.lifecycles[i].after_update(event.returns[j], bool(finite[j])) for j, i in enumerate(rows)
        ]
        event.recent_mean = [self.lifecycles[i].recent_mean for i in rows]
        event.states = [self.lifecycles[i].state.value for i in rows]
        self.reporter.on_update(event)
        self.elapsed += time.perf_counter() - started
        for j, (i, decision) in enumerate(zip(rows, decisions)):
            if decision is Decision.VALIDATE:
                decision = self._validate(i, j)
            if decision is Decision.STOP:
                self._finish(i, j)
        keep = [j for j, i in enumerate(rows) if not self.lifecycles[i].done]
        if len(keep) < len(rows):
            self._keep(keep)
        self.active = [rows[j] for j in keep]
        return bool(self.active)

    def _update(self, roll: Rollout) -> tuple[np.ndarray, np.ndarray | None]:
        """Targets, losses and one Adam step per network over the update's trajectories.

        The networks only see the steps that belong to an episode: each repetition's f
        trajectories are packed end to end into [R, S, d] (S = the longest total length),
        which halves the work against the padded [R, f, T] record on CartPole. Each loss is
        a sum over steps, so its gradient is accumulated over chunks of about
        UPDATE_CHUNK_ROWS rows (repetitions x steps): a chunk's activations stay in cache,
        which made an update about 40% faster than one pass over [R, S, 64]. A chunk leaves
        out the repetitions whose steps have all been seen (no measurable gain on CartPole,
        RESULTS.md; it keeps the shorter ones' padding out of the arithmetic).
        """
        cfg = self.config
        r, f, horizon = roll.actions.shape
        pack = _Packing(roll.mask)
        obs = torch.from_numpy(pack.gather(roll.obs))  # [R, S, d]
        valid = torch.from_numpy(pack.valid)
        values_full = None
        if self.critic is not None:
            # V at every visited state, and at each trajectory's final observation s_L; the
            # loss below recomputes V(s_t) chunk by chunk with autograd.
            final = roll.obs[np.arange(r)[:, None], np.arange(f)[None, :], roll.lengths]  # [R, f, d]
            with torch.no_grad():
                v_np = self.critic.forward(torch.cat([obs, torch.from_numpy(final)], dim=1))[..., 0].numpy()
            values_full = np.zeros((r, f, horizon + 1), dtype=np.float64)
            values_full[pack.index] = v_np[pack.packed_index]
            values_full[np.arange(r)[:, None], np.arange(f)[None, :], roll.lengths] = v_np[:, pack.size :]
        weights, targets = actor_weights_and_critic_targets(
            cfg.variant,
            roll.rewards,
            values_full,
            roll.lengths,
            roll.terminated,
            float(cfg.gamma),
            cfg.depth,
            bootstrap_truncation=cfg.truncation == "bootstrap",
        )
        actions = torch.from_numpy(pack.gather(roll.actions))
        w = torch.from_numpy(pack.gather(weights.astype(np.float32)))
        target_p = None if targets is None else torch.from_numpy(pack.gather(targets.astype(np.float32)))
        self.actor_opt.zero_grad(set_to_none=True)
        if self.critic_opt is not None:
            self.critic_opt.zero_grad(set_to_none=True)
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
            logp = log_probs(self.actor.forward(x, rows), take(actions))
            loss_a = actor_loss(logp, take(w), take(valid), trajectories=f)
            total = loss_a.sum()
            if c is not None:
                v = self.critic.forward(x, rows)[..., 0]
                loss_c = critic_loss(v, take(target_p), take(valid), trajectories=f)
                total = total + loss_c.sum()
                c[live] += loss_c.detach().numpy()
            a[live] += loss_a.detach().numpy()
            total.backward()
        self.actor_opt.step()
        if self.critic_opt is not None:
            self.critic_opt.step()
        return a, c

    def _validate(self, index: int, row: int) -> Decision:
        """1000 episodes (validation_episodes) of the frozen clean policy, as one batch."""
        cfg = self.config
        life = self.lifecycles[index]
        started = time.perf_counter()
        env = self.pool.get(cfg.validation_episodes)
        rng = np.random.default_rng([self.seeds[index], life.attempts + 1, 0xA11D])
        policy = self.actor.numpy_policy(slice(row, row + 1))
        roll = play(
            env,
            policy.logits,
            1,
            cfg.validation_episodes,
            rng,
            greedy=cfg.validation_policy == "greedy",
            record=False,
            gap_fn=policy.gap if policy.two_actions else None,
        )
        seconds = time.perf_counter() - started
        self.validation_seconds += seconds
        self.elapsed += seconds
        self.validation_steps += roll.steps
        returns = roll.returns[0]
        score = float(returns.mean())
        decision = life.after_validation(score)
        self.reporter.on_validation(
            ValidationEvent(
                index=index,
                attempt=life.attempts,
                returns=returns,
                lengths=roll.lengths[0],
                truncated=~roll.terminated[0],
                mean=score,
                passed=life.state is State.SOLVED,
                train_episodes=life.episodes,
            )
        )
        return decision

    def _finish(self, index: int, row: int) -> None:
        life = self.lifecycles[index]
        result = RepetitionResult(
            index=index,
            seed=self.seeds[index],
            status=life.state.value,
            reason=life.reason,
            train_episodes=life.episodes,
            validations=list(life.validations),
            criterion_episodes=life.criterion_episodes,
            wall_seconds=self.elapsed,
        )
        self.results[index] = result
        actor = self.actor.module(row, softmax=True)
        critic = self.critic.module(row, softmax=False) if self.critic else None
        self.reporter.on_finish(FinishEvent(result, actor, critic))

    def _keep(self, rows: list[int]) -> None:
        """Drop finished repetitions from the networks and their Adam states."""
        for net, opt_name, lr in (
            (self.actor, "actor_opt", self.config.lr_actor),
            (self.critic, "critic_opt", self.config.lr_critic),
        ):
            if net is None:
                continue
            old_opt: torch.optim.Adam = getattr(self, opt_name)
            old_state = [old_opt.state.get(p, {}) for p in net.params]
            net.keep(rows)
            new_opt = torch.optim.Adam(net.params, lr=lr)
            index = torch.as_tensor(rows, dtype=torch.long)
            for p, st in zip(net.params, old_state):
                if st:
                    new_opt.state[p] = {
                        "step": st["step"].clone(),
                        "exp_avg": st["exp_avg"][index].clone(),
                        "exp_avg_sq": st["exp_avg_sq"][index].clone(),
                    }
            setattr(self, opt_name, new_opt)

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-for-bit: weights, optimisers, sigma, RNG, lifecycles."""
        return {
            "config": self.config.model_dump(mode="json"),
            "active": list(self.active),
            "sigma": self.sigma,
            "updates": self.updates,
            "train_steps": self.train_steps,
            "validation_steps": self.validation_steps,
            "elapsed": self.elapsed,
            "rng": self.rng.bit_generator.state,
            "lifecycles": [life.state_dict() for life in self.lifecycles],
            "results": {i: r.as_dict() | {"index": r.index} for i, r in self.results.items()},
            "actor": self.actor.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic": self.critic.state_dict() if self.critic else None,
            "critic_opt": self.critic_opt.state_dict() if self.critic_opt else None,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        protocol = protocol_of(self.config)
        self.active = list(state["active"])
        self.lifecycles = [Lifecycle.from_state_dict(protocol, d) for d in state["lifecycles"]]
        self.sigma = float(state["sigma"])
        self.updates = int(state["updates"])
        self.train_steps = int(state["train_steps"])
        self.validation_steps = int(state["validation_steps"])
        self.elapsed = float(state["elapsed"])
        self.rng.bit_generator.state = state["rng"]
        self.results = {
            int(i): RepetitionResult(**{k: v for k, v in d.items()}) for i, d in state["results"].items()
        }
        for net, opt_name, lr, key in (
            (self.actor, "actor_opt", self.config.lr_actor, "actor"),
            (self.critic, "critic_opt", self.config.lr_critic, "critic"),
        ):
            if net is None:
                continue
            net.replace(state[key])
            opt = torch.optim.Adam(net.params, lr=lr)
            opt.load_state_dict(state[f"{key}_opt"])
            setattr(self, opt_name, opt)
