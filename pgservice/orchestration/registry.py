"""The model registry: the best trial's best repetition's actor, as `pgservice-<env>-<algo>`."""

from __future__ import annotations

import json
from typing import Any

from pgservice.engine.config import describe_values
from pgservice.engine.presets import registered_id
from pgservice.orchestration.spec import SweepSpec
from pgservice.tracking.schema import Alias, VersionTag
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
    env = spec.overrides.get("env") or spec.space.fixed.get("env", "CartPole-v1")
    name = f"pgservice-{registered_id(env)}-{spec.algo}"
    tags = {VersionTag.SWEEP: spec.name, VersionTag.SWEEP_RUN_ID: spec.sweep_run_id,
            VersionTag.TRIAL_ID: str(best["trial_id"]), VersionTag.TRIAL_RUN_ID: str(best["mlflow_run_id"]),
            VersionTag.REPETITION_RUN_ID: rep["mlflow_run_id"], VersionTag.SET: json.dumps(best["params"])}
    description = (f"The actor of repetition seed {rep['seed']} (final validation {rep['validation_mean']}) of the "
                   f"best set {describe_values(best['params'])} of sweep {spec.name!r} ({best['solved']}/"
                   f"{len(best['repetitions'])} repetitions validated), trial {best['trial_id']}.")
    version = runs.register_model(uri, name, tags, description)
    return {"name": name, "version": version, "source": uri, "aliases": [Alias.BEST]}


def mark_confirmed(runs: SweepRuns, registered: dict[str, Any], confirmed: dict[str, Any], n: int) -> None:
    """The registered version gets the alias `confirmed` when all n fresh repetitions validated."""
    if confirmed["solved"] == n:
        runs.set_alias(registered["name"], Alias.CONFIRMED, registered["version"])
        registered["aliases"].append(Alias.CONFIRMED)
