"""The engine's events as tracking ops: what one repetition's run holds (MlflowReporter's part).

Per repetition run: params (the config, the seed); every training episode (return, length,
update, sigma) in its Parquet series (tracking/curves.py: chunks while it trains, one file
once it ended); every 5th update (or fewer: schema.metrics_every, at most ~480 points a
series) `train_return_mean` (the mean return of the episodes since the previous point),
sigma, last-100 mean and losses (step = episodes trained); every validation's returns as
JSON and a histogram PNG of the returns of episodes that did not reach the time limit
(CartPole: the non-500 returns), the actor (and critic) as MLflow pytorch models, and tags
with status and reason (names: tracking/schema.py).

`ReporterEvents` holds the engine's Reporter methods and the series' chunks; its state (keys,
pending points, the series' rows, the thinned means' sums, what a restored trial skips) and
how an op is sent (`_emit`, `_flush`) are MlflowReporter's (tracking/reporter.py), which
opens the run tree, holds back and sends the writes, and ends the runs.
"""

from __future__ import annotations

import os
import time

import numpy as np

from pgservice.engine.config import REPORT_ENV
from pgservice.engine.events import FinishEvent, UpdateEvent, ValidationEvent
from pgservice.tracking.artifact_ops import LogCurve, LogDict, LogHistogram, LogModel
from pgservice.tracking.artifacts import has_softmax, mlp_tensors
from pgservice.tracking.curves import CHUNK_SECONDS
from pgservice.tracking.ops import EndRun, LogMetrics
from pgservice.tracking.run_store import METRIC_BATCH
from pgservice.tracking.schema import Artifact, Metric, Tag

# `pgservice train`: the repetitions' metric points go to the writer at most this often (and
# at 1000 points, and when a repetition ends), so the MLflow UI follows a long run.
FLUSH_SECONDS = 30.0
# Set to 1: also log every training episode's return as the metric `train_return` (step =
# episode index), as pgservice did before the Parquet series: ~150 us of tracking-server CPU
# a point. For comparing with runs of that time; off by default.
EPISODE_METRICS_ENV = "PGSERVICE_EPISODE_METRICS"


def episode_metrics() -> bool:
    return os.environ.get(EPISODE_METRICS_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def now_ms() -> int:
    return int(time.time() * 1000)


class ReporterEvents:
    """UpdateEvent, ValidationEvent and FinishEvent as ops, and the series written as chunks;
    mixed into MlflowReporter, whose state they read and extend."""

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

    # -- the series ------------------------------------------------------------------------
    def close_curves(self) -> None:
        """The open repetitions' series each as one file (a trial Tune stops)."""
        for key in sorted(self.open):
            self._write_curve(key, final=True)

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
        self.curve[key] = no_rows()
        return True


def no_rows() -> dict[str, list]:
    return {"returns": [], "lengths": [], "updates": [], "sigmas": []}
