"""What the trainer tells its Reporter: one event per update, validation and finished repetition.

The trainer knows nothing of Ray or MLflow; adapters (tracking/reporter.py, the live views,
Tune's trial) implement Reporter.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from typing import Protocol as TypingProtocol

import numpy as np

from pgservice.engine.results import RepetitionResult

if TYPE_CHECKING:  # torch is imported by what trains, not by what only reads events
    from torch import nn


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
    lengths: list[list[int]]  # per row: the update's episode lengths
    played_sigma: list[float]  # per row: the sigma its episodes were played with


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
