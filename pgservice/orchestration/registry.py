"""The model registry: the best trial's best repetition's actor, as `pgservice-<env>-<algo>`."""

from __future__ import annotations

from typing import Any

from pgservice.orchestration.spec import SweepSpec
from pgservice.tracking.schema import VersionTag
from pgservice.tracking.sweep_runs import SweepRuns


def register_best(runs: SweepRuns, spec: SweepSpec, best: dict[str, Any]) -> dict[str, Any] | None:
    """Register the best trial's best repetition's actor (by final validation) as pgservice-<env>-<algo>."""
    solved = [r for r in best["repetitions"] if r["status"] == "solved"] or best["repetitions"]
    if not solved:
        return None
    rep = max(solved, key=lambda r: r["validation_mean"] if r["validation_mean"] is not None else -1e18)
    uri = runs.model_uri(rep["mlflow_run_id"])
    if not uri:
        return None
    env = spec.overrides.get("env") or spec.space().fixed.get("env", "CartPole-v1")
    name = f"pgservice-{env}-{spec.algo}"
    version = runs.register_model(uri, name, {VersionTag.SWEEP: spec.name, VersionTag.TRIAL_ID: str(best["trial_id"]),
                                              VersionTag.REPETITION_RUN_ID: rep["mlflow_run_id"]})
    return {"name": name, "version": version, "source": uri}
