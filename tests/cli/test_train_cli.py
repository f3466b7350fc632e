"""`pgservice train`: a real run into the embedded MLflow store, and the model round trip."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml

from tests.conftest import curve_of, run_cli

# Scaled-down protocol so validation and retraining happen within a few hundred episodes.
FAST_YAML = {
    "algo": "actor-critic",
    "criterion": 20.0,
    "criterion_window": 20,
    "validation_episodes": 40,
    "validation_threshold": 25.0,
    "budget": 200,
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("train")
    cfg = cwd / "fast.yaml"
    cfg.write_text(yaml.safe_dump(FAST_YAML))
    proc = run_cli(
        ["train", "--config", str(cfg), "--repetitions", "2", "--seed", "3", "--output", "out.json", "--no-progress",
         "--experiment", "cli-test"],
        cwd,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return cwd, json.loads((cwd / "out.json").read_text()), proc


def test_output_json_schema(trained):
    _, out, _ = trained
    assert set(out) >= {"config", "wall_seconds", "repetitions"}
    assert out["config"]["algo"] == "actor-critic" and out["config"]["budget"] == 200
    assert out["config"]["depth"] == 100  # the report's selected set fills what the file leaves out
    assert [r["seed"] for r in out["repetitions"]] == [3, 4]
    for r in out["repetitions"]:
        assert r["status"] in ("solved", "failed")
        assert (r["reason"] is None) == (r["status"] == "solved")
        assert 0 < r["train_episodes"] <= 200
        assert all(isinstance(v, float) for v in r["validations"])
        assert isinstance(r["mlflow_run_id"], str) and len(r["mlflow_run_id"]) == 32


def test_mlflow_run_tree(trained):
    from mlflow import MlflowClient

    cwd, out, _ = trained
    db = cwd / "mlruns" / "mlflow.db"
    assert db.exists()
    client = MlflowClient(f"sqlite:///{db}")
    exp = client.get_experiment_by_name("cli-test")
    assert exp.artifact_location.startswith(f"file://{cwd / 'mlruns' / 'artifacts'}")
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("pgservice.kind") == "set"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0]
    assert parent.data.params["sigma"] == "0.0449" and parent.data.params["variant"] == "ac-full"
    assert parent.data.metrics["repetitions"] == 2
    for rep in out["repetitions"]:
        run = client.get_run(rep["mlflow_run_id"])
        assert run.info.status == "FINISHED"
        assert run.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert run.data.tags["status"] == rep["status"]
        assert run.data.tags["reason"] == (rep["reason"] or "")
        assert run.data.params["repetition_seed"] == str(rep["seed"])
        curve = curve_of(client, run.info.run_id)
        assert curve["episode"].tolist() == list(range(rep["train_episodes"]))
        assert (curve["return"] >= 8).all()  # CartPole episodes last at least 8 steps
        assert (curve["length"] == curve["return"]).all()  # CartPole: a reward of 1 a step
        assert curve["update"].tolist() == [e // 10 + 1 for e in range(rep["train_episodes"])]  # f = 10
        means = client.get_metric_history(run.info.run_id, "train_return_mean")
        assert "train_return" not in run.data.metrics and means
        assert max(m.step for m in means) == rep["train_episodes"]
        vals = client.get_metric_history(run.info.run_id, "validation_mean")
        got = [round(m.value, 4) for m in sorted(vals, key=lambda m: m.step)]
        assert got == [round(v, 4) for v in rep["validations"]]
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "validation")}
        for k in range(1, len(rep["validations"]) + 1):
            assert f"validation/attempt_{k}.json" in artifacts
            assert f"validation/attempt_{k}_hist.png" in artifacts
    assert any(rep["validations"] for rep in out["repetitions"]), "the fast protocol should validate"


def test_validation_artifact_holds_every_return(trained, tmp_path):
    from mlflow import MlflowClient

    cwd, out, _ = trained
    client = MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")
    rep = next(r for r in out["repetitions"] if r["validations"])
    path = client.download_artifacts(rep["mlflow_run_id"], "validation/attempt_1.json", str(tmp_path))
    data = json.loads(open(path).read())
    assert len(data["returns"]) == 40
    assert np.mean(data["returns"]) == pytest.approx(rep["validations"][0], rel=1e-5)
    png = client.download_artifacts(rep["mlflow_run_id"], "validation/attempt_1_hist.png", str(tmp_path))
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_logged_models_load_and_play_a_batch(trained):
    """The README's round trip: each repetition's actor and critic load from MLflow and play a
    batch of CartPole, and they are that repetition's own networks: the same outputs as the
    networks the engine hands over when the set is trained again (tests/own_models.py), on
    every observation of the batch and on fixed probes."""
    import mlflow
    from mlflow import MlflowClient

    from tests.own_models import assert_is_the_runs_model

    cwd, out, _ = trained
    uri = f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}"
    mlflow.set_tracking_uri(uri)
    for rep in out["repetitions"]:
        run = MlflowClient(uri).get_run(rep["mlflow_run_id"])
        actor = mlflow.pytorch.load_model(run.data.tags["model_uri.actor"])
        critic = mlflow.pytorch.load_model(run.data.tags["model_uri.critic"])
        for key in ("model_uri.actor", "model_uri.critic"):  # torch.export programs, not pickles
            local = Path(mlflow.artifacts.download_artifacts(artifact_uri=run.data.tags[key]))
            files = {f.name for f in (local / "data").iterdir()}
            assert files == {"model.pt2"}, files
        envs = gym.make_vec("CartPole-v1", num_envs=16)
        obs, _ = envs.reset(seed=0)
        seen = []
        alive = np.ones(16, dtype=bool)
        for _ in range(500):
            with torch.no_grad():
                probs = actor(torch.as_tensor(obs)).numpy()
                values = critic(torch.as_tensor(obs)).numpy()
            assert probs.shape == (16, 2) and values.shape == (16, 1)
            seen.append(obs[alive])
            obs, r, term, trunc, _ = envs.step(probs.argmax(-1))
            alive &= ~(term | trunc)
            if not alive.any():
                break
        envs.close()
        assert_is_the_runs_model(run, actor, critic, np.concatenate(seen))


def test_models_are_in_the_runs_experiment_with_params_and_validation_metrics(trained):
    from mlflow import MlflowClient

    cwd, out, proc = trained
    client = MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")
    exp = client.get_experiment_by_name("cli-test")
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"  # the UI opens it as training
    default = client.get_experiment_by_name("Default")
    assert not client.search_logged_models(experiment_ids=[default.experiment_id])
    models = client.search_logged_models(experiment_ids=[exp.experiment_id])
    assert sorted(m.name for m in models) == ["actor", "actor", "critic", "critic"]
    for rep in out["repetitions"]:
        run = client.get_run(rep["mlflow_run_id"])
        mine = [m for m in models if m.source_run_id == run.info.run_id]
        assert {m.model_id for m in mine} == {o.model_id for o in run.outputs.model_outputs}  # linked to the run
        for m in mine:
            assert m.params["sigma"] == "0.0449" and m.params["repetition_seed"] == str(rep["seed"])
            metrics = {x.key: x.value for x in m.metrics}
            assert metrics["train_episodes"] == rep["train_episodes"]
            if rep["validations"]:
                assert metrics["validation_last"] == pytest.approx(rep["validations"][-1], rel=1e-6)
        assert "seed" in run.info.run_name and "ac-full" in run.info.run_name  # named by what it is
    # The console: no library start-up chatter, and where to look next.
    assert "Creating initial MLflow database tables" not in proc.stdout + proc.stderr
    assert "/#/experiments/" in proc.stdout and "pgservice ui" in proc.stdout


def test_same_command_same_numbers(trained, tmp_path):
    cwd, out, _ = trained
    cfg = cwd / "fast.yaml"
    proc = run_cli(
        ["train", "--config", str(cfg), "--repetitions", "2", "--seed", "3", "--output", "again.json", "--no-progress",
         "--no-log-models"],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    again = json.loads((tmp_path / "again.json").read_text())

    def strip(o):
        return [{k: v for k, v in r.items() if k not in ("mlflow_run_id", "wall_seconds")} for r in o["repetitions"]]

    assert strip(again) == strip(out)


def test_flags_override_yaml(tmp_path):
    from pgservice.cli.train import merged_config

    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump({"algo": "actor-critic", "sigma": 0.1, "depth": 50}))
    cfg = merged_config(f, {"sigma": 0.03, "depth": None})
    assert (cfg.sigma, cfg.depth, cfg.gamma) == (0.03, 50, 0.995)


def test_tune_config_file_trains_its_selected_set(tmp_path):
    from pathlib import Path

    from pgservice.cli.train import merged_config

    repo = Path(__file__).resolve().parents[2]
    cfg = merged_config(repo / "tune_configs" / "reinforce.yaml", {})
    assert (cfg.algo, cfg.sigma, cfg.gamma, cfg.update_every, cfg.budget) == ("reinforce", 0.0671, 0.9975, 10, 10000)
    cfg = merged_config(repo / "tune_configs" / "actor_critic.yaml", {"budget": 500})
    assert (cfg.algo, cfg.sigma, cfg.depth, cfg.budget) == ("actor-critic", 0.0449, 100, 500)


@pytest.mark.parametrize("command,shown", [
    ("tune", ["[sqlite under ./mlruns]", "[pgservice-tune-<algo>]", "[a local Ray]", "[<algo>-<search>-<time>]"]),
    ("report", ["[the newest]", "[reports/<experiment>/]"]),
    ("train", ["[sqlite under ./mlruns]"]),
])
def test_help_shows_the_defaults_written_in_brackets(command, shown, tmp_path):
    proc = run_cli([command, "--help"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    text = " ".join(proc.stdout.split())  # help wraps long lines
    for default in shown:
        assert default in text, (default, proc.stdout)
