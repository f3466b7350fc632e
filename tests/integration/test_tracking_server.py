"""`train` and `tune` against a real MLflow tracking server over HTTP (sqlite backend here;
the PostgreSQL-backed topology is in test_cluster)."""

import json

import gymnasium as gym
import pytest
import torch
import yaml

from tests.conftest import episodes_of, run_cli
from tests.integration.test_tune import FAST_SPACE
from tests.own_models import assert_is_the_runs_model
from tests.servers import MlflowServer

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow-server")
    srv = MlflowServer(f"sqlite:///{root / 'server.db'}", root / "artifacts", root / "server.log").start()
    yield srv
    srv.stop()


def test_tune_over_http_and_model_from_server(server, tmp_path):
    from mlflow import MlflowClient

    space = tmp_path / "space.yaml"
    space.write_text(yaml.safe_dump(FAST_SPACE))
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "2", "--repetitions", "1",
                    "--name", "h1", "--tracking-uri", server.uri, "--experiment", "over-http", "--no-progress",
                    "--output", "out.json"], tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert not (tmp_path / "mlruns" / "mlflow.db").exists(), "nothing may go to the embedded store"
    out = json.loads((tmp_path / "out.json").read_text())
    client = MlflowClient(server.uri)
    exp = client.get_experiment_by_name("over-http")
    runs = client.search_runs([exp.experiment_id])
    kinds = [r.data.tags.get("pgservice.kind") for r in runs]
    assert sorted(kinds) == ["repetition", "repetition", "sweep", "trial", "trial"]
    assert all(r.info.status == "FINISHED" for r in runs)
    rep_id = out["trials"][0]["repetitions"][0]["mlflow_run_id"]
    assert episodes_of(client, rep_id) == list(range(out["trials"][0]["repetitions"][0]["train_episodes"]))
    import mlflow

    mlflow.set_tracking_uri(server.uri)
    rep = client.get_run(rep_id)
    actor = mlflow.pytorch.load_model(rep.data.tags["model_uri.actor"])  # through the server
    env = gym.make_vec("CartPole-v1", num_envs=4)
    obs, _ = env.reset(seed=1)
    env.close()
    with torch.no_grad():
        assert actor(torch.as_tensor(obs)).shape == (4, 2)
    assert_is_the_runs_model(rep, actor, observations=obs)  # the repetition's own actor
    versions = client.search_model_versions("name = 'pgservice-CartPole-v1-reinforce'")
    assert len(versions) == 1


def test_train_over_http(server, tmp_path):
    from mlflow import MlflowClient

    proc = run_cli(["train", "--repetitions", "2", "--budget", "100", "--tracking-uri", server.uri, "--experiment",
                    "train-http", "--no-progress", "--output", "o.json", "--no-log-models"], tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "o.json").read_text())
    client = MlflowClient(server.uri)
    for rep in out["repetitions"]:
        run = client.get_run(rep["mlflow_run_id"])
        assert run.info.status == "FINISHED" and run.data.metrics["train_episodes"] == 100
