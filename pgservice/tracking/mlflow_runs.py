"""The engine's Reporter written to MLflow: one run per set, one nested run per repetition.

Per repetition run: params (the config, the seed), the training return of every episode
(step = episode index) plus sigma, last-100 mean and losses every 5th update (step =
episodes trained), every validation's returns as JSON and a histogram PNG of the returns of episodes
that did not reach the time limit (CartPole: the non-500 returns), the actor (and critic)
as MLflow pytorch models, and tags with status and reason.

The reporter only builds small messages; a TrackingWriter process makes the MLflow calls.
In deferred mode (Tune trials) nothing reaches MLflow until commit(), which is called right
before a checkpoint, so MLflow never holds more than the last checkpoint plus what is
about to be checkpointed: a trial restored from it replays the same events into the same
runs without duplicates.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np

from pgservice.engine.config import TrainConfig
from pgservice.engine.trainer import FinishEvent, UpdateEvent, ValidationEvent
from pgservice.tracking.writer import METRIC_BATCH, TrackingWriter


def ensure_experiment(tracking_uri: str, name: str) -> str:
    """The experiment's id, created (with artifacts under mlruns/ for sqlite) if missing."""
    from mlflow import MlflowClient

    from pgservice.tracking.store import artifact_location_for

    client = MlflowClient(tracking_uri)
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


def log_torch_model(tracking_uri: str, run_id: str, name: str, tensors, softmax: bool) -> str:
    """Log an exported MLP as an MLflow pytorch model of run_id; returns its model URI."""
    import mlflow
    import mlflow.pytorch
    import torch

    from pgservice.engine.policy import export_mlp

    module = export_mlp(tensors, softmax)
    # Several rows keep the exported batch dimension dynamic (one row would fix it at 1).
    example = np.zeros((8, tensors[0].shape[0]), dtype=np.float32)
    mlflow.set_tracking_uri(tracking_uri)
    info = mlflow.pytorch.log_model(
        module,
        name=name,
        input_example=example,
        run_id=run_id,
        pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
        serialization_format="pt2",  # a torch.export program, not a pickle (README: secure defaults)
    )
    return info.model_uri


# sigma, last-100 mean and losses every this many updates (train_return: every episode).
UPDATE_METRICS_EVERY = 5


def now_ms() -> int:
    return int(time.time() * 1000)


class MlflowReporter:
    """Reporter for one set's run tree; the runs are keys "set" and "rep<i>" in the writer."""

    def __init__(self, writer: TrackingWriter, config: TrainConfig, log_models: bool = True,
                 deferred: bool = False) -> None:
        self.writer = writer
        self.config = config
        self.log_models = log_models
        self.deferred = deferred
        self.keys = [f"rep{i}" for i in range(config.repetitions)]
        self.pending: dict[str, list] = {k: [] for k in self.keys}
        self.queued: list[tuple] = []
        self.open = set(self.keys)
        self.seconds = 0.0  # time the trainer's process spent in this reporter
        # A restored trial replays updates that MLflow may already hold (committed after the
        # checkpoint it restored from): events up to this update are not sent again.
        self.skip_until_update = 0
        self.current_update = 0
        # What the adopted runs already hold (set from the writer after adopt): per key the
        # latest step of each metric, and the pgservice./model_uri. tags. A commit cut short
        # by a failure leaves a prefix of its metrics in MLflow; the replay sends the rest.
        self.logged_steps: dict[str, dict[str, int]] = {}
        self.logged_tags: dict[str, dict[str, str]] = {}

    # -- opening the run tree ---------------------------------------------------------------
    @classmethod
    def start(cls, writer: TrackingWriter, experiment: str, config: TrainConfig, *, parent: str | None = None,
              run_name: str | None = None, tags: dict[str, str] | None = None, log_models: bool = True,
              deferred: bool = False, kind: str = "set",
              rep_tags: dict[str, str] | None = None) -> MlflowReporter:
        """Create the set's run (child of `parent`, a run id) and one nested run per repetition."""
        rep = cls(writer, config, log_models, deferred)
        params = config_params(config)
        writer.send("create", "set", experiment, parent, run_name or f"{config.variant}-seed{config.seed}",
                    {"pgservice.kind": kind, **(tags or {})}, params)
        for i, seed in enumerate(config.seeds()):
            writer.send("create", f"rep{i}", experiment, "set", f"rep{i}-seed{seed}",
                        {"pgservice.kind": "repetition", "repetition": str(i), **(rep_tags or {})},
                        params | {"repetition_seed": str(seed), "repetition": str(i)})
        return rep

    @classmethod
    def adopt(cls, writer: TrackingWriter, config: TrainConfig, runs: dict[str, str], finished: set[int],
              log_models: bool = True, deferred: bool = False) -> MlflowReporter:
        """Continue in existing runs (a restored trial); finished repetitions stay as they are."""
        rep = cls(writer, config, log_models, deferred)
        writer.send("adopt", "set", runs["set"])
        for i, key in enumerate(rep.keys):
            if i in finished:
                rep.open.discard(key)
                writer.send("known", key, runs[key])
            else:
                writer.send("adopt", key, runs[key])
        return rep

    # -- Reporter ---------------------------------------------------------------------------
    def on_update(self, event: UpdateEvent) -> None:
        self.current_update = event.update
        if event.update <= self.skip_until_update:
            return
        started = time.perf_counter()
        ts = now_ms()
        for j, i in enumerate(event.rows):
            key = self.keys[i]
            out = self.pending[key]
            first = event.first_episode[j]
            out.extend(("train_return", float(r), ts, first + k) for k, r in enumerate(event.returns[j]))
            if event.update % UPDATE_METRICS_EVERY:
                continue
            step = first + len(event.returns[j])
            out.append(("sigma", event.sigma[j], ts, step))
            for name, value in (
                ("train_return_last100", event.recent_mean[j]),
                ("actor_loss", event.actor_loss[j]),
                ("critic_loss", None if event.critic_loss is None else event.critic_loss[j]),
            ):
                if value is not None and np.isfinite(value):
                    out.append((name, float(value), ts, step))
            if len(out) >= METRIC_BATCH:
                self._flush(key)
        self.seconds += time.perf_counter() - started

    def on_validation(self, event: ValidationEvent) -> None:
        if self.current_update <= self.skip_until_update:
            return
        started = time.perf_counter()
        key = self.keys[event.index]
        ts = now_ms()
        self.pending[key] += [
            ("validation_mean", event.mean, ts, event.attempt),
            ("validation_train_episodes", float(event.train_episodes), ts, event.attempt),
        ]
        self._flush(key)
        name = f"validation/attempt_{event.attempt}"
        data = {
            "attempt": event.attempt,
            "mean": event.mean,
            "passed": event.passed,
            "train_episodes": event.train_episodes,
            "returns": event.returns.tolist(),
            "truncated": event.truncated.astype(bool).tolist(),
        }
        self._emit("dict", key, data, f"{name}.json")
        self._emit("hist", key, np.asarray(event.returns), np.asarray(event.truncated, dtype=bool),
                   f"attempt {event.attempt}", f"{name}_hist.png")
        self.seconds += time.perf_counter() - started

    def on_finish(self, event: FinishEvent) -> None:
        if self.current_update <= self.skip_until_update:
            # MLflow holds this finish already; adopt() had marked the run RUNNING again.
            key = self.keys[event.result.index]
            self._emit("end", key, "FINISHED")
            self.open.discard(key)
            return
        started = time.perf_counter()
        result = event.result
        key = self.keys[result.index]
        ts = now_ms()
        metrics = [
            ("train_episodes", float(result.train_episodes), ts, 0),
            ("validation_attempts", float(len(result.validations)), ts, 0),
            ("solved", 1.0 if result.status == "solved" else 0.0, ts, 0),
            ("wall_seconds", result.wall_seconds, ts, 0),
        ]
        if result.criterion_episodes is not None:
            metrics.append(("criterion_episodes", float(result.criterion_episodes), ts, 0))
        if result.validations:
            metrics.append(("validation_best", max(result.validations), ts, 0))
            metrics.append(("validation_last", result.validations[-1], ts, 0))
        self.pending[key] += metrics
        self._flush(key)
        self._emit("tags", key, {"status": result.status, "reason": result.reason or ""})
        if self.log_models:
            held = self.logged_tags.get(key, {})
            if "model_uri.actor" not in held:
                self._emit("model", key, "actor", _tensors(event.actor), True)
            if event.critic is not None and "model_uri.critic" not in held:
                self._emit("model", key, "critic", _tensors(event.critic), False)
        self._emit("end", key, "FINISHED")
        self.open.discard(key)
        self.seconds += time.perf_counter() - started

    # -- committing and ending ---------------------------------------------------------------
    def commit(self) -> dict[str, str]:
        """Send everything held back and wait until it is written; the key -> run id map."""
        for key in self.keys:
            self._flush(key)
        if self.deferred:
            # Never backwards: a restored trial replaying updates MLflow already holds.
            committed = max(self.current_update, self.skip_until_update)
            self.queued.append(("tags", "set", {"pgservice.committed_update": str(committed)}))
        for op in self.queued:
            if op[0] == "metrics" and op[1] in self.logged_steps:
                op = ("metrics", op[1], self._not_logged(op[1], op[2]))
                if not op[2]:
                    continue
            self.writer.send(*op)
        self.queued.clear()
        return self.writer.barrier()

    def finish_set(self, results: list[dict[str, Any]] | None, status: str = "FINISHED",
                   extra_metrics: dict[str, float] | None = None, tags: dict[str, str] | None = None) -> None:
        """End still-open repetition runs with status and the set's run with summary metrics."""
        for key in sorted(self.open):
            self._flush(key)
            self._emit("end", key, status)
        self.open.clear()
        ts = now_ms()
        metrics = [(k, float(v), ts, 0) for k, v in (extra_metrics or {}).items()]
        if results:
            solved = [r for r in results if r["status"] == "solved"]
            metrics += [("solved_count", float(len(solved)), ts, 0), ("repetitions", float(len(results)), ts, 0)]
            if solved:
                metrics.append(("mean_validation_return", float(np.mean([r["validations"][-1] for r in solved])), ts, 0))
        if metrics:
            self._emit("metrics", "set", metrics)
        if tags:
            self._emit("tags", "set", tags)
        self._emit("end", "set", status)

    def _not_logged(self, key: str, metrics: list[tuple]) -> list[tuple]:
        """The metrics past the latest step MLflow holds for their name (steps only grow)."""
        latest = self.logged_steps[key]
        return [m for m in metrics if m[3] > latest.get(m[0], -1)]

    def _flush(self, key: str) -> None:
        out = self.pending[key]
        if out:
            self._emit("metrics", key, list(out))
            out.clear()

    def _emit(self, *op: Any) -> None:
        if self.deferred:
            self.queued.append(op)
        else:
            self.writer.send(*op)


def _tensors(module) -> list:
    """An exported MLP's weights as [W (in, out), b (1, out)] pairs, as BatchedMLP holds them."""
    import torch

    out = []
    for layer in module:
        if isinstance(layer, torch.nn.Linear):
            out += [layer.weight.detach().T.contiguous(), layer.bias.detach().reshape(1, -1).clone()]
    return out
