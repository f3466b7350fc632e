"""A tracking writer process: every MLflow call of a run tree, off the trainer's process.

MLflow's client is slow for the trainer (importing it costs ~4.7 s here, and the sqlite
store spends ~0.1 ms of Python per metric, holding the GIL), so the trainer only puts small
messages on a queue and a separate process makes the calls, on another core.

Runs are named by keys ("set", "rep0", ...) that the trainer chooses; the writer creates
them and keeps the key -> run id map, which `barrier()` and `close()` return. A barrier
waits until everything sent before it is written (used before a checkpoint). The writer
exits by itself when the process that started it dies.

Outages: a write that fails for a transient reason (connection refused or reset, timeout,
HTTP 429/5xx, a locked sqlite database) is retried with backoff, in order, for up to
`retry_seconds` (default 300, PGSERVICE_TRACKING_RETRY_SECONDS); everything sent meanwhile
waits in the queue, so an MLflow server that restarts within the window loses nothing.
Retried writes are idempotent: metrics are re-sent with their original timestamps (MLflow
drops exact duplicates), tags and artifacts overwrite, and a run is created once (a token
tag is looked up before creating it again, and a run created on a retry looks again when it
ends and deletes a late-committed twin, tag `pgservice.duplicate_of`). A write that fails
for good (permanent error, or the window passed) makes the writer *failed*: it writes
nothing more (later writes would leave gaps), barrier() and close() raise TrackingError
naming the first failure, and only `end` (marking runs FAILED/KILLED) is still tried, once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import sys
import time
import traceback
import uuid
from typing import Any

from pgservice.engine.config import one_line

METRIC_BATCH = 1000  # MLflow's log_batch limit on metrics per call
PARENT_TAG = "mlflow.parentRunId"
TOKEN_TAG = "pgservice.create_token"
DUPLICATE_TAG = "pgservice.duplicate_of"  # on a second run a lost creation request left behind
RETRY_SECONDS = 300.0


def default_retry_seconds() -> float:
    value = os.environ.get("PGSERVICE_TRACKING_RETRY_SECONDS")
    return float(value) if value else RETRY_SECONDS


class TrackingError(RuntimeError):
    """The writer could not write something; the message names the first failure."""


class TrackingWriter:
    def __init__(self, tracking_uri: str, retry_seconds: float | None = None) -> None:
        ctx = mp.get_context("spawn")
        self.tracking_uri = tracking_uri
        self.retry_seconds = default_retry_seconds() if retry_seconds is None else float(retry_seconds)
        self._inbox = ctx.Queue()
        self._outbox = ctx.Queue()
        self._process = ctx.Process(
            target=_writer_main, args=(tracking_uri, self._inbox, self._outbox, os.getpid(), self.retry_seconds),
            daemon=True, name="pgservice-tracking-writer",
        )
        self._process.start()
        self._barriers = 0
        self.closed = False
        self.failed = False  # a write failed for good: this writer writes nothing more
        self.info: dict[str, dict[str, str]] = {}  # per key: the pgservice./model_uri. tags adopt read
        self.latest: dict[str, dict[str, int]] = {}  # per adopted key: metric -> latest step logged
        # Seconds writes spent waiting for the tracking server before they went through.
        self.stats: dict[str, float] = {"outage_seconds": 0.0}

    @property
    def usable(self) -> bool:
        return not (self.closed or self.failed) and self._process.is_alive()

    def send(self, *op: Any) -> None:
        self._inbox.put(op)

    def barrier(self, timeout: float | None = None) -> dict[str, str]:
        """Wait until everything sent so far is written; return the key -> run id map."""
        self._barriers += 1
        token = self._barriers
        self.send("barrier", token)
        while True:
            try:
                kind, got, runs, errors = self._receive(self._timeout(timeout))
            except TrackingError:
                self.failed = True
                self._inbox.cancel_join_thread()
                raise
            if kind == "barrier" and got[0] == token:
                self.info, self.latest, self.stats = got[1], got[2], got[3]
                if errors:
                    self.failed = True
                    raise TrackingError(errors[0])
                return runs

    def close(self, timeout: float | None = None) -> dict[str, str]:
        """Write everything still queued, stop the writer, return the key -> run id map."""
        if self.closed:
            return {}
        self.closed = True
        self.send("stop", None)
        try:
            while True:
                kind, _, runs, errors = self._receive(self._timeout(timeout))
                if kind == "stopped":
                    break
        finally:
            self._process.join(timeout=30)
            if self._process.is_alive():
                self._inbox.cancel_join_thread()
                self._process.kill()
        if errors:
            self.failed = True
            raise TrackingError(errors[0])
        return runs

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

    def _receive(self, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self._outbox.get(timeout=1.0)
            except queue.Empty:
                if not self._process.is_alive():
                    raise TrackingError(f"tracking writer died (exit code {self._process.exitcode})") from None
                if time.monotonic() > deadline:
                    raise TrackingError(f"tracking writer did not answer within {timeout:.0f} s") from None


# -- the writer process -------------------------------------------------------------------


def _writer_main(tracking_uri: str, inbox, outbox, parent_pid: int, retry_seconds: float) -> None:
    profile_to = os.environ.get("PGSERVICE_WRITER_PROFILE")
    if profile_to:  # a cProfile of the writer, for benchmarks/RESULTS.md
        import cProfile

        cProfile.runctx("_writer_loop(tracking_uri, inbox, outbox, parent_pid, retry_seconds)", globals(), locals(),
                        profile_to)
    else:
        _writer_loop(tracking_uri, inbox, outbox, parent_pid, retry_seconds)


def _writer_loop(tracking_uri: str, inbox, outbox, parent_pid: int, retry_seconds: float) -> None:
    import logging

    logging.getLogger("mlflow").setLevel(logging.WARNING)
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    # pgservice retries (below, with its own window); MLflow's client would otherwise retry
    # each HTTP call for ~4 minutes by itself, and wait 120 s on a server that hangs.
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "30")
    handler = _Handler(tracking_uri, retry_seconds, parent_pid)
    while True:
        try:
            op = inbox.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent_pid:
                return  # the trainer is gone: nothing more will come
            continue
        kind = op[0]
        if kind == "stop":
            outbox.put(("stopped", None, dict(handler.runs), list(handler.errors)))
            return
        if kind == "barrier":
            stats = {"outage_seconds": handler.outage_seconds}
            outbox.put(("barrier", (op[1], dict(handler.info), dict(handler.latest), stats), dict(handler.runs),
                        list(handler.errors)))
            continue
        handler.apply(kind, op[1:])


# MLflow error codes of a server that is down, restarting or overloaded (a connection error
# arrives as INTERNAL_ERROR from MLflow's HTTP client); anything else is permanent.
TRANSIENT_CODES = frozenset({"INTERNAL_ERROR", "TEMPORARILY_UNAVAILABLE", "REQUEST_LIMIT_EXCEEDED",
                             "DEADLINE_EXCEEDED", "ABORTED", "RESOURCE_EXHAUSTED"})


def transient(err: BaseException) -> bool:
    """Would the same write succeed later (server down or busy), as opposed to never?"""
    from mlflow.exceptions import MlflowException

    if isinstance(err, MlflowException):
        return err.error_code in TRANSIENT_CODES
    import requests
    import sqlalchemy.exc

    # Not every OSError: a local PermissionError or a missing directory will not heal.
    return isinstance(err, (ConnectionError, TimeoutError, requests.ConnectionError, requests.Timeout,
                            sqlalchemy.exc.OperationalError))


class _Handler:
    def __init__(self, tracking_uri: str, retry_seconds: float = RETRY_SECONDS, parent_pid: int | None = None) -> None:
        import logging

        from mlflow import MlflowClient

        self.log = logging.getLogger("pgservice.tracking")
        self.uri = tracking_uri
        self.retry_seconds = retry_seconds
        self.client = MlflowClient(tracking_uri)
        self.runs: dict[str, str] = {}
        self.info: dict[str, dict[str, str]] = {}
        self.latest: dict[str, dict[str, int]] = {}
        self.experiments: dict[str, str] = {}
        self.errors: list[str] = []
        self.retrying = False  # the current op was tried before (create looks for its token)
        self.recheck: dict[str, tuple[str, str]] = {}  # key -> (experiment id, token) created on a retry
        self.outage_seconds = 0.0  # time writes spent failing before they went through
        # One window per outage: it starts at the first failure and ends at the next success,
        # whichever op that is, so a server that flaps cannot stretch a commit without bound.
        self.outage_since: float | None = None
        self.parent_pid = parent_pid

    def apply(self, kind: str, args: tuple) -> None:
        """Make one write, retrying transient failures for up to retry_seconds."""
        if self.errors:
            if kind == "known":  # no request: naming a run so that `end` can reach it
                self.op_known(*args)
            if kind == "end":  # still try to mark runs ended, once, quietly
                try:
                    self.op_end(*args)
                except Exception:  # noqa: BLE001
                    pass
            return
        delay = 0.25
        self.retrying = False
        while True:
            if self.parent_pid is not None and os.getppid() != self.parent_pid:
                # The trainer died: a retried attempt may already write these runs from a
                # checkpoint; writing more from here could duplicate what it replays.
                os._exit(0)
            try:
                getattr(self, f"op_{kind}")(*args)
            except Exception as err:  # noqa: BLE001 - classified below, reported via barrier()
                self.log.debug(traceback.format_exc())
                now = time.monotonic()
                if not transient(err):
                    self.errors.append(f"tracking: {kind} failed: {type(err).__name__}: {one_line(err)}")
                    return
                if self.outage_since is None:
                    self.outage_since = now
                    print(f"pgservice tracking: {self.uri} failed ({one_line(err)[:120]}); retrying for up to "
                          f"{self.retry_seconds:.0f} s, later writes wait in order", file=sys.stderr, flush=True)
                if now - self.outage_since >= self.retry_seconds:
                    self.errors.append(
                        f"tracking: {kind} failed: the tracking server at {self.uri} did not take writes for "
                        f"{self.retry_seconds:.0f} s ({type(err).__name__}: {one_line(err)})")
                    return
                time.sleep(min(delay, max(0.0, self.outage_since + self.retry_seconds - now)))
                delay = min(delay * 2, 5.0)
                self.retrying = True
                continue
            if self.outage_since is not None:
                waited = time.monotonic() - self.outage_since
                self.outage_since = None
                self.outage_seconds += waited
                print(f"pgservice tracking: {self.uri} took writes again after {waited:.1f} s", file=sys.stderr,
                      flush=True)
            return

    def _experiment(self, name: str) -> str:
        if name not in self.experiments:
            from pgservice.tracking.mlflow_runs import ensure_experiment

            self.experiments[name] = ensure_experiment(self.uri, name)
        return self.experiments[name]

    def op_create(self, key: str, experiment: str, parent: str | None, run_name: str,
                  tags: dict[str, str], params: dict[str, str]) -> None:
        from mlflow.entities import Param

        token = tags.setdefault(TOKEN_TAG, uuid.uuid4().hex)  # kept in the op's args across retries
        tags = dict(tags)
        if parent is not None:
            tags[PARENT_TAG] = self.runs.get(parent, parent)
        exp_id = self._experiment(experiment)
        run = None
        if self.retrying:  # an earlier attempt may have created the run before failing
            found = self.client.search_runs([exp_id], filter_string=f"tags.`{TOKEN_TAG}` = '{token}'", max_results=1)
            run = found[0] if found else None
        if run is None:
            run = self.client.create_run(exp_id, run_name=run_name, tags=tags)
        if self.retrying:
            # A lost attempt may still be committed after the lookup above: look again when
            # the run ends and delete any second run carrying the token.
            self.recheck[key] = (exp_id, token)
        self.runs[key] = run.info.run_id
        items = [Param(k, v) for k, v in params.items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(run.info.run_id, params=items[i : i + 100])

    def op_adopt(self, key: str, run_id: str) -> None:
        """Continue in an existing run (a resumed trial): mark it RUNNING again."""
        self.runs[key] = run_id
        run = self.client.get_run(run_id)
        self.info[key] = {k: v for k, v in run.data.tags.items() if k.startswith(("pgservice.", "model_uri."))}
        # The latest step of every metric: a restored trial does not send those steps again.
        self.latest[key] = {m.key: int(m.step) for m in run.data._metric_objs}
        self.client.update_run(run_id, status="RUNNING")

    def op_purge(self, experiment: str, tags: dict[str, str]) -> None:
        """Delete the runs carrying all these tags (a trial restarting from scratch replaces them)."""
        query = " and ".join(f"tags.`{k}` = '{v}'" for k, v in tags.items())
        for run in self.client.search_runs([self._experiment(experiment)], filter_string=query, max_results=10000):
            self.client.delete_run(run.info.run_id)

    def op_known(self, key: str, run_id: str) -> None:
        """Name an existing run that stays as it is (a finished repetition of a restored trial)."""
        self.runs[key] = run_id

    def op_metrics(self, key: str, metrics: list[tuple[str, float, int, int]]) -> None:
        from mlflow.entities import Metric

        run_id = self.runs[key]
        items = [Metric(k, v, ts, step) for k, v, ts, step in metrics]
        for i in range(0, len(items), METRIC_BATCH):
            self.client.log_batch(run_id, metrics=items[i : i + METRIC_BATCH])

    def op_tags(self, key: str, tags: dict[str, str]) -> None:
        from mlflow.entities import RunTag

        self.client.log_batch(self.runs[key], tags=[RunTag(k, v) for k, v in tags.items()])

    def op_dict(self, key: str, data: dict, path: str) -> None:
        self.client.log_dict(self.runs[key], data, path)

    def op_text(self, key: str, text: str, path: str) -> None:
        self.client.log_text(self.runs[key], text, path)

    def op_hist(self, key: str, returns, truncated, title: str, path: str) -> None:
        import matplotlib.pyplot as plt

        from pgservice.tracking.mlflow_runs import non_limit_histogram

        fig = non_limit_histogram(returns, truncated, title)
        try:
            self.client.log_figure(self.runs[key], fig, path)
        finally:
            plt.close(fig)

    def op_model(self, key: str, name: str, tensors, softmax: bool) -> None:
        from pgservice.tracking.mlflow_runs import log_torch_model

        uri = log_torch_model(self.uri, self.runs[key], name, tensors, softmax)
        self.op_tags(key, {f"model_uri.{name}": uri})

    def op_end(self, key: str, status: str) -> None:
        if key in self.runs:
            self.client.set_terminated(self.runs[key], status)
            if key in self.recheck:
                self._drop_duplicates(key, *self.recheck[key])

    def _drop_duplicates(self, key: str, exp_id: str, token: str) -> None:
        """Delete (soft) the runs with this key's creation token other than the one in use.

        Such a run is a creation request that timed out on the client but was committed by
        the server after the retry had looked for it: empty, never written to by pgservice.
        """
        ours = self.runs[key]
        try:
            for run in self.client.search_runs([exp_id], filter_string=f"tags.`{TOKEN_TAG}` = '{token}'"):
                if run.info.run_id != ours:
                    self.client.set_tag(run.info.run_id, DUPLICATE_TAG, ours)
                    self.client.set_terminated(run.info.run_id, "KILLED")
                    self.client.delete_run(run.info.run_id)
        except Exception as err:  # noqa: BLE001
            if transient(err):
                raise  # apply() retries the whole op_end; set_terminated is idempotent
            # A cleanup, not a write the run needs: a permanent failure must not fail the trial.
            print(f"pgservice tracking: could not look for a duplicate of run {ours}: {one_line(err)}",
                  file=sys.stderr, flush=True)
        del self.recheck[key]
