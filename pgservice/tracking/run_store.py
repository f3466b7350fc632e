"""The run store the tracking ops write through: one MLflow client, the key -> run id map, and
the writes a run defers to its next request.

The writer process (tracking/writer.py) keeps one; ops (tracking/ops.py) read and extend its
state. It knows no op, so the ops and the retry loop (tracking/retry.py) both import it and it
imports neither.
"""

from __future__ import annotations

from typing import Any

from pgservice.tracking.schema import MetricPoint

METRIC_BATCH = 1000  # MLflow's log_batch limit on metrics per call
PARAM_BATCH = 100  # and on params
TAG_BATCH = 100  # and on tags (and 1000 entities in all)
# A run's deferred writes (RunStore.defer) wait at most this long for a write to go with.
DEFER_SECONDS = 30.0


class RunStore:
    """What the ops write through: one MLflow client and the state the run keys need."""

    def __init__(self, tracking_uri: str) -> None:
        from mlflow import MlflowClient

        self.uri = tracking_uri
        self.client = MlflowClient(tracking_uri)
        self.runs: dict[str, str] = {}  # key -> run id
        self.adopted_tags: dict[str, dict[str, str]] = {}  # key -> the pgservice./model_uri. tags
        self.latest_steps: dict[str, dict[str, int]] = {}  # adopted key -> metric -> latest step
        self.experiments: dict[str, str] = {}
        self.retrying = False  # the op being applied was tried before (CreateRun looks for its token)
        self.recheck: dict[str, tuple[str, str]] = {}  # key -> (experiment id, token) created on a retry
        # run id -> (experiment id, params), as created or adopted: what a model logged for it carries
        self.known: dict[str, tuple[str, dict[str, str]]] = {}
        # Per run id: params, tags and metrics (MLflow entities) that go with the run's next
        # log_batch, and when the first of them was deferred (see defer()).
        self.deferred: dict[str, dict[str, Any]] = {}
        self._curves: Any = None

    @property
    def curves(self):
        """The runs' per-episode series (tracking/curves.py), through this store's client."""
        if self._curves is None:
            from pgservice.tracking.curves import CurveStore

            self._curves = CurveStore(self.client, self.defer)
        return self._curves

    def defer(self, run_id: str, *, params: dict[str, str] | None = None, tags: dict[str, str] | None = None,
              metrics: list | None = None) -> None:
        """Writes that need not be a request of their own: they go with the run's next
        log_batch (its metrics or tags), or before the run ends, before the writer answers a
        barrier or stops, and after DEFER_SECONDS at the latest (flush). The tracking server
        pays ~10 ms of CPU a request whatever it holds: a run's params, a curve's manifest
        and a model's URI and metrics each cost one otherwise."""
        import time

        held = self.deferred.setdefault(run_id, {"params": {}, "tags": {}, "metrics": [], "since": time.monotonic()})
        held["params"].update(params or {})
        held["tags"].update(tags or {})
        held["metrics"].extend(metrics or [])

    def write(self, run_id: str, metrics: list | None = None, tags: dict[str, str] | None = None) -> None:
        """One log_batch (or as few as MLflow's limits allow) of these metrics (entities) and
        tags with what is deferred for the run; the deferred writes are done once it returns.
        Split, the tags go with the last requests: a tag may claim the points before it (the
        set's committed update), so none is written before the run's points are."""
        from mlflow.entities import Param, RunTag

        held = self.deferred.get(run_id)
        params = dict(held["params"]) if held else {}
        all_tags = {**(held["tags"] if held else {}), **(tags or {})}
        items = (held["metrics"] if held else []) + list(metrics or [])
        p = [Param(k, v) for k, v in params.items()]
        t = [RunTag(k, v) for k, v in all_tags.items()]
        while p or t or items:
            bp, p = p[:PARAM_BATCH], p[PARAM_BATCH:]
            bm, items = items[:METRIC_BATCH - len(bp)], items[METRIC_BATCH - len(bp):]
            bt = []
            if not p and not items:  # the run's last points are in this request: its tags may join them
                room = min(TAG_BATCH, METRIC_BATCH - len(bp) - len(bm))
                bt, t = t[:room], t[room:]
            self.client.log_batch(run_id, metrics=bm, params=bp, tags=bt)
        self.deferred.pop(run_id, None)

    def flush(self, run_id: str | None = None, older_than: float | None = None) -> None:
        """Write what is deferred: for one run, for all, or for those waiting longer than older_than s."""
        import time

        now = time.monotonic()
        for rid in [run_id] if run_id is not None else list(self.deferred):
            held = self.deferred.get(rid)
            if held is not None and (older_than is None or now - held["since"] >= older_than):
                self.write(rid)

    def log_metrics(self, parts: list[tuple[str, list[MetricPoint], dict[str, str] | None]]) -> None:
        """Metric points (and tags) into runs ((run id, points, tags), in order), by MLflow's
        log_batch: one request a run (and 1000 entities), with what is deferred for the run.

        The parts of one run are joined: a merged write holds a trial run's `progress` point
        of each report since the last write, each a part of its own, and the server pays
        ~10 ms of CPU a request however few points it carries. A tag may claim what came
        before it (the set's committed update: every run's points up to there), so a part
        with tags ends a group: what came before it is written first, its own run last, and
        nothing after it is written before it. Points alone claim nothing: within a group,
        runs go in the order they first appear."""
        from mlflow.entities import Metric

        group: dict[str, tuple[list, dict[str, str]]] = {}
        for run_id, points, tags in parts:
            metrics, all_tags = group.setdefault(run_id, ([], {}))
            metrics.extend(Metric(k, v, ts, step) for k, v, ts, step in points)
            if tags:
                all_tags.update(tags)
                group[run_id] = group.pop(run_id)  # the tagged run last
                self._write_group(group)
                group = {}
        self._write_group(group)

    def _write_group(self, group: dict[str, tuple[list, dict[str, str]]]) -> None:
        for run_id, (metrics, tags) in group.items():
            self.write(run_id, metrics=metrics, tags=tags or None)

    def experiment_id(self, name: str) -> str:
        if name not in self.experiments:
            from pgservice.tracking.store import ensure_experiment

            self.experiments[name] = ensure_experiment(self.uri, name)
        return self.experiments[name]
