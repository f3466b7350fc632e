"""A tracking writer process: every MLflow call of a run tree, off the trainer's process.

MLflow's client is slow for the trainer (importing it costs ~4.7 s here, and the sqlite
store spends ~0.1 ms of Python per metric, holding the GIL), so the trainer only puts small
ops (tracking/ops.py, tracking/artifact_ops.py) on a queue and a separate process applies
them to a RunStore (tracking/run_store.py), on another core, through outages (tracking/retry.py).

`barrier()` waits until everything sent before it is written (used before a checkpoint)
and returns the key -> run id map, as `close()` does; `ask()` puts a barrier in the queue
without waiting, and `answered()` reads its answer once the writer has got there (a trial
learns its run ids without waiting for the writer's start-up). The writer exits by itself when the
process that started it dies. A write that fails for good makes the writer *failed*: it
writes nothing more, barrier() and close() raise TrackingError naming the first failure,
and only EndRun (marking runs FAILED/KILLED) is still tried, once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from dataclasses import dataclass, field

from pgservice.tracking.ops import MERGE_POINTS, METRIC_OPS, Flush, Op, SetTags, merge_metrics
from pgservice.tracking.retry import RetryingApplier, default_retry_seconds
from pgservice.tracking.run_store import DEFER_SECONDS, RunStore
from pgservice.tracking.writer_instruments import Recorder, profiled


class TrackingError(RuntimeError):
    """The writer could not write something; the message names the first failure."""


@dataclass
class _Barrier:
    token: int
    flush: bool = True  # write what is deferred (RunStore.defer) before answering


@dataclass
class _Stop:
    pass


@dataclass
class WriterState:
    """What the writer process reports at a barrier or when it stops."""

    token: int | None
    runs: dict[str, str]
    errors: list[str]
    adopted_tags: dict[str, dict[str, str]] = field(default_factory=dict)
    latest_steps: dict[str, dict[str, int]] = field(default_factory=dict)
    outage_seconds: float = 0.0
    stopped: bool = False
    experiments: dict[str, str] = field(default_factory=dict)  # name -> id, of the runs created


class TrackingWriter:
    def __init__(self, tracking_uri: str, retry_seconds: float | None = None) -> None:
        ctx = mp.get_context("spawn")
        self.tracking_uri = tracking_uri
        self.retry_seconds = default_retry_seconds() if retry_seconds is None else float(retry_seconds)
        self._inbox = ctx.Queue()
        self._outbox = ctx.Queue()
        self._process = ctx.Process(
            target=_writer_loop, args=(tracking_uri, self._inbox, self._outbox, os.getpid(), self.retry_seconds),
            daemon=True, name="pgservice-tracking-writer",
        )
        self._process.start()
        self._barriers = 0
        self._answered = 0  # the latest barrier token the writer has answered
        self._runs: dict[str, str] = {}
        self.closed = False
        self.failed = False  # a write failed for good: this writer writes nothing more
        self.adopted_tags: dict[str, dict[str, str]] = {}  # per adopted key: its pgservice./model_uri. tags
        self.latest_steps: dict[str, dict[str, int]] = {}  # per adopted key: metric -> latest step logged
        self.outage_seconds = 0.0  # seconds writes spent waiting for the tracking server
        self.experiments: dict[str, str] = {}  # experiment name -> id, as of the last answer

    @property
    def usable(self) -> bool:
        return not (self.closed or self.failed) and self._process.is_alive()

    def send(self, op: Op) -> None:
        self._inbox.put(op)

    def barrier(self, timeout: float | None = None) -> dict[str, str]:
        """Wait until everything sent so far is written; return the key -> run id map."""
        self._barriers += 1
        token = self._barriers
        self._inbox.put(_Barrier(token))
        while True:
            try:
                state = self._receive(self._timeout(timeout))
            except TrackingError:
                self.failed = True
                self._inbox.cancel_join_thread()
                raise
            self._note(state)  # an answer to an earlier ask() as well
            if state.token == token:
                return state.runs

    def ask(self) -> int:
        """A barrier not waited for: its token, for answered()."""
        self._barriers += 1
        self._inbox.put(_Barrier(self._barriers, flush=False))
        return self._barriers

    def answered(self, token: int, wait: bool = False, timeout: float | None = None) -> dict[str, str] | None:
        """The key -> run id map once the writer has reached barrier `token` (or a later
        one); None before, unless `wait` (then as barrier() waits). A write that failed
        raises TrackingError."""
        while True:
            if self._answered >= token:
                return self._runs
            try:
                state = self._receive(self._timeout(timeout)) if wait else self._outbox.get_nowait()
            except queue.Empty:
                return None
            except TrackingError:
                self.failed = True
                self._inbox.cancel_join_thread()
                raise
            self._note(state)

    def _note(self, state: WriterState) -> None:
        self.experiments.update(state.experiments)
        if state.token is not None:
            self._answered = max(self._answered, state.token)
            self._runs = state.runs
            self.adopted_tags, self.latest_steps = state.adopted_tags, state.latest_steps
            self.outage_seconds = state.outage_seconds
        if state.errors:
            self.failed = True
            raise TrackingError(state.errors[0])

    def close(self, timeout: float | None = None) -> dict[str, str]:
        """Write everything still queued, stop the writer, return the key -> run id map."""
        if self.closed:
            return {}
        self.closed = True
        self._inbox.put(_Stop())
        stopped = False
        try:
            while True:
                state = self._receive(self._timeout(timeout))
                self.experiments.update(state.experiments)
                if state.stopped:
                    stopped = True
                    break
        finally:
            # Stopped, the writer has written everything and answered: its interpreter's
            # teardown is left to finish by itself (a daemon: ended at this process's exit if
            # it has not). Otherwise it is given 30 s, then killed.
            if not stopped:
                self._process.join(timeout=30)
                if self._process.is_alive():
                    self._inbox.cancel_join_thread()
                    self._process.kill()
        if state.errors:
            self.failed = True
            raise TrackingError(state.errors[0])
        return state.runs

    def kill(self) -> None:
        """Stop a failed writer without waiting for its queue."""
        self.closed = True
        # What is still in the pipe will never be read: do not let exit wait for it.
        self._inbox.cancel_join_thread()
        if self._process.is_alive():
            self._process.kill()
        self._process.join(timeout=10)

    def _timeout(self, timeout: float | None) -> float:
        # Long enough for one outage window plus the writes queued behind it.
        return timeout if timeout is not None else self.retry_seconds + 600.0

    def _receive(self, timeout: float) -> WriterState:
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self._outbox.get(timeout=1.0)
            except queue.Empty:
                if not self._process.is_alive():
                    raise TrackingError(f"tracking writer died (exit code {self._process.exitcode})") from None
                if time.monotonic() > deadline:
                    raise TrackingError(f"tracking writer did not answer within {timeout:.0f} s") from None


# The writer process's MLflow client settings (unless the environment sets them):
CLIENT_ENV = {
    "GIT_PYTHON_REFRESH": "quiet",
    # pgservice retries (tracking/retry.py, with its own window); MLflow's client would
    # otherwise retry each HTTP call for ~4 minutes by itself, and wait 120 s on a server that hangs.
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "30",
    # Ending a run would otherwise first read it back (one request a run) to print its URL.
    "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT": "true",
}

# A directory: each writer process writes its cProfile stats there when it ends
# (tracking/writer_instruments.py; benchmarks/profile_e2e.py writer); unset, nothing is profiled.
PROFILE_ENV = "PGSERVICE_WRITER_PROFILE"
# A directory: each writer process records every message it takes from its queue there, as
# pickled (seconds since the writer started, message) pairs in `writer-<pid>.pickle`, so a
# load test can replay a real trial's write stream without training (benchmarks/tracking_load.py).
RECORD_ENV = "PGSERVICE_WRITER_RECORD"


def _merge_waiting(first: Op, inbox, record=None) -> tuple[list[Op], object]:
    """first and the metric and tag writes already waiting behind it, as one metrics write
    (one transaction instead of one per run and mark, up to MERGE_POINTS points) followed by
    the tags, one write a run in the order of each run's last tag write (a later value of a
    tag replaces an earlier one); and the first other message read, to apply next.

    Only metrics move ahead of tags: a tag never claims that MLflow lacks a metric, and the
    one that claims it holds them (the committed update) then comes after all of them."""
    metrics, tags, held, points = [first], {}, None, first.points()
    while True:
        try:
            message = inbox.get_nowait()
        except queue.Empty:
            break
        if record is not None:
            record(message)
        if isinstance(message, SetTags):
            # In the order of each run's last tag write: the committed update, written with
            # the last of them, stays after every tag that came before it.
            tags[message.key] = {**tags.pop(message.key, {}), **message.tags}
            continue
        if not isinstance(message, METRIC_OPS) or points + message.points() > MERGE_POINTS:
            held = message
            break
        metrics.append(message)
        points += message.points()
    return merge_metrics(metrics) + [SetTags(key, values) for key, values in tags.items()], held


def _writer_loop(tracking_uri: str, inbox, outbox, parent_pid: int, retry_seconds: float) -> None:
    """The writer process: apply ops in order until _Stop, or until the trainer is gone."""
    profile_dir = os.environ.get(PROFILE_ENV)
    if not profile_dir:
        return _apply_loop(tracking_uri, inbox, outbox, parent_pid, retry_seconds)
    return profiled(profile_dir, _apply_loop, tracking_uri, inbox, outbox, parent_pid, retry_seconds)


def _apply_loop(tracking_uri: str, inbox, outbox, parent_pid: int, retry_seconds: float, tick=None) -> None:
    import logging

    logging.getLogger("mlflow").setLevel(logging.WARNING)
    for name, value in CLIENT_ENV.items():
        os.environ.setdefault(name, value)
    applier = RetryingApplier(RunStore(tracking_uri), retry_seconds, parent_pid)
    store = applier.store
    record = Recorder(os.environ[RECORD_ENV]) if os.environ.get(RECORD_ENV) else None
    held = None  # a message read ahead while merging metrics, applied next
    checked = time.monotonic()
    while True:
        if tick is not None:
            tick()
        if store.deferred and time.monotonic() - checked >= 5.0:  # deferred writes wait DEFER_SECONDS at most
            checked = time.monotonic()
            applier.apply(Flush(older_than=DEFER_SECONDS))
        if held is not None:
            message, held = held, None
        else:
            try:
                message = inbox.get(timeout=1.0)
            except queue.Empty:
                if os.getppid() != parent_pid:
                    return  # the trainer is gone: nothing more will come
                continue
            if record is not None:
                record(message)
        if isinstance(message, METRIC_OPS):
            merged, held = _merge_waiting(message, inbox, record)
            for op in merged:
                applier.apply(op)
            continue
        if (isinstance(message, _Stop) or (isinstance(message, _Barrier) and message.flush)) and store.deferred:
            applier.apply(Flush())  # what a barrier answers for is written, deferred writes too
        if isinstance(message, _Stop):
            outbox.put(WriterState(None, dict(store.runs), list(applier.errors), stopped=True,
                                   experiments=dict(store.experiments)))
            # The answer through the pipe, the process leaves the ordinary way; close() does
            # not wait for its teardown (MLflow, SQLAlchemy, torch: ~2 s), all being written.
            outbox.close()
            outbox.join_thread()
            return
        if isinstance(message, _Barrier):
            outbox.put(WriterState(message.token, dict(store.runs), list(applier.errors), dict(store.adopted_tags),
                                   dict(store.latest_steps), applier.outage_seconds,
                                   experiments=dict(store.experiments)))
            continue
        applier.apply(message)
