"""Sweeps on Ray Tune: one trial per hyperparameter set, its repetitions trained together.

Ray stays in this module. A trial is `run_trial`: it builds the set's TrainConfig from the
sampled point (space.point_to_config), runs the engine's Trainer step by step, reports the
objective to Tune and checkpoints at update boundaries (weights, optimisers, sigma, random
state, lifecycles and the MLflow run ids). MLflow runs are written from inside the trial to
the configured tracking URI: sweep run (created by the driver) -> trial run -> one run per
repetition, exactly as `pgservice train` logs them.

Objective (reported to Tune as `objective`, mode max, and logged on every trial run):
first the number of repetitions that passed validation, then the mean of their final
validation returns:  objective = solved * 1e6 + mean_validation_return  (a set none of whose
repetitions validated scores solved * 1e6 - 1e5). Returns on the supported envs stay far
below 1e6 in magnitude, so the order is lexicographic.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from pgservice.engine.config import ConfigError, one_line
from pgservice.orchestration.space import SearchSpace, load_space, point_to_config
from pgservice.strict_json import json_safe
from pgservice.tracking.writer import RETRY_SECONDS

SOLVED_WEIGHT = 1e6
NO_VALIDATION_SCORE = -1e5
SWEEP_FILE = "pgservice_sweep.json"
CHECKPOINT_FILE = "trial.pt"


# -- the objective ------------------------------------------------------------------------


def objective_of(rows: list[dict[str, Any]]) -> tuple[float, int, float]:
    """(objective, solved count, mean final validation return of solved reps or nan)."""
    solved = [r for r in rows if r["status"] == "solved"]
    vals = [r["validations"][-1] for r in solved]
    mean_val = float(np.mean(vals)) if vals else float("nan")
    score = len(solved) * SOLVED_WEIGHT + (mean_val if vals else NO_VALIDATION_SCORE)
    return float(score), len(solved), mean_val


# -- what a trial gets --------------------------------------------------------------------


ORPHAN_TAG = "pgservice.orphaned"  # runs of a trial the resumed sweep does not know and did not redo


@dataclass
class SweepSpec:
    """Everything a trial needs besides its sampled point; saved beside Tune's state."""

    name: str
    algo: str
    space_file: str
    search: str
    num_samples: int
    seed: int
    repetitions: int
    overrides: dict[str, Any]
    tracking_uri: str
    experiment: str
    sweep_run_id: str
    storage: str
    checkpoint_seconds: float = 20.0
    log_models: bool = True
    max_failures: int = 2
    max_concurrent: int | None = None
    tracking_retry_seconds: float = RETRY_SECONDS
    command: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    kind: str = "sweep"  # or "ablation": space_file is an ablation plan, one trial per variant

    def space(self) -> SearchSpace:
        return load_space(Path(self.space_file), self.algo)

    def plan(self):
        from pgservice.orchestration.ablation import load_ablation

        return load_ablation(Path(self.space_file))

    def config_for(self, point: dict[str, Any]):
        if self.kind == "ablation":
            return self.plan().config(point["variant"], self.trial_overrides())
        return point_to_config(self.space(), point, self.trial_overrides())

    def param_names(self) -> list[str]:
        if self.kind == "ablation":
            return ["variant"]
        return [d.name for d in self.space().dimensions]

    def trial_overrides(self) -> dict[str, Any]:
        return {**self.overrides, "repetitions": self.repetitions, "seed": self.seed}


def _save_trial_state(path: Path, state: dict[str, Any]) -> None:
    import torch

    torch.save(state, path)


def load_trial_state(path: Path) -> dict[str, Any]:
    """A trial checkpoint, loaded with weights_only=True (no arbitrary unpickling)."""
    import torch

    try:
        return torch.load(path, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any failure means the checkpoint is unusable
        raise ConfigError(f"checkpoint {path} is corrupt or unreadable ({type(err).__name__})") from None


# -- the trial (runs in a Ray worker) ------------------------------------------------------


_WRITERS: dict[str, Any] = {}


def _shared_writer(tracking_uri: str, retry_seconds: float):
    """One tracking writer per worker process and URI, reused by the trials it runs.

    A writer that failed (a write it could not make) is replaced: the retried trial starts
    from its checkpoint with a fresh one.
    """
    from pgservice.tracking.writer import TrackingWriter

    writer = _WRITERS.get(tracking_uri)
    if writer is not None and not writer.usable:
        writer.kill()
        writer = None
    if writer is None:
        writer = _WRITERS[tracking_uri] = TrackingWriter(tracking_uri, retry_seconds=retry_seconds)
    return writer


class _Events:
    """Counts what the trainer reports, for Tune's intermediate results."""

    def __init__(self) -> None:
        self.episodes = 0

    def on_update(self, event) -> None:
        self.episodes += sum(len(r) for r in event.returns)

    def on_validation(self, event) -> None:
        pass

    def on_finish(self, event) -> None:
        pass


def run_trial(point: dict[str, Any], spec: dict[str, Any]) -> None:
    """The Tune trainable: one hyperparameter set, all repetitions in one Trainer."""
    entered = time.perf_counter()
    import ray
    from ray import tune

    sweep = SweepSpec(**spec)
    config = sweep.config_for(point)
    variant = point.get("variant") if sweep.kind == "ablation" else None
    trial_id = tune.get_context().get_trial_id()
    node_id = ray.get_runtime_context().get_node_id()
    writer = _shared_writer(sweep.tracking_uri, sweep.tracking_retry_seconds)
    outage_base = writer.stats["outage_seconds"]  # before this attempt's first write
    checkpoint = tune.get_checkpoint()
    state = None
    if checkpoint is not None:
        with checkpoint.as_directory() as d:
            state = load_trial_state(Path(d) / CHECKPOINT_FILE)
    trial = _TrialRun(sweep, config, trial_id, node_id, writer, state, variant, outage_base)
    try:
        trial.open()
        trial.setup_seconds = time.perf_counter() - entered
        trial.train()
    except BaseException as err:
        # Mark the trial's runs FAILED (KILLED when Tune stops the trial); a retry from the
        # checkpoint adopts them again.
        stopped = isinstance(err, (StopIteration, KeyboardInterrupt)) or (
            isinstance(err, SystemExit) and err.code in (0, None))
        trial.end_runs("KILLED" if stopped else "FAILED")
        raise
    finally:
        if trial.trainer is not None:
            trial.trainer.pool.close()


class _TrialRun:
    """One attempt of a trial: opens (or adopts) its MLflow runs, trains, reports, checkpoints."""

    def __init__(self, sweep: SweepSpec, config, trial_id: str, node_id: str, writer, state, variant,
                 outage_base: float) -> None:
        self.sweep, self.config, self.trial_id, self.node_id = sweep, config, trial_id, node_id
        self.writer, self.state, self.variant = writer, state, variant
        self.events = _Events()
        self.tracker = None
        self.trainer = None
        self.runs: dict[str, str] = dict(state["runs"]) if state else {}
        self.restores = 0 if state is None else state.get("restores", 0) + 1
        # Seconds this trial's writes waited for the tracking server, over all its attempts.
        self.outage_prior = float(state.get("outage_seconds", 0.0)) if state else 0.0
        self.outage_base = outage_base
        self.logged_outage = 0.0
        self.setup_seconds = 0.0

    def outage(self) -> float:
        return self.outage_prior + self.writer.stats["outage_seconds"] - self.outage_base

    def open(self) -> None:
        from pgservice.engine.trainer import FanOutReporter, Trainer
        from pgservice.tracking.mlflow_runs import MlflowReporter

        sweep, writer, state = self.sweep, self.writer, self.state
        if state is None:
            # A trial restarting without a checkpoint replaces any runs an earlier attempt left.
            writer.send("purge", sweep.experiment, {"pgservice.sweep": sweep.sweep_run_id, "trial_id": self.trial_id})
            extra_tags = {"variant": self.variant} if self.variant else {}
            self.tracker = MlflowReporter.start(
                writer, sweep.experiment, self.config, parent=sweep.sweep_run_id,
                run_name=self.variant or f"trial-{self.trial_id}",
                tags={"pgservice.sweep": sweep.sweep_run_id, "trial_id": self.trial_id,
                      "pgservice.node_id": self.node_id, **extra_tags},
                log_models=sweep.log_models, deferred=True, kind="trial",
                rep_tags={"pgservice.sweep": sweep.sweep_run_id, "trial_id": self.trial_id},
            )
            self.runs = self.tracker.commit()
            self.trainer = Trainer(self.config, FanOutReporter([self.tracker, self.events]))
        else:
            trainer = self.trainer = Trainer(self.config, None)
            trainer.load_state_dict(state["trainer"])
            tracker = self.tracker = MlflowReporter.adopt(writer, self.config, self.runs, set(trainer.results),
                                                          log_models=sweep.log_models, deferred=True)
            writer.barrier()
            committed = int(writer.info.get("set", {}).get("pgservice.committed_update", "0"))
            tracker.skip_until_update = committed
            tracker.logged_steps, tracker.logged_tags = dict(writer.latest), dict(writer.info)
            tracker.current_update = trainer.updates
            trainer.reporter = FanOutReporter([tracker, self.events])
            self.events.episodes = state.get("episodes", 0)
            tracker.queued.append(("tags", "set", {"pgservice.restored": str(self.restores)}))
        self.tracker.queued.append(("tags", "set", {"pgservice.node_id": self.node_id}))

    def train(self) -> None:
        fault = _Fault(self.sweep.extra.get("fault"), first_attempt=self.state is None)
        last = time.monotonic()
        while self.trainer.step():
            fault.maybe(self.trainer)
            if time.monotonic() - last >= self.sweep.checkpoint_seconds:
                self.report(final=False)
                last = time.monotonic()
        self.report(final=True)

    def _queue_outage(self, stamp: int) -> None:
        outage = self.outage()
        if outage > self.logged_outage:
            self.logged_outage = outage
            self.tracker.queued.append(("metrics", "set", [("tracking_outage_seconds", outage, stamp,
                                                            self.trainer.updates)]))

    def report(self, final: bool) -> None:
        from ray import tune

        trainer, tracker, runs = self.trainer, self.tracker, self.runs
        rows = [r.as_dict() for r in trainer.ordered_results()]
        score, solved, mean_val = objective_of(rows)
        metrics = {
            "objective": score,
            "solved": solved,
            "mean_validation_return": mean_val,
            "finished_repetitions": len(rows),
            "episodes": self.events.episodes,
            "mlflow_run_id": runs["set"],
            "pgservice_node_id": self.node_id,
            "complete": final,
            "trainer_seconds": trainer.elapsed,
            "setup_seconds": self.setup_seconds,
        }
        if final:
            full = [r | {"mlflow_run_id": runs.get(f"rep{r.get('index', i)}")} for i, r in enumerate(rows)]
            metrics["repetitions_json"] = json.dumps(full)
            # The objective itself is logged below, at step = updates, as at every report.
            tracker.finish_set(rows, extra_metrics={"wall_seconds": trainer.elapsed}, tags={"trial_id": self.trial_id})
        stamp = int(time.time() * 1000)
        tracker.queued.append(("metrics", "set", [("objective", score, stamp, trainer.updates)]))
        self._queue_outage(stamp)
        tracker.commit()  # MLflow now holds exactly what this checkpoint holds
        if final and self.outage() > self.logged_outage:
            self._queue_outage(stamp)  # the final commit itself waited
            tracker.commit()
        metrics["tracking_outage_seconds"] = self.outage()
        d = Path(tempfile.mkdtemp(prefix="pgservice-ckpt-"))
        _save_trial_state(d / CHECKPOINT_FILE, {"trainer": trainer.state_dict(), "runs": runs,
                                                 "episodes": self.events.episodes, "restores": self.restores,
                                                 "outage_seconds": self.outage()})
        tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(str(d)))
        shutil.rmtree(d, ignore_errors=True)

    def end_runs(self, status: str) -> None:
        """End the attempt's open runs with status (tried once if the writer has failed)."""
        try:
            if self.tracker is not None:
                self.tracker.queued.clear()
                keys = sorted(self.tracker.open)
            else:
                keys = sorted(k for k in self.runs if k != "set")
                for key in keys:
                    self.writer.send("known", key, self.runs[key])
                if "set" in self.runs:
                    self.writer.send("known", "set", self.runs["set"])
            for key in keys:
                self.writer.send("end", key, status)
            self.writer.send("end", "set", status)
            self.writer.barrier(timeout=60)
        except Exception:  # noqa: BLE001 - the trial's own error is the one to surface
            pass


class _Fault:
    """Fault injection for the reliability tests: PGSERVICE_FAULT=raise:N, kill:N or nan:N.

    The driver copies the variable into the sweep spec; a trial's first attempt then raises,
    SIGKILLs its own worker process, or writes NaN into the first active repetition's actor
    weights, after N updates. Restored attempts run clean.
    """

    def __init__(self, spec: str | None, first_attempt: bool) -> None:
        self.kind, self.after = None, 0
        if spec and first_attempt:
            kind, _, n = spec.partition(":")
            self.kind, self.after = kind, int(n or 1)

    def maybe(self, trainer) -> None:
        updates = trainer.updates
        if self.kind is None or updates < self.after:
            return
        if self.kind == "nan":
            import torch

            with torch.no_grad():
                trainer.actor.params[0][0] = float("nan")
            self.kind = None
            return
        if self.kind == "kill":
            import signal

            os.kill(os.getpid(), signal.SIGKILL)
        raise RuntimeError(f"injected fault after {updates} updates")


# -- the driver ---------------------------------------------------------------------------


def check_ray_address(address: str | None) -> None:
    """Fail fast (one line, exit 2) when a given Ray address does not answer."""
    if not address or address in ("auto", "local"):
        return
    if address.startswith("ray://"):
        raise ConfigError("address: Ray Client (ray://) is deprecated; give the head's GCS address host:port")
    parsed = urlparse(address if "://" in address else f"tcp://{address}")
    try:
        host, port = parsed.hostname, parsed.port or 6379
    except ValueError:
        raise ConfigError(f"address: {address!r} is not host:port") from None
    if not host:
        raise ConfigError(f"address: {address!r} is not host:port")
    try:
        with socket.create_connection((host, port), timeout=3):
            pass
    except OSError as err:
        raise ConfigError(f"address: Ray cluster at {host}:{port} is unreachable ({err.strerror or err})") from None


def init_ray(address: str | None) -> None:
    import ray

    if ray.is_initialized():
        return
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    if address:
        host = urlparse(address if "://" in address else f"tcp://{address}").hostname or ""
        if host.startswith("127.") or host == "localhost":
            # A cluster on loopback: keep the driver there too (Ray would pick this
            # machine's other address and not find itself among the nodes).
            kwargs["_node_ip_address"] = "127.0.0.1"
        try:
            ray.init(address=address, **kwargs)
        except Exception as err:  # noqa: BLE001 - auth, version and connection failures alike
            raise ConfigError(f"address: cannot join the Ray cluster at {address}: {one_line(err)}") from None
    else:
        # address="local": a new Ray of its own, even when a `ray start` cluster runs on this
        # machine (ray.init() without an address would join that one, and refuse num_cpus).
        ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, _node_ip_address="127.0.0.1",
                 **kwargs)


def ray_samplers(space: SearchSpace) -> dict[str, Any]:
    from ray import tune

    out = {}
    for d in space.dimensions:
        if d.kind == "grid":
            out[d.name] = tune.choice(list(d.values))
        elif d.kind == "uniform":
            out[d.name] = tune.uniform(*d.values)
        elif d.kind == "loguniform":
            out[d.name] = tune.loguniform(*d.values)
        elif d.kind == "randint":
            out[d.name] = tune.randint(*d.values)
    return out


def search_algorithm(search: str, seed: int, max_concurrent: int):
    from ray.tune.search import BasicVariantGenerator, ConcurrencyLimiter

    if search == "random":
        return BasicVariantGenerator(random_state=seed, max_concurrent=max_concurrent)
    if search == "optuna":
        import optuna
        from ray.tune.search.optuna import OptunaSearch

        sampler = optuna.samplers.TPESampler(seed=seed)
        return ConcurrencyLimiter(OptunaSearch(sampler=sampler), max_concurrent=max_concurrent)
    raise ConfigError(f"--search: {search!r} is not one of random, optuna")


def git_sha() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class LiveTrials:
    """A rich view of the sweep's trials, as a Tune callback (runs in the driver)."""

    def __init__(self, names: list[str], enabled: bool) -> None:
        self.names = names
        self.rows: dict[str, dict[str, Any]] = {}
        self.enabled = enabled
        self.live = None

    def callback(self):
        from ray.tune import Callback

        view = self

        class _Callback(Callback):
            def on_trial_start(self, iteration, trials, trial, **info):
                view._set(trial, state="RUNNING")

            def on_trial_result(self, iteration, trials, trial, result, **info):
                view._set(trial, state="RUNNING", result=result)

            def on_trial_complete(self, iteration, trials, trial, **info):
                view._set(trial, state="TERMINATED", result=trial.last_result)

            def on_trial_error(self, iteration, trials, trial, **info):
                view._set(trial, state="ERROR", result=trial.last_result)

        return _Callback()

    def _set(self, trial, state: str, result: dict | None = None) -> None:
        row = self.rows.setdefault(trial.trial_id, {"config": dict(trial.config)})
        row["state"] = state
        if result:
            row.update({k: result.get(k) for k in ("solved", "mean_validation_return", "objective", "episodes")})
        if self.live is not None:
            self.live.update(self.table(), refresh=True)

    def table(self):
        from rich.table import Table

        t = Table(title="pgservice tune: trials")
        for col in ["trial", "state", *self.names, "solved", "mean val", "episodes"]:
            t.add_column(col)
        best = max((r.get("objective") or -1e18 for r in self.rows.values()), default=None)
        for tid, r in self.rows.items():
            cfg = r["config"]
            mark = " *" if best is not None and r.get("objective") == best and best > -1e18 else ""
            mv = r.get("mean_validation_return")
            t.add_row(tid + mark, r["state"], *[str(cfg.get(n)) for n in self.names], str(r.get("solved", "-")),
                      "-" if mv is None or mv != mv else f"{mv:.2f}", str(r.get("episodes", "-")))
        return t

    def __enter__(self):
        if self.enabled:
            from rich.console import Console
            from rich.live import Live

            self.live = Live(self.table(), console=Console(stderr=True), auto_refresh=False, transient=True)
            self.live.__enter__()
        return self

    def __exit__(self, *exc):
        if self.live is not None:
            self.live.__exit__(*exc)
            self.live = None


def _tuner(spec: SweepSpec, live: LiveTrials, restore: bool):
    import ray
    from ray import tune

    trainable = tune.with_resources(tune.with_parameters(run_trial, spec=asdict(spec)), {"cpu": 1})
    path = str(Path(spec.storage) / spec.name)
    if restore:
        try:
            tuner = tune.Tuner.restore(path, trainable=trainable, resume_unfinished=True, resume_errored=True)
        except Exception as err:  # noqa: BLE001 - a missing or corrupt experiment state
            raise ConfigError(f"--resume: Tune's state in {path} cannot be restored ({one_line(err, 200)})") from None
        check_checkpoints(tuner)
        return tuner
    max_concurrent = spec.max_concurrent or max(1, int(ray.cluster_resources().get("CPU", 1)))
    if spec.kind == "ablation":
        param_space = {"variant": tune.grid_search(list(spec.plan().variants))}
    else:
        param_space = ray_samplers(spec.space())
    return tune.Tuner(
        trainable,
        param_space=param_space,
        tune_config=tune.TuneConfig(
            metric="objective",
            mode="max",
            num_samples=spec.num_samples,
            search_alg=search_algorithm(spec.search, spec.seed, max_concurrent),
            reuse_actors=True,
        ),
        run_config=tune.RunConfig(
            name=spec.name,
            storage_path=spec.storage,
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
            callbacks=[live.callback()],
            verbose=0,
        ),
    )


def check_checkpoints(tuner) -> None:
    """Before resuming: every checkpoint a trial will restore from must load (weights_only)."""
    try:
        results = list(tuner.get_results())
    except Exception as err:  # noqa: BLE001 - Tune could not read its own experiment state
        raise ConfigError(f"--resume: Tune's trial states cannot be restored ({one_line(err, 200)})") from None
    for res in results:
        if (res.metrics or {}).get("complete") or res.checkpoint is None:
            continue
        path = Path(res.checkpoint.path) / CHECKPOINT_FILE
        if not path.is_file():
            raise ConfigError(f"--resume: checkpoint {path} is missing")
        state = load_trial_state(path)
        if not isinstance(state, dict) or not {"trainer", "runs"} <= set(state):
            raise ConfigError(f"--resume: checkpoint {path} is not a pgservice trial checkpoint")


def sweep_table(result_grid, names: list[str]) -> list[dict[str, Any]]:
    """One entry per trial, sorted by the objective (best first)."""
    ids = trial_ids_by_path(result_grid)
    entries = []
    for res in result_grid:
        m = res.metrics or {}
        reps = json.loads(m["repetitions_json"]) if m.get("repetitions_json") else []
        params = {n: _plain(res.config.get(n)) for n in names}
        entries.append(
            {
                "trial_id": m.get("trial_id") or _trial_id(res, ids),
                "params": params,
                "status": "ERROR" if res.error else ("TERMINATED" if m.get("complete") else "INCOMPLETE"),
                "objective": m.get("objective"),
                "solved": m.get("solved"),
                "mean_validation_return": m.get("mean_validation_return"),
                "repetitions": [
                    {"seed": r["seed"], "status": r["status"], "reason": r["reason"],
                     "validation_mean": (r["validations"][-1] if r["validations"] else None),
                     "validations": r["validations"], "train_episodes": r["train_episodes"],
                     "criterion_episodes": r.get("criterion_episodes"), "mlflow_run_id": r.get("mlflow_run_id")}
                    for r in reps
                ],
                "mlflow_run_id": m.get("mlflow_run_id"),
                "node_id": m.get("pgservice_node_id"),
                "error": error_line(res.error) if res.error else None,
            }
        )
    entries.sort(key=lambda e: -(e["objective"] if e["objective"] is not None else -1e18))
    return entries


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


def _trial_id(res, ids: dict[str, str]) -> str | None:
    """Tune's id of the trial behind a result that reported nothing (it failed first)."""
    path = getattr(res, "path", None) or ""
    return ids.get(path) or (Path(path).name if path else None)


def trial_ids_by_path(grid) -> dict[str, str]:
    """Trial path -> trial id for every trial of a result grid (from Tune's trials: a result
    that reported no metrics does not carry its id)."""
    trials = getattr(getattr(grid, "_experiment_analysis", None), "trials", None) or []
    return {str(t.path): t.trial_id for t in trials}


def _plain(v):
    return v.item() if hasattr(v, "item") else v


def run_sweep(spec: SweepSpec, *, address: str | None, resume: bool, confirm: int = 0, progress: bool = True,
              console=None, output: Path | None = None) -> dict[str, Any]:
    """Drive one sweep end to end; returns the summary written to --output."""
    from mlflow import MlflowClient
    from rich.console import Console

    console = console or Console()
    names = spec.param_names()
    client = MlflowClient(spec.tracking_uri)
    if not resume:
        Path(spec.storage, spec.name).mkdir(parents=True, exist_ok=True)
        _write_spec(spec)
    started = time.perf_counter()
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # Tune's own console output off: pgservice shows its view
    # Frequent trial checkpoints force experiment snapshots (num_to_keep=2), which is what
    # keeps --resume close to the trials' latest checkpoints; the warning about it is noise.
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    init_ray(address)
    live = LiveTrials(names, progress)
    tuner = _tuner(spec, live, restore=resume)
    if resume:  # the state checked out: keep settings given again (and a moved storage) for the next resume
        _write_spec(spec)
    status = "FAILED"
    try:
        with live:
            grid = tuner.fit()
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        if status != "FINISHED":
            _reconcile(client, spec, "KILLED" if status == "KILLED" else "FAILED")
            client.set_terminated(spec.sweep_run_id, status)
    wall = time.perf_counter() - started
    entries = sweep_table(grid, names)
    for entry in entries:  # an errored trial's runs are FAILED, whatever its last attempt managed
        if entry["status"] == "ERROR" and entry["trial_id"]:
            _reconcile(client, spec, "FAILED", trial_id=entry["trial_id"])
    _reconcile(client, spec, "KILLED")
    _drop_superseded(client, spec, set(trial_ids_by_path(grid).values()) | {e["trial_id"] for e in entries}, entries)
    described = spec.plan().variants if spec.kind == "ablation" else spec.space().describe()
    summary = {"sweep": spec.name, "kind": spec.kind, "search": spec.search, "seed": spec.seed, "algo": spec.algo,
               "space": described, "mlflow_sweep_run_id": spec.sweep_run_id, "wall_seconds": wall,
               "trials": entries}
    best = next((e for e in entries if e["status"] == "TERMINATED"), None)
    if best is not None and spec.kind == "sweep":
        space = spec.space()
        summary["best"] = {"trial_id": best["trial_id"], "params": best["params"], "objective": best["objective"]}
        registered = register_best(client, spec, best)
        if registered:
            summary["registered_model"] = registered
        if confirm:
            summary["confirm"] = confirm_winner(spec, space, best, confirm, console)
    _log_sweep_results(client, spec, entries, summary)
    client.set_terminated(spec.sweep_run_id, "FINISHED")
    console.print(results_table(entries, names))
    summary = json_safe(summary)
    if output is not None:
        output.write_text(json.dumps(summary, indent=2, default=str))
    return summary


def _write_spec(spec: SweepSpec) -> None:
    """pgservice_sweep.json, replaced atomically (a resume reads it back), unless unchanged."""
    path = Path(spec.storage, spec.name, SWEEP_FILE)
    text = json.dumps(asdict(spec), indent=2)
    if path.exists() and path.read_text() == text:
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _reconcile(client, spec: SweepSpec, status: str, trial_id: str | None = None) -> None:
    """No run of the sweep (or of one trial) stays RUNNING: end leftovers with status."""
    exp = client.get_experiment_by_name(spec.experiment)
    if exp is None:
        return
    query = f"tags.`pgservice.sweep` = '{spec.sweep_run_id}' and attributes.status = 'RUNNING'"
    if trial_id is not None:
        query += f" and tags.`trial_id` = '{trial_id}'"
    runs = client.search_runs([exp.experiment_id], filter_string=query, max_results=5000)
    for run in runs:
        client.set_terminated(run.info.run_id, status)


def _same(value):
    """A param as MLflow (a string) or Tune (a number) holds it, comparable either way."""
    try:
        return round(float(value), 12)
    except (TypeError, ValueError):
        return str(value)


def _drop_superseded(client, spec: SweepSpec, trial_ids: set[str], entries: list[dict[str, Any]]) -> None:
    """Delete the runs of trials Tune no longer knows (soft delete: MLflow keeps them, deleted).

    A trial that started after the driver's last experiment snapshot and then the driver was
    killed is unknown to the resumed sweep: the restored searcher suggests the same set again
    under a new trial id, which trains it again with the same seeds. The old trial's runs are
    then duplicates, and the sweep keeps exactly its planned trials. An unknown trial whose
    set was not trained again is kept, tagged `pgservice.orphaned` (ended KILLED by
    _reconcile if it was running): its runs are the only record of that work, but it is
    not part of the sweep, and `pgservice report` leaves it out.
    """
    exp = client.get_experiment_by_name(spec.experiment)
    if exp is None:
        return
    runs = client.search_runs([exp.experiment_id], filter_string=f"tags.`pgservice.sweep` = '{spec.sweep_run_id}'",
                              max_results=50000)
    names = spec.param_names()
    trained = [tuple(_same(e["params"].get(n)) for n in names) for e in entries if e["status"] == "TERMINATED"]
    unknown = {r.data.tags["trial_id"]: tuple(_same(r.data.params.get(n)) for n in names) for r in runs
               if r.data.tags.get("pgservice.kind") == "trial" and r.data.tags.get("trial_id") not in trial_ids | {None}}
    stale = {t for t, point in unknown.items() if point in trained}  # its set was trained again
    orphaned = set(unknown) - stale
    for run in runs:
        if run.data.tags.get("trial_id") in stale:
            client.set_tag(run.info.run_id, "pgservice.superseded", "a resumed sweep trained this set again")
            client.delete_run(run.info.run_id)
        elif run.data.tags.get("trial_id") in orphaned and ORPHAN_TAG not in run.data.tags:
            client.set_tag(run.info.run_id, ORPHAN_TAG, "a trial of a killed driver that the resumed sweep does not include")


def register_best(client, spec: SweepSpec, best: dict[str, Any]) -> dict[str, Any] | None:
    """Register the best trial's best repetition's actor as pgservice-<env>-<algo>."""
    import mlflow

    solved = [r for r in best["repetitions"] if r["status"] == "solved"] or best["repetitions"]
    if not solved:
        return None
    rep = max(solved, key=lambda r: r["validation_mean"] if r["validation_mean"] is not None else -1e18)
    run = client.get_run(rep["mlflow_run_id"])
    uri = run.data.tags.get("model_uri.actor")
    if not uri:
        return None
    env = spec.overrides.get("env") or space_env(spec)
    name = f"pgservice-{env}-{spec.algo}"
    mlflow.set_tracking_uri(spec.tracking_uri)
    version = mlflow.register_model(uri, name, tags={"sweep": spec.name, "trial_id": str(best["trial_id"]),
                                                     "repetition_run_id": rep["mlflow_run_id"]})
    client.set_tag(spec.sweep_run_id, "registered_model", f"{name}/{version.version}")
    return {"name": name, "version": str(version.version), "source": uri}


def space_env(spec: SweepSpec) -> str:
    return spec.space().fixed.get("env", "CartPole-v1")


def confirm_winner(spec: SweepSpec, space: SearchSpace, best: dict[str, Any], n: int, console) -> dict[str, Any]:
    """Retrain the winning set on n fresh seeds (after the search's) and log it beside its score."""
    from pgservice.engine.trainer import FanOutReporter, Trainer
    from pgservice.tracking.mlflow_runs import MlflowReporter
    from pgservice.tracking.writer import TrackingWriter

    overrides = {**spec.trial_overrides(), "repetitions": n, "seed": spec.seed + spec.repetitions}
    config = point_to_config(space, best["params"], overrides)
    writer = TrackingWriter(spec.tracking_uri, retry_seconds=spec.tracking_retry_seconds)
    tracker = MlflowReporter.start(writer, spec.experiment, config, parent=spec.sweep_run_id, run_name="confirm",
                                   tags={"pgservice.sweep": spec.sweep_run_id}, kind="confirm",
                                   rep_tags={"pgservice.sweep": spec.sweep_run_id}, log_models=spec.log_models)
    results = Trainer(config, FanOutReporter([tracker])).run()
    rows = [r.as_dict() for r in results]
    score, solved, mean_val = objective_of(rows)
    tracker.finish_set(rows, extra_metrics={"objective": score})
    runs = writer.close()
    from mlflow import MlflowClient

    MlflowClient(spec.tracking_uri).log_batch(spec.sweep_run_id, metrics=_metrics({
        "confirm_solved": solved, "confirm_repetitions": n,
        "confirm_mean_validation_return": mean_val, "confirm_objective": score,
        "search_best_objective": best["objective"],
    }))
    console.print(f"confirm: the winning set solved {solved}/{n} fresh seeds (mean validation {mean_val:.2f}); "
                  f"in the search it solved {best['solved']}/{spec.repetitions}")
    return {"seeds": config.seeds(), "solved": solved, "mean_validation_return": mean_val, "objective": score,
            "mlflow_run_id": runs.get("set"), "repetitions": rows}


def _metrics(values: dict[str, float]):
    from mlflow.entities import Metric

    ts = int(time.time() * 1000)
    return [Metric(k, float(v), ts, 0) for k, v in values.items() if v is not None and v == v]


def _log_sweep_results(client, spec: SweepSpec, entries: list[dict[str, Any]], summary: dict[str, Any]) -> None:
    import pandas as pd

    rows = []
    for rank, e in enumerate(entries, 1):
        rows.append({"rank": rank, "trial_id": e["trial_id"], **e["params"], "status": e["status"],
                     "solved": e["solved"], "repetitions": len(e["repetitions"]),
                     "mean_validation_return": e["mean_validation_return"], "objective": e["objective"],
                     "mlflow_run_id": e["mlflow_run_id"]})
    frame = pd.DataFrame(rows)
    client.log_text(spec.sweep_run_id, frame.to_csv(index=False), "sweep_results.csv")
    client.log_text(spec.sweep_run_id, json.dumps(json_safe(summary), indent=2, default=str), "sweep_results.json")
    done = [e for e in entries if e["status"] == "TERMINATED"]
    client.log_batch(spec.sweep_run_id, metrics=_metrics({
        "trials": len(entries), "trials_completed": len(done),
        "best_objective": done[0]["objective"] if done else None,
        "best_solved": done[0]["solved"] if done else None,
        "best_mean_validation_return": done[0]["mean_validation_return"] if done else None,
        "wall_seconds": summary["wall_seconds"],
    }))


def results_table(entries: list[dict[str, Any]], names: list[str]):
    from rich.table import Table

    short = {"update_every": "f", "depth": "n"}
    t = Table(title="sets by objective: validated repetitions, then mean validation return")
    errors = any(e.get("error") for e in entries)
    for col in ["#", "trial", *[short.get(n, n) for n in names], "solved", "mean val", "status",
                *(["error"] if errors else [])]:
        t.add_column(col)
    for i, e in enumerate(entries, 1):
        reps = e["repetitions"]
        mv = e["mean_validation_return"]
        t.add_row(str(i), str(e["trial_id"]).split("_")[-1], *[str(e["params"][n]) for n in names],
                  f"{e['solved']}/{len(reps)}" if reps else "-",
                  "-" if mv is None or mv != mv else f"{mv:.2f}", e["status"],
                  *([e.get("error") or ""] if errors else []))
    return t


def create_sweep_run(spec_fields: dict[str, Any], described: dict[str, Any], fixed: dict[str, Any]) -> str:
    """The sweep's parent run: search, space, seed, git SHA and command."""
    from mlflow import MlflowClient
    from mlflow.entities import Param

    from pgservice.tracking.mlflow_runs import ensure_experiment

    uri = spec_fields["tracking_uri"]
    client = MlflowClient(uri)
    exp_id = ensure_experiment(uri, spec_fields["experiment"])
    kind = spec_fields.get("kind", "sweep")
    run = client.create_run(exp_id, run_name=f"{kind}-{spec_fields['name']}", tags={
        "pgservice.kind": kind, "pgservice.command": spec_fields.get("command", ""), "git_sha": git_sha(),
        "sweep_name": spec_fields["name"],
    })
    params = {"search": spec_fields["search"], "seed": spec_fields["seed"], "algo": spec_fields["algo"],
              "num_samples": spec_fields["num_samples"], "repetitions": spec_fields["repetitions"],
              "space": json.dumps(described), "fixed": json.dumps(fixed),
              "overrides": json.dumps(spec_fields["overrides"]), "space_file": spec_fields["space_file"],
              "python": sys.version.split()[0]}
    client.log_batch(run.info.run_id, params=[Param(k, str(v)[:6000]) for k, v in params.items()])
    return run.info.run_id
