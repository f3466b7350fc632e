"""The compose topology without Docker: PostgreSQL-backed MLflow server, a Ray head and a
worker node with token auth, all on 127.0.0.1, and `pgservice tune --address` against them."""

import json
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml

from tests.conftest import episodes_of, run_cli
from tests.integration.test_tune import FAST_SPACE
from tests.own_models import assert_is_the_runs_model
from tests.servers import MlflowServer, PostgresDatabase, RayCluster

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    root = tmp_path_factory.mktemp("stack")
    db = PostgresDatabase().create()
    server = MlflowServer(db.uri, root / "artifacts", root / "mlflow.log")
    cluster = RayCluster(root)
    try:
        server.start()
        cluster.start_head(cpus=1, dashboard=True)
        cluster.add_worker(cpus=1)
        yield {"root": root, "server": server, "cluster": cluster, "db": db}
    finally:
        cluster.stop()
        server.stop()
        db.drop()


def test_sweep_on_two_ray_nodes_tracked_on_the_postgres_backed_server(stack, tmp_path):
    from mlflow import MlflowClient

    server, cluster = stack["server"], stack["cluster"]
    nodes = cluster.nodes()
    assert len([n for n in nodes if n["alive"]]) == 2
    space = tmp_path / "space.yaml"
    space.write_text(yaml.safe_dump(FAST_SPACE))
    env = {k: cluster.env[k] for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN")}
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "2", "--repetitions", "2",
                    "--name", "c1", "--address", cluster.address, "--tracking-uri", server.uri, "--experiment",
                    "cluster", "--max-concurrent", "2", "--no-progress", "--output", "out.json",
                    "--storage", str(tmp_path / "tune")], tmp_path, timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads((tmp_path / "out.json").read_text())
    client = MlflowClient(server.uri)
    exp = client.get_experiment_by_name("cluster")
    runs = client.search_runs([exp.experiment_id], max_results=100)
    trials = [r for r in runs if r.data.tags.get("pgservice.kind") == "trial"]
    reps = [r for r in runs if r.data.tags.get("pgservice.kind") == "repetition"]
    assert len(trials) == 2 and len(reps) == 4
    assert all(r.info.status == "FINISHED" for r in runs)
    # the trials ran on both nodes (each node offers one CPU, each trial takes one)
    used = {t.data.tags["pgservice.node_id"] for t in trials}
    assert used == {n["id"] for n in nodes if n["alive"]}
    for rep in reps:
        assert episodes_of(client, rep.info.run_id) == list(range(int(rep.data.metrics["train_episodes"])))
        attempts = int(rep.data.metrics["validation_attempts"])
        if attempts:
            names = {a.path for a in client.list_artifacts(rep.info.run_id, "validation")}
            assert f"validation/attempt_{attempts}_hist.png" in names
            assert f"validation/attempt_{attempts}.json" in names
        assert "model_uri.actor" in rep.data.tags
    # artifacts went through the server's proxy into its artifact destination
    assert any((stack["root"] / "artifacts").rglob("*.png"))
    import mlflow

    mlflow.set_tracking_uri(server.uri)
    # the model, read back through the server, plays CartPole and is the repetition's own actor
    actor = mlflow.pytorch.load_model(reps[0].data.tags["model_uri.actor"])
    envs = gym.make_vec("CartPole-v1", num_envs=8)
    obs, _ = envs.reset(seed=3)
    done = np.zeros(8, dtype=bool)
    seen = []
    for _ in range(500):
        with torch.no_grad():
            action = actor(torch.as_tensor(obs)).numpy().argmax(-1)
        seen.append(obs[~done])
        obs, r, term, trunc, _ = envs.step(action)
        done |= term | trunc
        if done.all():
            break
    envs.close()
    assert_is_the_runs_model(reps[0], actor, observations=np.concatenate(seen))
    assert out["registered_model"]["name"] == "pgservice-CartPole-v1-reinforce"


def test_tune_refuses_a_cluster_without_the_token(stack, tmp_path):
    """Token auth is on: a driver without the token cannot join."""
    space = tmp_path / "space.yaml"
    space.write_text(yaml.safe_dump(FAST_SPACE))
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "1", "--repetitions", "1",
                    "--address", stack["cluster"].address, "--tracking-uri", stack["server"].uri, "--no-progress"],
                   tmp_path, timeout=300, env={"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": "wrong-token"})
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and " INFO " not in ln]
    print("REFUSED:", proc.stderr[-1500:])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert lines[-1].startswith("pgservice tune: error: address: cannot join the Ray cluster"), lines
    from mlflow import MlflowClient

    assert MlflowClient(stack["server"].uri).get_experiment_by_name("pgservice-tune-reinforce") is None


AGENT_WAIT = 180  # seconds a submission waits for the head's job agent to come up


def test_ray_job_submit_to_the_head_runs_pgservice_and_needs_the_token(stack, tmp_path):
    """README: `ray job submit` to the head works (the dashboard's jobs API, token auth on)."""
    from mlflow import MlflowClient

    cluster, server = stack["cluster"], stack["server"]
    out = tmp_path / "job.json"
    entry = [sys.executable, "-m", "pgservice", "train", "--budget", "100", "--repetitions", "1", "--seed", "4",
             "--validation-episodes", "20", "--tracking-uri", server.uri, "--experiment", "jobs", "--output", str(out),
             "--no-progress", "--no-log-models"]
    submit = [cluster.ray, "job", "submit", "--address", cluster.dashboard, "--submission-id", "pgservice-job-1", "--",
              *entry]
    # The head's job agent starts after the dashboard answers; until it is up Ray refuses a
    # submission with "No available agent to submit job, please try again later" (seen on a
    # loaded 2-core machine): try again, as it says, for up to AGENT_WAIT seconds.
    deadline = time.monotonic() + AGENT_WAIT
    while True:
        proc = subprocess.run(submit, env=cluster.env, capture_output=True, text=True, timeout=600)
        if proc.returncode == 0 or "No available agent" not in proc.stderr or time.monotonic() > deadline:
            break
        time.sleep(5)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # the same submission with a wrong token, to the dashboard that just took the right one
    other = [a if a != "pgservice-job-1" else "pgservice-job-2" for a in submit]
    refused = subprocess.run(other, env={**cluster.env, "RAY_AUTH_TOKEN": "wrong-token"}, capture_output=True,
                             text=True, timeout=300)
    said = (refused.stdout + refused.stderr).lower()
    assert refused.returncode != 0 and "invalid authentication token" in said, said[-3000:]
    status = subprocess.run([cluster.ray, "job", "status", "--address", cluster.dashboard, "pgservice-job-1"],
                            env=cluster.env, capture_output=True, text=True, timeout=120)
    assert "Job 'pgservice-job-1' succeeded" in status.stdout + status.stderr, status.stdout + status.stderr
    summary = json.loads(out.read_text())
    assert len(summary["repetitions"]) == 1 and summary["repetitions"][0]["seed"] == 4
    client = MlflowClient(server.uri)
    exp = client.get_experiment_by_name("jobs")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 2 and all(r.info.status == "FINISHED" for r in runs)
    rep = next(r for r in runs if r.info.run_id == summary["repetitions"][0]["mlflow_run_id"])
    assert episodes_of(client, rep.info.run_id) == list(range(summary["repetitions"][0]["train_episodes"]))


LOCAL_AUTH = """
import os, subprocess, sys
import ray
from pgservice.orchestration.ray_cluster import init_ray
init_ray(None)  # the local Ray of `pgservice tune` without --address
gcs = ray._private.worker.global_worker.node.gcs_address
join = "import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False); print('JOINED')"
base = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
for label, env in (("wrong", {**base, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": "wrong-token"}),
                   ("right", {**base, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": open(os.path.expanduser(
                       "~/.ray/auth_token")).read().strip()})):
    p = subprocess.run([sys.executable, "-c", join, gcs], env=env, capture_output=True, text=True, timeout=120)
    print(label, "JOINED" in p.stdout, "AuthenticationError" in p.stderr)
ray.shutdown()
"""


def test_the_local_ray_takes_only_drivers_with_its_token(tmp_path):
    """README: the local Ray listens beyond loopback (Ray binds every interface) but token
    authentication, on by default, refuses a driver without the token. It runs while the
    module's `ray start` cluster is up: without --address, pgservice starts a Ray of its own
    (ray.init() alone would join that cluster, and refused the num_cpus it is given)."""
    proc = subprocess.run([sys.executable, "-c", LOCAL_AUTH], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(("wrong", "right"))]
    assert lines == ["wrong False True", "right True False"], proc.stdout[-2000:] + proc.stderr[-2000:]
