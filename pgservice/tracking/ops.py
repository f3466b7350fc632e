"""The writes a tracking writer makes on runs, tags and metrics, one small dataclass each.

A reporter builds ops in the trainer's process; the writer process applies them, in order,
to a `RunStore` (tracking/run_store.py: an MLflow client plus the key -> run id map). Runs
are named by keys ("set", "rep0", ...) the reporter chooses. Every op is safe to apply again
after a failure that left it half done (see tracking/retry.py): metrics are re-sent with
their original timestamps (MLflow drops exact duplicates), tags and artifacts overwrite, and
a run is created once (a token tag is looked up before creating it again). The ops that
upload files (series, JSON, figures, models) are in tracking/artifact_ops.py.
"""

from __future__ import annotations

import sys
import uuid
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

from pgservice.errors import one_line
from pgservice.tracking.errors import transient
from pgservice.tracking.run_store import RunStore
from pgservice.tracking.schema import MetricPoint, Tag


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
class Flush(Op):
    """Write what is deferred (RunStore.defer): every run's, or what waited older_than s."""

    label: ClassVar[str] = "flush"
    older_than: float | None = None

    def apply(self, store: RunStore) -> None:
        store.flush(older_than=self.older_than)


@dataclass
class SetTags(Op):
    """Tags on a run (they overwrite)."""

    label: ClassVar[str] = "tags"
    key: str
    tags: dict[str, str]

    def apply(self, store: RunStore) -> None:
        store.write(store.runs[self.key], tags=self.tags)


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
