"""The engine's Reporter written to MLflow: one run per set, one nested run per repetition.

Per repetition run: params (the config, the seed), the training return of every episode
(step = episode index) plus sigma, last-100 mean and losses per update (step = episodes
trained), every validation's returns as JSON and a histogram PNG of the returns of episodes
that did not reach the time limit (CartPole: the non-500 returns), the actor (and critic)
as MLflow pytorch models, and tags with status and reason. Metrics are buffered and sent
with log_batch, so tracking stays a small fraction of a run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from pgservice.engine.config import TrainConfig
from pgservice.engine.trainer import FinishEvent, UpdateEvent, ValidationEvent

METRIC_BATCH = 1000  # MLflow's log_batch limit on metrics per call
PARENT_TAG = "mlflow.parentRunId"


def _client(tracking_uri: str):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri)


def ensure_experiment(tracking_uri: str, name: str) -> str:
    """The experiment's id, created (with artifacts under mlruns/ for sqlite) if missing."""
    from pgservice.tracking.store import artifact_location_for

    client = _client(tracking_uri)
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        if exp.lifecycle_stage == "deleted":
            client.restore_experiment(exp.experiment_id)
        return exp.experiment_id
    try:
        return client.create_experiment(name, artifact_location=artifact_location_for(tracking_uri, name))
    except Exception:  # noqa: BLE001 - another process may have created it meanwhile
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def config_params(config: TrainConfig) -> dict[str, str]:
    data = config.model_dump(mode="json")
    data["variant"] = config.variant
    return {k: json.dumps(v) if isinstance(v, (list, dict)) else str(v) for k, v in data.items()}


def non_limit_histogram(returns: np.ndarray, truncated: np.ndarray, title: str):
    """A matplotlib figure of the returns of episodes that ended before the time limit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    short = returns[~truncated]
    if short.size:
        ax.hist(short, bins=min(50, max(5, short.size // 4)), color="tab:blue", alpha=0.8)
    ax.set_title(f"{title}: {short.size} of {returns.size} episodes below the time limit")
    ax.set_xlabel("validation return")
    ax.set_ylabel("episodes")
    fig.tight_layout()
    return fig


@dataclass
class RepetitionRun:
    run_id: str
    pending: list = field(default_factory=list)


class MlflowReporter:
    """Reporter for one hyperparameter set; create() opens the runs, close() ends them."""

    def __init__(
        self,
        tracking_uri: str,
        experiment_id: str,
        config: TrainConfig,
        parent_run_id: str,
        repetition_run_ids: list[str],
        log_models: bool = True,
    ) -> None:
        self.tracking_uri = tracking_uri
        self.experiment_id = experiment_id
        self.config = config
        self.parent_run_id = parent_run_id
        self.runs = [RepetitionRun(rid) for rid in repetition_run_ids]
        self.log_models = log_models
        self.client = _client(tracking_uri)
        self.seconds = 0.0  # time spent in tracking calls, to report its cost
        self.open = {i for i in range(len(self.runs))}

    # -- creating the run tree --------------------------------------------------------------
    @classmethod
    def create(
        cls,
        tracking_uri: str,
        experiment: str,
        config: TrainConfig,
        parent_run_id: str | None = None,
        run_name: str | None = None,
        tags: dict[str, str] | None = None,
        log_models: bool = True,
    ) -> MlflowReporter:
        """Open the set's run (or use parent_run_id) and one nested run per repetition."""
        started = time.perf_counter()
        experiment_id = ensure_experiment(tracking_uri, experiment)
        client = _client(tracking_uri)
        params = config_params(config)
        if parent_run_id is None:
            run = client.create_run(
                experiment_id,
                run_name=run_name or f"{config.variant}-seed{config.seed}",
                tags={"pgservice.kind": "set", **(tags or {})},
            )
            parent_run_id = run.info.run_id
            _log_params(client, parent_run_id, params)
        rep_ids = []
        for i, seed in enumerate(config.seeds()):
            run = client.create_run(
                experiment_id,
                run_name=f"rep{i}-seed{seed}",
                tags={PARENT_TAG: parent_run_id, "pgservice.kind": "repetition", "repetition": str(i)},
            )
            _log_params(client, run.info.run_id, params | {"repetition_seed": str(seed), "repetition": str(i)})
            rep_ids.append(run.info.run_id)
        reporter = cls(tracking_uri, experiment_id, config, parent_run_id, rep_ids, log_models)
        reporter.seconds += time.perf_counter() - started
        return reporter

    # -- Reporter ---------------------------------------------------------------------------
    def on_update(self, event: UpdateEvent) -> None:
        started = time.perf_counter()
        now = int(time.time() * 1000)
        from mlflow.entities import Metric

        for j, i in enumerate(event.rows):
            run = self.runs[i]
            first = event.first_episode[j]
            for k, ret in enumerate(event.returns[j]):
                run.pending.append(Metric("train_return", float(ret), now, first + k))
            step = first + len(event.returns[j])
            run.pending.append(Metric("sigma", event.sigma[j], now, step))
            if np.isfinite(event.recent_mean[j]):
                run.pending.append(Metric("train_return_last100", event.recent_mean[j], now, step))
            if np.isfinite(event.actor_loss[j]):
                run.pending.append(Metric("actor_loss", event.actor_loss[j], now, step))
            if event.critic_loss is not None and np.isfinite(event.critic_loss[j]):
                run.pending.append(Metric("critic_loss", event.critic_loss[j], now, step))
            if len(run.pending) >= METRIC_BATCH:
                self._flush(i)
        self.seconds += time.perf_counter() - started

    def on_validation(self, event: ValidationEvent) -> None:
        started = time.perf_counter()
        from mlflow.entities import Metric

        i = event.index
        run = self.runs[i]
        now = int(time.time() * 1000)
        run.pending.append(Metric("validation_mean", event.mean, now, event.attempt))
        run.pending.append(Metric("validation_train_episodes", float(event.train_episodes), now, event.attempt))
        self._flush(i)
        name = f"validation/attempt_{event.attempt}"
        self.client.log_dict(
            run.run_id,
            {
                "attempt": event.attempt,
                "mean": event.mean,
                "passed": event.passed,
                "train_episodes": event.train_episodes,
                "returns": event.returns.tolist(),
                "truncated": event.truncated.astype(bool).tolist(),
            },
            f"{name}.json",
        )
        fig = non_limit_histogram(event.returns, event.truncated, f"attempt {event.attempt}")
        self.client.log_figure(run.run_id, fig, f"{name}_hist.png")
        import matplotlib.pyplot as plt

        plt.close(fig)
        self.seconds += time.perf_counter() - started

    def on_finish(self, event: FinishEvent) -> None:
        started = time.perf_counter()
        from mlflow.entities import Metric, RunTag

        result = event.result
        i = result.index
        run = self.runs[i]
        self._flush(i)
        now = int(time.time() * 1000)
        metrics = [
            Metric("train_episodes", float(result.train_episodes), now, 0),
            Metric("validation_attempts", float(len(result.validations)), now, 0),
            Metric("solved", 1.0 if result.status == "solved" else 0.0, now, 0),
            Metric("wall_seconds", result.wall_seconds, now, 0),
        ]
        if result.criterion_episodes is not None:
            metrics.append(Metric("criterion_episodes", float(result.criterion_episodes), now, 0))
        if result.validations:
            metrics.append(Metric("validation_best", max(result.validations), now, 0))
            metrics.append(Metric("validation_last", result.validations[-1], now, 0))
        tags = [RunTag("status", result.status), RunTag("reason", result.reason or "")]
        self.client.log_batch(run.run_id, metrics=metrics, tags=tags)
        if self.log_models:
            uris = {"actor": self._log_model(run.run_id, event.actor, "actor")}
            if event.critic is not None:
                uris["critic"] = self._log_model(run.run_id, event.critic, "critic")
            self.client.log_batch(run.run_id, tags=[RunTag(f"model_uri.{k}", v) for k, v in uris.items()])
        self.client.set_terminated(run.run_id, "FINISHED")
        self.open.discard(i)
        self.seconds += time.perf_counter() - started

    # -- ending -----------------------------------------------------------------------------
    def close(self, results: list[dict[str, Any]] | None = None, status: str = "FINISHED") -> None:
        """End the set's run with summary metrics; end still-open repetition runs with status."""
        from mlflow.entities import Metric

        for i in sorted(self.open):
            try:
                self._flush(i)
            finally:
                self.client.set_terminated(self.runs[i].run_id, status)
        self.open.clear()
        if results:
            now = int(time.time() * 1000)
            solved = [r for r in results if r["status"] == "solved"]
            vals = [r["validations"][-1] for r in solved]
            metrics = [
                Metric("solved_count", float(len(solved)), now, 0),
                Metric("repetitions", float(len(results)), now, 0),
            ]
            if vals:
                metrics.append(Metric("mean_validation_return", float(np.mean(vals)), now, 0))
            self.client.log_batch(self.parent_run_id, metrics=metrics)

    def end_parent(self, status: str = "FINISHED") -> None:
        self.client.set_terminated(self.parent_run_id, status)

    def _flush(self, i: int) -> None:
        run = self.runs[i]
        while run.pending:
            chunk, run.pending = run.pending[:METRIC_BATCH], run.pending[METRIC_BATCH:]
            self.client.log_batch(run.run_id, metrics=chunk)

    def _log_model(self, run_id: str, module: torch.nn.Module, name: str) -> str:
        import mlflow.pytorch

        first = next(m for m in module.modules() if isinstance(m, torch.nn.Linear))
        # Several rows keep the exported batch dimension dynamic (one row would fix it at 1).
        example = np.zeros((8, first.in_features), dtype=np.float32)
        mlflow.set_tracking_uri(self.tracking_uri)
        info = mlflow.pytorch.log_model(
            module,
            name=name,
            input_example=example,
            run_id=run_id,
            pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
        )
        return info.model_uri


def _log_params(client, run_id: str, params: dict[str, str]) -> None:
    from mlflow.entities import Param

    client.log_batch(run_id, params=[Param(k, v) for k, v in params.items()])
