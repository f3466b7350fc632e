"""The driver's MLflow calls for a sweep or ablation: its parent run, the runs below it, the
registry and the final tables. Trials write their own runs through a TrackingWriter; these
calls run in the driver, with MLflow's client retries."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pgservice.engine.lifecycle import State
from pgservice.strict_json import json_safe
from pgservice.tracking.schema import Alias, Artifact, Kind, Metric, Tag
from pgservice.tracking.store import ensure_experiment


@contextlib.contextmanager
def _quiet_prints() -> Iterator[None]:
    """MLflow's own prints to stderr off, unless pgservice runs with --verbose."""
    if os.environ.get("PGSERVICE_VERBOSE"):
        yield
        return
    with contextlib.redirect_stderr(io.StringIO()):
        yield


def git_sha() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def create_sweep_run(tracking_uri: str, experiment: str, *, name: str, study: str, command: str,
                     params: dict[str, Any], description: str = "") -> str:
    """The sweep's (or ablation's) parent run, with its params, git SHA and command; its id."""
    from mlflow import MlflowClient
    from mlflow.entities import Param

    client = MlflowClient(tracking_uri)
    exp_id = ensure_experiment(tracking_uri, experiment)
    run = client.create_run(exp_id, run_name=f"{study}-{name}", tags={
        Tag.KIND: study, Tag.COMMAND: command, Tag.GIT_SHA: git_sha(), Tag.SWEEP_NAME: name,
        **({Tag.DESCRIPTION: description} if description else {}),
    })
    client.log_batch(run.info.run_id, params=[Param(k, str(v)[:6000]) for k, v in params.items()])
    return run.info.run_id


@dataclass
class TrialRun:
    """A trial's run as the resume clean-up sees it."""

    run_id: str
    trial_id: str | None
    kind: str | None
    params: dict[str, str]
    tags: dict[str, str]


class SweepRuns:
    """The runs of one sweep (tag pgservice.sweep = the sweep run's id) in one experiment."""

    def __init__(self, tracking_uri: str, experiment: str, sweep_run_id: str) -> None:
        from mlflow import MlflowClient

        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.sweep_run_id = sweep_run_id
        self.client = MlflowClient(tracking_uri)

    def _experiment_id(self) -> str | None:
        exp = self.client.get_experiment_by_name(self.experiment)
        return None if exp is None else exp.experiment_id

    def _search(self, extra: str = "", max_results: int = 50000) -> list:
        exp_id = self._experiment_id()
        if exp_id is None:
            return []
        query = f"tags.`{Tag.SWEEP}` = '{self.sweep_run_id}'" + (f" and {extra}" if extra else "")
        return self.client.search_runs([exp_id], filter_string=query, max_results=max_results)

    def end(self, status: str) -> None:
        """The sweep run itself ends with status."""
        self.client.set_terminated(self.sweep_run_id, status)

    def end_leftovers(self, status: str, trial_id: str | None = None) -> None:
        """No run of the sweep (or of one trial) stays RUNNING: end leftovers with status."""
        extra = "attributes.status = 'RUNNING'"
        if trial_id is not None:
            extra += f" and tags.`{Tag.TRIAL_ID}` = '{trial_id}'"
        for run in self._search(extra, max_results=5000):
            self.client.set_terminated(run.info.run_id, status)

    def runs(self) -> list[TrialRun]:
        """Every run below the sweep (trials and repetitions)."""
        return [TrialRun(r.info.run_id, r.data.tags.get(Tag.TRIAL_ID), r.data.tags.get(Tag.KIND), dict(r.data.params),
                         dict(r.data.tags)) for r in self._search()]

    def trial_run_ids(self) -> dict[tuple[str, str | None], str]:
        """(trial id, None) -> the trial's run id and (trial id, repetition index) -> the
        repetition's, for the sweep's runs (deleted ones left out)."""
        out = {}
        for run in self.runs():
            if run.trial_id is None:
                continue
            if run.kind == Kind.TRIAL:
                out[(run.trial_id, None)] = run.run_id
            elif run.kind == Kind.REPETITION:
                out[(run.trial_id, run.tags.get(Tag.REPETITION))] = run.run_id
        return out

    def supersede(self, run_id: str) -> None:
        """Delete (soft: MLflow keeps it, deleted) a run of a trial whose set was trained again."""
        self.client.set_tag(run_id, Tag.SUPERSEDED, "a resumed sweep trained this set again")
        self.client.delete_run(run_id)

    def mark_orphaned(self, run_id: str) -> None:
        self.client.set_tag(run_id, Tag.ORPHANED, "a trial of a killed driver that the resumed sweep does not include")

    def wait_ended(self, run_ids: list[str], timeout: float) -> list[str]:
        """Wait (at most timeout s) until none of the runs is RUNNING; the ones still running."""
        deadline = time.monotonic() + timeout
        running = list(run_ids)
        while running:
            running = [r for r in running if self.client.get_run(r).info.status == "RUNNING"]
            if not running or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        return running

    def mark_pruned(self, trial_run_id: str, episode: int, repetitions: list[dict[str, Any]]) -> None:
        """A trial the sweep's scheduler stopped at `episode`: tag `pgservice.pruned` with the
        episode on its run and on its repetitions that were still training (status `pruned`,
        their episodes and validation attempts), and end them KILLED."""
        from mlflow.entities import Metric as MlflowMetric
        from mlflow.entities import RunTag

        ts = int(time.time() * 1000)

        def end(run_id: str, metrics: dict[str, float], tags: dict[str, str]) -> None:
            self.client.log_batch(run_id, metrics=[MlflowMetric(k, float(v), ts, 0) for k, v in metrics.items()],
                                  tags=[RunTag(k, v) for k, v in tags.items()])
            self.client.set_terminated(run_id, "KILLED")

        for rep in repetitions:
            if rep["status"] == State.PRUNED.value and rep.get("mlflow_run_id"):
                end(rep["mlflow_run_id"],
                    {Metric.TRAIN_EPISODES: rep["train_episodes"], Metric.VALIDATION_ATTEMPTS: len(rep["validations"]),
                     Metric.SOLVED: 0},
                    {Tag.PRUNED: str(rep["train_episodes"]), Tag.STATUS: rep["status"], Tag.REASON: ""})
        solved = [r["validations"][-1] for r in repetitions if r["status"] == State.SOLVED.value]
        summary = {Metric.SOLVED_COUNT: len(solved), Metric.REPETITIONS: len(repetitions)}
        if solved:
            summary[Metric.MEAN_VALIDATION_RETURN] = sum(solved) / len(solved)
        end(trial_run_id, summary, {Tag.PRUNED: str(episode)})

    def register_model(self, model_uri: str, name: str, tags: dict[str, str], description: str) -> str:
        """Register a logged model under name with its tags, description and the alias `best`;
        tag the sweep run with name/version. The version."""
        import mlflow

        mlflow.set_tracking_uri(self.tracking_uri)
        with _quiet_prints():  # MLflow prints "Successfully registered model ..." itself
            version = mlflow.register_model(model_uri, name, tags=tags)
        self.client.update_model_version(name, version.version, description=description)
        self.client.set_registered_model_alias(name, Alias.BEST, version.version)
        self.client.set_tag(self.sweep_run_id, Tag.REGISTERED_MODEL, f"{name}/{version.version}")
        return str(version.version)

    def set_alias(self, name: str, alias: str, version: str) -> None:
        self.client.set_registered_model_alias(name, alias, version)

    def model_uri(self, repetition_run_id: str, name: str = "actor") -> str | None:
        return self.client.get_run(repetition_run_id).data.tags.get(Tag.model_uri(name))

    def log_metrics(self, values: dict[str, float | None]) -> None:
        """Metrics on the sweep run (step 0); None and NaN are left out."""
        from mlflow.entities import Metric as MlflowMetric

        ts = int(time.time() * 1000)
        metrics = [MlflowMetric(k, float(v), ts, 0) for k, v in values.items() if v is not None and v == v]
        self.client.log_batch(self.sweep_run_id, metrics=metrics)

    def log_results(self, table_csv: str, summary: dict[str, Any], entries: list[dict[str, Any]]) -> None:
        """The final table (CSV and the summary JSON) and the sweep's headline metrics."""
        self.client.log_text(self.sweep_run_id, table_csv, Artifact.SWEEP_RESULTS_CSV)
        self.client.log_text(self.sweep_run_id, json.dumps(json_safe(summary), indent=2, default=str),
                             Artifact.SWEEP_RESULTS_JSON)
        done = [e for e in entries if e["status"] == "TERMINATED"]
        best = done[0] if done else {}
        self.log_metrics({
            Metric.TRIALS: len(entries), Metric.TRIALS_COMPLETED: len(done),
            Metric.TRIALS_PRUNED: sum(e["status"] == "PRUNED" for e in entries),
            Metric.BEST_OBJECTIVE: best.get("objective"), Metric.BEST_SOLVED: best.get("solved"),
            Metric.BEST_MEAN_VALIDATION_RETURN: best.get("mean_validation_return"),
            Metric.WALL_SECONDS: summary["wall_seconds"],
        })


def study_params(fields: dict[str, Any], described: dict[str, Any], fixed: dict[str, Any]) -> dict[str, Any]:
    """The parent run's params: search, space, seed, algo, ..."""
    return {"search": fields["search"], "seed": fields["seed"], "algo": fields["algo"],
            "num_samples": fields["num_samples"], "repetitions": fields["repetitions"],
            "space": json.dumps(described), "fixed": json.dumps(fixed),
            "overrides": json.dumps(fields["overrides"]), "space_file": fields["space_file"],
            "python": sys.version.split()[0], "scheduler": fields.get("scheduler", "none"),
            **{k: fields[k] for k in ("report_episodes", "grace_episodes", "reduction_factor", "min_samples")
               if fields.get(k) is not None}}
