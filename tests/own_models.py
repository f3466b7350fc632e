"""A logged model against its run's own networks.

The tests that load a model from MLflow check it is the model the run trained, not merely a
model: the repetition's set is trained again here, in this process, from the run's params
(tracking/reporter.py writes the whole TrainConfig there; the engine is deterministic, so the
same config gives the same weights), and the loaded model's outputs are compared with those
of the networks the engine handed over when that repetition finished (its FinishEvent).
"""

from __future__ import annotations

import json

import numpy as np
import torch

from pgservice.engine.config import TrainConfig, build_config
from pgservice.engine.events import FinishEvent, NullReporter
from pgservice.engine.trainer import Trainer


def config_of(params: dict[str, str]) -> TrainConfig:
    """The TrainConfig a repetition run's params were written from (lists as JSON, None as
    "None", every other value as str() of it)."""
    values = {}
    for name in TrainConfig.model_fields:
        text = params[name]
        values[name] = None if text == "None" else json.loads(text) if text[:1] in "[{" else text
    return build_config(values, "the run's params")


class _Finished(NullReporter):
    def __init__(self) -> None:
        self.events: dict[int, FinishEvent] = {}

    def on_finish(self, event: FinishEvent) -> None:
        self.events[event.result.index] = event


_TRAINED: dict[TrainConfig, dict[int, FinishEvent]] = {}  # a set is trained once for all its repetitions


def retrained(run) -> FinishEvent:
    """The run's repetition trained again here: its result, actor and critic."""
    config = config_of(run.data.params)
    if config not in _TRAINED:
        reporter = _Finished()
        Trainer(config, reporter).run()
        _TRAINED[config] = reporter.events
    own = _TRAINED[config][int(run.data.params["repetition"])]
    # the same repetition again (else a mismatch below would blame the model)
    assert own.result.seed == int(run.data.params["repetition_seed"])
    assert own.result.train_episodes == run.data.metrics["train_episodes"], (own.result, run.data.metrics)
    return own


def assert_same_outputs(loaded: torch.nn.Module, own: torch.nn.Module, observations) -> None:
    x = torch.as_tensor(np.asarray(observations, dtype=np.float32))
    with torch.no_grad():
        np.testing.assert_allclose(loaded(x).numpy(), own(x).numpy(), rtol=1e-6, atol=1e-6)


def probe_observations(obs_dim: int, n: int = 64, seed: int = 0) -> np.ndarray:
    """Fixed observations to compare two networks on: [n, obs_dim], standard normal."""
    return np.random.default_rng(seed).normal(size=(n, obs_dim)).astype(np.float32)


def assert_is_the_runs_model(run, actor: torch.nn.Module, critic: torch.nn.Module | None = None,
                             observations=None) -> FinishEvent:
    """`actor` (and `critic`), loaded from MLflow, give the outputs of the networks `run`
    (a repetition run) trained, on `observations` and on fixed probe observations."""
    own = retrained(run)
    probes = [probe_observations(own.actor[0].in_features)]
    if observations is not None:
        probes.append(np.asarray(observations, dtype=np.float32))
    for obs in probes:
        assert_same_outputs(actor, own.actor, obs)
        if critic is not None:
            assert_same_outputs(critic, own.critic, obs)
    return own
