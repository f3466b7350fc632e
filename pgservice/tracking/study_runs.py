"""A sweep or ablation read back from MLflow for `pgservice report`, and the report logged to it.

Everything is read through MLflow (`mlflow.search_runs` into pandas, artifacts downloaded
through the client: the repetitions' Parquet series, tracking/curves.py, or for runs of
pgservice before it their `train_return` metric history), so a report builds the same
against the embedded store or a remote tracking server.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pgservice.engine.config import VARIANTS
from pgservice.errors import ConfigError
from pgservice.tracking.curves import read_curve
from pgservice.tracking.schema import Artifact, Kind, Metric, Tag


def tag_column(tag: str) -> str:
    return f"tags.{tag}"


def metric_column(metric: str) -> str:
    return f"metrics.{metric}"


@dataclass
class Group:
    """One variant (ablation) or one hyperparameter set (sweep) with its repetitions."""

    name: str
    trial_run: pd.Series
    reps: pd.DataFrame
    curves: list[np.ndarray] = field(default_factory=list)
    final_validation: list[np.ndarray] = field(default_factory=list)
    final_truncated: list[np.ndarray] = field(default_factory=list)
    pruned_at: int | None = None  # the sweep's scheduler stopped it at this episode (tag pgservice.pruned)


@dataclass
class Study:
    kind: str  # Kind.ABLATION | Kind.SWEEP
    experiment: str
    tracking_uri: str
    parent: pd.Series
    groups: list[Group]


def load_study(tracking_uri: str, experiment: str, run_id: str | None = None) -> Study:
    """Read a sweep or ablation (the newest in the experiment unless run_id) from MLflow."""
    import mlflow
    from mlflow import MlflowClient

    mlflow.set_tracking_uri(tracking_uri)
    client = MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ConfigError(f"--experiment: no MLflow experiment named {experiment!r} at {tracking_uri}")
    found = [mlflow.search_runs([exp.experiment_id], filter_string=f"tags.`{Tag.KIND}` = '{kind}'")
             for kind in Kind.STUDIES]
    found = [f for f in found if not f.empty]
    parents = (pd.concat(found).sort_values("start_time", ascending=False) if found
               else pd.DataFrame(columns=["run_id"]))
    if run_id:
        parents = parents[parents["run_id"] == run_id]
    if parents.empty:
        what = f"run {run_id}" if run_id else "sweep or ablation run"
        raise ConfigError(f"--experiment: {experiment!r} has no {what} to report on")
    parent = parents.iloc[0]
    sweep_id = parent["run_id"]
    runs = mlflow.search_runs([exp.experiment_id], filter_string=f"tags.`{Tag.SWEEP}` = '{sweep_id}'",
                              max_results=100000)
    kind = parent[tag_column(Tag.KIND)]
    if tag_column(Tag.ORPHANED) in runs:  # a killed driver's trial the resumed sweep left out
        runs = runs[runs[tag_column(Tag.ORPHANED)].isna()]
    trials = runs[runs[tag_column(Tag.KIND)] == Kind.TRIAL]
    reps = runs[runs[tag_column(Tag.KIND)] == Kind.REPETITION]
    groups = []
    for _, trial in trials.iterrows():
        name = trial.get(tag_column(Tag.VARIANT)) if kind == Kind.ABLATION else trial.get(tag_column(Tag.TRIAL_ID))
        mine = reps[reps[tag_column(Tag.PARENT)] == trial["run_id"]].copy()
        mine["_order"] = mine[tag_column(Tag.REPETITION)].astype(int)
        pruned = trial.get(tag_column(Tag.PRUNED))
        groups.append(Group(str(name), trial, mine.sort_values("_order"),
                            pruned_at=int(pruned) if isinstance(pruned, str) and pruned.isdigit() else None))
    if kind == Kind.ABLATION:
        groups.sort(key=_ablation_order)
    else:  # completed sets by objective, then the sets the scheduler stopped
        groups.sort(key=lambda g: (g.pruned_at is not None,
                                   -float(g.trial_run.get(metric_column(Metric.OBJECTIVE), -1e18) or -1e18)))
    with tempfile.TemporaryDirectory() as tmp:
        for g in groups:
            for _, rep in g.reps.iterrows():
                _read_repetition(client, g, rep, tmp)
    return Study(kind, experiment, tracking_uri, parent, groups)


def _ablation_order(g: Group) -> tuple:
    """SPEC.md's order of the variants; cells of a fidelity study (`b.ac-full`,
    `ac-full.lra0.001.lrc0.01`) by reading, then variant, then their rates."""
    parts = g.name.split(".")
    at = next((i for i, p in enumerate(parts) if p in VARIANTS), None)
    if at is None:
        return ("", len(VARIANTS), 0.0, 0.0, g.name)
    rates = [float(p) for p in (g.trial_run.get("params.lr_actor"), g.trial_run.get("params.lr_critic"))
             if _number(p)]
    return (".".join(parts[:at]), VARIANTS.index(parts[at]), *(rates + [0.0, 0.0])[:2], g.name)


def _number(x) -> bool:
    try:
        float(x)
        return True
    except (TypeError, ValueError):
        return False


def _read_repetition(client, group: Group, rep: pd.Series, tmp: str) -> None:
    """A repetition's training curve and its final validation's returns, into the group."""
    rid = rep["run_id"]
    tags = {Tag.CURVE_FORMAT: rep.get(tag_column(Tag.CURVE_FORMAT)), Tag.CURVE: rep.get(tag_column(Tag.CURVE))}
    group.curves.append(read_curve(client, rid, tags, tmp)["return"].to_numpy())
    attempts = rep.get(metric_column(Metric.VALIDATION_ATTEMPTS))
    if attempts and attempts == attempts and attempts >= 1:
        path = client.download_artifacts(rid, Artifact.validation(int(attempts)), tmp)
        data = json.loads(Path(path).read_text())
        group.final_validation.append(np.array(data["returns"], dtype=float))
        group.final_truncated.append(np.array(data["truncated"], dtype=bool))


def log_report(tracking_uri: str, parent_run_id: str, directory: Path) -> None:
    """The report's files, under report/ on the study's parent run."""
    from mlflow import MlflowClient

    MlflowClient(tracking_uri).log_artifacts(parent_run_id, str(directory), Artifact.REPORT_DIR)


def log_files(tracking_uri: str, run_id: str, files: list[Path], artifact_path: str) -> None:
    """Files logged to a run under artifact_path (the fidelity report on each stage's run)."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri)
    for f in files:
        client.log_artifact(run_id, str(f), artifact_path)
