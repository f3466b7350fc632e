"""`pgservice reproduce-ablation`: the ablation's variants (report §3), or issue 14's studies of
them (--study lr, readings, fidelity: pipeline.py checks and runs each), then the report."""

from __future__ import annotations

import datetime
import sys
from pathlib import Path
from typing import Optional

import typer

from pgservice.cli import options
from pgservice.config_flags import field_help
from pgservice.console import claim_verdicts, next_steps, print_report, quiet
from pgservice.errors import ConfigError
from pgservice.paths import (
    config_file,
    experiment_name,
    report_dir,
    storage_dir,
    trials_at_once,
    writable_dir,
)


def reproduce_ablation(
    config: Optional[Path] = typer.Option(None, "--config", help="ablation YAML [tune_configs/ablation.yaml]"),
    study: str = typer.Option("ablation", help="ablation (the plan's variants), lr (each variant at every learning "
                              "rate), readings (the variants under each reading of the report) or fidelity (lr, "
                              "the rates chosen and confirmed, readings, the actor-critic sweep at them)"),
    repetitions: Optional[int] = typer.Option(None, help="repetitions per variant [the file's, 20]"),
    budget: Optional[int] = typer.Option(None, help=field_help("budget")),
    seed: int = typer.Option(0, help="seed of the first repetition"),
    tracking_uri: Optional[str] = options.tracking_uri(),
    experiment: Optional[str] = typer.Option(None, help="MLflow experiment [pgservice-ablation, or pgservice-<study>]"),
    address: Optional[str] = options.address(),
    storage: Optional[Path] = options.storage(),
    name: Optional[str] = typer.Option(None, help="ablation name (Tune's experiment dir) [<study>-<time>]"),
    output_dir: Optional[Path] = options.output_dir(),
    max_concurrent: Optional[int] = typer.Option(None, "--max-concurrent",
                                                 help="variants trained at once [cluster CPUs]"),
    sweep_samples: int = typer.Option(10, "--sweep-samples", help="fidelity: sets in the actor-critic sweep"),
    sweep_repetitions: int = typer.Option(5, "--sweep-repetitions", help="fidelity: repetitions per sweep set"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live view of trials"),
    log_models: bool = typer.Option(True, "--log-models/--no-log-models", help="log actor/critic models"),
    verbose: bool = options.verbose(),
) -> None:
    """Train the ablation's variants (report §3) as Tune trials, then write the report; --study lr,
    readings or fidelity run issue 14's learning-rate study and readings of the report."""
    quiet(verbose)

    from pgservice.orchestration.ablation import load_ablation
    from pgservice.orchestration.ray_cluster import check_ray_address
    from pgservice.orchestration.space import load_space
    from pgservice.orchestration.spec import check_settings
    from pgservice.orchestration.views import output_console
    from pgservice.pipeline import STAGES, StudySettings, check_study, run_study
    from pgservice.studies import STUDIES
    from pgservice.tracking.store import check_reachable, resolve_tracking_uri

    if study not in STUDIES:
        raise ConfigError(f"--study: {study!r} is not one of {', '.join(STUDIES)}")
    plan = load_ablation(config or config_file("ablation.yaml"))
    reps = repetitions if repetitions is not None else plan.repetitions
    check_settings({"repetitions": reps})
    for flag, value in (("--sweep-samples", sweep_samples), ("--sweep-repetitions", sweep_repetitions)):
        if value < 1:
            raise ConfigError(f"{flag}: must be at least 1 (got {value})")
    overrides = {k: v for k, v in {"budget": budget}.items() if v is not None}
    experiment = experiment_name(experiment) if experiment is not None else (
        "pgservice-ablation" if study == "ablation" else f"pgservice-{study}")
    if name is None:
        name = f"{study}-{datetime.datetime.now():%Y%m%d-%H%M%S}"
    # the fidelity study's sweep: tune_configs/actor_critic.yaml, read once
    sweep_space = load_space(config_file("actor_critic.yaml"), "actor-critic") if study == "fidelity" else None
    sweep = {"num_samples": sweep_samples, "repetitions": sweep_repetitions}

    def at_once(trials: int) -> int | None:
        return trials_at_once(address, max_concurrent, trials)

    check_study(study, plan, name, reps, seed, overrides, at_once, sweep_space, sweep)
    stages = STAGES if study == "fidelity" else ()  # each its own study: <name>-<stage> in <experiment>-<stage>
    for stage in stages:
        experiment_name(f"{experiment}-{stage}")
    uri = resolve_tracking_uri(tracking_uri)
    check_reachable(uri)
    check_ray_address(address)
    storage = storage_dir(storage)
    out_dir = report_dir(output_dir, experiment)
    writable_dir(storage, "--storage")
    writable_dir(out_dir, "--output-dir")
    for taken in [name, *(f"{name}-{stage}" for stage in stages)]:
        if (storage / taken).exists():
            raise ConfigError(f"--name: {taken!r} exists in {storage}")
    console = output_console()
    settings = StudySettings(tracking_uri=uri, experiment=experiment, storage=storage, address=address,
                             log_models=log_models, max_concurrent=max_concurrent, progress=progress,
                             command=" ".join(sys.argv), at_once=at_once)
    result = run_study(study, plan, name, reps, seed, overrides, settings, console, out_dir, sweep_space, sweep)
    if study == "fidelity":
        console.print(f"fidelity report written to {result['dir']}/fidelity.md", soft_wrap=True)
        for line in claim_verdicts(result["data"]["readings"]["claims"]):
            console.print(line, soft_wrap=True)
        next_steps(console, uri, result["data"]["runs"]["readings"], "ablation")
        return
    print_report(console, result)
    next_steps(console, uri, result["run_id"], "ablation")
