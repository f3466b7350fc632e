"""Learning beyond CartPole: the presets' sets learn on a short budget, an lr-0 control does not.

Acrobot-v1 (3 actions) and Pendulum-v1 (continuous, learned log-std) with the actor-critic
set of their preset; the protocol's criterion is out of reach, so every repetition trains its
whole budget. The runs are seeded: the figures are the same on every run of this code.
"""

from __future__ import annotations

import numpy as np
import pytest

from pgservice.engine.config import build_config
from pgservice.engine.trainer import Trainer

pytestmark = pytest.mark.slow


class Returns:
    """A Reporter keeping every repetition's training returns in episode order."""

    def __init__(self, n: int) -> None:
        self.returns: list[list[float]] = [[] for _ in range(n)]

    def on_update(self, event) -> None:
        for i, rets in zip(event.rows, event.returns):
            self.returns[i] += rets

    def on_validation(self, event) -> None:
        pass

    def on_finish(self, event) -> None:
        pass


def gain(env_id: str, budget: int, repetitions: int, lr: float | None) -> float:
    """Mean over repetitions of (last-100 mean - first-100 mean) of the training returns."""
    values = {"env": env_id, "algo": "actor-critic", "repetitions": repetitions, "budget": budget, "seed": 0,
              "criterion": 1e9, "validation_threshold": 1e9}
    if lr is not None:
        values.update(lr_actor=lr, lr_critic=lr)
    rec = Returns(repetitions)
    Trainer(build_config(values), rec).run()
    assert all(len(r) == budget for r in rec.returns)
    return float(np.mean([np.mean(r[-100:]) - np.mean(r[:100]) for r in rec.returns]))


# env, budget, repetitions, the margin the preset's set must beat, the band the control stays in
CASES = [("Acrobot-v1", 500, 2, 30.0, 15.0), ("Pendulum-v1", 600, 2, 80.0, 50.0)]


@pytest.mark.parametrize(("env_id", "budget", "repetitions", "margin", "band"), CASES, ids=[c[0] for c in CASES])
def test_preset_set_learns_and_an_lr_0_control_does_not(env_id, budget, repetitions, margin, band):
    learned = gain(env_id, budget, repetitions, None)
    control = gain(env_id, budget, repetitions, 0.0)
    assert learned >= margin, (env_id, learned, control)
    assert abs(control) < band, (env_id, learned, control)
