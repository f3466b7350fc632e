"""The writer's bulk metric path leaves what MLflow's own log_batch leaves, row for row.

The same batches go into two runs of one store, one run by `MlflowClient.log_batch`, the other
by tracking/bulk_metrics.py; the metrics and latest-metrics tables must then hold the same
rows for both, and MLflow must read the same history and summary back. On a sqlite store and
on this machine's PostgreSQL. The batches are the awkward cases: points repeated within a
batch and across batches (a retried write), NaN and +-inf, steps out of order, a later
timestamp or a larger value at the same step, numpy floats, several keys. (MLflow's sqlite
store writes a numpy integer timestamp as a blob; the bulk path stores numbers: checked apart.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mlflow import MlflowClient
from mlflow.entities import Metric
from mlflow.exceptions import MlflowException
from sqlalchemy import create_engine, text

from pgservice.tracking.bulk_metrics import BulkMetrics
from pgservice.tracking.ops import (
    MERGE_POINTS,
    CreateRun,
    LogMetrics,
    LogMetricsMany,
    RunStore,
    SetTags,
    merge_metrics,
)
from pgservice.tracking.writer import TrackingWriter
from tests.servers import PostgresDatabase

TS = 1_765_000_000_000


def batches() -> list[list[tuple]]:
    rng = np.random.default_rng(7)
    big = [("train_return", float(rng.integers(8, 500)), TS + i // 50, i) for i in range(2500)]
    return [
        big[:1200],
        [("train_return", 9.0, TS, 3), ("train_return", 9.0, TS, 3),  # repeated inside a batch
         ("sigma", float("nan"), TS, 10), ("sigma", float("nan"), TS, 10),
         ("loss", float("inf"), TS, 1), ("loss", -float("inf"), TS, 2)],
        big[1000:2500],  # overlaps the first: a retried write re-sends its points
        [("loss", 5.0, TS + 9, 2), ("loss", 4.0, TS + 9, 2), ("loss", 4.0, TS + 10, 2),  # same step, later ts
         ("late", 1.0, TS, 50), ("late", 2.0, TS, 40), ("late", 3.0, TS, 50),  # out of order, larger value
         ("np", np.float64(0.25), TS, 1), ("np", np.float64(0.5), TS, 1)],
        [("late", 0.5, TS - 5, 50), ("sigma", 0.1, TS, 9), ("sigma", float("nan"), TS + 1, 10)],
        [("train_return", 500.0, TS + 100, 2499)],
    ]


def table(engine, name: str, run_id: str) -> list[tuple]:
    with engine.connect() as conn:
        rows = conn.execute(text(f"SELECT key, value, timestamp, step, is_nan FROM {name} WHERE run_uuid = :r"),
                            {"r": run_id}).all()
    return sorted((k, float(v), int(ts), int(s), bool(n)) for k, v, ts, s, n in rows)


def history(client, run_id: str, key: str) -> list[str]:
    """A metric's points as MLflow reads them back, sorted (repr: NaN equals NaN)."""
    return sorted(repr((m.value, m.timestamp, m.step)) for m in client.get_metric_history(run_id, key))


def compare(uri: str, engine_uri: str) -> None:
    client = MlflowClient(uri)
    exp = client.create_experiment("bulk")
    by_mlflow = client.create_run(exp).info.run_id
    by_bulk = client.create_run(exp).info.run_id
    other_mlflow, other_bulk = client.create_run(exp).info.run_id, client.create_run(exp).info.run_id
    bulk = BulkMetrics.for_client(client)
    assert bulk is not None
    for batch in batches():
        shifted = [(k, v + 1.0, ts + 7, step) for k, v, ts, step in reversed(batch)]
        client.log_batch(by_mlflow, metrics=[Metric(*m) for m in batch])
        client.log_batch(other_mlflow, metrics=[Metric(*m) for m in shifted])
        if len(batch) > 10:
            bulk.log(by_bulk, batch)
            bulk.log(other_bulk, shifted)
        else:  # two runs in one transaction, as a merged write
            bulk.log_many([(by_bulk, batch), (other_bulk, shifted)])
    engine = create_engine(engine_uri)
    try:
        for name in ("metrics", "latest_metrics"):
            for mine, theirs in ((by_bulk, by_mlflow), (other_bulk, other_mlflow)):
                expected = table(engine, name, theirs)
                assert expected, name
                assert table(engine, name, mine) == expected, name
    finally:
        engine.dispose()
    a, b = client.get_run(by_mlflow).data.metrics, client.get_run(by_bulk).data.metrics
    assert a.keys() == b.keys() and all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a)
    for key in a:
        assert history(client, by_bulk, key) == history(client, by_mlflow, key), key

    bulk.log(by_bulk, [("np32", np.float32(0.25), np.int64(TS), np.int64(3))])
    assert [(m.value, m.timestamp, m.step) for m in client.get_metric_history(by_bulk, "np32")] == [(0.25, TS, 3)]

    # What MLflow refuses, the bulk path refuses with the same error codes.
    with pytest.raises(MlflowException) as missing:
        bulk.log("0" * 32, [("x", 1.0, TS, 0)])
    assert missing.value.error_code == "RESOURCE_DOES_NOT_EXIST"
    client.delete_run(by_bulk)
    with pytest.raises(MlflowException) as deleted:
        bulk.log(by_bulk, [("x", 1.0, TS, 0)])
    assert deleted.value.error_code == "INVALID_PARAMETER_VALUE"
    for bad in [("x", "1", TS, 0), ("x", True, TS, 0), ("x", 1.0, -1, 0), ("bad/../key", 1.0, TS, 0),
                ("k" * 251, 1.0, TS, 0), ("x", 1.0, TS, 0.5), ("x", 1.0, float("inf"), 0)]:
        with pytest.raises(MlflowException):
            bulk.log(by_mlflow, [bad])


def test_sqlite_rows_match_log_batch(tmp_path):
    db = tmp_path / "mlflow.db"
    compare(f"sqlite:///{db}", f"sqlite:///{db}")


def test_postgresql_rows_match_log_batch():
    db = PostgresDatabase().create()
    try:
        compare(db.uri, db.uri)
    finally:
        db.drop()


def test_writer_store_uses_bulk_path_for_sql_only(tmp_path, monkeypatch):
    """A RunStore on sqlite writes LogMetrics through the bulk path (and MLflow reads them);
    with PGSERVICE_BULK_METRICS=0, through MLflow's log_batch."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    for setting, bulk in (("1", True), ("0", False)):
        monkeypatch.setenv("PGSERVICE_BULK_METRICS", setting)
        store = RunStore(uri)
        run = store.client.create_run(store.client.create_experiment(f"e{setting}")).info.run_id
        store.runs["rep0"] = run
        LogMetrics("rep0", [("train_return", float(i), TS, i) for i in range(1500)]).apply(store)
        assert bool(store._bulk) is bulk
        assert len(store.client.get_metric_history(run, "train_return")) == 1500
        assert store.client.get_run(run).data.metrics["train_return"] == 1499.0
    assert BulkMetrics.for_client(MlflowClient("http://127.0.0.1:9")) is None


def test_merge_keeps_order_and_what_is_written():
    a, b, c = LogMetrics("rep0", [("x", 1.0, TS, 0)]), LogMetrics("rep1", [("x", 2.0, TS, 0)]), SetTags("set", {"t": "1"})
    d = LogMetrics("rep0", [("x", 3.0, TS, 1)])
    merged = merge_metrics([a, b, c, d, LogMetricsMany([b]), c])
    assert [type(op).__name__ for op in merged] == ["LogMetricsMany", "SetTags", "LogMetricsMany", "SetTags"]
    assert merged[0].parts == [a, b] and merged[2].parts == [d, b]
    big = LogMetrics("rep2", [("x", 0.0, TS, i) for i in range(MERGE_POINTS)])
    assert [type(op).__name__ for op in merge_metrics([a, big, b])] == ["LogMetrics", "LogMetrics", "LogMetrics"]


def test_one_transaction_for_many_runs_fails_whole(tmp_path):
    """Merged writes are one transaction: a deleted run among them fails them all, nothing
    half-written (the writer's retry then reports it, as for a single run)."""
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("bulk")
    live, gone = (client.create_run(exp).info.run_id for _ in range(2))
    client.delete_run(gone)
    bulk = BulkMetrics.for_client(client)
    with pytest.raises(MlflowException):
        bulk.log_many([(live, [("x", 1.0, TS, 0)]), (gone, [("x", 1.0, TS, 0)])])
    assert client.get_metric_history(live, "x") == []
    bulk.log_many([(live, [("x", 1.0, TS, 0), ("y", 2.0, TS, 0)]), (live, [("x", 3.0, TS, 1)])])
    assert client.get_run(live).data.metrics == {"x": 3.0, "y": 2.0}


def test_writer_process_merges_waiting_metrics(tmp_path):
    """A real writer process given many small metric and tag writes at once (queued while it
    starts, so it merges them: _merge_waiting's own test below) writes all of them, each tag's
    last value, and the tag written after them last."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    writer = TrackingWriter(uri)
    try:
        writer.send(CreateRun("rep0", "merge", None, "a", {}, {}))
        writer.send(CreateRun("rep1", "merge", None, "b", {}, {}))
        for i in range(300):
            writer.send(LogMetrics(f"rep{i % 2}", [("train_return", float(i), TS, i)]))
            writer.send(SetTags("rep0", {"committed": str(i)}))
        writer.send(SetTags("rep0", {"after": "metrics"}))
        runs = writer.barrier()
    finally:
        writer.close()
    client = MlflowClient(uri)
    for j in (0, 1):
        steps = [m.step for m in client.get_metric_history(runs[f"rep{j}"], "train_return")]
        assert sorted(steps) == list(range(j, 300, 2))
    tags = client.get_run(runs["rep0"]).data.tags
    assert tags["after"] == "metrics" and tags["committed"] == "299"


def test_merge_waiting_moves_only_metrics_ahead_of_tags():
    """The writer's merge of what waits: all metrics first, then each run's tags with their
    last values, and it stops at any other write (kept, to apply next)."""
    import queue

    from pgservice.tracking.ops import EndRun
    from pgservice.tracking.writer import _merge_waiting

    inbox = queue.Queue()
    waiting = [SetTags("set", {"c": "1"}), LogMetrics("rep1", [("x", 1.0, TS, 0)]), SetTags("set", {"c": "2", "d": "x"}),
               LogMetrics("rep0", [("x", 2.0, TS, 1)]), EndRun("rep0", "FINISHED"), LogMetrics("rep0", [])]
    for op in waiting:
        inbox.put(op)
    first = LogMetrics("rep0", [("x", 0.0, TS, 0)])
    ops, held = _merge_waiting(first, inbox)
    assert isinstance(ops[0], LogMetricsMany) and [p.key for p in ops[0].parts] == ["rep0", "rep1", "rep0"]
    assert ops[1:] == [SetTags("set", {"c": "2", "d": "x"})]
    assert held == waiting[4] and inbox.qsize() == 1

    # Tags come in the order of each run's last tag write: the committed update stays last.
    for op in [SetTags("set", {"committed": "1"}), SetTags("rep0", {"x": "y"}), SetTags("set", {"committed": "2"})]:
        inbox.put(op)
    inbox.get()  # the EndRun's follower from above
    ops, held = _merge_waiting(LogMetrics("rep0", [("x", 0.0, TS, 5)]), inbox)
    assert ops[1:] == [SetTags("rep0", {"x": "y"}), SetTags("set", {"committed": "2"})] and held is None
