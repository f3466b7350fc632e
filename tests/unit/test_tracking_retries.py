"""The tracking writer's retry rules, on real stores: what counts as transient, one outage
window, nothing written after a write that failed for good, run creation at most once, and
a restored trial's reporter not re-sending steps MLflow holds."""

from __future__ import annotations

import time

import pytest
from mlflow.exceptions import MlflowException, RestException

from pgservice.engine.config import build_config
from pgservice.tracking.errors import transient
from pgservice.tracking.ops import METRIC_OPS, CreateRun, EndRun, SetTags
from pgservice.tracking.reporter import MlflowReporter
from pgservice.tracking.retry import RetryingApplier
from pgservice.tracking.run_store import RunStore
from pgservice.tracking.schema import Tag

DUPLICATE_TAG, TOKEN_TAG = Tag.DUPLICATE_OF, Tag.CREATE_TOKEN


@pytest.mark.parametrize("err,expected", [
    (MlflowException("API request to http://x failed with exception ConnectionRefused"), True),
    (RestException({"error_code": "TEMPORARILY_UNAVAILABLE", "message": "503"}), True),
    (RestException({"error_code": "RESOURCE_DOES_NOT_EXIST", "message": "no run"}), False),
    (RestException({"error_code": "INVALID_PARAMETER_VALUE", "message": "bad"}), False),
    (ConnectionRefusedError(), True),
    (TimeoutError(), True),
    (PermissionError("read-only"), False),
    (ValueError("bug"), False),
])
def test_transient_classification(err, expected):
    assert transient(err) is expected


def test_server_down_past_the_window_fails_once_and_writes_nothing_after(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")  # as the writer process sets it
    handler = RetryingApplier(RunStore("http://127.0.0.1:9"), retry_seconds=1.0)  # nothing listens on port 9
    handler.store.runs["set"] = "0" * 32
    started = time.monotonic()
    handler.apply(SetTags("set", {"a": "1"}))
    assert 1.0 <= time.monotonic() - started < 10
    assert len(handler.errors) == 1 and "did not take writes for 1 s" in handler.errors[0]
    started = time.monotonic()
    handler.apply(SetTags("set", {"b": "2"}))  # skipped at once: it would leave a gap
    assert time.monotonic() - started < 0.5 and len(handler.errors) == 1


def test_run_creation_is_idempotent_across_retries(tmp_path):
    handler = RetryingApplier(RunStore(f"sqlite:///{tmp_path / 'm.db'}"))
    store = handler.store
    tags = {"pgservice.kind": "trial"}
    op = CreateRun("set", "exp", None, "trial-x", tags, {"sigma": "0.1"})
    handler.apply(op)
    first = store.runs["set"]
    assert TOKEN_TAG in tags  # the token stays in the op's arguments
    store.retrying = True  # as if the response to the first attempt had been lost
    op.apply(store)
    assert store.runs["set"] == first
    exp = store.client.get_experiment_by_name("exp")
    assert len(store.client.search_runs([exp.experiment_id])) == 1


def test_a_late_committed_twin_of_a_retried_creation_is_deleted_when_the_run_ends(tmp_path):
    handler = RunStore(f"sqlite:///{tmp_path / 'm.db'}")
    CreateRun("other", "exp", None, "other", {}, {}).apply(handler)  # a run created on a first attempt
    tags = {"pgservice.kind": "repetition"}
    handler.retrying = True  # the first attempt timed out; nothing carries its token yet
    CreateRun("rep0", "exp", None, "rep-0", tags, {"seed": "1"}).apply(handler)
    ours = handler.runs["rep0"]
    exp = handler.client.get_experiment_by_name("exp")
    # Now the server commits the first attempt's request: a second run with the same token.
    twin = handler.client.create_run(exp.experiment_id, run_name="rep-0", tags=dict(tags)).info.run_id
    EndRun("other", "FINISHED").apply(handler)
    assert handler.client.get_run(twin).info.lifecycle_stage == "active"  # only rep0's end looks
    EndRun("rep0", "FINISHED").apply(handler)
    gone = handler.client.get_run(twin)
    assert gone.info.lifecycle_stage == "deleted" and gone.info.status == "KILLED"
    assert gone.data.tags[DUPLICATE_TAG] == ours
    kept = handler.client.get_run(ours)
    assert kept.info.lifecycle_stage == "active" and kept.info.status == "FINISHED"
    assert kept.data.params == {"seed": "1"}
    assert {r.info.run_id for r in handler.client.search_runs([exp.experiment_id])} == {ours, handler.runs["other"]}


class _Recorder:
    """Collects what a reporter sends, in place of the writer process."""

    def __init__(self) -> None:
        self.sent: list[tuple] = []

    def send(self, op) -> None:
        self.sent.append(op)

    def barrier(self, timeout: float | None = None) -> dict:
        return {}


def test_restored_reporter_sends_only_steps_past_what_mlflow_holds():
    config = build_config({"algo": "reinforce", "repetitions": 1, "budget": 100})
    writer = _Recorder()
    rep = MlflowReporter(writer, config, deferred=True)
    rep.logged_steps = {"rep0": {"train_return": 41, "sigma": 40, "train_episodes": 0}}
    rep.log_metrics("rep0", [("train_return", 1.0, 5, s) for s in range(38, 46)]
                    + [("sigma", 0.1, 5, 40), ("sigma", 0.1, 5, 50), ("train_episodes", 100.0, 5, 0),
                       ("validation_mean", 480.0, 5, 1)])
    rep.log_metrics("rep0", [("train_return", 1.0, 5, 30)])  # all held: not sent
    rep.commit()
    parts = [p for op in writer.sent if isinstance(op, METRIC_OPS) for p in op.parts]
    metrics = [p for p in parts if p.key == "rep0"]
    assert len(metrics) == 1
    # the commit's committed-update tag goes with the set's part, the write's last
    assert parts[-1].key == "set" and "pgservice.committed_update" in parts[-1].tags
    kept = [(m[0], m[3]) for m in metrics[0].metrics]
    assert kept == [("train_return", s) for s in range(42, 46)] + [("sigma", 50), ("validation_mean", 1)]
