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
from rich.console import Console

from pgservice.engine.config import ConfigError, build_config, train_values_from_file

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts show defaults in [brackets]: not markup
    help="Experiment orchestration for policy-gradient RL on Gymnasium (REINFORCE, actor-critic).",
)

ALGOS = ("reinforce", "actor-critic")

try:  # typer >= 0.20 vendors click; older versions use the click package
    from typer._click import exceptions as click_exceptions
except ImportError:  # pragma: no cover
    from click import exceptions as click_exceptions


@app.callback()
def _root() -> None:
    """pgservice: train, tune, reproduce-ablation, report."""


def _fail(message: str) -> None:
    raise ConfigError(message)


def check_output_path(path: Optional[Path]) -> Optional[Path]:
    """An --output file must be writable before any work starts."""
    if path is None:
        return None
    path = path.expanduser().resolve()
    parent = path.parent
    if path.is_dir():
        _fail(f"output: {path} is a directory")
    if not parent.exists():
        _fail(f"output: directory {parent} does not exist")
    existed = path.exists()
    try:  # a real open: permission bits alone say nothing for root or a read-only mount
        with open(path, "a"):
            pass
    except OSError as err:
        _fail(f"output: {path} is not writable ({err.strerror})")
    if not existed:
        path.unlink(missing_ok=True)
    return path


def writable_dir(path: Path, flag: str) -> None:
    """A directory the command will write to: created if missing, and writable."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        _fail(f"{flag}: cannot create {path} ({err.strerror})")
    if not os.access(path, os.W_OK):
        _fail(f"{flag}: {path} is not writable")


def merged_config(config_file: Optional[Path], flags: dict[str, Any]):
    """defaults < YAML file < flags given on the command line."""
    values: dict[str, Any] = {}
    if config_file is not None:
        values.update(train_values_from_file(config_file))
    values.update({k: v for k, v in flags.items() if v is not None})
    source = str(config_file) if config_file is not None else "config"
    return build_config(values, source=source)


@app.command()
def train(
    algo: Optional[str] = typer.Option(None, help="reinforce or actor-critic"),
    bootstrap: Optional[bool] = typer.Option(None, "--bootstrap/--no-bootstrap", help="actor-critic: n-step bootstrapping"),
    baseline: Optional[bool] = typer.Option(None, "--baseline/--no-baseline", help="actor-critic: baseline subtraction"),
    sigma: Optional[float] = typer.Option(None, help="exploration noise std (default: the report's set)"),
    gamma: Optional[float] = typer.Option(None, help="discount factor"),
    update_every: Optional[int] = typer.Option(None, "--update-every", help="f: trajectories per update"),
    depth: Optional[int] = typer.Option(None, help="n: bootstrap depth (actor-critic)"),
    budget: Optional[int] = typer.Option(None, help="training trajectories per repetition [10000]"),
    repetitions: Optional[int] = typer.Option(None, help="repetitions trained together [5]"),
    seed: Optional[int] = typer.Option(None, help="seed of the first repetition [0]"),
    env: Optional[str] = typer.Option(None, help="Gymnasium id [CartPole-v1]"),
    validation_episodes: Optional[int] = typer.Option(None, "--validation-episodes", help="episodes per validation [1000]"),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML file (e.g. tune_configs/reinforce.yaml); flags override it"),
    output: Optional[Path] = typer.Option(None, help="write the summary JSON here"),
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    experiment: str = typer.Option("pgservice-train", help="MLflow experiment name"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live progress display"),
    log_models: bool = typer.Option(True, "--log-models/--no-log-models", help="log actor/critic as MLflow models"),
) -> None:
    """Train one hyperparameter set, all repetitions in one process, tracked in MLflow."""
    if algo is not None and algo not in ALGOS:
        _fail(f"--algo: {algo!r} is not one of {', '.join(ALGOS)}")
    flags = dict(
        algo=algo, bootstrap=bootstrap, baseline=baseline, sigma=sigma, gamma=gamma,
        update_every=update_every, depth=depth, budget=budget, repetitions=repetitions,
        seed=seed, env=env, validation_episodes=validation_episodes,
    )
    cfg = merged_config(config, flags)
    output = check_output_path(output)

    from pgservice.engine.envs import describe_env
    from pgservice.tracking.store import check_reachable, resolve_tracking_uri

    env_info = describe_env(cfg.env)
    uri = resolve_tracking_uri(tracking_uri)
    check_reachable(uri)

    from pgservice.runner import run_set

    console = Console()
    summary = run_set(cfg, uri, experiment, env_info=env_info, progress=progress, log_models=log_models,
                      console=console, command=" ".join(sys.argv))
    if output is not None:
        output.write_text(json.dumps(summary, indent=2))
        console.print(f"summary written to {output}")


@app.command()
def tune(
    algo: str = typer.Option(..., help="reinforce or actor-critic"),
    search: str = typer.Option("random", help="random (the report's grids) or optuna (TPE)"),
    space: Optional[Path] = typer.Option(None, "--space", help="search-space YAML [tune_configs/<algo>.yaml]"),
    num_samples: int = typer.Option(10, "--num-samples", help="hyperparameter sets to try"),
    repetitions: int = typer.Option(5, help="repetitions per set"),
    budget: Optional[int] = typer.Option(None, help="training trajectories per repetition [10000]"),
    validation_episodes: Optional[int] = typer.Option(None, "--validation-episodes", help="episodes per validation [1000]"),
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
) -> None:
    """Sweep hyperparameters on Ray Tune (random or Optuna), tracked as sweep -> trial -> repetition."""
    import datetime

    from pgservice.engine.envs import describe_env
    from pgservice.orchestration.space import load_space
    from pgservice.tracking.store import check_reachable, embedded_root, resolve_tracking_uri

    if algo not in ALGOS:
        _fail(f"--algo: {algo!r} is not one of {', '.join(ALGOS)}")
    if search not in ("random", "optuna"):
        _fail(f"--search: {search!r} is not one of random, optuna")
    if num_samples < 1:
        _fail(f"--num-samples: must be at least 1 (got {num_samples})")
    if repetitions < 1:
        _fail(f"--repetitions: must be at least 1 (got {repetitions})")
    if confirm < 0:
        _fail(f"--confirm: must be >= 0 (got {confirm})")
    if max_concurrent is not None and max_concurrent < 1:
        _fail(f"--max-concurrent: must be at least 1 (got {max_concurrent})")
    if max_failures < 0:
        _fail(f"--max-failures: must be >= 0 (got {max_failures})")
    if tracking_retry_seconds is not None and not tracking_retry_seconds >= 0:
        _fail(f"--tracking-retry-seconds: must be >= 0 (got {tracking_retry_seconds})")
    if checkpoint_seconds is not None and not checkpoint_seconds >= 0:
        _fail(f"--checkpoint-seconds: must be >= 0 (got {checkpoint_seconds})")
    output = check_output_path(output)
    storage = (storage or embedded_root().parent / "tune_results").expanduser().resolve()
    # Given on the command line: for a new sweep, or again for a resumed one (else SweepSpec's
    # defaults, or what the sweep started with).
    trial_settings = {k: v for k, v in {"tracking_retry_seconds": tracking_retry_seconds,
                                        "checkpoint_seconds": checkpoint_seconds}.items() if v is not None}

    from pgservice.orchestration import tuning

    if resume is not None:
        spec_file = storage / resume / tuning.SWEEP_FILE
        if not spec_file.exists():
            _fail(f"--resume: no sweep named {resume!r} in {storage}")
        try:
            fields = json.loads(spec_file.read_text())
            # Resume where the sweep was found (a sweep directory may have been moved).
            # Trial-side settings given again on the command line apply to the resumed trials
            # (--max-failures is Tune's, fixed when the sweep started).
            spec = tuning.SweepSpec(**{**fields, "storage": str(storage), **trial_settings})
        except (ValueError, TypeError) as err:
            _fail(f"--resume: {spec_file} is corrupt ({type(err).__name__})")
        check_reachable(spec.tracking_uri)
        tuning.check_ray_address(address)
        tuning.init_ray(address)
    else:
        file = space or _default_space_file(algo)
        sp = load_space(file, algo)
        overrides = {k: v for k, v in {"budget": budget, "validation_episodes": validation_episodes}.items() if v is not None}
        from pgservice.orchestration.space import point_to_config

        first = {d.name: d.values[0] for d in sp.dimensions}
        cfg = point_to_config(sp, first, {**overrides, "repetitions": repetitions, "seed": seed})
        describe_env(cfg.env)
        uri = resolve_tracking_uri(tracking_uri)
        check_reachable(uri)
        tuning.check_ray_address(address)
        writable_dir(storage, "--storage")
        sweep_name = name or f"{algo}-{search}-{datetime.datetime.now():%Y%m%d-%H%M%S}"
        if (storage / sweep_name).exists():
            _fail(f"--name: a sweep named {sweep_name!r} exists in {storage}; use --resume {sweep_name} or another name")
        fields = dict(name=sweep_name, algo=algo, space_file=str(Path(file).resolve()), search=search,
                      num_samples=num_samples, seed=seed, repetitions=repetitions, overrides=overrides,
                      tracking_uri=uri, experiment=experiment or f"pgservice-tune-{algo}", storage=str(storage),
                      log_models=log_models, max_failures=max_failures, max_concurrent=max_concurrent,
                      command=" ".join(sys.argv), **trial_settings)
        if os.environ.get("PGSERVICE_FAULT"):  # fault injection for the reliability tests
            fields["extra"] = {"fault": os.environ["PGSERVICE_FAULT"]}
        tuning.init_ray(address)  # join (or start) Ray before anything is written to MLflow
        fields["sweep_run_id"] = tuning.create_sweep_run(fields, sp.describe(), sp.fixed)
        spec = tuning.SweepSpec(**fields)

    console = Console()
    console.print(f"sweep {spec.name!r}: {spec.num_samples} sets x {spec.repetitions} repetitions, search {spec.search}, "
                  f"state in {spec.storage}/{spec.name}, MLflow run {spec.sweep_run_id} at {spec.tracking_uri}")
    tuning.run_sweep(spec, address=address, resume=resume is not None, confirm=confirm, progress=progress,
                     console=console, output=output)
    if output is not None:
        console.print(f"sweep table written to {output}")


@app.command("reproduce-ablation")
def reproduce_ablation(
    config: Optional[Path] = typer.Option(None, "--config", help="ablation YAML [tune_configs/ablation.yaml]"),
    repetitions: Optional[int] = typer.Option(None, help="repetitions per variant [the file's, 20]"),
    budget: Optional[int] = typer.Option(None, help="training trajectories per repetition [10000]"),
    seed: int = typer.Option(0, help="seed of the first repetition"),
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    experiment: str = typer.Option("pgservice-ablation", help="MLflow experiment"),
    address: Optional[str] = typer.Option(None, envvar="RAY_ADDRESS", help="existing Ray cluster (host:port or auto) [a local Ray]"),
    storage: Optional[Path] = typer.Option(None, envvar="PGSERVICE_STORAGE", help="where Tune keeps its state [./tune_results]"),
    name: Optional[str] = typer.Option(None, help="ablation name (Tune's experiment dir) [ablation-<time>]"),
    output_dir: Optional[Path] = typer.Option(None, "--output-dir", help="report directory [reports/<experiment>/]"),
    max_concurrent: Optional[int] = typer.Option(None, "--max-concurrent", help="variants trained at once [cluster CPUs]"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="live view of trials"),
    log_models: bool = typer.Option(True, "--log-models/--no-log-models", help="log actor/critic models"),
) -> None:
    """Train the four ablation variants (report §3) as Tune trials, then write the report."""
    import datetime

    from pgservice.engine.envs import describe_env
    from pgservice.orchestration import tuning
    from pgservice.orchestration.ablation import load_ablation
    from pgservice.tracking.store import check_reachable, embedded_root, resolve_tracking_uri

    file = config or _repo_file("ablation.yaml")
    plan = load_ablation(file)
    reps = repetitions if repetitions is not None else plan.repetitions
    if reps < 1:
        _fail(f"--repetitions: must be at least 1 (got {reps})")
    overrides = {k: v for k, v in {"budget": budget}.items() if v is not None}
    for variant in plan.variants:
        cfg = plan.config(variant, {**overrides, "repetitions": reps, "seed": seed})
    describe_env(cfg.env)
    uri = resolve_tracking_uri(tracking_uri)
    check_reachable(uri)
    tuning.check_ray_address(address)
    storage = (storage or embedded_root().parent / "tune_results").expanduser().resolve()
    out_dir = (output_dir or embedded_root().parent / "reports" / experiment).expanduser().resolve()
    writable_dir(storage, "--storage")
    writable_dir(out_dir, "--output-dir")
    ablation_name = name or f"ablation-{datetime.datetime.now():%Y%m%d-%H%M%S}"
    if (storage / ablation_name).exists():
        _fail(f"--name: {ablation_name!r} exists in {storage}")
    fields = dict(name=ablation_name, algo="ablation", space_file=str(Path(file).resolve()), search="random",
                  num_samples=1, seed=seed, repetitions=reps, overrides=overrides, tracking_uri=uri,
                  experiment=experiment, storage=str(storage), log_models=log_models, max_concurrent=max_concurrent,
                  command=" ".join(sys.argv), kind="ablation")
    tuning.init_ray(address)
    fields["sweep_run_id"] = tuning.create_sweep_run(fields, plan.variants, plan.fixed)
    spec = tuning.SweepSpec(**fields)
    console = Console()
    console.print(f"ablation {spec.name!r}: {len(plan.variants)} variants x {reps} repetitions, "
                  f"MLflow run {spec.sweep_run_id} at {uri}")
    tuning.run_sweep(spec, address=address, resume=False, progress=progress, console=console,
                     output=out_dir / "ablation_trials.json")
    from pgservice.reporting.report import build_report

    result = build_report(uri, experiment, out_dir, run_id=spec.sweep_run_id)
    _print_report(console, result)


@app.command()
def report(
    experiment: str = typer.Option(..., help="MLflow experiment holding a sweep or an ablation"),
    run_id: Optional[str] = typer.Option(None, "--run-id", help="the sweep/ablation run [the newest]"),
    tracking_uri: Optional[str] = typer.Option(None, "--tracking-uri", envvar="MLFLOW_TRACKING_URI", help="MLflow tracking URI [sqlite under ./mlruns]"),
    output_dir: Optional[Path] = typer.Option(None, "--output-dir", help="report directory [reports/<experiment>/]"),
) -> None:
    """Build the report (tables, figures, claims tested) of a sweep or ablation from MLflow."""
    from pgservice.reporting.report import build_report
    from pgservice.tracking.store import check_reachable, embedded_root, resolve_tracking_uri

    uri = resolve_tracking_uri(tracking_uri)
    if tracking_uri is None and not (embedded_root() / "mlflow.db").exists():
        _fail(f"--experiment: no MLflow store at {embedded_root()} (pass --tracking-uri)")
    check_reachable(uri)
    out_dir = (output_dir or embedded_root().parent / "reports" / experiment).expanduser().resolve()
    result = build_report(uri, experiment, out_dir, run_id=run_id)
    _print_report(Console(), result)


def _print_report(console, result) -> None:
    console.print(f"report written to {result['dir']}/report.md ({result['json']}, {len(result['files'])} figures)")
    for claim in result["data"].get("claims", []):
        console.print(f"- {claim['words']}")


def _repo_file(name: str, flag: str = "--config") -> Path:
    """A tune_configs file: ./tune_configs, then $PGSERVICE_CONFIGS (the image sets it), then
    the directory beside the package (a source checkout)."""
    places = [Path.cwd() / "tune_configs"]
    if os.environ.get("PGSERVICE_CONFIGS"):
        places.append(Path(os.environ["PGSERVICE_CONFIGS"]))
    places.append(Path(__file__).resolve().parents[1] / "tune_configs")
    for c in places:
        if (c / name).exists():
            return c / name
    raise ConfigError(f"{flag}: no {name} in {', '.join(str(c) for c in places)}; pass {flag} FILE")


def _default_space_file(algo: str) -> Path:
    return _repo_file("reinforce.yaml" if algo == "reinforce" else "actor_critic.yaml", flag="--space")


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
    except ConfigError as err:
        print(f"{prefix}: error: {err}", file=sys.stderr)
        sys.exit(2)
    except TrackingError as err:  # MLflow could not take the writes (see README: reliability)
        print(f"{prefix}: error: {err}", file=sys.stderr)
        sys.exit(1)
    except click_exceptions.NoArgsIsHelpError:
        sys.exit(0)
    except click_exceptions.UsageError as err:
        message = err.format_message().replace("\n", " ")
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


if __name__ == "__main__":
    main()
