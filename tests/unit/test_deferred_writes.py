"""RunStore.defer (tracking/ops.py): what need not be a request of its own goes with the run's
next log_batch, and is in MLflow before the run ends, a flushing barrier is answered, or
the writer stops. Against a real sqlite store and a real tracking-writer process."""

from __future__ import annotations

import pytest

from pgservice.tracking.ops import CreateRun, EndRun, LogMetrics, SetTags
from pgservice.tracking.run_store import RunStore
from pgservice.tracking.writer import TrackingWriter

PARAMS = {f"p{i}": str(i) for i in range(60)}


@pytest.fixture()
def uri(tmp_path):
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def _count_batches(store: RunStore) -> list:
    """The log_batch calls the store's (real) client makes, recorded as they pass."""
    calls = []
    real = store.client.log_batch

    def log_batch(run_id, metrics=(), params=(), tags=(), **kw):
        calls.append((len(metrics), len(params), len(tags)))
        return real(run_id, metrics=metrics, params=params, tags=tags, **kw)

    store.client.log_batch = log_batch
    return calls


def test_params_go_with_the_runs_first_write_in_one_request(uri):
    store = RunStore(uri)
    calls = _count_batches(store)
    CreateRun("rep0", "e", None, "r", {"a": "1"}, PARAMS).apply(store)
    run_id = store.runs["rep0"]
    assert store.client.get_run(run_id).data.params == {} and calls == []
    LogMetrics("rep0", [("m", 1.0, 5, 0), ("m", 2.0, 5, 1)], {"status": "solved"}).apply(store)
    run = store.client.get_run(run_id)
    assert run.data.params == PARAMS and run.data.tags["status"] == "solved" and run.data.metrics["m"] == 2.0
    assert calls == [(2, 60, 1)] and not store.deferred


def test_deferred_writes_are_done_before_the_run_ends(uri):
    store = RunStore(uri)
    CreateRun("rep0", "e", None, "r", {}, PARAMS).apply(store)
    run_id = store.runs["rep0"]
    store.defer(run_id, tags={"model_uri.actor": "models:/m-1"})
    EndRun("rep0", "FINISHED").apply(store)
    run = store.client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.params == PARAMS
    assert run.data.tags["model_uri.actor"] == "models:/m-1"


def test_a_write_larger_than_one_batch_is_split_within_mlflows_limits(uri):
    store = RunStore(uri)
    calls = _count_batches(store)
    CreateRun("rep0", "e", None, "r", {}, {f"p{i}": "x" for i in range(150)}).apply(store)
    SetTags("rep0", {f"t{i}": "y" for i in range(120)}).apply(store)
    LogMetrics("rep0", [("m", float(i), 5, i) for i in range(2500)]).apply(store)
    assert all(p <= 100 and t <= 100 and m + p + t <= 1000 for m, p, t in calls), calls
    run = store.client.get_run(store.runs["rep0"])
    assert len(run.data.params) == 150 and sum(k.startswith("t") for k in run.data.tags) == 120
    assert len(store.client.get_metric_history(run.info.run_id, "m")) == 2500


def _batches_by_run(store: RunStore) -> list:
    """(run key, metric points, tags) of each log_batch the store's (real) client makes."""
    calls = []
    real = store.client.log_batch
    keys = {v: k for k, v in store.runs.items()}

    def log_batch(run_id, metrics=(), params=(), tags=(), **kw):
        calls.append((keys[run_id], [(m.key, m.step) for m in metrics], {t.key: t.value for t in tags}))
        return real(run_id, metrics=metrics, params=params, tags=tags, **kw)

    store.client.log_batch = log_batch
    return calls


def test_a_merged_write_sends_one_request_a_run_however_many_parts_it_holds(uri):
    """A merged write holds a trial run's `progress` point of each report since the last one,
    each a part of its own, between the repetitions' parts: one log_batch a run, every point
    kept in its order."""
    from pgservice.tracking.ops import LogMetricsMany

    store = RunStore(uri)
    for key in ("set", "rep0", "rep1"):
        CreateRun(key, "e", None, key, {}, {}).apply(store)
    calls = _batches_by_run(store)
    parts = [LogMetrics("set", [("progress", float(i), 5, i)]) for i in range(17)]
    parts.insert(5, LogMetrics("rep0", [("sigma", 0.5, 5, 0), ("sigma", 0.4, 5, 1)]))
    parts.insert(9, LogMetrics("rep1", [("sigma", 0.3, 5, 0)]))
    parts.append(LogMetrics("rep0", [("sigma", 0.2, 5, 2)]))
    LogMetricsMany(parts).apply(store)
    assert calls == [("set", [("progress", i) for i in range(17)], {}),
                     ("rep0", [("sigma", 0), ("sigma", 1), ("sigma", 2)], {}), ("rep1", [("sigma", 0)], {})]
    history = store.client.get_metric_history(store.runs["set"], "progress")
    assert [(m.step, m.value) for m in history] == [(i, float(i)) for i in range(17)]
    assert [m.value for m in store.client.get_metric_history(store.runs["rep0"], "sigma")] == [0.5, 0.4, 0.2]


def test_a_tag_in_a_merged_write_is_written_after_everything_before_it_and_before_what_follows(uri):
    """The set's committed-update tag claims every run's points before it (a resumed trial
    skips what it claims): joining a run's parts never writes a claim before what it claims,
    nor a point after it before it; points without tags still go one request a run."""
    from pgservice.tracking.ops import LogMetricsMany

    store = RunStore(uri)
    for key in ("set", "rep0", "rep1"):
        CreateRun(key, "e", None, key, {}, {}).apply(store)
    calls = _batches_by_run(store)
    LogMetricsMany([
        LogMetrics("set", [("progress", 1.0, 5, 1)]),
        LogMetrics("rep0", [("sigma", 0.5, 5, 0)]),
        LogMetrics("rep1", [("sigma", 0.5, 5, 0)]),
        LogMetrics("set", [("progress", 2.0, 5, 2)], {"pgservice.committed_update": "2"}),
        LogMetrics("rep0", [("sigma", 0.4, 5, 1)]),
        LogMetrics("set", [("progress", 3.0, 5, 3)]),
        LogMetrics("rep0", [("sigma", 0.3, 5, 2)], {"status": "solved"}),
        LogMetrics("rep1", [("sigma", 0.3, 5, 1)]),
    ]).apply(store)
    assert calls == [
        ("rep0", [("sigma", 0)], {}), ("rep1", [("sigma", 0)], {}),
        ("set", [("progress", 1), ("progress", 2)], {"pgservice.committed_update": "2"}),
        ("set", [("progress", 3)], {}), ("rep0", [("sigma", 1), ("sigma", 2)], {"status": "solved"}),
        ("rep1", [("sigma", 1)], {}),
    ]


def test_a_split_write_sends_its_tags_with_the_runs_last_points(uri):
    """A tag may claim the points before it (the set's committed update): a write split by
    MLflow's limits sends its tags only in the request with the run's last points."""
    store = RunStore(uri)
    CreateRun("set", "e", None, "r", {}, {f"p{i}": "x" for i in range(30)}).apply(store)
    calls = _count_batches(store)
    LogMetrics("set", [("progress", float(i), 5, i) for i in range(2500)],
               {"pgservice.committed_update": "2500", **{f"t{i}": "y" for i in range(120)}}).apply(store)
    assert all(p <= 100 and t <= 100 and m + p + t <= 1000 for m, p, t in calls), calls
    last_points = max(i for i, (m, _, _) in enumerate(calls) if m)
    assert all(t == 0 for _, _, t in calls[:last_points]) and calls[last_points][2] > 0, calls
    run = store.client.get_run(store.runs["set"])
    assert run.data.tags["pgservice.committed_update"] == "2500" and len(run.data.params) == 30
    assert len(store.client.get_metric_history(run.info.run_id, "progress")) == 2500


def test_a_barrier_answers_once_the_deferred_writes_are_in_mlflow(uri):
    from mlflow import MlflowClient

    writer = TrackingWriter(uri, retry_seconds=10)
    try:
        writer.send(CreateRun("rep0", "e", None, "r", {}, PARAMS))
        token = writer.ask()  # answered without flushing: the run exists, its params wait
        runs = writer.answered(token, wait=True, timeout=120)
        run_id = runs["rep0"]
        assert MlflowClient(uri).get_run(run_id).data.params == {}
        writer.barrier(timeout=120)
        assert MlflowClient(uri).get_run(run_id).data.params == PARAMS
    finally:
        writer.close(timeout=120)
