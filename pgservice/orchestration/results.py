"""A sweep's results: the objective Tune maximises, one entry per trial from Tune's result grid
(completed, stopped early by the scheduler, errored), and the line of a failed trial's error
that names it.

Objective (reported to Tune as `objective`, mode max, and logged on every trial run): first
the number of repetitions that passed validation, then the mean of their final validation
returns:  objective = solved * 1e6 + mean_validation_return. A set none of whose repetitions
validated scores -1e5 + its progress (orchestration/progress.py: the mean over repetitions of
the last-`criterion_window` training return, capped at the criterion), so a searcher still
tells a set that is learning from one that is not on an env where nothing validates yet
(LunarLander early in a search). Returns on the supported envs stay far below 1e5 in
magnitude, so the order is lexicographic: any validated repetition beats none, and among sets
with none, better training ranks higher.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from pgservice.engine.lifecycle import State
from pgservice.engine.results import validated_summary
from pgservice.orchestration.progress import NO_PROGRESS, PROGRESS
from pgservice.strict_json import plain

SOLVED_WEIGHT = 1e6
NO_VALIDATION_SCORE = -1e5


def objective_of(rows: list[dict[str, Any]], progress: float | None = None) -> tuple[float, int, float]:
    """(objective, solved count, mean final validation return of solved reps or nan); `progress`
    is the set's progress, what a set with no validated repetition scores above -1e5."""
    solved, mean_val = validated_summary(rows)
    if solved:
        score = solved * SOLVED_WEIGHT + mean_val
    else:
        score = NO_VALIDATION_SCORE + (progress if progress is not None and math.isfinite(progress) else NO_PROGRESS)
    return float(score), solved, mean_val


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def error_line(error: BaseException | str) -> str:
    """The line of a trial's error that names it.

    Tune wraps the trial's exception in a RayTaskError whose first line is the task
    ("ray::ImplicitFunc.train() (pid=...)"), then the indented frames, then the exception
    ("RuntimeError: ..."). So: after the last header (a "ray::" line or "Traceback (most
    recent call last):"), the first line that is not indented. Without a header, the first line.
    """
    lines = [ln.rstrip() for ln in _ANSI.sub("", str(error)).splitlines() if ln.strip()]
    if not lines:
        return type(error).__name__ if isinstance(error, BaseException) else "(no message)"
    headers = [i for i, ln in enumerate(lines) if ln.startswith(("ray::", "Traceback (most recent call last)"))]
    if headers:
        after = [ln for ln in lines[headers[-1] + 1 :] if not ln[0].isspace()]
        if after:
            return after[0][:500]
    return lines[0].strip()[:500]


def trial_ids_by_path(grid) -> dict[str, str]:
    """Trial path -> trial id for every trial of a result grid's experiment (a result that
    reported no metrics does not carry its id): Tune's trials as its public
    ExperimentAnalysis reads them from the experiment's storage, where the grid was read."""
    from ray.tune import ExperimentAnalysis

    analysis = ExperimentAnalysis(grid.experiment_path, storage_filesystem=grid.filesystem)
    return {str(t.path): t.trial_id for t in analysis.trials}


def _trial_id(res, ids: dict[str, str]) -> str | None:
    """Tune's id of the trial behind a result that reported nothing (it failed first)."""
    path = getattr(res, "path", None) or ""
    return ids.get(path) or (Path(path).name if path else None)


def _repetition_entry(r: dict[str, Any]) -> dict[str, Any]:
    return {"seed": r["seed"], "status": r["status"], "reason": r["reason"],
            "validation_mean": (r["validations"][-1] if r["validations"] else None),
            "validations": r["validations"], "train_episodes": r["train_episodes"],
            "criterion_episodes": r.get("criterion_episodes"), "mlflow_run_id": r.get("mlflow_run_id")}


def trial_state(metrics: dict[str, Any], error: Any, pruning: bool) -> str:
    """TERMINATED (its protocol ran to the end), PRUNED (the scheduler stopped it: it ended
    without error and without its final report), ERROR or INCOMPLETE."""
    if error:
        return "ERROR"
    if metrics.get("complete"):
        return "TERMINATED"
    return "PRUNED" if pruning and metrics else "INCOMPLETE"


def pruned_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """A stopped trial's repetitions: those still training end `pruned`."""
    done = (State.SOLVED.value, State.FAILED.value)
    return [r if r["status"] in done else r | {"status": State.PRUNED.value} for r in rows]


_ORDER = {"TERMINATED": 0, "PRUNED": 1}  # completed trials first, then the stopped ones, then the rest


def sweep_entries(result_grid, names: list[str], pruning: bool = False) -> list[dict[str, Any]]:
    """One entry per trial: the completed ones by objective (best first), then the stopped
    ones (pruning: the sweep has a scheduler), then errored and incomplete ones."""
    ids = trial_ids_by_path(result_grid)
    entries = []
    for res in result_grid:
        m = res.metrics or {}
        status = trial_state(m, res.error, pruning)
        reps = json.loads(m["repetitions_json"]) if m.get("repetitions_json") and status in _ORDER else []
        if status == "PRUNED":
            reps = pruned_rows(reps)
        entries.append({
            "trial_id": m.get("trial_id") or _trial_id(res, ids),
            "params": {n: plain(res.config.get(n)) for n in names},
            "status": status,
            "objective": m.get("objective"),
            "solved": m.get("solved"),
            "mean_validation_return": m.get("mean_validation_return"),
            "episodes_trained": m.get("episodes_trained"),
            "pruned_at_episode": m.get("episodes_trained") if status == "PRUNED" else None,
            "progress": m.get(PROGRESS),
            "repetitions": [_repetition_entry(r) for r in reps],
            "mlflow_run_id": m.get("mlflow_run_id"),
            "node_id": m.get("pgservice_node_id"),
            "error": error_line(res.error) if res.error else None,
        })
    entries.sort(key=lambda e: (_ORDER.get(e["status"], 2), -(e["objective"] if e["objective"] is not None else -1e18)))
    return entries


def results_csv(entries: list[dict[str, Any]]) -> str:
    """The final table as CSV, one row per trial by rank (logged on the sweep run)."""
    import pandas as pd

    rows = [{"rank": rank, "trial_id": e["trial_id"], **e["params"], "status": e["status"],
             "solved": e["solved"], "repetitions": len(e["repetitions"]),
             "mean_validation_return": e["mean_validation_return"], "objective": e["objective"],
             "episodes_trained": e.get("episodes_trained"), "mlflow_run_id": e["mlflow_run_id"]}
            for rank, e in enumerate(entries, 1)]
    return pd.DataFrame(rows).to_csv(index=False)
