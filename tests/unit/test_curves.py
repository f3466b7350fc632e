"""tracking/curves.py against a real MLflow store (sqlite, local artifacts): chunks and the
manifest, the merge, a restored trial's cut-back, compaction, and the reader's checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pgservice.tracking import curves
from pgservice.tracking.curves import CurveError, CurveStore, Manifest, episodes_table, read_curve
from pgservice.tracking.schema import Artifact, Tag


@pytest.fixture()
def store(tmp_path):
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("c", artifact_location=(tmp_path / "art").as_uri())
    run = client.create_run(exp, tags={Tag.CURVE_FORMAT: curves.FORMAT}).info.run_id
    return client, run, tmp_path


def _table(start: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed + start)
    returns = rng.integers(8, 500, n).astype(float)
    return episodes_table(start, returns, returns.astype(int), np.arange(start, start + n) // 10 + 1,
                          np.full(n, 0.05 + start * 1e-6))


def _read(client, run):
    return read_curve(client, run, client.get_run(run).data.tags)


def _tag(client, run) -> list:
    return json.loads(client.get_run(run).data.tags[Tag.CURVE])["files"]


def test_chunks_then_one_merged_file(store):
    client, run, _ = store
    cs = CurveStore(client)
    parts = [_table(0, 30), _table(30, 25), _table(55, 40)]
    cs.append(run, 0, parts[0], final=False)
    cs.append(run, 30, parts[1], final=False)
    assert _tag(client, run) == [[0, 30, Artifact.curve_chunk(0, 30)], [30, 55, Artifact.curve_chunk(30, 55)]]
    assert _read(client, run)["episode"].tolist() == list(range(55))
    cs = CurveStore(client)  # another writer (a restarted process): the merge downloads the chunks
    cs.adopt(run, client.get_run(run).data.tags[Tag.CURVE])
    cs.append(run, 55, parts[2], final=True)
    assert _tag(client, run) == [[0, 95, Artifact.CURVE_MERGED]]
    df = _read(client, run)
    import pyarrow as pa

    assert df.equals(pa.concat_tables(parts).to_pandas())
    with pytest.raises(RuntimeError, match="holds episodes up to 95"):
        cs.append(run, 90, _table(90, 3), final=False)  # a gap or an overlap is never written


def test_a_restored_trial_cuts_the_series_back_to_its_checkpoint(store):
    client, run, _ = store
    cs = CurveStore(client)
    for start, n in ((0, 20), (20, 20), (40, 20)):
        cs.append(run, start, _table(start, n), final=False)
    cs.truncate(run, 40)  # the last chunk was uploaded after the checkpoint
    assert [f[:2] for f in _tag(client, run)] == [[0, 20], [20, 40]]
    cs.truncate(run, 30)  # a checkpoint inside a chunk: the chunk is cut
    assert [f[:2] for f in _tag(client, run)] == [[0, 20], [20, 30]]
    assert _read(client, run)["episode"].tolist() == list(range(30))
    # the replay writes the rest again; the file of the old [40, 60) is named by no manifest
    cs.append(run, 30, _table(30, 30, seed=7), final=True)
    df = _read(client, run)
    assert df["episode"].tolist() == list(range(60))
    assert df["return"].tolist()[30:] == _table(30, 30, seed=7).column("return").to_pylist()
    # a merged file is cut back too, and no manifest names the merged path until the next merge
    cs.truncate(run, 50)
    files = _tag(client, run)
    assert [f[:2] for f in files] == [[0, 50]] and files[0][2] != Artifact.CURVE_MERGED
    with pytest.raises(RuntimeError, match="without a gap"):
        cs.truncate(run, 80)


def test_a_long_manifest_is_compacted(store, monkeypatch):
    client, run, _ = store
    monkeypatch.setattr(curves, "MAX_FILES", 4)
    cs = CurveStore(client)
    for k in range(6):
        cs.append(run, 10 * k, _table(10 * k, 10), final=False)
        assert len(_tag(client, run)) <= 4
    assert _read(client, run)["episode"].tolist() == list(range(60))


def test_the_reader_reads_only_what_the_manifest_names_and_checks_it(store):
    client, run, tmp = store
    cs = CurveStore(client)
    cs.append(run, 0, _table(0, 10), final=False)
    cs.append(run, 10, _table(10, 10), final=False)
    # a chunk written past the manifest (a crash before its tag) is not read
    client.log_artifact(run, _write(tmp, _table(20, 10), "episodes_000000020-000000030.parquet"), "curve/chunks")
    assert _read(client, run)["episode"].tolist() == list(range(20))
    art = Path(client.get_run(run).info.artifact_uri.removeprefix("file://"))
    chunk = art / Artifact.curve_chunk(10, 20)
    good = chunk.read_bytes()
    chunk.write_bytes(good[: len(good) // 2])
    with pytest.raises(CurveError, match=f"run {run}: .*truncated"):
        _read(client, run)
    chunk.write_bytes(_write_bytes(_table(10, 9)))  # a valid file with fewer rows than named
    with pytest.raises(CurveError, match="holds 9 episodes"):
        _read(client, run)
    chunk.unlink()
    with pytest.raises(CurveError, match=f"run {run}: its curve file {Artifact.curve_chunk(10, 20)}"):
        _read(client, run)
    client.set_tag(run, Tag.CURVE, '{"v":1,"files":[[0,10,"a"],[12,20,"b"]]}')
    with pytest.raises(CurveError, match="does not tile"):
        _read(client, run)
    client.set_tag(run, Tag.CURVE, "not json")
    with pytest.raises(CurveError, match="not readable"):
        _read(client, run)


def test_a_run_without_the_format_is_read_from_its_metric_history(store):
    from mlflow.entities import Metric

    client, _, _ = store
    run = client.create_run(client.get_experiment_by_name("c").experiment_id).info.run_id
    values = [float(v) for v in np.random.default_rng(1).integers(8, 500, 1200)]
    client.log_batch(run, metrics=[Metric("train_return", v, 5, i) for i, v in enumerate(values[:1000])])
    client.log_batch(run, metrics=[Metric("train_return", v, 5, 1000 + i) for i, v in enumerate(values[1000:])])
    df = _read(client, run)
    assert df["episode"].tolist() == list(range(1200)) and df["return"].tolist() == values
    # the format without a manifest: a repetition that wrote no chunk yet
    fresh = client.create_run(client.get_experiment_by_name("c").experiment_id,
                              tags={Tag.CURVE_FORMAT: curves.FORMAT}).info.run_id
    assert len(_read(client, fresh)) == 0 and list(_read(client, fresh).columns) == list(curves.COLUMNS)


def test_manifest_round_trip():
    m = Manifest([(0, 5, "a"), (5, 9, "b")])
    assert Manifest.from_tag(m.to_tag()) == m and m.end == 9
    assert Manifest.from_tag(None).files == [] and Manifest.from_tag("").end == 0


def _write_bytes(table) -> bytes:
    import io

    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def _write(tmp: Path, table, name: str) -> str:
    path = tmp / name
    path.write_bytes(_write_bytes(table))
    return str(path)
