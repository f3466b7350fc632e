"""The writes a tracking writer makes that upload files: a repetition's series, a validation's
JSON and histogram, the models; and the two that prepare or break those uploads.

Like the ops on runs, tags and metrics (tracking/ops.py), each is safe to apply again after a
failure that left it half done: an artifact overwrites, a series names a file only once it is
uploaded (tracking/curves.py). What they upload with is imported when first applied, in the
writer process, not where the reporter builds them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from pgservice.tracking.ops import Op
from pgservice.tracking.run_store import RunStore
from pgservice.tracking.schema import Tag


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
class CutNextUpload(Op):
    """The reliability tests' `kill-upload` fault (orchestration/fault_injection.py): the
    writer's next curve chunk is uploaded half, then the trial's process and the writer die."""

    label: ClassVar[str] = "fault"

    def apply(self, store: RunStore) -> None:
        store.curves.cut_next_upload = True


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
