"""A tracking writer process: every MLflow call of a run tree, off the trainer's process.

MLflow's client is slow for the trainer (importing it costs ~4.7 s here, and the sqlite
store spends ~0.1 ms of Python per metric, holding the GIL), so the trainer only puts small
messages on a queue and a separate process makes the calls, on another core.

Runs are named by keys ("set", "rep0", ...) that the trainer chooses; the writer creates
them and keeps the key -> run id map, which `barrier()` and `close()` return. A barrier
waits until everything sent before it is written (used before a checkpoint). Failures are
collected and raised as TrackingError by barrier() and close(). The writer exits by itself
when the process that started it dies.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
import traceback
from typing import Any

METRIC_BATCH = 1000  # MLflow's log_batch limit on metrics per call
PARENT_TAG = "mlflow.parentRunId"


class TrackingError(RuntimeError):
    """The writer could not write something; the message names the first failure."""


class TrackingWriter:
    def __init__(self, tracking_uri: str) -> None:
        ctx = mp.get_context("spawn")
        self.tracking_uri = tracking_uri
        self._inbox = ctx.Queue()
        self._outbox = ctx.Queue()
        self._process = ctx.Process(
            target=_writer_main, args=(tracking_uri, self._inbox, self._outbox, os.getpid()), daemon=True,
            name="pgservice-tracking-writer",
        )
        self._process.start()
        self._barriers = 0
        self.closed = False
        self.info: dict[str, dict[str, str]] = {}  # per key: what adopt read from the run

    def send(self, *op: Any) -> None:
        self._inbox.put(op)

    def barrier(self, timeout: float = 600.0) -> dict[str, str]:
        """Wait until everything sent so far is written; return the key -> run id map."""
        self._barriers += 1
        token = self._barriers
        self.send("barrier", token)
        while True:
            kind, got, runs, errors = self._receive(timeout)
            if kind == "barrier" and got[0] == token:
                self.info = got[1]
                if errors:
                    raise TrackingError(errors[0])
                return runs

    def close(self, timeout: float = 600.0) -> dict[str, str]:
        """Write everything still queued, stop the writer, return the key -> run id map."""
        if self.closed:
            return {}
        self.closed = True
        self.send("stop", None)
        try:
            while True:
                kind, _, runs, errors = self._receive(timeout)
                if kind == "stopped":
                    break
        finally:
            self._process.join(timeout=30)
            if self._process.is_alive():
                self._process.kill()
        if errors:
            raise TrackingError(errors[0])
        return runs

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


def _writer_main(tracking_uri: str, inbox, outbox, parent_pid: int) -> None:
    profile_to = os.environ.get("PGSERVICE_WRITER_PROFILE")
    if profile_to:  # a cProfile of the writer, for benchmarks/RESULTS.md
        import cProfile

        cProfile.runctx("_writer_loop(tracking_uri, inbox, outbox, parent_pid)", globals(), locals(), profile_to)
    else:
        _writer_loop(tracking_uri, inbox, outbox, parent_pid)


def _writer_loop(tracking_uri: str, inbox, outbox, parent_pid: int) -> None:
    import logging

    logging.getLogger("mlflow").setLevel(logging.WARNING)
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    handler = _Handler(tracking_uri)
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
            outbox.put(("barrier", (op[1], dict(handler.info)), dict(handler.runs), list(handler.errors)))
            continue
        try:
            getattr(handler, f"op_{kind}")(*op[1:])
        except Exception as err:  # noqa: BLE001 - reported to the trainer, writing goes on
            detail = str(err).splitlines()[0] if str(err) else type(err).__name__
            handler.errors.append(f"tracking: {kind} failed: {type(err).__name__}: {detail}")
            handler.log.debug(traceback.format_exc())


class _Handler:
    def __init__(self, tracking_uri: str) -> None:
        import logging

        from mlflow import MlflowClient

        self.log = logging.getLogger("pgservice.tracking")
        self.uri = tracking_uri
        self.client = MlflowClient(tracking_uri)
        self.runs: dict[str, str] = {}
        self.info: dict[str, dict[str, str]] = {}
        self.experiments: dict[str, str] = {}
        self.errors: list[str] = []

    def _experiment(self, name: str) -> str:
        if name not in self.experiments:
            from pgservice.tracking.mlflow_runs import ensure_experiment

            self.experiments[name] = ensure_experiment(self.uri, name)
        return self.experiments[name]

    def op_create(self, key: str, experiment: str, parent: str | None, run_name: str,
                  tags: dict[str, str], params: dict[str, str]) -> None:
        from mlflow.entities import Param

        tags = dict(tags)
        if parent is not None:
            tags[PARENT_TAG] = self.runs.get(parent, parent)
        run = self.client.create_run(self._experiment(experiment), run_name=run_name, tags=tags)
        self.runs[key] = run.info.run_id
        items = [Param(k, v) for k, v in params.items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(run.info.run_id, params=items[i : i + 100])

    def op_adopt(self, key: str, run_id: str) -> None:
        """Continue in an existing run (a resumed trial): mark it RUNNING again."""
        self.runs[key] = run_id
        run = self.client.get_run(run_id)
        self.info[key] = {k: v for k, v in run.data.tags.items() if k.startswith("pgservice.")}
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
