"""The train -> validate -> retrain protocol of one repetition (report §2.3, SPEC.md).

A small state machine in plain Python: it decides, the trainer acts. Transitions:

    TRAINING --criterion met--> VALIDATING --mean >= threshold--> SOLVED
    VALIDATING --failed, attempts left--> RETRAINING --k more episodes and criterion--> VALIDATING
    any training state --budget spent--> FAILED(budget)
    VALIDATING --failed, no attempts left--> FAILED(validation)
    any state --non-finite weights or loss--> FAILED(nan)

PRUNED is the end of a repetition whose set a sweep's scheduler stopped early (orchestration
decides it, from outside the engine): neither solved nor failed.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any


class State(str, enum.Enum):
    TRAINING = "training"
    VALIDATING = "validating"
    RETRAINING = "retraining"
    SOLVED = "solved"
    FAILED = "failed"
    PRUNED = "pruned"


class Decision(str, enum.Enum):
    TRAIN = "train"
    VALIDATE = "validate"
    STOP = "stop"


@dataclass(frozen=True)
class Protocol:
    budget: int = 10_000
    criterion: float = 485.0
    window: int = 100
    threshold: float = 475.0
    max_attempts: int = 4
    retrain_min: int = 10
    retrain_max: int = 100

    def retrain_episodes(self, score: float) -> int:
        """k = round(10 + 90 (475 - s) / 475), clamped to [10, 100] (SPEC.md).

        round is Python's (halves to even: s = 451.25 gives round(14.5) = 14). The scale is
        |threshold|, so an env with negative returns (a threshold of -100) retrains longer
        the further below it a score is, as CartPole does; the config rejects a threshold of 0.
        """
        span = self.retrain_max - self.retrain_min
        k = round(self.retrain_min + span * (self.threshold - score) / abs(self.threshold))
        return int(min(max(k, self.retrain_min), self.retrain_max))


@dataclass
class Lifecycle:
    protocol: Protocol
    state: State = State.TRAINING
    reason: str | None = None
    episodes: int = 0
    recent: deque = field(default_factory=deque)
    validations: list[float] = field(default_factory=list)
    retrain_required: int = 0
    episodes_at_last_validation: int = 0
    criterion_episodes: int | None = None  # training episodes when the criterion was first met

    def __post_init__(self) -> None:
        self.recent = deque(self.recent, maxlen=self.protocol.window)

    @property
    def done(self) -> bool:
        return self.state in (State.SOLVED, State.FAILED, State.PRUNED)

    @property
    def attempts(self) -> int:
        return len(self.validations)

    @property
    def recent_mean(self) -> float:
        return float(sum(self.recent) / len(self.recent)) if self.recent else float("nan")

    def budget_left(self) -> int:
        return self.protocol.budget - self.episodes

    def after_update(self, returns: list[float], finite: bool = True) -> Decision:
        """Record the returns of one update's trajectories and decide what comes next."""
        if self.done:
            raise RuntimeError(f"repetition already {self.state.value}")
        if self.state is State.VALIDATING:
            raise RuntimeError("a validation result is pending")
        self.episodes += len(returns)
        self.recent.extend(float(r) for r in returns)
        if not finite or not all(math.isfinite(r) for r in returns):
            return self._fail("nan")
        trained_since = self.episodes - self.episodes_at_last_validation
        ready = (
            len(self.recent) >= self.protocol.window
            and self.recent_mean >= self.protocol.criterion
            and (self.state is State.TRAINING or trained_since >= self.retrain_required)
        )
        if ready:
            if self.criterion_episodes is None:
                self.criterion_episodes = self.episodes
            self.state = State.VALIDATING
            return Decision.VALIDATE
        if self.episodes >= self.protocol.budget:
            return self._fail("budget")
        return Decision.TRAIN

    def after_validation(self, score: float) -> Decision:
        if self.state is not State.VALIDATING:
            raise RuntimeError(f"no validation pending (state {self.state.value})")
        self.validations.append(float(score))
        if not math.isfinite(score):
            return self._fail("nan")
        if score >= self.protocol.threshold:
            self.state = State.SOLVED
            return Decision.STOP
        if self.attempts >= self.protocol.max_attempts:
            return self._fail("validation")
        if self.episodes >= self.protocol.budget:
            return self._fail("budget")
        self.state = State.RETRAINING
        self.retrain_required = self.protocol.retrain_episodes(score)
        self.episodes_at_last_validation = self.episodes
        return Decision.TRAIN

    def _fail(self, reason: str) -> Decision:
        self.state = State.FAILED
        self.reason = reason
        return Decision.STOP

    def state_dict(self) -> dict[str, Any]:
        return {
            "state": self.state.value,
            "reason": self.reason,
            "episodes": self.episodes,
            "recent": list(self.recent),
            "validations": list(self.validations),
            "retrain_required": self.retrain_required,
            "episodes_at_last_validation": self.episodes_at_last_validation,
            "criterion_episodes": self.criterion_episodes,
        }

    @classmethod
    def from_state_dict(cls, protocol: Protocol, data: dict[str, Any]) -> Lifecycle:
        data = dict(data)
        data["state"] = State(data["state"])
        return cls(protocol=protocol, **data)
