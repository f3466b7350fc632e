"""benchmarks/tracking_load.py, small and real: a `pgservice train`'s recorded write stream,
replayed into an MLflow server on PostgreSQL as two concurrent streams, leaves in the server
what the recording's own store holds (per stream), and the server's CPU is read."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from tests.servers import PostgresCpu, tree_cpu_seconds

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
# Tags that name ids, tokens or the writing process: not the recorded content.
VOLATILE_TAGS = ("pgservice.create_token", "mlflow.parentRunId", "mlflow.user", "mlflow.source.name",
                 "mlflow.source.type", "mlflow.source.git.commit", "mlflow.log-model.history")


def _tracking_load():
    spec = importlib.util.spec_from_file_location("tracking_load", REPO / "benchmarks" / "tracking_load.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("tracking_load", module)
    spec.loader.exec_module(module)
    return module


def _artifacts(client, run_id: str, path: str | None = None) -> list[str]:
    out = []
    for f in client.list_artifacts(run_id, path):
        out += _artifacts(client, run_id, f.path) if f.is_dir else [f.path]
    return sorted(out)


def _content(uri: str, experiment: str, tmp: Path) -> dict:
    """Per run name: status, params, tags (less VOLATILE_TAGS; the parent by name), every
    metric's (step, value) history, and its artifacts (JSON ones by content)."""
    import mlflow
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    names = {r.info.run_id: r.info.run_name for r in runs}
    out = {}
    for run in runs:
        tags = {k: v for k, v in run.data.tags.items() if k not in VOLATILE_TAGS}
        parent = run.data.tags.get("mlflow.parentRunId")
        metrics = {k: sorted((m.step, m.value) for m in client.get_metric_history(run.info.run_id, k))
                   for k in run.data.metrics}
        files = _artifacts(client, run.info.run_id)
        json_files = {}
        for f in files:
            if f.endswith(".json"):
                local = mlflow.artifacts.download_artifacts(run_id=run.info.run_id, artifact_path=f,
                                                            dst_path=str(tmp / run.info.run_id), tracking_uri=uri)
                json_files[f] = json.loads(Path(local).read_text())
        assert run.info.run_name not in out, f"two runs named {run.info.run_name}"
        out[run.info.run_name] = {"status": run.info.status, "params": dict(run.data.params), "tags": tags,
                                  "parent": names.get(parent, parent and "?"), "metrics": metrics,
                                  "artifacts": files, "json": json_files}
    return out


def test_replayed_stream_reproduces_the_recorded_store(tmp_path):
    tl = _tracking_load()
    experiment = "recorded"
    got, files = tl.record(["train", "--algo", "reinforce", "--repetitions", "2", "--budget", "200", "--no-log-models",
                            # a criterion reached: validations
                            "--criterion", "15", "--criterion-window", "10", "--validation-episodes", "50",
                            "--no-progress", "--experiment", experiment, "--output", "out.json"],
                           tmp_path, tmp_path / "recording")
    assert len(files) == 1 and files[0].name.startswith("writer-"), files  # train: one writer for both repetitions
    ops = tl.read_stream(files[0])
    kinds = {tl.kind(op) for _, op in ops}
    # (a repetition's status tags go with its end's LogMetrics; the series as a LogCurve)
    assert {"CreateRun", "LogMetrics", "LogCurve", "LogDict", "LogHistogram", "EndRun"} <= kinds, kinds
    assert any(tl.is_metric(op) for _, op in ops), kinds
    assert sum(1 for _, op in ops if tl.kind(op) == "CreateRun") == 3  # the set and 2 repetitions
    assert got["client_cpu"] > 0
    source_uri = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    source = _content(source_uri, experiment, tmp_path / "source")
    assert len(source) == 3 and all(r["metrics"] for r in source.values())
    assert any(f.endswith(".json") for r in source.values() for f in r["artifacts"])  # a validation's returns
    assert any(f.endswith(".png") for r in source.values() for f in r["artifacts"])  # its histogram

    server = tl.Server(tmp_path / "server", "plain").start()
    try:
        assert tree_cpu_seconds(server.server.pid) > 0
        warm_rows = server.metric_rows()  # the server's warm-up requests' own points
        result = tl.replay(server, [ops, ops], paced=True, label="test")
        assert not result["errors"], result["errors"]
        assert result["streams"] == 2 and result["ops"] >= 2 * (len(ops) // 2)
        # the server did work, and the readers saw it
        assert result["server_cpu"]["mlflow"] > 0, result["server_cpu"]
        assert result["server_cpu"]["postgres"] > 0, result["server_cpu"]
        assert result["latency"]["p95_ms"] > 0 and result["wall"] >= ops[-1][0]
        assert result["requests"] > 0 and result["request_latency"]["p95_ms"] > 0
        assert len(set(result["experiments"])) == 2
        for i, name in enumerate(result["experiments"]):
            replayed = _content(server.uri, name, tmp_path / f"replayed{i}")
            assert set(replayed) == set(source)
            for run_name, want in source.items():
                assert replayed[run_name] == want, run_name
        points = sum(len(h) for r in source.values() for h in r["metrics"].values())
        assert server.metric_rows() - warm_rows == 2 * points
    finally:
        server.stop()
    assert PostgresCpu().seconds() > 0
