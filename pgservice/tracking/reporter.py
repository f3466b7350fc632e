"""The engine's Reporter written to MLflow: one run per set, one nested run per repetition.

Per repetition run: params (the config, the seed); every training episode (return, length,
update, sigma) in its Parquet series (tracking/curves.py: chunks while it trains, one file
once it ended); every 5th update (or fewer: schema.metrics_every, at most ~480 points a
series) `train_return_mean` (the mean return of the episodes since the previous point),
sigma, last-100 mean and losses (step = episodes trained); every validation's returns as
JSON and a histogram PNG of the returns of episodes that did not reach the time limit
(CartPole: the non-500 returns), the actor (and critic) as MLflow pytorch models, and tags
with status and reason (names: tracking/schema.py).

The reporter only builds ops (tracking/ops.py); a TrackingWriter process applies them. In
deferred mode (Tune trials) events are held until send() (at every reported episode mark:
the writer writes them while the trainer goes on) or commit() (send and wait, right before a
checkpoint). MLflow may then hold more than the last checkpoint: each send ends with the
`committed_update` tag, and a trial restored from the checkpoint replays the same events
into the same runs, skipping those up to that update, metric steps MLflow holds, and models
it holds: no duplicates, nothing lost. The series is the exception: it is written only at
commits (and when a repetition ends), and a restored trial cuts it back to its checkpoint
and writes the replayed episodes again. What the thinned means accumulate between points is
part of the trial's checkpoint (state_dict).
"""

from __future__ import annotations

import json
import os
import time
from typing import Any

import numpy as np

from pgservice.engine.config import REPORT_ENV, TrainConfig
from pgservice.engine.events import FinishEvent, UpdateEvent, ValidationEvent
from pgservice.engine.results import validated_summary
from pgservice.tracking.artifacts import has_softmax, mlp_tensors
from pgservice.tracking.curves import CHUNK_SECONDS
from pgservice.tracking.curves import FORMAT as CURVE_FORMAT
from pgservice.tracking.ops import (
    METRIC_BATCH,
    METRIC_OPS,
    AdoptRun,
    CreateRun,
    EndRun,
    LogCurve,
    LogDict,
    LogHistogram,
    LogMetrics,
    LogMetricsMany,
    LogModel,
    MetricPoint,
    NameRun,
    Op,
    PurgeRuns,
    SetTags,
    TruncateCurve,
    WarmUp,
    merge_metrics,
)
from pgservice.tracking.schema import Artifact, Kind, Metric, Tag, metrics_every
from pgservice.tracking.writer import TrackingWriter

SET = "set"  # the writer's key of the set's (or trial's) run; repetitions are rep<i>
# A Tune trial's held-back writes go to its writer at most this often between commits (the
# tracking server pays per request: a trial's marks come several times a second).
SEND_SECONDS = 10.0
# `pgservice train`: the repetitions' metric points go to the writer at most this often (and
# at 1000 points, and when a repetition ends), so the MLflow UI follows a long run.
FLUSH_SECONDS = 30.0
# Set to 1: also log every training episode's return as the metric `train_return` (step =
# episode index), as pgservice did before the Parquet series: ~150 us of tracking-server CPU
# a point. For comparing with runs of that time; off by default.
EPISODE_METRICS_ENV = "PGSERVICE_EPISODE_METRICS"


def _episode_metrics() -> bool:
    return os.environ.get(EPISODE_METRICS_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def config_params(config: TrainConfig) -> dict[str, str]:
    data = config.model_dump(mode="json")
    data["variant"] = config.variant
    return {k: json.dumps(v) if isinstance(v, (list, dict)) else str(v) for k, v in data.items()}


def now_ms() -> int:
    return int(time.time() * 1000)


class MlflowReporter:
    """Reporter for one set's run tree; the runs are keys "set" and "rep<i>" in the writer."""

    def __init__(self, writer: TrackingWriter, config: TrainConfig, log_models: bool = True,
                 deferred: bool = False) -> None:
        self.writer = writer
        self.config = config
        self.log_models = log_models
        self.deferred = deferred
        self.keys = [f"rep{i}" for i in range(config.repetitions)]
        self.pending: dict[str, list[MetricPoint]] = {k: [] for k in self.keys}
        self.queued: list[Op] = []
        self.open = set(self.keys)
        self.seconds = 0.0  # time the trainer's process spent in this reporter
        # A restored trial replays updates that MLflow may already hold (committed after the
        # checkpoint it restored from): events up to this update are not sent again.
        self.skip_until_update = 0
        self.current_update = 0
        # What the adopted runs already hold (read back by resume()): per key the latest step
        # of each metric, and the pgservice./model_uri. tags. A commit cut short by a failure
        # leaves a prefix of its metrics in MLflow; the replay sends the rest.
        self.logged_steps: dict[str, dict[str, int]] = {}
        self.logged_tags: dict[str, dict[str, str]] = {}
        self.every = metrics_every(config.budget, config.update_every)
        self.episode_metrics = _episode_metrics()
        # Per repetition: the episodes not yet in its series (from curve_start on), and the sum
        # and count of the returns since its last train_return_mean point.
        self.curve: dict[str, dict[str, list]] = {k: _no_rows() for k in self.keys}
        self.curve_start: dict[str, int] = {k: 0 for k in self.keys}
        self.since: dict[str, list[float]] = {k: [0.0, 0] for k in self.keys}
        self.last_chunk = time.monotonic()
        self.last_send = float("-inf")
        self.last_flush = time.monotonic()
        self.committed_chunks = 0  # curve chunks the last commit wrote

    # -- opening the run tree ---------------------------------------------------------------
    @classmethod
    def start(cls, writer: TrackingWriter, experiment: str, config: TrainConfig, *, parent: str | None = None,
              run_name: str | None = None, tags: dict[str, str] | None = None, log_models: bool = True,
              deferred: bool = False, run_kind: str = Kind.SET, rep_tags: dict[str, str] | None = None,
              replace: dict[str, str] | None = None) -> MlflowReporter:
        """Create the set's run (child of `parent`, a run id) and one nested run per repetition.

        `replace`: tags of runs an earlier attempt left (a trial restarting without a
        checkpoint); those runs are deleted first.
        """
        rep = cls(writer, config, log_models, deferred)
        if replace:
            writer.send(PurgeRuns(experiment, replace))
        params = config_params(config)
        name = run_name or config.label()
        seeds = config.seeds()
        described = (f"{config.label()} on {config.env}: {len(seeds)} repetitions (seeds {seeds[0]}..{seeds[-1]}), "
                     f"budget {config.budget} trajectories each; the repetitions are nested below")
        writer.send(CreateRun(SET, experiment, parent, name,
                              {Tag.KIND: run_kind, Tag.DESCRIPTION: described, **(tags or {})}, params))
        for i, seed in enumerate(seeds):
            writer.send(CreateRun(f"rep{i}", experiment, SET, f"{name}, rep {i} (seed {seed})",
                                  {Tag.KIND: Kind.REPETITION, Tag.REPETITION: str(i), Tag.CURVE_FORMAT: CURVE_FORMAT,
                                   Tag.DESCRIPTION: f"repetition {i} (seed {seed}) of {config.label()}",
                                   **(rep_tags or {})},
                                  params | {"repetition_seed": str(seed), "repetition": str(i)}))
        return rep

    @classmethod
    def adopt(cls, writer: TrackingWriter, config: TrainConfig, runs: dict[str, str], finished: set[int],
              log_models: bool = True, deferred: bool = False) -> MlflowReporter:
        """Continue in existing runs (a restored trial); finished repetitions stay as they are.

        Call resume() next, before the first event."""
        rep = cls(writer, config, log_models, deferred)
        writer.send(AdoptRun(SET, runs[SET]))
        for i, key in enumerate(rep.keys):
            if i in finished:
                rep.open.discard(key)
                writer.send(NameRun(key, runs[key]))
            else:
                writer.send(AdoptRun(key, runs[key]))
        return rep

    def warm_up(self, architectures: list | None = None) -> None:
        """Once per writer, after the runs are opened: the writer loads what models and
        figures need while it is idle, so the first costs no more than the next (WarmUp);
        architectures: (layer sizes, softmax) of the models it will log."""
        if not getattr(self.writer, "warmed_up", False):
            self.writer.send(WarmUp(models=self.log_models, architectures=architectures))
            self.writer.warmed_up = True

    def resume(self, update: int, episodes: dict[int, int] | None = None) -> None:
        """After adopt(): read back what the runs hold, so that replayed events up to the
        last committed update, and metric steps MLflow holds, are not sent again; the open
        repetitions' series cut back to `episodes` (repetition index -> episodes trained at
        the checkpoint), from where the replay writes them again."""
        for i, n in (episodes or {}).items():
            key = self.keys[i]
            if key in self.open:
                self.writer.send(TruncateCurve(key, int(n)))
                self.curve_start[key] = int(n)
        self.writer.barrier()
        self.skip_until_update = int(self.writer.adopted_tags.get(SET, {}).get(Tag.COMMITTED_UPDATE, "0"))
        self.logged_steps = dict(self.writer.latest_steps)
        self.logged_tags = dict(self.writer.adopted_tags)
        self.current_update = update

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint must hold for the thinned means to continue as uninterrupted."""
        return {"since": {k: list(v) for k, v in self.since.items()}}

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        for key, (total, count) in (state or {}).get("since", {}).items():
            if key in self.since:
                self.since[key] = [float(total), int(count)]

    # -- Reporter ---------------------------------------------------------------------------
    def on_update(self, event: UpdateEvent) -> None:
        self.current_update = event.update
        started = time.perf_counter()
        # The series and the means' sums follow every event, replayed ones too (the series was
        # cut back to the checkpoint; the sums are the checkpoint's).
        due = event.update % self.every == 0
        points: list[tuple[str, float, int]] = []
        for j, i in enumerate(event.rows):
            key = self.keys[i]
            rets = event.returns[j]
            rows = self.curve[key]
            rows["returns"] += rets
            rows["lengths"] += event.lengths[j]
            rows["updates"] += [event.update] * len(rets)
            rows["sigmas"] += [event.played_sigma[j]] * len(rets)
            since = self.since[key]
            since[0] += float(sum(rets))
            since[1] += len(rets)
            if due and since[1]:
                points.append((key, since[0] / since[1], event.first_episode[j] + len(rets)))
                self.since[key] = [0.0, 0]
        if not self.deferred and time.monotonic() - self.last_chunk >= CHUNK_SECONDS:
            self._write_curves()
        if event.update <= self.skip_until_update:
            self.seconds += time.perf_counter() - started
            return
        ts = now_ms()
        means = {key: (value, step) for key, value, step in points}
        for j, i in enumerate(event.rows):
            key = self.keys[i]
            out = self.pending[key]
            if self.episode_metrics:
                first = event.first_episode[j]
                out.extend((Metric.TRAIN_RETURN, float(r), ts, first + k) for k, r in enumerate(event.returns[j]))
            if not due:
                if len(out) >= METRIC_BATCH:
                    self._flush(key)
                continue
            step = event.first_episode[j] + len(event.returns[j])
            if key in means:
                out.append((Metric.TRAIN_RETURN_MEAN, means[key][0], ts, means[key][1]))
            out.append((Metric.SIGMA, event.sigma[j], ts, step))
            for name, value in (
                (Metric.TRAIN_RETURN_LAST100, event.recent_mean[j]),
                (Metric.ACTOR_LOSS, event.actor_loss[j]),
                (Metric.CRITIC_LOSS, None if event.critic_loss is None else event.critic_loss[j]),
            ):
                if value is not None and np.isfinite(value):
                    out.append((name, float(value), ts, step))
            if len(out) >= METRIC_BATCH:
                self._flush(key)
        if not self.deferred and time.monotonic() - self.last_flush >= FLUSH_SECONDS:
            self.last_flush = time.monotonic()
            for key in self.keys:  # consecutive: the writer merges them into one write a run
                self._flush(key)
        self.seconds += time.perf_counter() - started

    def on_validation(self, event: ValidationEvent) -> None:
        if self.current_update <= self.skip_until_update:
            return
        started = time.perf_counter()
        key = self.keys[event.index]
        ts = now_ms()
        self.pending[key] += [
            (Metric.VALIDATION_MEAN, event.mean, ts, event.attempt),
            (Metric.VALIDATION_TRAIN_EPISODES, float(event.train_episodes), ts, event.attempt),
        ]  # (they go with the repetition's next metric write)
        data = {
            "attempt": event.attempt,
            "mean": event.mean,
            "passed": event.passed,
            "train_episodes": event.train_episodes,
            "returns": event.returns.tolist(),
            "truncated": event.truncated.astype(bool).tolist(),
        }
        self._emit(LogDict(key, data, Artifact.validation(event.attempt)))
        self._emit(LogHistogram(key, np.asarray(event.returns), np.asarray(event.truncated, dtype=bool),
                                f"attempt {event.attempt}", Artifact.validation_histogram(event.attempt),
                                None if self.config.env == REPORT_ENV else float(self.config.validation_threshold)))
        self.seconds += time.perf_counter() - started

    def on_finish(self, event: FinishEvent) -> None:
        key = self.keys[event.result.index]
        # The whole series as one file (it was cut back to the checkpoint, so also when MLflow
        # holds the rest of this finish already).
        self._write_curve(key, final=True)
        if self.current_update <= self.skip_until_update:
            # MLflow holds this finish already; adopt() had marked the run RUNNING again.
            self._emit(EndRun(key, "FINISHED"))
            self.open.discard(key)
            return
        started = time.perf_counter()
        result = event.result
        ts = now_ms()
        metrics = []
        total, count = self.since[key]
        if count:  # the episodes since the last point
            metrics.append((Metric.TRAIN_RETURN_MEAN, total / count, ts, result.train_episodes))
            self.since[key] = [0.0, 0]
        metrics += [
            (Metric.TRAIN_EPISODES, float(result.train_episodes), ts, 0),
            (Metric.VALIDATION_ATTEMPTS, float(len(result.validations)), ts, 0),
            (Metric.SOLVED, 1.0 if result.status == "solved" else 0.0, ts, 0),
            (Metric.WALL_SECONDS, result.wall_seconds, ts, 0),
        ]
        if result.criterion_episodes is not None:
            metrics.append((Metric.CRITERION_EPISODES, float(result.criterion_episodes), ts, 0))
        if result.validations:
            metrics.append((Metric.VALIDATION_BEST, max(result.validations), ts, 0))
            metrics.append((Metric.VALIDATION_LAST, result.validations[-1], ts, 0))
        if self.log_models:
            held = self.logged_tags.get(key, {})
            # The logged models' own metrics: how the repetition ended.
            own = {m[0]: m[1] for m in metrics if m[0] not in (Metric.WALL_SECONDS, Metric.TRAIN_RETURN_MEAN)}
            if Tag.model_uri("actor") not in held:
                # probabilities for Discrete actions, the raw (unclipped) mean for Box actions
                self._emit(LogModel(key, "actor", mlp_tensors(event.actor), has_softmax(event.actor), own))
            if event.critic is not None and Tag.model_uri("critic") not in held:
                self._emit(LogModel(key, "critic", mlp_tensors(event.critic), False, own))
        # The series' points not sent yet, the end's metrics and status tags: one request
        # (the models' URIs and metrics go with it: RunStore.defer).
        self._emit(LogMetrics(key, self.pending[key] + metrics,
                              {Tag.STATUS: result.status, Tag.REASON: result.reason or ""}))
        self.pending[key] = []
        self._emit(EndRun(key, "FINISHED"))
        self.open.discard(key)
        self.seconds += time.perf_counter() - started

    # -- writes of the caller's own -----------------------------------------------------------
    def set_tags(self, key: str, tags: dict[str, str]) -> None:
        self._emit(SetTags(key, tags))

    def log_metrics(self, key: str, metrics: list[MetricPoint]) -> None:
        self._emit(LogMetrics(key, list(metrics)))

    # -- committing and ending ---------------------------------------------------------------
    def commit(self, timeout: float | None = None) -> dict[str, str]:
        """Write the open repetitions' new episodes into their series, send everything held
        back and wait (at most timeout s, else the writer's own limit) until it is written;
        the key -> run id map."""
        self.committed_chunks = self._write_curves()
        self.send(force=True)
        return self.writer.barrier(timeout)

    def close_curves(self) -> None:
        """The open repetitions' series each as one file (a trial Tune stops)."""
        for key in sorted(self.open):
            self._write_curve(key, final=True)

    def send(self, force: bool = False) -> None:
        """Send everything held back, without waiting: the writer writes it while the trainer
        goes on (MLflow may then hold more than the last checkpoint: a restored trial skips it).
        Unless forced, at most every SEND_SECONDS (what waits goes with a later send or commit)."""
        if not force and time.monotonic() - self.last_send < SEND_SECONDS:
            return
        self.last_send = time.monotonic()
        for key in self.keys:
            self._flush(key)
        if self.deferred:
            # Never backwards: a restored trial replaying updates MLflow already holds.
            committed = max(self.current_update, self.skip_until_update)
            self.queued.append(SetTags(SET, {Tag.COMMITTED_UPDATE: str(committed)}))
        out = []
        for op in self.queued:
            if isinstance(op, LogMetrics) and op.key in self.logged_steps:
                op = LogMetrics(op.key, self._not_logged(op.key, op.metrics), op.tags)
                if not op.metrics and not op.tags:
                    continue
            out.append(op)
        for op in _committed_with_metrics(merge_metrics(out)):  # consecutive metrics (all repetitions') in one write
            self.writer.send(op)
        self.queued.clear()

    def finish_set(self, results: list[dict[str, Any]] | None, status: str = "FINISHED",
                   extra_metrics: dict[str, float] | None = None, tags: dict[str, str] | None = None) -> None:
        """End still-open repetition runs with status and the set's run with summary metrics."""
        for key in sorted(self.open):
            self._flush(key)
            self._write_curve(key, final=True)
            self._emit(EndRun(key, status))
        self.open.clear()
        ts = now_ms()
        metrics = [(k, float(v), ts, 0) for k, v in (extra_metrics or {}).items()]
        if results:
            solved, mean_validation = validated_summary(results)
            metrics += [(Metric.SOLVED_COUNT, float(solved), ts, 0), (Metric.REPETITIONS, float(len(results)), ts, 0)]
            if solved:
                metrics.append((Metric.MEAN_VALIDATION_RETURN, mean_validation, ts, 0))
        if metrics:
            self._emit(LogMetrics(SET, metrics))
        if tags:
            self._emit(SetTags(SET, tags))
        self._emit(EndRun(SET, status))

    def abandon(self, status: str) -> None:
        """End the open runs with status (FAILED, KILLED), dropping what was not committed."""
        self.queued.clear()
        for key in sorted(self.open):
            self.writer.send(EndRun(key, status))
        self.writer.send(EndRun(SET, status))
        self.writer.barrier(timeout=60)

    @staticmethod
    def end_runs(writer: TrackingWriter, runs: dict[str, str], status: str) -> None:
        """End runs known only by id (an attempt that failed before its reporter existed)."""
        keys = sorted(k for k in runs if k != SET)
        for key in keys:
            writer.send(NameRun(key, runs[key]))
        if SET in runs:
            writer.send(NameRun(SET, runs[SET]))
        for key in keys:
            writer.send(EndRun(key, status))
        writer.send(EndRun(SET, status))
        writer.barrier(timeout=60)

    def _write_curves(self) -> int:
        """The open repetitions' new episodes, a chunk each; how many chunks."""
        written = sum(self._write_curve(key, final=False) for key in self.keys if key in self.open)
        self.last_chunk = time.monotonic()
        return written

    def _write_curve(self, key: str, final: bool) -> bool:
        """The episodes not yet in key's series as a chunk (final: the whole series as one file)."""
        rows = self.curve[key]
        if not rows["returns"] and not final:
            return False
        self._emit(LogCurve(key, self.curve_start[key], rows, final))
        self.curve_start[key] += len(rows["returns"])
        self.curve[key] = _no_rows()
        return True

    def _not_logged(self, key: str, metrics: list[MetricPoint]) -> list[MetricPoint]:
        """The metrics past the latest step MLflow holds for their name (steps only grow)."""
        latest = self.logged_steps[key]
        return [m for m in metrics if m[3] > latest.get(m[0], -1)]

    def _flush(self, key: str) -> None:
        out = self.pending[key]
        if out:
            self._emit(LogMetrics(key, list(out)))
            out.clear()

    def _emit(self, op: Op) -> None:
        if self.deferred:
            self.queued.append(op)
        else:
            self.writer.send(op)


def _committed_with_metrics(ops: list[Op]) -> list[Op]:
    """ops, where a send ends with metrics and then the set's committed-update tag: the tag
    written with the set's own points, as the last part of that write (after every other
    run's points: it still claims only what is written), one request fewer a send."""
    if len(ops) < 2 or not isinstance(ops[-1], SetTags) or ops[-1].key != SET or not isinstance(ops[-2], METRIC_OPS):
        return ops
    mine = [p for p in ops[-2].parts if p.key == SET]
    if len(mine) > 1:
        return ops
    others = [p for p in ops[-2].parts if p.key != SET]
    tags = {**(mine[0].tags or {} if mine else {}), **ops[-1].tags}
    last = LogMetrics(SET, list(mine[0].metrics) if mine else [], tags)
    return ops[:-2] + [LogMetricsMany(others + [last]) if others else last]


def _no_rows() -> dict[str, list]:
    return {"returns": [], "lengths": [], "updates": [], "sigmas": []}
