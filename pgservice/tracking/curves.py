"""A repetition's per-episode training data as Parquet artifacts of its run, and reading it back.

Every training episode is a row: `episode` (its index in the repetition, from 0), `return`,
`length` (steps), `update` (the update that played it, from 1) and `sigma` (the exploration
it was played with: the categorical's sigma, or a Gaussian's std in sigma's units). MLflow
metric points cost a tracking server ~150 us each and every episode would be one; a chunk of
them is one artifact upload.

Layout in a repetition run (names: tracking/schema.py):
- `curve/chunks/episodes_<start>-<end>.parquet`: the episodes [start, end), written while the
  repetition trains (at each commit of a Tune trial, before its checkpoint; every
  CHUNK_SECONDS in `pgservice train`);
- `curve/episodes.parquet`: all of them, once the repetition has ended (its chunks merged);
- the tag `pgservice.curve`: the manifest, the files that make up the series, in order, as
  JSON `{"v": 1, "files": [[start, end, path], ...]}`. A file is named in it only after its
  upload completed; readers read only what it names, so a chunk cut off mid-upload, or one a
  crashed attempt wrote past its checkpoint, is never read;
- the tag `pgservice.curve_format` (set when the run is created): the run's series is here,
  not in the metric `train_return` of pgservice before it.

A trial restored from a checkpoint first cuts the manifest back to the episodes its
checkpoint holds (`CurveStore.truncate`) and then writes its replayed episodes again, so a
resumed repetition's series equals an uninterrupted one's, with no gap and no duplicate.
A manifest longer than MAX_FILES is compacted into one chunk (a tag holds at most 8000
characters). Files a later manifest no longer names are left in place (MLflow's client has
no public call that deletes an artifact); they are small and never read.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pgservice.errors import ConfigError
from pgservice.tracking.schema import Artifact, Metric, Tag

FORMAT = "1"  # the value of Tag.CURVE_FORMAT
COLUMNS = ("episode", "return", "length", "update", "sigma")
MAX_FILES = 32  # more files than this in a manifest: compacted into one chunk
CHUNK_SECONDS = 60.0  # `pgservice train`: a chunk of each repetition at most this often


class CurveError(ConfigError):
    """A run's curve cannot be read as its manifest says: the store is damaged (exit 2)."""


def _schema():
    import pyarrow as pa

    return pa.schema([("episode", pa.int64()), ("return", pa.float64()), ("length", pa.int64()),
                      ("update", pa.int64()), ("sigma", pa.float64())])


def episodes_table(start: int, returns, lengths, updates, sigmas):
    """The Parquet table of episodes start, start+1, ... (columns as the module says)."""
    import pyarrow as pa

    returns = np.asarray(returns, dtype=np.float64)
    n = returns.size
    cols = [np.arange(start, start + n, dtype=np.int64), returns, np.asarray(lengths, dtype=np.int64),
            np.asarray(updates, dtype=np.int64), np.asarray(sigmas, dtype=np.float64)]
    if any(c.shape != (n,) for c in cols):
        raise ValueError(f"curve columns of unequal lengths: {[c.shape for c in cols]}")
    return pa.Table.from_arrays([pa.array(c) for c in cols], schema=_schema())


def write_parquet(table, where) -> None:
    """A series' file: zstd, the index columns delta-encoded, sigma (constant within an update)
    by dictionary: about a third of pyarrow's defaults (CartPole: ~3.6 bytes an episode)."""
    import pyarrow.parquet as pq

    pq.write_table(table, where, compression="zstd", use_dictionary=["sigma"],
                   column_encoding={"episode": "DELTA_BINARY_PACKED", "update": "DELTA_BINARY_PACKED"})


def empty_table():
    return episodes_table(0, [], [], [], [])


@dataclass
class Manifest:
    """The files of a run's series, in order: (start, end, artifact path), tiling [0, end)."""

    files: list[tuple[int, int, str]] = field(default_factory=list)

    @property
    def end(self) -> int:
        return self.files[-1][1] if self.files else 0

    def to_tag(self) -> str:
        return json.dumps({"v": 1, "files": [list(f) for f in self.files]}, separators=(",", ":"))

    @classmethod
    def from_tag(cls, text: str | None, run_id: str = "?") -> Manifest:
        """The manifest a tag holds (None or empty: no file yet); CurveError if it is not one."""
        if not text:
            return cls()
        try:
            data = json.loads(text)
            files = [(int(s), int(e), str(p)) for s, e, p in data["files"]]
        except (ValueError, TypeError, KeyError) as err:
            raise CurveError(f"run {run_id}: its curve manifest (tag {Tag.CURVE}) is not readable ({err})") from None
        at = 0
        for start, end, path in files:
            if start != at or end <= start:
                raise CurveError(f"run {run_id}: its curve manifest does not tile the episodes "
                                 f"(file {path} holds [{start}, {end}) after episode {at})")
            at = end
        return cls(files)


# -- the writer's side ---------------------------------------------------------------------
class CurveStore:
    """Writes runs' series through an MlflowClient (in the tracking writer process), keeping
    each run's manifest and the tables it wrote (a merge then downloads nothing it wrote)."""

    def __init__(self, client: Any, defer: Any = None) -> None:
        self.client = client
        # How the manifest tag is written: defer(run_id, tags=...) (RunStore.defer: with the
        # run's next write, before any barrier is answered), else set_tag at once.
        self.defer = defer
        self.manifests: dict[str, Manifest] = {}  # run id -> its manifest as MLflow holds it
        self.tables: dict[str, dict[str, Any]] = {}  # run id -> artifact path -> table
        self.cut_next_upload = False  # the kill-upload fault (orchestration/fault_injection.py)

    def adopt(self, run_id: str, tag: str | None) -> None:
        """A run written before (a restored trial): its manifest as its tag holds it."""
        self.manifests[run_id] = Manifest.from_tag(tag, run_id)

    def truncate(self, run_id: str, episodes: int) -> None:
        """Cut the run's series back to its first `episodes` (what the checkpoint a trial was
        restored from holds): files past it leave the manifest, a file across it is cut."""
        old = self.manifests.get(run_id, Manifest())
        keep = [f for f in old.files if f[1] <= episodes]
        for start, end, path in old.files:
            if start < episodes < end:
                table = self._table(run_id, path).slice(0, episodes - start)
                keep.append((start, episodes, self._upload(run_id, table, Artifact.curve_chunk(start, episodes))))
        # The merged file is rewritten when the repetition ends: no manifest names it meanwhile.
        keep = [self._as_chunk(run_id, f) if f[2] == Artifact.CURVE_MERGED else f for f in keep]
        new = Manifest(keep)
        if new.end != episodes:
            raise RuntimeError(f"curve of run {run_id}: its checkpoint holds {episodes} episodes but its "
                               f"manifest only {new.end}: the series cannot be continued without a gap")
        if new.files != old.files:
            self._set(run_id, new)

    def append(self, run_id: str, start: int, table, final: bool) -> None:
        """Episodes [start, start + rows) after what the run holds; with final, the whole
        series as one file (the repetition ended)."""
        old = self.manifests.get(run_id, Manifest())
        if start != old.end:
            raise RuntimeError(f"curve of run {run_id}: a chunk from episode {start}, but the run holds "
                               f"episodes up to {old.end}")
        end = start + table.num_rows
        if final or len(old.files) + 1 > MAX_FILES:
            if final and table.num_rows == 0 and [f[2] for f in old.files] == [Artifact.CURVE_MERGED]:
                return
            import pyarrow as pa

            whole = pa.concat_tables([self._table(run_id, p) for _, _, p in old.files] + [table])
            path = Artifact.CURVE_MERGED if final else Artifact.curve_chunk(0, end)
            new = Manifest([(0, end, self._upload(run_id, whole, path))])
        elif table.num_rows == 0:
            return
        else:
            new = Manifest(old.files + [(start, end, self._upload(run_id, table, Artifact.curve_chunk(start, end)))])
        self._set(run_id, new)
        if final:  # the run is done: nothing of it is needed here again
            self.tables.pop(run_id, None)

    def _as_chunk(self, run_id: str, entry: tuple[int, int, str]) -> tuple[int, int, str]:
        start, end, path = entry
        return start, end, self._upload(run_id, self._table(run_id, path), Artifact.curve_chunk(start, end))

    def _upload(self, run_id: str, table, path: str) -> str:

        with tempfile.TemporaryDirectory(prefix="pgservice-curve-") as tmp:
            local = os.path.join(tmp, path.rsplit("/", 1)[-1])
            write_parquet(table, local)
            if self.cut_next_upload and path != Artifact.CURVE_MERGED:
                _cut_upload_and_die(self.client, run_id, local, path)
            self.client.log_artifact(run_id, local, path.rsplit("/", 1)[0])
        self.tables.setdefault(run_id, {})[path] = table
        return path

    def _set(self, run_id: str, manifest: Manifest) -> None:
        if self.defer is not None:
            self.defer(run_id, tags={Tag.CURVE: manifest.to_tag()})
        else:
            self.client.set_tag(run_id, Tag.CURVE, manifest.to_tag())
        self.manifests[run_id] = manifest

    def _table(self, run_id: str, path: str):
        held = self.tables.get(run_id, {}).get(path)
        if held is not None:
            return held
        with tempfile.TemporaryDirectory(prefix="pgservice-curve-") as tmp:
            table = _read_file(self.client, run_id, path, tmp)
        self.tables.setdefault(run_id, {})[path] = table
        return table


def _cut_upload_and_die(client: Any, run_id: str, local: str, path: str) -> None:
    """The kill-upload fault: the first half of the file reaches the store, then the trial's
    process (the writer's parent) and the writer are SIGKILLed, as a crash mid-upload."""
    import signal

    with open(local, "rb") as f:
        data = f.read()
    with open(local, "wb") as f:
        f.write(data[: len(data) // 2])
    client.log_artifact(run_id, local, path.rsplit("/", 1)[0])
    os.kill(os.getppid(), signal.SIGKILL)
    os.kill(os.getpid(), signal.SIGKILL)


# -- the readers' side ---------------------------------------------------------------------
def _read_file(client: Any, run_id: str, path: str, tmp: str, span: tuple[int, int] | None = None):
    """One file of a run's series, checked against the span the manifest gives it."""
    import pyarrow.parquet as pq

    try:
        local = client.download_artifacts(run_id, path, tmp)
    except Exception as err:  # noqa: BLE001 - MLflow raises its own, OSError, or requests' errors
        raise CurveError(f"run {run_id}: its curve file {path} cannot be read ({type(err).__name__})") from None
    try:
        table = pq.read_table(local, schema=_schema())
    except Exception as err:  # noqa: BLE001 - pyarrow's ArrowInvalid, OSError on a cut file
        raise CurveError(f"run {run_id}: its curve file {path} is damaged or truncated "
                         f"({type(err).__name__})") from None
    if span is not None:
        start, end = span
        episodes = table.column("episode").to_numpy()
        if episodes.size != end - start or not np.array_equal(episodes, np.arange(start, end)):
            raise CurveError(f"run {run_id}: its curve file {path} holds {episodes.size} episodes, "
                             f"the manifest says [{start}, {end})")
    return table


def read_curve(client: Any, run_id: str, tags: dict[str, Any], tmp: str | None = None):
    """A repetition's per-episode series as a pandas DataFrame (COLUMNS, by episode).

    `tags`: the run's tags (a search_runs row's or run.data.tags). A run of pgservice before
    the curve format (no Tag.CURVE_FORMAT) is read from its `train_return` metric history
    (then only `episode` and `return` are known). A run with the format but a missing, cut or
    mismatching file raises CurveError naming the run: never a silently shorter curve.
    """
    import pandas as pd

    if not _present(tags.get(Tag.CURVE_FORMAT)):
        history = sorted(client.get_metric_history(run_id, Metric.TRAIN_RETURN), key=lambda m: m.step)
        return pd.DataFrame({"episode": np.array([m.step for m in history], dtype=np.int64),
                             "return": np.array([m.value for m in history], dtype=np.float64)})
    manifest = Manifest.from_tag(tags.get(Tag.CURVE) if _present(tags.get(Tag.CURVE)) else None, run_id)
    if not manifest.files:
        return empty_table().to_pandas()
    import pyarrow as pa

    with tempfile.TemporaryDirectory(prefix="pgservice-curve-", dir=tmp) as where:
        tables = [_read_file(client, run_id, path, where, (start, end)) for start, end, path in manifest.files]
    return pa.concat_tables(tables).to_pandas()


def _present(value: Any) -> bool:
    """A tag value that is there (pandas gives NaN for a tag another run has and this one lacks)."""
    return isinstance(value, str) and value != ""
