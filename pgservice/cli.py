"""Command line: pgservice train | tune | reproduce-ablation | report (typer + rich).

Bad input ends with one line on stderr naming the problem and exit status 2, before any
work is done or anything is written to MLflow.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from pgservice.config_flags import config_values, field_help, with_config_flags
from pgservice.console import claim_verdicts
from pgservice.console import next_steps as _next_steps
from pgservice.console import print_report as _print_report
from pgservice.console import quiet as _quiet
from pgservice.console import resume_command as _resume_command
from pgservice.engine.config import ALGOS, ConfigError, build_config, train_values_from_file
from pgservice.paths import (
    config_file,
    default_experiment,
    default_space_file,
    experiment_name,
    output_file,
    writable_dir,
)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts show defaults in [brackets]: not markup
    help="Experiment orchestration for policy-gradient RL on Gymnasium (REINFORCE, actor-critic).",
)

try:  # typer >= 0.20 vendors click; older versions use the click package
    from typer._click import exceptions as click_exceptions
except ImportError:  # pragma: no cover
    from click import exceptions as click_exceptions


def _output_console():
    from pgservice.orchestration.views import output_console

    return output_console()


@app.callback()
def _root() -> None:
    """pgservice: train, tune, reproduce-ablation, report."""


def _fail(message: str) -> None:
    raise ConfigError(message)


def merged_config(path: Optional[Path], flags: dict[str, Any]):
    """defaults < YAML file < flags given on the command line."""
    values: dict[str, Any] = {}
    if path is not None:
        values.update(train_values_from_file(path, flags.get("algo")))
    values.update({k: v for k, v in flags.items() if v is not None})
    source = str(path) if path is not None else "config"
    return build_config(values, source=source)


@app.command()
@with_config_flags
def train(
    config: Optional[Path] = typer.Option(None, "--config", help="YAML file (e.g. tune_configs/reinforce.yaml); flags override it"),
    output: Optional[Path] = typer.Option(None, help="write the summary JSON here"),
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    experiment: Optional[str] = typer.Option(None, help="MLflow experiment name [pgservice-train, or "
                                             "pgservice-train-<env> off CartPole-v1]"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live progress display"),
    log_models: bool = typer.Option(True, "--log-models/--no-log-models", help="log actor/critic as MLflow models"),
    verbose: bool = typer.Option(False, "--verbose", help="show MLflow's and Ray's own start-up messages"),
    **values: Any,
) -> None:
    """Train one hyperparameter set, all repetitions in one process, tracked in MLflow."""
    _quiet(verbose)
    cfg = merged_config(config, config_values(values))
    experiment = experiment_name(experiment) if experiment is not None else default_experiment("train", cfg.env)
    output = output_file(output)

    from pgservice.engine.envs import check_env
    from pgservice.engine.resources import check_resources
    from pgservice.tracking.store import check_reachable, resolve_tracking_uri

    env_info = check_env(cfg)
    check_resources(cfg, env_info)
    uri = resolve_tracking_uri(tracking_uri)
    check_reachable(uri)

    from pgservice.orchestration.run_set import run_set

    console = _output_console()
    summary = run_set(cfg, uri, experiment, env_info=env_info, progress=progress, log_models=log_models,
                      console=console, command=" ".join(sys.argv))
    if output is not None:
        output.write_text(json.dumps(summary, indent=2))
        console.print(f"summary written to {output}", soft_wrap=True)
    _next_steps(console, uri, summary["mlflow_parent_run_id"], experiment_id=summary["mlflow_experiment_id"])


@app.command()
def tune(
    algo: Optional[str] = typer.Option(None, help="reinforce or actor-critic (with --resume: the sweep's)"),
    env: Optional[str] = typer.Option(None, help="Gymnasium id or module:id; its preset's space is the default "
                                                 "[the space's env, CartPole-v1]"),
    search: str = typer.Option("random", help="random (the report's grids) or optuna (TPE)"),
    space: Optional[Path] = typer.Option(None, "--space", help="search-space YAML [the env's preset "
                                                               "tune_configs/envs/<env>.yaml, else tune_configs/<algo>.yaml]"),
    num_samples: int = typer.Option(10, "--num-samples", help="hyperparameter sets to try"),
    repetitions: int = typer.Option(5, help="repetitions per set"),
    budget: Optional[int] = typer.Option(None, help=field_help("budget")),
    validation_episodes: Optional[int] = typer.Option(None, "--validation-episodes", help=field_help("validation_episodes")),
    seed: int = typer.Option(0, help="seeds the search and the repetitions (seed .. seed+repetitions-1)"),
    max_concurrent: Optional[int] = typer.Option(None, "--max-concurrent", help="trials at once [cluster CPUs]"),
    name: Optional[str] = typer.Option(None, help="sweep name (Tune's experiment dir) [<algo>-<search>-<time>]"),
    experiment: Optional[str] = typer.Option(None, help="MLflow experiment [pgservice-tune-<algo>]"),
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    address: Optional[str] = typer.Option(None, envvar="RAY_ADDRESS", help="existing Ray cluster (host:port or auto) [a local Ray]"),
    storage: Optional[Path] = typer.Option(None, envvar="PGSERVICE_STORAGE", help="where Tune keeps its state [./tune_results]"),
    resume: Optional[str] = typer.Option(None, help="continue the interrupted sweep of this name"),
    confirm: int = typer.Option(0, help="retrain the winner on this many fresh seeds"),
    checkpoint_seconds: Optional[float] = typer.Option(None, "--checkpoint-seconds",
                                                      help="trial checkpoint period [20; --resume: the sweep's]"),
    max_failures: int = typer.Option(2, "--max-failures", help="retries of a failed trial from its checkpoint"),
    tracking_retry_seconds: Optional[float] = typer.Option(
        None, "--tracking-retry-seconds", envvar="PGSERVICE_TRACKING_RETRY_SECONDS",
        help="how long a trial keeps retrying writes while the MLflow server is down before it fails "
             "[300; --resume: the sweep's]"),
    output: Optional[Path] = typer.Option(None, help="write the sweep table JSON here"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live view of trials"),
    log_models: bool = typer.Option(True, "--log-models/--no-log-models", help="log actor/critic models"),
    scheduler: Optional[str] = typer.Option(None, help="stop hopeless trials early: none, asha, median or hyperband "
                                                       "(Ray Tune's) [none; --resume: the sweep's]"),
    grace_episodes: Optional[int] = typer.Option(None, "--grace-episodes",
                                                 help="episodes before a trial can be stopped [30% of the budget]"),
    reduction_factor: Optional[float] = typer.Option(None, "--reduction-factor", help="asha, hyperband: [3]"),
    min_samples: Optional[int] = typer.Option(None, "--min-samples",
                                              help="median: other trials needed to compare against [3]"),
    report_episodes: Optional[int] = typer.Option(None, "--report-episodes",
                                                  help="a trial reports its progress every this many episodes [100]"),
    verbose: bool = typer.Option(False, "--verbose", help="show MLflow's and Ray's own start-up messages"),
) -> None:
    """Sweep hyperparameters on Ray Tune (random or Optuna), tracked as sweep -> trial -> repetition."""
    import datetime

    _quiet(verbose)

    from pgservice.engine.envs import check_env
    from pgservice.engine.resources import machine_cpus
    from pgservice.orchestration.ray_cluster import check_ray_address, init_ray
    from pgservice.orchestration.schedulers import check_resumed, check_scheduler, largest_budget, scheduler_fields
    from pgservice.orchestration.search import check_search
    from pgservice.orchestration.space import check_space_resources, load_space, point_to_config
    from pgservice.orchestration.spec import SweepSpec, sweep_name
    from pgservice.orchestration.sweep import open_study, run_sweep
    from pgservice.tracking.store import check_reachable, embedded_root, resolve_tracking_uri

    if algo is not None and algo not in ALGOS:
        _fail(f"--algo: {algo!r} is not one of {', '.join(ALGOS)}")
    if algo is None and resume is None:
        _fail("--algo: a new sweep needs --algo (reinforce or actor-critic); --resume NAME alone continues one")
    check_search(search)
    check_scheduler(scheduler or "none")
    scheduler_options = {"grace_episodes": grace_episodes, "reduction_factor": reduction_factor,
                         "min_samples": min_samples}
    for flag, value, low in (("--num-samples", num_samples, 1), ("--repetitions", repetitions, 1),
                             ("--confirm", confirm, 0), ("--max-concurrent", max_concurrent, 1),
                             ("--max-failures", max_failures, 0), ("--tracking-retry-seconds", tracking_retry_seconds, 0),
                             ("--checkpoint-seconds", checkpoint_seconds, 0)):
        if value is not None and not value >= low:
            _fail(f"{flag}: must be {'at least 1' if low else '>= 0'} (got {value})")
    output = output_file(output)
    storage = (storage or embedded_root().parent / "tune_results").expanduser().resolve()
    # Given on the command line: for a new sweep, or again for a resumed one (else SweepSpec's
    # defaults, or what the sweep started with).
    trial_settings = {k: v for k, v in {"tracking_retry_seconds": tracking_retry_seconds,
                                        "checkpoint_seconds": checkpoint_seconds}.items() if v is not None}

    if resume is not None:
        # Trial-side settings given again apply to the resumed trials (--max-failures is
        # Tune's, fixed when the sweep started).
        spec = SweepSpec.load(storage, resume, **trial_settings)
        if algo is not None and algo != spec.algo:
            _fail(f"--algo: the sweep {resume!r} is a {spec.algo} sweep, not {algo}; leave --algo out to resume it")
        check_resumed(spec, scheduler, report_episodes=report_episodes, **scheduler_options)
        check_reachable(spec.tracking_uri)
        check_ray_address(address)
        init_ray(address)
    else:
        file = space or default_space_file(algo, env)
        sp = load_space(file, algo)
        overrides = {k: v for k, v in {"budget": budget, "validation_episodes": validation_episodes,
                                       "env": env}.items() if v is not None}
        first = {d.name: d.values[0] for d in sp.dimensions}
        cfg = point_to_config(sp, first, {**overrides, "repetitions": repetitions, "seed": seed})
        check_env(cfg)
        if name is not None:
            sweep_name(name, "--name")
        if experiment is not None:
            experiment_name(experiment)
        # the largest trial x the trials a local Ray runs at once (one CPU each) must fit this machine
        at_once = None if address else min(max_concurrent or machine_cpus(), num_samples)
        check_space_resources(sp, {**overrides, "repetitions": repetitions, "seed": seed}, at_once, confirm)
        early = scheduler_fields(scheduler or "none", largest_budget(sp, cfg, overrides), report_episodes,
                                 **scheduler_options)
        uri = resolve_tracking_uri(tracking_uri)
        check_reachable(uri)
        check_ray_address(address)
        writable_dir(storage, "--storage")
        new_name = name or f"{algo}-{search}-{datetime.datetime.now():%Y%m%d-%H%M%S}"
        if (storage / new_name).exists():
            _fail(f"--name: a sweep named {new_name!r} exists in {storage}; use --resume {new_name} or another name")
        fields = dict(name=new_name, algo=algo, space_file=str(Path(file).resolve()), search=search,
                      num_samples=num_samples, seed=seed, repetitions=repetitions, overrides=overrides,
                      tracking_uri=uri, experiment=experiment or default_experiment("tune", cfg.env, algo), storage=str(storage),
                      log_models=log_models, max_failures=max_failures, max_concurrent=max_concurrent,
                      command=" ".join(sys.argv), **trial_settings, **early)
        spec = open_study(fields, sp.describe(), sp.fixed, address)

    console = _output_console()
    console.print(f"sweep {spec.name!r}: {spec.num_samples} sets x {spec.repetitions} repetitions, search {spec.search}, "
                  f"scheduler {spec.scheduler}, state in {spec.storage}/{spec.name}, MLflow run {spec.sweep_run_id} at "
                  f"{spec.tracking_uri}", soft_wrap=True)
    console.print(f"if it is interrupted, continue it with: {_resume_command(spec)}", soft_wrap=True)
    run_sweep(spec, address=address, resume=resume is not None, confirm=confirm, progress=progress,
              console=console, output=output)
    if output is not None:
        console.print(f"sweep table written to {output}", soft_wrap=True)
    _next_steps(console, spec.tracking_uri, spec.sweep_run_id, "sweep")


@app.command("reproduce-ablation")
def reproduce_ablation(
    config: Optional[Path] = typer.Option(None, "--config", help="ablation YAML [tune_configs/ablation.yaml]"),
    study: str = typer.Option("ablation", help="ablation (the plan's variants), lr (each variant at every learning "
                              "rate), readings (the variants under each reading of the report) or fidelity (lr, "
                              "the rates chosen and confirmed, readings, the actor-critic sweep at them)"),
    repetitions: Optional[int] = typer.Option(None, help="repetitions per variant [the file's, 20]"),
    budget: Optional[int] = typer.Option(None, help=field_help("budget")),
    seed: int = typer.Option(0, help="seed of the first repetition"),
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    experiment: Optional[str] = typer.Option(None, help="MLflow experiment [pgservice-ablation, or pgservice-<study>]"),
    address: Optional[str] = typer.Option(None, envvar="RAY_ADDRESS", help="existing Ray cluster (host:port or auto) [a local Ray]"),
    storage: Optional[Path] = typer.Option(None, envvar="PGSERVICE_STORAGE", help="where Tune keeps its state [./tune_results]"),
    name: Optional[str] = typer.Option(None, help="ablation name (Tune's experiment dir) [<study>-<time>]"),
    output_dir: Optional[Path] = typer.Option(None, "--output-dir", help="report directory [reports/<experiment>/]"),
    max_concurrent: Optional[int] = typer.Option(None, "--max-concurrent", help="variants trained at once [cluster CPUs]"),
    sweep_samples: int = typer.Option(10, "--sweep-samples", help="fidelity: sets in the actor-critic sweep"),
    sweep_repetitions: int = typer.Option(5, "--sweep-repetitions", help="fidelity: repetitions per sweep set"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live view of trials"),
    log_models: bool = typer.Option(True, "--log-models/--no-log-models", help="log actor/critic models"),
    verbose: bool = typer.Option(False, "--verbose", help="show MLflow's and Ray's own start-up messages"),
) -> None:
    """Train the ablation's variants (report §3) as Tune trials, then write the report; --study lr,
    readings or fidelity run issue 14's learning-rate study and readings of the report."""
    import datetime

    _quiet(verbose)

    from pgservice.engine.resources import machine_cpus
    from pgservice.orchestration.ablation import check_plan_resources, load_ablation
    from pgservice.orchestration.ray_cluster import check_ray_address
    from pgservice.orchestration.spec import sweep_name
    from pgservice.pipeline import (
        STAGES,
        StudySettings,
        check_cells,
        check_fidelity,
        run_fidelity,
        run_plan,
        write_plan,
    )
    from pgservice.studies import STUDIES, base_rates, check_base, lr_study_plan, readings_plan
    from pgservice.tracking.store import check_reachable, embedded_root, resolve_tracking_uri

    if study not in STUDIES:
        _fail(f"--study: {study!r} is not one of {', '.join(STUDIES)}")
    file = config or config_file("ablation.yaml")
    plan = load_ablation(file)
    reps = repetitions if repetitions is not None else plan.repetitions
    if reps < 1:
        _fail(f"--repetitions: must be at least 1 (got {reps})")
    for flag, value in (("--sweep-samples", sweep_samples), ("--sweep-repetitions", sweep_repetitions)):
        if value < 1:
            _fail(f"{flag}: must be at least 1 (got {value})")
    if study != "ablation":
        check_base(plan, study)
        if reps < 2:
            _fail(f"--repetitions: --study {study} tests claims over repetitions: at least 2 (got {reps})")
    overrides = {k: v for k, v in {"budget": budget}.items() if v is not None}
    experiment = experiment_name(experiment) if experiment is not None else (
        "pgservice-ablation" if study == "ablation" else f"pgservice-{study}")
    if name is not None:
        sweep_name(name, "--name")

    def at_once(cells: int) -> int | None:  # trials side by side on a local Ray (one CPU each)
        return None if address else min(max_concurrent or machine_cpus(), cells)

    check_plan_resources(plan, {**overrides, "repetitions": reps, "seed": seed}, at_once(len(plan.variants)))
    sweep = {"num_samples": sweep_samples, "repetitions": sweep_repetitions}
    if study == "fidelity":  # every stage's cells, seeds and sweep, before anything runs
        check_fidelity(plan, reps, seed, overrides, at_once, config_file("actor_critic.yaml"), sweep)
        for stage in STAGES:
            experiment_name(f"{experiment}-{stage}")
    uri = resolve_tracking_uri(tracking_uri)
    check_reachable(uri)
    check_ray_address(address)
    storage = (storage or embedded_root().parent / "tune_results").expanduser().resolve()
    out_dir = (output_dir or embedded_root().parent / "reports" / experiment).expanduser().resolve()
    writable_dir(storage, "--storage")
    writable_dir(out_dir, "--output-dir")
    ablation_name = name or f"{study}-{datetime.datetime.now():%Y%m%d-%H%M%S}"
    for taken in [ablation_name] + ([f"{ablation_name}-{stage}" for stage in STAGES] if study == "fidelity" else []):
        sweep_name(taken, "--name")
        if (storage / taken).exists():
            _fail(f"--name: {taken!r} exists in {storage}")
    console = _output_console()
    settings = StudySettings(tracking_uri=uri, experiment=experiment, storage=storage, address=address,
                             log_models=log_models, max_concurrent=max_concurrent, progress=progress,
                             command=" ".join(sys.argv))
    if study == "fidelity":
        result = run_fidelity(plan, ablation_name, reps, seed, overrides, settings, console, out_dir,
                              config_file("actor_critic.yaml"), sweep=sweep)
        console.print(f"fidelity report written to {result['dir']}/fidelity.md", soft_wrap=True)
        for line in claim_verdicts(result["data"]["readings"]["claims"]):
            console.print(line, soft_wrap=True)
        _next_steps(console, uri, result["data"]["runs"]["readings"], "ablation")
        return
    if study == "ablation":
        plan_file = Path(file)
    else:
        data = lr_study_plan(plan) if study == "lr" else readings_plan(plan, base_rates(plan))
        check_cells(data, f"{file} ({study} study)", overrides, reps, seed, at_once)  # before anything is written
        plan_file = storage / ablation_name / "plan.yaml"
        plan = write_plan(data, plan_file)
    result = run_plan(plan_file, plan, ablation_name, reps, seed, overrides, settings, console, out_dir)
    _print_report(console, result)
    _next_steps(console, uri, result["run_id"], "ablation")


@app.command()
def report(
    experiment: str = typer.Option(..., help="MLflow experiment holding a sweep or an ablation"),
    run_id: Optional[str] = typer.Option(None, "--run-id", help="the sweep/ablation run [the newest]"),
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    output_dir: Optional[Path] = typer.Option(None, "--output-dir", help="report directory [reports/<experiment>/]"),
    verbose: bool = typer.Option(False, "--verbose", help="show MLflow's and Ray's own start-up messages"),
) -> None:
    """Build the report (tables, figures, claims tested) of a sweep or ablation from MLflow."""
    _quiet(verbose)
    from pgservice.reporting.report import build_report
    from pgservice.tracking.store import check_reachable, embedded_root, resolve_tracking_uri

    experiment_name(experiment)
    uri = resolve_tracking_uri(tracking_uri)
    if tracking_uri is None and not (embedded_root() / "mlflow.db").exists():
        _fail(f"--experiment: no MLflow store at {embedded_root()} (pass --tracking-uri)")
    check_reachable(uri)
    out_dir = (output_dir or embedded_root().parent / "reports" / experiment).expanduser().resolve()
    result = build_report(uri, experiment, out_dir, run_id=run_id)
    console = _output_console()
    _print_report(console, result)
    _next_steps(console, uri, result["data"]["run_id"], "study")


@app.command()
def ui(
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    host: str = typer.Option("127.0.0.1", help="address to listen on"),
    port: int = typer.Option(5000, help="port to listen on"),
) -> None:
    """Open the MLflow UI on the tracking store (the embedded one by default): starts `mlflow server`
    on 127.0.0.1 and prints its URL; for an http(s) tracking URI, prints that server's UI address."""
    from pgservice.tracking.store import resolve_tracking_uri
    from pgservice.tracking.ui import check_server_ui, is_server, serve_ui, ui_address

    if not 0 < port < 65536:
        _fail(f"--port: {port} is not a port number")
    uri = resolve_tracking_uri(tracking_uri)
    if is_server(uri):
        check_server_ui(uri)
        print(f"MLflow UI of {uri}: {ui_address(uri)} (a server: nothing to start)")
        return
    serve_ui(uri, host, port)


def main() -> None:
    """Entry point: one-line errors with exit status 2 for bad input, no tracebacks."""
    import logging

    from pgservice.tracking.writer import TrackingError

    logging.getLogger("mlflow").setLevel(logging.WARNING)
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    command = sys.argv[1] if len(sys.argv) > 1 else ""
    prefix = f"pgservice {command}".strip()
    try:
        app(standalone_mode=False)
    except ConfigError as err:  # one line, whatever the message quotes (a name with a CR in it)
        print(f"{prefix}: error: {' '.join(str(err).split())}", file=sys.stderr)
        sys.exit(2)
    except TrackingError as err:  # MLflow could not take the writes (see README: reliability)
        print(f"{prefix}: error: {err}", file=sys.stderr)
        sys.exit(1)
    except click_exceptions.NoArgsIsHelpError as err:  # `pgservice` alone: its help, as --help prints it
        if err.ctx is not None:
            print(err.ctx.get_help())
        sys.exit(0)
    except click_exceptions.UsageError as err:
        message = " ".join(err.format_message().split())
        print(f"{prefix}: error: {message}", file=sys.stderr)
        sys.exit(2)
    except (typer.Exit, click_exceptions.ClickException) as err:
        code = getattr(err, "exit_code", 1)
        if code:
            print(f"{prefix}: error: {err}", file=sys.stderr)
        sys.exit(code)
    except (typer.Abort, KeyboardInterrupt):
        print(f"{prefix}: interrupted", file=sys.stderr)
        sys.exit(130)


def run() -> None:
    """The `pgservice` command: main(), then leave without tearing the interpreter down.

    A sweep's driver holds ~4 000 modules (Ray, Tune, MLflow, pandas, SQLAlchemy); Python's
    own teardown of them took ~2 s after the work was done. Everything that matters at exit
    still runs first: non-daemon threads are joined, Ray is shut down (ray_cluster.shutdown_ray,
    without Ray's own idle waits) and every atexit handler runs (multiprocessing's joins of its
    children and queues, logging's flush); only the module teardown and final garbage
    collection are skipped. Bugs (any exception but SystemExit) leave the ordinary way, with
    their traceback. main() itself stays callable in-process (tests call it)."""
    import atexit
    import threading

    try:
        main()
        code = 0
    except SystemExit as err:
        if err.code is None or isinstance(err.code, int):
            code = err.code or 0
        else:  # sys.exit("message"): Python prints it and exits 1
            print(err.code, file=sys.stderr)
            code = 1
    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)
    if run_exitfuncs is None:  # not CPython: the ordinary exit
        sys.exit(code)
    # As Python's own exit does, threading's exit callbacks first: concurrent.futures' stops
    # the idle workers of every thread pool still alive (MLflow's artifact repositories keep
    # one each), which a join would otherwise wait on for ever; queued work is done first.
    for callback in reversed(getattr(threading, "_threading_atexits", [])):
        callback()
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join()
    if "ray" in sys.modules:  # a command that used Ray: leave it without Ray's exit-time waits
        from pgservice.orchestration.ray_cluster import shutdown_ray

        shutdown_ray()
    run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`) or stream: nothing more to say there
            pass
    os._exit(code)


if __name__ == "__main__":
    run()
