"""Studies end to end: run on Ray Tune (orchestration), then reported (reporting); issue 14's pipeline.

Above orchestration and reporting, beside the cli: the one place that chains a run and its
report, and a stage's report into the next stage's plan.

`run_plan` is `reproduce-ablation`'s one study: parent run, trials, report. `run_fidelity`
chains two of them and a sweep in one process (one Ray for all):

1. the learning-rate study (studies.lr_study_plan) on seeds seed .. seed+repetitions-1;
2. the rates by studies.RATE_RULE;
3. the readings (studies.READINGS), (b) and greedy at the chosen rates, on the next
   `repetitions` seeds: fresh ones, so no reading is tested on the seeds that chose the rates,
   and reading (b)'s cells are the choice confirmed on fresh seeds;
4. the default actor-critic sweep (tune_configs/actor_critic.yaml: 10 sets x 5, random
   search) at the chosen rates;

then writes fidelity.md / fidelity.json (reporting/fidelity.py) and logs them to each stage.
`check_fidelity` checks every stage's plan before anything runs.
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

    def study_fields(self, experiment: str) -> dict[str, Any]:
        """SweepSpec's fields these settings give every study."""
        return dict(tracking_uri=self.tracking_uri, experiment=experiment, storage=str(self.storage),
                    log_models=self.log_models, max_concurrent=self.max_concurrent, command=self.command)


def run_plan(plan_file: Path, plan: AblationPlan, name: str, repetitions: int, seed: int,
             overrides: dict[str, Any], s: StudySettings, console, out_dir: Path,
             experiment: str | None = None) -> dict[str, Any]:
    """One ablation-kind study of plan's cells; returns its report (reporting.report.build_report)."""
    from pgservice.orchestration.sweep import open_study

    experiment = experiment or s.experiment
    fields = dict(name=name, algo="ablation", space_file=str(Path(plan_file).resolve()), search="random",
                  num_samples=1, seed=seed, repetitions=repetitions, overrides=overrides, study=Kind.ABLATION,
                  **s.study_fields(experiment))
    out_dir.mkdir(parents=True, exist_ok=True)  # before the parent run exists: nothing left RUNNING
    spec = open_study(fields, plan.variants, plan.fixed, s.address)
    console.print(f"ablation {spec.name!r}: {len(plan.variants)} cells x {repetitions} repetitions, "
                  f"MLflow run {spec.sweep_run_id} at {s.tracking_uri}", soft_wrap=True)
    return _run_and_report(spec, s, console, out_dir / "ablation_trials.json")


def _run_and_report(spec, s: StudySettings, console, output: Path) -> dict[str, Any]:
    """Run an opened study, then its report in output's directory, with its run id and wall time."""
    from pgservice.orchestration.sweep import run_sweep
    from pgservice.reporting.report import build_report

    started = time.perf_counter()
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
                  **s.study_fields(experiment))
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = open_study(fields, sp.describe(), sp.fixed, s.address)
    console.print(f"sweep {spec.name!r}: {num_samples} sets x {repetitions} repetitions at {overrides}, "
                  f"MLflow run {spec.sweep_run_id}", soft_wrap=True)
    return _run_and_report(spec, s, console, out_dir / "sweep_trials.json")


STAGES = ("lr", "readings", "sweep")  # --study fidelity's studies: <name>-<stage> in <experiment>-<stage>


def check_cells(data: dict[str, Any], source: str, overrides: dict[str, Any], repetitions: int, seed: int,
                at_once) -> AblationPlan:
    """A design's plan checked before anything is written or run: its cells (plan_from_data), their
    envs and memory (at_once(n): trials side by side for n cells, None on a cluster)."""
    from pgservice.orchestration.ablation import check_plan_resources

    plan = plan_from_data(data, source)
    check_plan_resources(plan, {**overrides, "repetitions": repetitions, "seed": seed}, at_once(len(plan.variants)))
    return plan


def check_fidelity(base: AblationPlan, repetitions: int, seed: int, overrides: dict[str, Any], at_once,
                   sweep_space: Path, sweep: dict[str, int]) -> None:
    """Before anything runs: every stage's cells (check_cells, the readings at the plan's own
    rates and on their fresh seeds), and the sweep's."""
    from pgservice.orchestration.space import check_space_resources, load_space
    from pgservice.studies import base_rates, lr_study_plan, readings_plan

    check_cells(lr_study_plan(base), f"{base.source} (lr stage)", overrides, repetitions, seed, at_once)
    check_cells(readings_plan(base, base_rates(base)), f"{base.source} (readings stage)", overrides, repetitions,
                seed + repetitions, at_once)
    sp = load_space(sweep_space, "actor-critic")
    check_space_resources(sp, {**overrides, **base_rates(base)["actor-critic"], "repetitions": sweep["repetitions"],
                               "seed": seed}, at_once(sweep["num_samples"]))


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
    rates = choose_rates(stages["lr"]["data"]["variants"], cell_params(lr_plan))
    console.print(f"rates chosen by the rule: actor-critic {rates['actor-critic']}, reinforce {rates['reinforce']}",
                  soft_wrap=True)

    readings = write_plan(readings_plan(base, rates), directory / "readings_plan.yaml")
    stages["readings"] = run_plan(directory / "readings_plan.yaml", readings, f"{name}-readings", repetitions,
                                  seed + repetitions, overrides, s, console, out_dir / "readings",
                                  experiment=f"{s.experiment}-readings")

    sweep = sweep or {}
    stages["sweep"] = run_sweep_at(sweep_space, "actor-critic", f"{name}-sweep",
                                   {**overrides, **rates["actor-critic"]}, s, console, out_dir / "sweep",
                                   experiment=f"{s.experiment}-sweep", seed=seed, **sweep)
    return write_fidelity_report(out_dir, stages, rates, wall_seconds=time.perf_counter() - started,
                                 tracking_uri=s.tracking_uri, seeds={"lr": seed, "readings": seed + repetitions,
                                                                     "repetitions": repetitions})


def plan_from_data(data: dict[str, Any], source: str) -> AblationPlan:
    """A design's plan, every cell name and config checked (ConfigError, one line), not written."""
    from pgservice.engine.config import ConfigError
    from pgservice.orchestration.ablation import VARIANT_NAME

    plan = AblationPlan(int(data["repetitions"]), dict(data["fixed"]), {}, source)
    for cell, values in data["variants"].items():
        if not VARIANT_NAME.fullmatch(cell):
            raise ConfigError(f"{source}: the cell name {cell!r} is not a variant name (letters, digits, '.', '_', "
                              f"'-', at most 64 characters; it has {len(cell)}): shorten the plan's variant names")
        plan.variants[cell] = dict(values)
        plan.config(cell)
    return plan


def write_plan(data: dict[str, Any], path: Path) -> AblationPlan:
    """A design's plan as YAML at path (the study's trials read it): checked first, then
    written, then loaded back (what the trials will read)."""
    plan_from_data(data, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_ablation(path)
