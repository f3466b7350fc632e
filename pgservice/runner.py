"""Run one hyperparameter set end to end: trainer + MLflow reporter + live progress.

This is `pgservice train`; sweeps reuse the same pieces inside Ray Tune trials.
"""

from __future__ import annotations

import time
from typing import Any

from rich.console import Console

from pgservice.engine.config import TrainConfig
from pgservice.engine.envs import EnvInfo
from pgservice.engine.trainer import FanOutReporter, Trainer
from pgservice.progress import LiveProgress, results_table
from pgservice.tracking.mlflow_runs import MlflowReporter


def summarise(config: TrainConfig, results, run_ids: list[str], wall: float, extra: dict | None = None) -> dict[str, Any]:
    return {
        "config": config.model_dump(mode="json"),
        "wall_seconds": wall,
        "repetitions": [r.as_dict() | {"mlflow_run_id": rid} for r, rid in zip(results, run_ids)],
        **(extra or {}),
    }


def run_set(
    config: TrainConfig,
    tracking_uri: str,
    experiment: str,
    env_info: EnvInfo | None = None,
    progress: bool = True,
    log_models: bool = True,
    console: Console | None = None,
    command: str = "",
) -> dict[str, Any]:
    console = console or Console()
    tracker = MlflowReporter.create(
        tracking_uri, experiment, config, tags={"pgservice.command": command}, log_models=log_models
    )
    live = LiveProgress(config) if progress else None
    reporter = FanOutReporter([tracker] + ([live] if live else []))
    started = time.perf_counter()
    status = "FAILED"
    try:
        trainer = Trainer(config, reporter, env_info=env_info)
        if live:
            with live:
                results = trainer.run()
        else:
            results = trainer.run()
        wall = time.perf_counter() - started
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        if status != "FINISHED":
            tracker.close(status=status)
            tracker.end_parent(status)
    summary = summarise(config, results, [r.run_id for r in tracker.runs], wall,
                        {"mlflow_parent_run_id": tracker.parent_run_id,
                         "tracking_seconds": tracker.seconds})
    tracker.close(summary["repetitions"])
    tracker.end_parent("FINISHED")
    console.print(results_table(config, results, wall))
    console.print(
        f"MLflow: experiment {experiment!r}, run {tracker.parent_run_id} at {tracking_uri} "
        f"(tracking took {tracker.seconds:.1f} s of {wall:.1f} s)"
    )
    return summary
