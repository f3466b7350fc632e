"""The engine's Reporter written to MLflow: one run per set, one nested run per repetition.

What a repetition's run holds, and how the engine's events become its writes, is in
tracking/reporter_events.py; this module opens the run tree (or adopts it, for a restored
trial), holds back and sends the writes, and ends the runs.

The reporter only builds ops (tracking/ops.py, tracking/artifact_ops.py); a TrackingWriter
process applies them. In deferred mode (Tune trials) events are held until send() (at every
reported episode mark: the writer writes them while the trainer goes on) or commit() (send
and wait, right before a checkpoint). MLflow may then hold more than the last checkpoint: each send ends with the
`committed_update` tag, and a trial restored from the checkpoint replays the same events
into the same runs, skipping those up to that update, metric steps MLflow holds, and models
it holds: no duplicates, nothing lost. The series is the exception: it is written only at
commits (and when a repetition ends), and a restored trial cuts it back to its checkpoint
and writes the replayed episodes again. What the thinned means accumulate between points is
part of the trial's checkpoint (state_dict).
"""

from __future__ import annotations

import json
import time
from typing import Any

from pgservice.engine.config import TrainConfig
from pgservice.engine.results import validated_summary
from pgservice.tracking.artifact_ops import TruncateCurve, WarmUp
from pgservice.tracking.curves import FORMAT as CURVE_FORMAT
from pgservice.tracking.ops import (
    METRIC_OPS,
    AdoptRun,
    CreateRun,
    EndRun,
    LogMetrics,
    LogMetricsMany,
    NameRun,
    Op,
    PurgeRuns,
    SetTags,
    merge_metrics,
)
from pgservice.tracking.reporter_events import ReporterEvents, episode_metrics, no_rows, now_ms
from pgservice.tracking.schema import Kind, Metric, MetricPoint, Tag, metrics_every
from pgservice.tracking.writer import TrackingWriter

SET = "set"  # the writer's key of the set's (or trial's) run; repetitions are rep<i>
# A Tune trial's held-back writes go to its writer at most this often between commits (the
# tracking server pays per request: a trial's marks come several times a second).
SEND_SECONDS = 10.0


def config_params(config: TrainConfig) -> dict[str, str]:
    data = config.model_dump(mode="json")
    data["variant"] = config.variant
    return {k: json.dumps(v) if isinstance(v, (list, dict)) else str(v) for k, v in data.items()}


class MlflowReporter(ReporterEvents):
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
        self.episode_metrics = episode_metrics()
        # Per repetition: the episodes not yet in its series (from curve_start on), and the sum
        # and count of the returns since its last train_return_mean point.
        self.curve: dict[str, dict[str, list]] = {k: no_rows() for k in self.keys}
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
