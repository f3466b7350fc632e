"""Studies end to end: run on Ray Tune (orchestration), then reported (reporting); issue 14's pipeline.

Above orchestration and reporting, beside the cli: the one place that chains a run and its
report, and a stage's report into the next stage's plan. `reproduce-ablation --study` is
dispatched here: `check_study` checks, before anything runs, every study it will run (each as
its SweepSpec is checked), and `run_study` runs them.

`run_plan` is one study: parent run, trials, report (`--study ablation` is one of the base
plan; `lr` and `readings` one of a design of it, studies.py). `run_fidelity` chains two of
them and a sweep in one process (one Ray for all):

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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pgservice.errors import ConfigError
from pgservice.orchestration.ablation import AblationPlan, load_ablation
from pgservice.orchestration.space import SearchSpace
from pgservice.orchestration.spec import SweepSpec
from pgservice.studies import base_rates, check_base, lr_study_plan, readings_plan

STAGES = ("lr", "readings", "sweep")  # --study fidelity's studies: <name>-<stage> in <experiment>-<stage>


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
    at_once: Callable[[int], int | None]  # trials side by side for a study of n (paths.trials_at_once)

    def study_fields(self, experiment: str) -> dict[str, Any]:
        """SweepSpec's fields these settings give every study."""
        return dict(tracking_uri=self.tracking_uri, experiment=experiment, storage=self.storage,
                    log_models=self.log_models, max_concurrent=self.max_concurrent, command=self.command)


def study_design(study: str, base: AblationPlan) -> dict[str, Any]:
    """The plan data of --study lr or readings over base's variants (readings: at base's own rates)."""
    return lr_study_plan(base) if study == "lr" else readings_plan(base, base_rates(base))


def check_study(study: str, base: AblationPlan, name: str, repetitions: int, seed: int, overrides: dict[str, Any],
                at_once: Callable[[int], int | None], sweep_space: SearchSpace | None = None,
                sweep: dict[str, int] | None = None) -> None:
    """reproduce-ablation's checks, before anything is run or written: a design's rules (the
    base's variants, repetitions to test claims over), then every study it will run checked
    as its spec is (SweepSpec.check): the base plan, an lr or readings design's cells, each
    fidelity stage (check_fidelity)."""
    if study != "ablation":
        check_base(base, study)
        if repetitions < 2:
            raise ConfigError(f"--repetitions: --study {study} tests claims over repetitions: at least 2 "
                              f"(got {repetitions})")
    SweepSpec.check(base, name=name, overrides=overrides, repetitions=repetitions, seed=seed,
                    at_once=at_once(len(base.variants)))
    if study in ("lr", "readings"):
        check_cells(study_design(study, base), f"{base.source} ({study} study)", name, overrides, repetitions, seed,
                    at_once)
    if study == "fidelity":
        check_fidelity(base, name, repetitions, seed, overrides, at_once, sweep_space, sweep)


def run_study(study: str, base: AblationPlan, name: str, repetitions: int, seed: int, overrides: dict[str, Any],
              s: StudySettings, console, out_dir: Path, sweep_space: SearchSpace | None = None,
              sweep: dict[str, int] | None = None) -> dict[str, Any]:
    """reproduce-ablation's --study, checked (check_study): the base's variants (ablation), a
    design of them (lr, readings: its plan written beside Tune's state) or all of issue 14
    (fidelity); returns its report (fidelity: fidelity.json's data)."""
    if study == "fidelity":
        return run_fidelity(base, name, repetitions, seed, overrides, s, console, out_dir, sweep_space, sweep)
    plan = base if study == "ablation" else write_plan(study_design(study, base), s.storage / name / "plan.yaml")
    return run_plan(plan, name, repetitions, seed, overrides, s, console, out_dir)


def run_plan(plan: AblationPlan, name: str, repetitions: int, seed: int, overrides: dict[str, Any],
             s: StudySettings, console, out_dir: Path, experiment: str | None = None) -> dict[str, Any]:
    """One ablation-kind study of plan's cells; returns its report (reporting.report.build_report)."""
    from pgservice.orchestration.sweep import open_study

    spec = SweepSpec.create(plan, name=name, repetitions=repetitions, seed=seed, overrides=overrides,
                            at_once=s.at_once(len(plan.variants)), **s.study_fields(experiment or s.experiment))
    out_dir.mkdir(parents=True, exist_ok=True)  # before the parent run exists: nothing left RUNNING
    spec = open_study(spec, s.address)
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


def run_sweep_at(space: SearchSpace, name: str, overrides: dict[str, Any], s: StudySettings, console,
                 out_dir: Path, experiment: str, num_samples: int = 10, repetitions: int = 5,
                 seed: int = 0) -> dict[str, Any]:
    """A random-search sweep of space with overrides (the chosen rates), then its report."""
    from pgservice.orchestration.sweep import open_study

    spec = SweepSpec.create(space, name=name, search="random", num_samples=num_samples, repetitions=repetitions,
                            seed=seed, overrides=overrides, at_once=s.at_once(num_samples),
                            **s.study_fields(experiment))
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = open_study(spec, s.address)
    console.print(f"sweep {spec.name!r}: {num_samples} sets x {repetitions} repetitions at {overrides}, "
                  f"MLflow run {spec.sweep_run_id}", soft_wrap=True)
    return _run_and_report(spec, s, console, out_dir / "sweep_trials.json")


def check_cells(data: dict[str, Any], source: str, name: str, overrides: dict[str, Any], repetitions: int,
                seed: int, at_once: Callable[[int], int | None]) -> AblationPlan:
    """A design's plan checked before anything is written or run: its cells (plan_from_data),
    then the study of them as its spec is (SweepSpec.check: the name, envs and memory)."""
    plan = plan_from_data(data, source)
    SweepSpec.check(plan, name=name, overrides=overrides, repetitions=repetitions, seed=seed,
                    at_once=at_once(len(plan.variants)))
    return plan


def check_fidelity(base: AblationPlan, name: str, repetitions: int, seed: int, overrides: dict[str, Any],
                   at_once: Callable[[int], int | None], sweep_space: SearchSpace, sweep: dict[str, int]) -> None:
    """Before anything runs: every stage's study (check_cells, the readings at the plan's own
    rates and on their fresh seeds), and the sweep's, at the plan's own rates too."""
    check_cells(lr_study_plan(base), f"{base.source} (lr stage)", f"{name}-lr", overrides, repetitions, seed,
                at_once)
    check_cells(readings_plan(base, base_rates(base)), f"{base.source} (readings stage)", f"{name}-readings",
                overrides, repetitions, seed + repetitions, at_once)
    SweepSpec.check(sweep_space, name=f"{name}-sweep", overrides={**overrides, **base_rates(base)["actor-critic"]},
                    num_samples=sweep["num_samples"], repetitions=sweep["repetitions"], seed=seed,
                    at_once=at_once(sweep["num_samples"]))


def run_fidelity(base: AblationPlan, name: str, repetitions: int, seed: int, overrides: dict[str, Any],
                 s: StudySettings, console, out_dir: Path, sweep_space: SearchSpace,
                 sweep: dict[str, int] | None = None) -> dict[str, Any]:
    """The whole of issue 14 in one process; returns fidelity.json's data."""
    from pgservice.reporting.fidelity import write_fidelity_report
    from pgservice.studies import cell_params, choose_rates

    started = time.perf_counter()
    directory = s.storage / name
    stages: dict[str, Any] = {}

    lr_plan = write_plan(lr_study_plan(base), directory / "lr_plan.yaml")
    stages["lr"] = run_plan(lr_plan, f"{name}-lr", repetitions, seed, overrides, s, console, out_dir / "lr",
                            experiment=f"{s.experiment}-lr")
    rates = choose_rates(stages["lr"]["data"]["variants"], cell_params(lr_plan))
    console.print(f"rates chosen by the rule: actor-critic {rates['actor-critic']}, reinforce {rates['reinforce']}",
                  soft_wrap=True)

    readings = write_plan(readings_plan(base, rates), directory / "readings_plan.yaml")
    stages["readings"] = run_plan(readings, f"{name}-readings", repetitions, seed + repetitions, overrides, s,
                                  console, out_dir / "readings", experiment=f"{s.experiment}-readings")

    sweep = sweep or {}
    stages["sweep"] = run_sweep_at(sweep_space, f"{name}-sweep", {**overrides, **rates["actor-critic"]}, s, console,
                                   out_dir / "sweep", experiment=f"{s.experiment}-sweep", seed=seed, **sweep)
    return write_fidelity_report(out_dir, stages, rates, wall_seconds=time.perf_counter() - started,
                                 tracking_uri=s.tracking_uri, seeds={"lr": seed, "readings": seed + repetitions,
                                                                     "repetitions": repetitions})


def plan_from_data(data: dict[str, Any], source: str) -> AblationPlan:
    """A design's plan, every cell name and config checked (ConfigError, one line), not written."""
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
