"""Studies end to end: run on Ray Tune (orchestration), then reported (reporting); issue 14's pipeline.

Above orchestration and reporting, beside the cli: the one place that chains a run and its
report, and a stage's report into the next stage's plan.

`run_plan` is `reproduce-ablation`'s one study: parent run, trials, report. `run_fidelity`
chains four of them and a sweep in one process (one Ray for all):

1. the learning-rate study (studies.lr_study_plan);
2. the rates by studies.RATE_RULE, confirmed on `repetitions` fresh seeds (the seeds after
   the study's) for every variant at them (reading b's cells);
3. the readings (studies.READINGS), (b) and greedy at the chosen rates;
4. the default actor-critic sweep (tune_configs/actor_critic.yaml: 10 sets x 5, random
   search) at the chosen rates;

then writes fidelity.md / fidelity.json (reporting/fidelity.py) and logs them to each stage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pgservice.orchestration.ablation import AblationPlan, load_ablation
from pgservice.tracking.schema import Kind


@dataclass
class StudySettings:
    """Where a study's runs and state go, and how it runs (the command line's options)."""

    tracking_uri: str
    experiment: str
    storage: Path
    address: str | None
    log_models: bool
    max_concurrent: int | None
    progress: bool
    command: str


def run_plan(plan_file: Path, plan: AblationPlan, name: str, repetitions: int, seed: int,
             overrides: dict[str, Any], s: StudySettings, console, out_dir: Path,
             experiment: str | None = None) -> dict[str, Any]:
    """One ablation-kind study of plan's cells; returns its report (reporting.report.build_report)."""
    from pgservice.orchestration.sweep import open_study

    experiment = experiment or s.experiment
    fields = dict(name=name, algo="ablation", space_file=str(Path(plan_file).resolve()), search="random",
                  num_samples=1, seed=seed, repetitions=repetitions, overrides=overrides,
                  tracking_uri=s.tracking_uri, experiment=experiment, storage=str(s.storage),
                  log_models=s.log_models, max_concurrent=s.max_concurrent, command=s.command, study=Kind.ABLATION)
    spec = open_study(fields, plan.variants, plan.fixed, s.address)
    console.print(f"ablation {spec.name!r}: {len(plan.variants)} cells x {repetitions} repetitions, "
                  f"MLflow run {spec.sweep_run_id} at {s.tracking_uri}", soft_wrap=True)
    return _run_and_report(spec, s, console, out_dir / "ablation_trials.json")


def _run_and_report(spec, s: StudySettings, console, output: Path) -> dict[str, Any]:
    """Run an opened study, then its report in output's directory, with its run id and wall time."""
    from pgservice.orchestration.sweep import run_sweep
    from pgservice.reporting.report import build_report

    started = time.perf_counter()
    output.parent.mkdir(parents=True, exist_ok=True)
    run_sweep(spec, address=s.address, resume=False, progress=s.progress, console=console, output=output)
    result = build_report(s.tracking_uri, spec.experiment, output.parent, run_id=spec.sweep_run_id)
    result["run_id"] = spec.sweep_run_id
    result["wall_seconds"] = time.perf_counter() - started
    return result


def run_sweep_at(space_file: Path, algo: str, name: str, overrides: dict[str, Any], s: StudySettings, console,
                 out_dir: Path, experiment: str, num_samples: int = 10, repetitions: int = 5,
                 seed: int = 0) -> dict[str, Any]:
    """A random-search sweep of space_file with overrides (the chosen rates), then its report."""
    from pgservice.orchestration.space import load_space
    from pgservice.orchestration.sweep import open_study

    sp = load_space(space_file, algo)
    fields = dict(name=name, algo=algo, space_file=str(Path(space_file).resolve()), search="random",
                  num_samples=num_samples, seed=seed, repetitions=repetitions, overrides=overrides,
                  tracking_uri=s.tracking_uri, experiment=experiment, storage=str(s.storage),
                  log_models=s.log_models, max_concurrent=s.max_concurrent, command=s.command)
    spec = open_study(fields, sp.describe(), sp.fixed, s.address)
    console.print(f"sweep {spec.name!r}: {num_samples} sets x {repetitions} repetitions at {overrides}, "
                  f"MLflow run {spec.sweep_run_id}", soft_wrap=True)
    return _run_and_report(spec, s, console, out_dir / "sweep_trials.json")


def run_fidelity(base: AblationPlan, name: str, repetitions: int, seed: int, overrides: dict[str, Any],
                 s: StudySettings, console, out_dir: Path, sweep_space: Path,
                 sweep: dict[str, int] | None = None) -> dict[str, Any]:
    """The whole of issue 14 in one process; returns fidelity.json's data."""
    from pgservice.reporting.fidelity import write_fidelity_report
    from pgservice.studies import cell_params, choose_rates, lr_study_plan, readings_plan

    started = time.perf_counter()
    directory = s.storage / name
    stages: dict[str, Any] = {}

    lr_plan = write_plan(lr_study_plan(base), directory / "lr_plan.yaml")
    stages["lr"] = run_plan(directory / "lr_plan.yaml", lr_plan, f"{name}-lr", repetitions, seed, overrides, s,
                            console, out_dir / "lr", experiment=f"{s.experiment}-lr")
    params = cell_params(lr_plan)
    rates = choose_rates(stages["lr"]["data"]["variants"], params)
    console.print(f"rates chosen by the rule: actor-critic {rates['actor-critic']}, reinforce {rates['reinforce']}",
                  soft_wrap=True)

    # Every variant at the chosen rates (reading b) on the seeds after the study's.
    confirm_plan = write_plan(readings_plan(base, rates, ("b",)), directory / "confirm_plan.yaml")
    stages["confirm"] = run_plan(directory / "confirm_plan.yaml", confirm_plan, f"{name}-confirm", repetitions,
                                 seed + repetitions, overrides, s, console, out_dir / "confirm",
                                 experiment=f"{s.experiment}-confirm")

    readings = write_plan(readings_plan(base, rates), directory / "readings_plan.yaml")
    stages["readings"] = run_plan(directory / "readings_plan.yaml", readings, f"{name}-readings", repetitions, seed,
                                  overrides, s, console, out_dir / "readings", experiment=f"{s.experiment}-readings")

    sweep = sweep or {}
    stages["sweep"] = run_sweep_at(sweep_space, "actor-critic", f"{name}-sweep",
                                   {**overrides, **rates["actor-critic"]}, s, console, out_dir / "sweep",
                                   experiment=f"{s.experiment}-sweep", seed=seed, **sweep)
    return write_fidelity_report(out_dir, stages, rates, params, wall_seconds=time.perf_counter() - started,
                                 tracking_uri=s.tracking_uri)


def write_plan(data: dict[str, Any], path: Path) -> AblationPlan:
    """A design's plan as YAML at path (the study's trials read it), validated by loading it back."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_ablation(path)
