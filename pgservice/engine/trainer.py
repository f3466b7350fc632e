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
from typing import Any

import numpy as np

from pgservice.engine.config import TrainConfig
from pgservice.engine.distributions import ActionDistribution, distribution_for
from pgservice.engine.envs import EnvInfo, VectorEnvPool, describe_env
from pgservice.engine.events import (  # noqa: F401 - the events and reporters, re-exported
    FanOutReporter,
    FinishEvent,
    NullReporter,
    Reporter,
    UpdateEvent,
    ValidationEvent,
)
from pgservice.engine.learner import Learner
from pgservice.engine.lifecycle import Decision, Lifecycle, Protocol, State
from pgservice.engine.memory import keep_freed_memory
from pgservice.engine.policy import BatchedMLP
from pgservice.engine.results import RepetitionResult
from pgservice.engine.rollout import play
from pgservice.engine.threads import limit_threads
from pgservice.engine.update import UpdateRule, update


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


class Trainer:
    def __init__(
        self,
        config: TrainConfig,
        reporter: Reporter | None = None,
        env_info: EnvInfo | None = None,
    ) -> None:
        self.config = config
        self.reporter = reporter or NullReporter()
        self.env_info = env_info or describe_env(config.env, config.env_backend)
        limit_threads(config.threads)
        keep_freed_memory()
        self.seeds = config.seeds()
        info = self.env_info
        self.dist: ActionDistribution = distribution_for(info, config)
        learned = config.action_std == "learned" and info.continuous
        self.actor = Learner(BatchedMLP((info.obs_dim, *config.hidden, self.dist.out_dim), self.seeds, stream=1),
                             config.lr_actor, np.log(self.dist.std(config.sigma)) if learned else None)
        self.critic = (Learner(BatchedMLP((info.obs_dim, *config.hidden, 1), self.seeds, stream=2), config.lr_critic)
                       if config.uses_critic else None)
        self.rule = UpdateRule(config.variant, float(config.gamma), config.depth, config.truncation == "bootstrap")
        self.lifecycles = [Lifecycle(protocol_of(config)) for _ in self.seeds]
        self.active: list[int] = list(range(len(self.seeds)))
        self.sigma = float(config.sigma)
        self.updates = 0
        self.train_steps = 0
        self.validation_steps = 0
        self.validation_seconds = 0.0
        self.elapsed = 0.0  # seconds spent in step(), carried across checkpoints
        self.results: dict[int, RepetitionResult] = {}
        self.rng = np.random.default_rng([config.seed, len(self.seeds), 0x5EED])
        self.pool = VectorEnvPool(config.env, info.backend, config.threads)

    def architectures(self) -> list[tuple[tuple[int, ...], bool]]:
        """(layer sizes, softmax) of the models a finished repetition hands over: actor, critic."""
        out = [(self.actor.net.sizes, self.dist.softmax)]
        if self.critic is not None:
            out.append((self.critic.net.sizes, False))
        return out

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

    def exploration(self) -> np.ndarray:
        """[R]: the categorical's sigma, or the Gaussian's std per repetition and dimension [R, A]."""
        r = self.actor.repetitions
        if not self.env_info.continuous:
            return np.full(r, self.sigma)
        learned = self.actor.std()
        return learned if learned is not None else np.tile(self.dist.std(self.sigma), (r, 1))

    def sigma_now(self) -> list[float]:
        """Per active row, the exploration in sigma's units (a learned std relative to its scale)."""
        learned = self.actor.std() if self.env_info.continuous else None
        if learned is None:
            return [self.sigma] * self.actor.repetitions
        return (learned / self.dist.scale).mean(axis=1).tolist()

    def step(self) -> bool:
        """One update of every active repetition. Returns False when all have finished."""
        if not self.active:
            return False
        started = time.perf_counter()
        n_eps = min(self.config.update_every, min(self.lifecycles[i].budget_left() for i in self.active))
        rows = list(self.active)
        env = self.pool.get(len(rows) * n_eps)
        explore = self.exploration()
        played = self.sigma_now()
        actor = self.dist.step_actor(self.actor.numpy_policy(), self.rng, (len(rows), n_eps), "explore", explore,
                                     record_noise=self.config.log_prob == "noisy")
        roll = play(env, actor, len(rows), n_eps, self.rng, distribution=self.dist)
        self.train_steps += roll.steps
        a_loss, c_loss = self.update(roll)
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
            sigma=self.sigma_now(),
            actor_loss=a_loss.tolist(),
            critic_loss=None if c_loss is None else c_loss.tolist(),
            steps=roll.steps,
            lengths=[roll.lengths[j].tolist() for j in range(len(rows))],
            played_sigma=played,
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
            for learner in (self.actor, self.critic):
                if learner is not None:
                    learner.keep(keep)
        self.active = [rows[j] for j in keep]
        return bool(self.active)

    def update(self, roll) -> tuple[np.ndarray, np.ndarray | None]:
        """One update of the batch over a rollout of it (engine/update.py); per-row losses."""
        std = self.exploration() if self.env_info.continuous else None
        return update(roll, self.rule, self.dist, self.actor, self.critic, std)

    def _validate(self, index: int, row: int) -> Decision:
        """1000 episodes (validation_episodes) of the frozen clean policy, as one batch.

        A categorical policy samples its actions (or, validation_policy greedy, takes the
        most probable); a Gaussian acts with its mean, clipped to the Box (SPEC.md).
        validation_policy explore: both act as in training, with the exploration noise at
        the sigma (or std) of this moment, the one training ended with (the authors' code)."""
        cfg = self.config
        life = self.lifecycles[index]
        started = time.perf_counter()
        env = self.pool.get(cfg.validation_episodes)
        rng = np.random.default_rng([self.seeds[index], life.attempts + 1, 0xA11D])
        mode = {"greedy": "greedy", "explore": "explore"}.get(cfg.validation_policy, "sample")
        noise = self.exploration()[row:row + 1] if mode == "explore" else None
        actor = self.dist.step_actor(self.actor.numpy_policy(slice(row, row + 1)), rng, (1, cfg.validation_episodes),
                                     mode, noise)
        roll = play(env, actor, 1, cfg.validation_episodes, rng, record=False, distribution=self.dist)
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
        actor = self.actor.module(row, softmax=self.dist.softmax)
        critic = self.critic.module(row, softmax=False) if self.critic else None
        self.reporter.on_finish(FinishEvent(result, actor, critic))

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-for-bit: weights, optimisers, sigma, RNG, lifecycles."""
        state = {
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
        }
        for key, learner in (("actor", self.actor), ("critic", self.critic)):
            part = learner.state_dict() if learner is not None else {"weights": None, "opt": None, "log_std": None}
            state[key], state[f"{key}_opt"], state[f"{key}_log_std"] = part["weights"], part["opt"], part["log_std"]
        return state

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
        for key, learner in (("actor", self.actor), ("critic", self.critic)):
            if learner is not None:
                learner.load_state_dict({"weights": state[key], "opt": state[f"{key}_opt"],
                                         "log_std": state.get(f"{key}_log_std")})
