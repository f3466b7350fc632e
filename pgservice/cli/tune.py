"""`pgservice tune`: a new sweep, or an interrupted one resumed (--resume NAME).

Its flags are SweepSpec's fields (orchestration/spec.py, config_flags.with_spec_flags), and
those of the overrides (--env, --budget, --validation-episodes), the space file and the run
itself. SweepSpec.create checks a new sweep's settings; here are the checks of the command's
own: --algo, --confirm, the files and directories it writes, the store and the cluster.
"""

from __future__ import annotations

import datetime
import os
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from pgservice.cli import options
from pgservice.config_flags import field_help, with_spec_flags
from pgservice.console import next_steps, quiet
from pgservice.engine.config import ALGOS
from pgservice.errors import ConfigError
from pgservice.orchestration.spec import SCHEDULER_OPTIONS, TRIAL_SETTINGS, SweepSpec, check_settings
from pgservice.paths import (
    default_experiment,
    default_space_file,
    experiment_name,
    output_file,
    storage_dir,
    trials_at_once,
    writable_dir,
)


@with_spec_flags(SweepSpec)
def tune(
    env: Optional[str] = typer.Option(None, help="Gymnasium id or module:id; its preset's space is the default "
                                                 "[the space's env, CartPole-v1]"),
    space: Optional[Path] = typer.Option(None, "--space", help="search-space YAML [the env's preset tune_configs/"
                                                               "envs/<env>.yaml, else tune_configs/<algo>.yaml]"),
    budget: Optional[int] = typer.Option(None, help=field_help("budget")),
    validation_episodes: Optional[int] = typer.Option(None, "--validation-episodes",
                                                      help=field_help("validation_episodes")),
    address: Optional[str] = options.address(),
    resume: Optional[str] = typer.Option(None, help="continue the interrupted sweep of this name"),
    confirm: int = typer.Option(0, help="retrain the winner on this many fresh seeds"),
    output: Optional[Path] = typer.Option(None, help="write the sweep table JSON here"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live view of trials"),
    verbose: bool = options.verbose(),
    **settings: Any,
) -> None:
    """Sweep hyperparameters on Ray Tune (random or Optuna), tracked as sweep -> trial -> repetition."""
    quiet(verbose)
    algo = settings["algo"]
    if algo is not None and algo not in ALGOS:
        raise ConfigError(f"--algo: {algo!r} is not one of {', '.join(ALGOS)}")
    if algo is None and resume is None:
        raise ConfigError("--algo: a new sweep needs --algo (reinforce or actor-critic); --resume NAME alone "
                          "continues one")
    check_settings(settings)
    if not confirm >= 0:
        raise ConfigError(f"--confirm: must be >= 0 (got {confirm})")
    output = output_file(output)
    settings["storage"] = storage_dir(settings["storage"])
    if resume is not None:
        spec = _resumed(resume, settings, address)
    else:
        overrides = {k: v for k, v in {"budget": budget, "validation_episodes": validation_episodes,
                                       "env": env}.items() if v is not None}
        spec = _opened(space, env, overrides, settings, address, confirm)

    from pgservice.orchestration.sweep import run_sweep
    from pgservice.orchestration.views import output_console

    console = output_console()
    console.print(f"sweep {spec.name!r}: {spec.num_samples} sets x {spec.repetitions} repetitions, search "
                  f"{spec.search}, scheduler {spec.scheduler}, state in {spec.storage}/{spec.name}, MLflow run "
                  f"{spec.sweep_run_id} at {spec.tracking_uri}", soft_wrap=True)
    console.print(f"if it is interrupted, continue it with: {resume_command(spec)}", soft_wrap=True)
    run_sweep(spec, address=address, resume=resume is not None, confirm=confirm, progress=progress,
              console=console, output=output)
    if output is not None:
        console.print(f"sweep table written to {output}", soft_wrap=True)
    next_steps(console, spec.tracking_uri, spec.sweep_run_id, "sweep")


def _resumed(name: str, settings: dict[str, Any], address: str | None) -> SweepSpec:
    """The sweep `name`, as it was saved, with the trial-side settings given again; the settings
    it runs with (--algo, the scheduler's) given differently are refused, the others ignored."""
    from pgservice.orchestration.ray_cluster import check_ray_address, init_ray
    from pgservice.orchestration.schedulers import check_resumed
    from pgservice.tracking.store import check_reachable

    spec = SweepSpec.load(settings["storage"], name,
                          **{k: settings[k] for k in TRIAL_SETTINGS if settings[k] is not None})
    if settings["algo"] is not None and settings["algo"] != spec.algo:
        raise ConfigError(f"--algo: the sweep {name!r} is a {spec.algo} sweep, not {settings['algo']}; leave --algo "
                          "out to resume it")
    check_resumed(spec, settings["scheduler"], report_episodes=settings["report_episodes"],
                  **{k: settings[k] for k in SCHEDULER_OPTIONS})
    check_reachable(spec.tracking_uri)
    check_ray_address(address)
    init_ray(address)
    return spec


def _opened(space: Path | None, env: str | None, overrides: dict[str, Any], settings: dict[str, Any],
            address: str | None, confirm: int) -> SweepSpec:
    """A new sweep: its space parsed (once: the spec keeps it), its spec created (every setting
    checked), the store, the cluster and --storage checked, then its parent run opened."""
    from pgservice.orchestration.ray_cluster import check_ray_address
    from pgservice.orchestration.space import load_space, point_to_config
    from pgservice.orchestration.sweep import open_study
    from pgservice.tracking.store import check_reachable

    algo, storage = settings["algo"], settings["storage"]
    sp = load_space(space or default_space_file(algo, env), algo)
    if settings["experiment"] is not None:
        experiment = experiment_name(settings["experiment"])
    else:  # named after the env of the space's first point
        trial = {**overrides, "repetitions": settings["repetitions"], "seed": settings["seed"]}
        experiment = default_experiment("tune", point_to_config(sp, sp.first_point(), trial).env, algo)
    name = settings["name"]
    if name is None:
        name = f"{algo}-{settings['search']}-{datetime.datetime.now():%Y%m%d-%H%M%S}"
    spec = SweepSpec.create(sp, overrides=overrides, confirm=confirm, command=" ".join(sys.argv),
                            at_once=trials_at_once(address, settings["max_concurrent"], settings["num_samples"]),
                            **{**settings, "name": name, "experiment": experiment})
    check_reachable(spec.tracking_uri)
    check_ray_address(address)
    writable_dir(storage, "--storage")
    if (storage / name).exists():
        raise ConfigError(f"--name: a sweep named {name!r} exists in {storage}; use --resume {name} or another name")
    return open_study(spec, address)


def resume_command(spec: SweepSpec) -> str:
    """The command that continues this sweep (--storage only where it is not the default)."""
    storage = "" if os.environ.get("PGSERVICE_STORAGE") or spec.storage == str(storage_dir()) \
        else f" --storage {spec.storage}"
    return f"pgservice tune --resume {spec.name}{storage}"
