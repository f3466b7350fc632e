"""`pgservice train`: one hyperparameter set, its flags TrainConfig's fields (config_flags.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from pgservice.cli import options
from pgservice.config_flags import config_values, with_config_flags
from pgservice.console import next_steps, quiet
from pgservice.engine.config import build_config
from pgservice.engine.config_files import train_values_from_file
from pgservice.paths import default_experiment, experiment_name, output_file


def merged_config(path: Optional[Path], flags: dict[str, Any]):
    """defaults < YAML file < flags given on the command line."""
    values: dict[str, Any] = {}
    if path is not None:
        values.update(train_values_from_file(path, flags.get("algo")))
    values.update({k: v for k, v in flags.items() if v is not None})
    source = str(path) if path is not None else "config"
    return build_config(values, source=source)


@with_config_flags
def train(
    config: Optional[Path] = typer.Option(None, "--config", help="YAML file (e.g. tune_configs/reinforce.yaml); "
                                                                 "flags override it"),
    output: Optional[Path] = typer.Option(None, help="write the summary JSON here"),
    tracking_uri: Optional[str] = options.tracking_uri(),
    experiment: Optional[str] = typer.Option(None, help="MLflow experiment name [pgservice-train, or "
                                             "pgservice-train-<env> off CartPole-v1]"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live progress display"),
    log_models: bool = typer.Option(True, "--log-models/--no-log-models", help="log actor/critic as MLflow models"),
    verbose: bool = options.verbose(),
    **values: Any,
) -> None:
    """Train one hyperparameter set, all repetitions in one process, tracked in MLflow."""
    quiet(verbose)
    cfg = merged_config(config, config_values(values))
    experiment = experiment_name(experiment) if experiment is not None else default_experiment("train", cfg.env)
    output = output_file(output)

    from pgservice.engine.envs import check_env
    from pgservice.engine.resources import check_resources
    from pgservice.tracking.store import check_reachable, resolve_tracking_uri

    env_info = check_env(cfg)
    check_resources(cfg, env_info)
    uri = resolve_tracking_uri(tracking_uri)
    check_reachable(uri)

    from pgservice.orchestration.run_set import run_set
    from pgservice.orchestration.views import output_console

    console = output_console()
    summary = run_set(cfg, uri, experiment, env_info=env_info, progress=progress, log_models=log_models,
                      console=console, command=" ".join(sys.argv))
    if output is not None:
        output.write_text(json.dumps(summary, indent=2))
        console.print(f"summary written to {output}", soft_wrap=True)
    next_steps(console, uri, summary["mlflow_parent_run_id"], experiment_id=summary["mlflow_experiment_id"])
