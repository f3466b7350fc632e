"""The writes a tracking writer makes, one small dataclass each, and the run store they act on.

A reporter builds ops in the trainer's process; the writer process applies them, in order,
to a `RunStore` (an MLflow client plus the key -> run id map). Runs are named by keys
("set", "rep0", ...) the reporter chooses. Every op is safe to apply again after a failure
that left it half done (see tracking/retry.py): metrics are re-sent with their original
timestamps (MLflow drops exact duplicates), tags and artifacts overwrite, and a run is
created once (a token tag is looked up before creating it again).
"""

from __future__ import annotations

import sys
import uuid
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pgservice.engine.config import one_line
from pgservice.tracking.schema import Tag

METRIC_BATCH = 1000  # MLflow's log_batch limit on metrics per call
PARAM_BATCH = 100  # and on params
TAG_BATCH = 100  # and on tags (and 1000 entities in all)
# A run's deferred writes (RunStore.defer) wait at most this long for a write to go with.
DEFER_SECONDS = 30.0

# One metric point as the reporter builds it: (name, value, timestamp ms, step).
MetricPoint = tuple[str, float, int, int]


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


@dataclass
class Op(ABC):
    label: ClassVar[str] = "op"  # names the op in error messages

    @abstractmethod
    def apply(self, store: RunStore) -> None:
        """Write this op into the store."""


@dataclass
class CreateRun(Op):
    """Create a run (child of `parent`, a key or a run id) with its tags and params."""

    label: ClassVar[str] = "create"
    key: str
    experiment: str
    parent: str | None
    run_name: str
    tags: dict[str, str]
    params: dict[str, str]

    def apply(self, store: RunStore) -> None:
        token = self.tags.setdefault(Tag.CREATE_TOKEN, uuid.uuid4().hex)  # kept in the op across retries
        tags = dict(self.tags)
        if self.parent is not None:
            tags[Tag.PARENT] = store.runs.get(self.parent, self.parent)
        exp_id = store.experiment_id(self.experiment)
        run = None
        if store.retrying:  # an earlier attempt may have created the run before failing
            found = store.client.search_runs([exp_id], filter_string=f"tags.`{Tag.CREATE_TOKEN}` = '{token}'",
                                             max_results=1)
            run = found[0] if found else None
        if run is None:
            run = store.client.create_run(exp_id, run_name=self.run_name, tags=tags)
        if store.retrying:
            # A lost attempt may still be committed after the lookup above: look again when
            # the run ends and delete any second run carrying the token.
            store.recheck[self.key] = (exp_id, token)
        store.runs[self.key] = run.info.run_id
        store.known[run.info.run_id] = (exp_id, dict(self.params))
        # The params go with the run's first log_batch (RunStore.defer).
        store.defer(run.info.run_id, params=self.params)


@dataclass
class NameRun(Op):
    """Name an existing run that stays as it is (a finished repetition of a restored trial)."""

    label: ClassVar[str] = "known"
    key: str
    run_id: str

    def apply(self, store: RunStore) -> None:
        store.runs[self.key] = self.run_id


@dataclass
class AdoptRun(NameRun):
    """Continue in an existing run (a restored trial): read back what it holds, mark it RUNNING."""

    label: ClassVar[str] = "adopt"

    def apply(self, store: RunStore) -> None:
        super().apply(store)
        client = store.client
        run = client.get_run(self.run_id)
        store.known[self.run_id] = (run.info.experiment_id, dict(run.data.params))
        store.adopted_tags[self.key] = {k: v for k, v in run.data.tags.items() if k.startswith(Tag.ADOPTED_PREFIXES)}
        store.curves.adopt(self.run_id, run.data.tags.get(Tag.CURVE))
        # The latest step of every metric: a restored trial does not send those steps again.
        store.latest_steps[self.key] = {
            name: max(int(m.step) for m in client.get_metric_history(self.run_id, name)) for name in run.data.metrics
        }
        client.update_run(self.run_id, status="RUNNING")


@dataclass
class PurgeRuns(Op):
    """Delete the runs carrying all these tags (a trial restarting from scratch replaces them)."""

    label: ClassVar[str] = "purge"
    experiment: str
    tags: dict[str, str]

    def apply(self, store: RunStore) -> None:
        query = " and ".join(f"tags.`{k}` = '{v}'" for k, v in self.tags.items())
        for run in store.client.search_runs([store.experiment_id(self.experiment)], filter_string=query,
                                            max_results=10000):
            store.client.delete_run(run.info.run_id)
            store.deferred.pop(run.info.run_id, None)


@dataclass
class LogMetrics(Op):
    """Metric points (RunStore.log_metrics), and tags written in the same request."""

    label: ClassVar[str] = "metrics"
    key: str
    metrics: list[MetricPoint]
    tags: dict[str, str] | None = None

    def apply(self, store: RunStore) -> None:
        store.log_metrics([(store.runs[self.key], self.metrics, self.tags)])

    @property
    def parts(self) -> list[LogMetrics]:  # as LogMetricsMany's: what merge_metrics joins
        return [self]

    def points(self) -> int:
        return len(self.metrics)


@dataclass
class LogMetricsMany(Op):
    """Metric points of several runs, written together (one transaction on a SQL store): the
    reporter's and the writer's merge of consecutive LogMetrics (`merge_metrics`)."""

    label: ClassVar[str] = "metrics"
    parts: list[LogMetrics]

    def apply(self, store: RunStore) -> None:
        store.log_metrics([(store.runs[p.key], p.metrics, p.tags) for p in self.parts])

    def points(self) -> int:
        return sum(len(p.metrics) for p in self.parts)


MERGE_POINTS = 20_000  # at most this many points in one merged write
METRIC_OPS = (LogMetrics, LogMetricsMany)


def merge_metrics(ops: list[Op]) -> list[Op]:
    """The ops in order, each run of consecutive LogMetrics / LogMetricsMany (up to
    MERGE_POINTS points) as one LogMetricsMany: what they write, and its order, is unchanged.
    The ops given are not changed."""
    out: list[Op] = []
    for op in ops:
        last = out[-1] if out else None
        if not isinstance(op, METRIC_OPS):
            out.append(op)
        elif isinstance(last, METRIC_OPS) and last.points() + op.points() <= MERGE_POINTS:
            if isinstance(last, LogMetrics):
                last = out[-1] = LogMetricsMany([last])
            last.parts.extend(op.parts)
        else:
            out.append(LogMetricsMany(list(op.parts)) if isinstance(op, LogMetricsMany) else op)
    return out


@dataclass
class LogCurve(Op):
    """A repetition's episodes [start, start + n) into its series (tracking/curves.py): a
    chunk, or with final the whole series as one file; the manifest tag after the upload."""

    label: ClassVar[str] = "curve"
    key: str
    start: int
    columns: dict[str, Any] = field(repr=False)  # returns, lengths, updates, sigmas: equal-length lists
    final: bool = False

    def apply(self, store: RunStore) -> None:
        from pgservice.tracking.curves import episodes_table

        c = self.columns
        table = episodes_table(self.start, c["returns"], c["lengths"], c["updates"], c["sigmas"])
        store.curves.append(store.runs[self.key], self.start, table, self.final)


@dataclass
class TruncateCurve(Op):
    """An adopted repetition's series cut back to the episodes its trial's checkpoint holds."""

    label: ClassVar[str] = "curve"
    key: str
    episodes: int

    def apply(self, store: RunStore) -> None:
        store.curves.truncate(store.runs[self.key], self.episodes)


@dataclass
class Flush(Op):
    """Write what is deferred (RunStore.defer): every run's, or what waited older_than s."""

    label: ClassVar[str] = "flush"
    older_than: float | None = None

    def apply(self, store: RunStore) -> None:
        store.flush(older_than=self.older_than)


@dataclass
class CutNextUpload(Op):
    """The reliability tests' `kill-upload` fault (orchestration/fault_injection.py): the
    writer's next curve chunk is uploaded half, then the trial's process and the writer die."""

    label: ClassVar[str] = "fault"

    def apply(self, store: RunStore) -> None:
        store.curves.cut_next_upload = True


@dataclass
class SetTags(Op):
    """Tags on a run (they overwrite)."""

    label: ClassVar[str] = "tags"
    key: str
    tags: dict[str, str]

    def apply(self, store: RunStore) -> None:
        store.write(store.runs[self.key], tags=self.tags)


@dataclass
class LogDict(Op):
    """A JSON artifact (a validation's returns)."""

    label: ClassVar[str] = "dict"
    key: str
    data: dict[str, Any]
    path: str

    def apply(self, store: RunStore) -> None:
        store.client.log_dict(store.runs[self.key], self.data, self.path)


@dataclass
class LogHistogram(Op):
    """A validation's histogram: on the report's env (threshold None) of the returns of
    episodes that ended before the time limit, elsewhere of every return, threshold marked."""

    label: ClassVar[str] = "hist"
    key: str
    returns: Any  # np.ndarray
    truncated: Any  # np.ndarray of bool
    title: str
    path: str
    threshold: float | None = None

    def apply(self, store: RunStore) -> None:
        from pgservice.tracking.artifacts import non_limit_histogram, return_histogram

        fig = (non_limit_histogram(self.returns, self.truncated, self.title) if self.threshold is None
               else return_histogram(self.returns, self.threshold, self.title))
        store.client.log_figure(store.runs[self.key], fig, self.path)


@dataclass
class WarmUp(Op):
    """Load and run once what logging models (and figures) needs, while the writer is idle.

    A writer process's first model costs ~2 s more than the next ones (torch.export's and
    MLflow's imports and first uses), paid when a repetition ends unless done before. Sent
    once per writer, after the runs are created; writes nothing to the store, never fails.
    """

    label: ClassVar[str] = "warm-up"
    models: bool = True
    architectures: list | None = None  # (layer sizes, softmax) of the models to come

    def apply(self, store: RunStore) -> None:
        from pgservice.tracking.artifacts import warm_up

        warm_up(self.models, self.architectures)


@dataclass
class LogModel(Op):
    """An MLP (as [W, b] tensors) exported and logged as an MLflow pytorch model; its URI tagged."""

    label: ClassVar[str] = "model"
    key: str
    name: str
    tensors: list = field(repr=False)
    softmax: bool = False
    metrics: dict[str, float] = field(default_factory=dict)  # the logged model's own metrics

    def apply(self, store: RunStore) -> None:
        from pgservice.tracking.artifacts import log_torch_model

        run_id = store.runs[self.key]
        uri, metrics = log_torch_model(store.uri, run_id, self.name, self.tensors, self.softmax, self.metrics,
                                       store.known.get(run_id))
        # The URI tag and the model's metrics go with the run's next write (its end at the latest).
        store.defer(run_id, tags={Tag.model_uri(self.name): uri}, metrics=metrics)


@dataclass
class EndRun(Op):
    """End a run with status (FINISHED, FAILED, KILLED); a run created on a retry checks for a twin."""

    label: ClassVar[str] = "end"
    key: str
    status: str

    def apply(self, store: RunStore) -> None:
        if self.key in store.runs:
            store.flush(store.runs[self.key])
            store.client.set_terminated(store.runs[self.key], self.status)
            if self.key in store.recheck:
                _drop_duplicates(store, self.key, *store.recheck[self.key])


def _drop_duplicates(store: RunStore, key: str, exp_id: str, token: str) -> None:
    """Delete (soft) the runs with this key's creation token other than the one in use.

    Such a run is a creation request that timed out on the client but was committed by
    the server after the retry had looked for it: empty, never written to by pgservice.
    """
    from pgservice.tracking.retry import transient

    ours = store.runs[key]
    client = store.client
    try:
        for run in client.search_runs([exp_id], filter_string=f"tags.`{Tag.CREATE_TOKEN}` = '{token}'"):
            if run.info.run_id != ours:
                client.set_tag(run.info.run_id, Tag.DUPLICATE_OF, ours)
                client.set_terminated(run.info.run_id, "KILLED")
                client.delete_run(run.info.run_id)
    except Exception as err:  # noqa: BLE001
        if transient(err):
            raise  # the retry applies the whole EndRun again; set_terminated is idempotent
        # A cleanup, not a write the run needs: a permanent failure must not fail the trial.
        print(f"pgservice tracking: could not look for a duplicate of run {ours}: {one_line(err)}",
              file=sys.stderr, flush=True)
    del store.recheck[key]
