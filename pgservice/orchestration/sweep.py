"""The sweep driver: a study (sweep or ablation) opened, run on Ray Tune, resumed, and closed.

`open_study` joins (or starts) Ray and creates the study's parent run; `run_sweep` builds the
Tuner (or restores it for `--resume`), runs the trials (orchestration/trial.py) with a live
view, then makes the study consistent in MLflow: no run left RUNNING, errored trials FAILED,
trials the scheduler stopped marked pruned (orchestration/schedulers.py), superseded trials
of a resumed sweep deleted (orchestration/resume.py), the best completed trial's actor
registered, `--confirm`, and the final table logged and printed.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from pgservice.errors import ConfigError, one_line
from pgservice.orchestration.checkpoints import check_checkpoints
from pgservice.orchestration.confirm import confirm_winner
from pgservice.orchestration.fault_injection import fault_from_environment
from pgservice.orchestration.ray_cluster import cluster_cpus, init_ray
from pgservice.orchestration.ray_internals import RestoreFailed
from pgservice.orchestration.registry import mark_confirmed, register_best
from pgservice.orchestration.results import results_csv, sweep_entries, trial_ids_by_path
from pgservice.orchestration.resume import drop_superseded
from pgservice.orchestration.search import ray_samplers, search_algorithm, variant_grid
from pgservice.orchestration.spec import SweepSpec
from pgservice.orchestration.trainable import make_trainable
from pgservice.orchestration.trial_process import STOP_SECONDS
from pgservice.orchestration.tune_storage import (
    check_saved_state,
    no_restart_on_a_failed_restore,
    storage_filesystem,
)
from pgservice.orchestration.views import LiveTrials, output_console, sweep_results_table
from pgservice.strict_json import json_safe
from pgservice.tracking.store import warm_store
from pgservice.tracking.sweep_runs import SweepRuns, create_sweep_run, study_params


def open_study(spec: SweepSpec, address: str | None) -> SweepSpec:
    """A new sweep or ablation: Ray joined (or started) first, then its parent run in MLflow;
    returns the spec with that run's id."""
    spec = replace(spec, fault=fault_from_environment())  # fault injection for the reliability tests
    import ray  # noqa: F401 - imported before the thread, so the two imports never interleave

    warm = warm_store(spec.tracking_uri)  # MLflow's import and store, read-only, beside Ray's start-up
    init_ray(address)  # join (or start) Ray before anything is written to MLflow
    warm.join(timeout=120)
    described = spec.described()
    if spec.is_ablation:
        what = f"the variants {', '.join(described)}, {spec.repetitions} repetitions each"
    else:
        what = (f"{spec.num_samples} sets x {spec.repetitions} repetitions, {spec.search} search over "
                f"{', '.join(described)}")
    run_id = create_sweep_run(
        spec.tracking_uri, spec.experiment, name=spec.name, study=spec.study, command=spec.command,
        params=study_params(asdict(spec), described, spec.space.fixed),
        description=f"{spec.study} {spec.name} ({spec.algo}): {what}. Trials are nested below, their "
                    f"repetitions below them.")
    return replace(spec, sweep_run_id=run_id)


def _fill_run_ids(runs: SweepRuns, entries: list[dict[str, Any]]) -> None:
    """Run ids a trial's last result did not carry (it ended before its first checkpoint,
    while the writer was still creating its runs), read back from MLflow by trial id."""
    missing = [e for e in entries if e["trial_id"] and (
        not e["mlflow_run_id"] or any(not r["mlflow_run_id"] for r in e["repetitions"]))]
    if not missing:
        return
    found = runs.trial_run_ids()
    for entry in missing:
        entry["mlflow_run_id"] = entry["mlflow_run_id"] or found.get((entry["trial_id"], None))
        for i, rep in enumerate(entry["repetitions"]):
            rep["mlflow_run_id"] = rep["mlflow_run_id"] or found.get((entry["trial_id"], str(i)))


def run_sweep(spec: SweepSpec, *, address: str | None, resume: bool, confirm: int = 0, progress: bool = True,
              console=None, output: Path | None = None) -> dict[str, Any]:
    """Drive one sweep end to end; returns the summary written to --output."""
    console = console or output_console()
    names = spec.param_names()
    runs = SweepRuns(spec.tracking_uri, spec.experiment, spec.sweep_run_id)
    if not resume:
        spec.directory.mkdir(parents=True, exist_ok=True)
        spec.save()
    started = time.perf_counter()
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # Tune's own console output off: pgservice shows its view
    # Frequent trial checkpoints force experiment snapshots (num_to_keep=2), which is what
    # keeps --resume close to the trials' latest checkpoints; the warning about it is noise.
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    # Tune's JSON and CSV loggers are given (_loggers); its TensorBoard logger is not added:
    # it imports tensorboardX, and with it torch, in the driver (~2 s before the first trial).
    os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] = "1"
    init_ray(address)
    live = LiveTrials(names, progress)
    tuner = _tuner(spec, live, restore=resume)
    # The state checked out: keep settings given again (and a moved storage) for the next resume.
    # (Before fit: Tune copies its staging copy of the sweep's directory over the storage's.)
    if resume:
        spec.save()
    status = "FAILED"
    try:
        with live, no_restart_on_a_failed_restore():
            grid = tuner.fit()
        status = "FINISHED"
    except RestoreFailed as err:  # before any trial ran: the sweep's runs stay as the killed driver left them
        status = "REFUSED"
        raise ConfigError(f"--resume: Tune could not restore the sweep in {spec.directory} ({err})") from None
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        if status not in ("FINISHED", "REFUSED"):
            runs.end_leftovers("KILLED" if status == "KILLED" else "FAILED")
            runs.end(status)
    wall = time.perf_counter() - started
    entries = sweep_entries(grid, names, pruning=spec.scheduler != "none")
    _fill_run_ids(runs, entries)
    pruned = [e for e in entries if e["status"] == "PRUNED" and e["mlflow_run_id"]]
    # A stopped trial writes what it logged and ends its runs itself; Tune does not wait for that.
    runs.wait_ended([e["mlflow_run_id"] for e in pruned], timeout=STOP_SECONDS)
    for entry in pruned:
        runs.mark_pruned(entry["mlflow_run_id"], entry["pruned_at_episode"], entry["repetitions"])
    for entry in entries:  # an errored trial's runs are FAILED, whatever its last attempt managed
        if entry["status"] == "ERROR" and entry["trial_id"]:
            runs.end_leftovers("FAILED", trial_id=entry["trial_id"])
    runs.end_leftovers("KILLED")
    drop_superseded(runs, names, set(trial_ids_by_path(grid).values()) | {e["trial_id"] for e in entries}, entries)
    summary = {"sweep": spec.name, "kind": spec.study, "search": spec.search, "seed": spec.seed, "algo": spec.algo,
               "space": spec.described(), "mlflow_sweep_run_id": spec.sweep_run_id, "wall_seconds": wall,
               "trials": entries}
    best = next((e for e in entries if e["status"] == "TERMINATED"), None)
    if best is not None and not spec.is_ablation:
        summary["best"] = {"trial_id": best["trial_id"], "params": best["params"], "objective": best["objective"]}
        registered = register_best(runs, spec, best)
        if registered:
            summary["registered_model"] = registered
        if confirm:
            summary["confirm"] = confirm_winner(spec, best, confirm, console)
            if registered:
                mark_confirmed(runs, registered, summary["confirm"], confirm)
    runs.log_results(results_csv(entries), summary, entries)
    runs.end("FINISHED")
    console.print(sweep_results_table(entries, names))
    summary = json_safe(summary)
    if output is not None:
        output.write_text(json.dumps(summary, indent=2, default=str))
    return summary


def _tuner(spec: SweepSpec, live: LiveTrials, restore: bool):
    from ray import tune

    from pgservice.orchestration.mark_scheduler import SchedulerState, make_scheduler
    from pgservice.orchestration.searcher_catch_up import SearcherCatchUp

    trainable = make_trainable(spec)
    path = str(spec.directory)
    if restore:
        check_saved_state(spec.directory)
        try:
            tuner = tune.Tuner.restore(path, trainable=trainable, resume_unfinished=True, resume_errored=True,
                                       storage_filesystem=storage_filesystem())
        except Exception as err:  # noqa: BLE001 - a missing or corrupt experiment state
            raise ConfigError(f"--resume: Tune's state in {path} cannot be restored ({one_line(err, 200)})") from None
        check_checkpoints(tuner)
        return tuner
    max_concurrent = spec.max_concurrent or cluster_cpus()
    param_space = variant_grid(list(spec.space.variants)) if spec.is_ablation else ray_samplers(spec.space)
    scheduler = make_scheduler(spec)
    # The scheduler judges `progress`; the searcher (and the final table) the objective. Tune
    # takes one metric in its config only when neither has its own.
    metric = {"metric": "objective", "mode": "max"} if scheduler is None else {}
    searcher = search_algorithm(spec.search, spec.seed, max_concurrent,
                                metric=None if scheduler is None else "objective")
    return tune.Tuner(
        trainable,
        param_space=param_space,
        tune_config=tune.TuneConfig(
            **metric,
            num_samples=spec.num_samples,
            search_alg=searcher,
            scheduler=scheduler,
            reuse_actors=True,
        ),
        run_config=tune.RunConfig(
            name=spec.name,
            storage_path=spec.storage,
            storage_filesystem=storage_filesystem(),  # files replaced whole (a killed driver leaves none cut)
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
            callbacks=_loggers([live.callback(), SearcherCatchUp(searcher),
                                *([] if scheduler is None else [SchedulerState()])]),
            verbose=0,
        ),
    )


def _loggers(callbacks: list | None) -> list:
    """The callbacks with Tune's JSON and CSV loggers (each trial's result.json and
    progress.csv, what Tune's analysis reads), added where missing."""
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback

    callbacks = list(callbacks or [])
    for kind in (JsonLoggerCallback, CSVLoggerCallback):
        if not any(isinstance(c, kind) for c in callbacks):
            callbacks.append(kind())
    return callbacks
