"""What a repetition ends with, and the one summary of a set's repetitions every layer uses."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class RepetitionResult:
    index: int
    seed: int
    status: str  # "solved" | "failed"
    reason: str | None
    train_episodes: int
    validations: list[float]
    criterion_episodes: int | None
    wall_seconds: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "status": self.status,
            "reason": self.reason,
            "train_episodes": self.train_episodes,
            "validations": self.validations,
            "criterion_episodes": self.criterion_episodes,
            "wall_seconds": self.wall_seconds,
        }


def validated_summary(rows: list[dict[str, Any]]) -> tuple[int, float]:
    """(repetitions that passed validation, mean of their final validation returns or nan).

    `rows` are RepetitionResult.as_dict() rows (or anything with "status" and "validations").
    """
    vals = [r["validations"][-1] for r in rows if r["status"] == "solved"]
    return len(vals), float(np.mean(vals)) if vals else float("nan")
