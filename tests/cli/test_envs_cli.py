"""Any Gymnasium env through the commands: presets, a user's own env (module:id) through
`train` and `tune`, env-named experiments, and bad env input (one line, exit 2)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml

from tests.cli.test_bad_input import check_one_line_exit_2
from tests.conftest import REPO, curve_of, run_cli

pytestmark = pytest.mark.slow

# tests/toy_envs.py is importable as tests.toy_envs by every process (Ray's workers inherit it)
WITH_TESTS = {"PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
CORRIDOR = "tests.toy_envs:Corridor-v0"


def _client(cwd):
    from mlflow import MlflowClient

    return MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")


def test_user_env_trains_through_train(tmp_path):
    proc = run_cli(["train", "--env", CORRIDOR, "--repetitions", "2", "--budget", "300", "--validation-episodes", "50",
                    "--criterion-window", "20", "--sigma", "0.1", "--lr-actor", "0.01", "--update-every", "5",
                    "--output", "out.json", "--no-progress"],
                   tmp_path, env=WITH_TESTS)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["config"]["env"] == CORRIDOR
    assert out["config"]["validation_threshold"] == 0.5  # the env's own reward_threshold
    assert out["config"]["criterion"] == 0.5  # criterion = threshold where no preset says otherwise
    # the corridor is short: both repetitions learn to walk out within the budget
    assert [r["status"] for r in out["repetitions"]] == ["solved", "solved"], out["repetitions"]
    client = _client(tmp_path)
    exp = client.get_experiment_by_name("pgservice-train-Corridor-v0")
    assert exp is not None
    runs = client.search_runs([exp.experiment_id])
    assert {r.data.params["env"] for r in runs} == {CORRIDOR}


def test_user_env_trains_through_tune(tmp_path):
    proc = run_cli(["tune", "--env", CORRIDOR, "--algo", "reinforce", "--num-samples", "2", "--repetitions", "2",
                    "--budget", "200", "--validation-episodes", "20", "--no-progress", "--output", "out.json",
                    "--no-log-models"], tmp_path, timeout=900, env=WITH_TESTS)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads((tmp_path / "out.json").read_text())
    assert len(table["trials"]) == 2 and all(t["status"] == "TERMINATED" for t in table["trials"]), table["trials"]
    client = _client(tmp_path)
    exp = client.get_experiment_by_name("pgservice-tune-Corridor-v0-reinforce")
    assert exp is not None
    reps = client.search_runs([exp.experiment_id], "tags.`pgservice.kind` = 'repetition'")
    assert len(reps) == 4 and {r.data.params["env"] for r in reps} == {CORRIDOR}
    trained = {r["mlflow_run_id"]: r for t in table["trials"] for r in t["repetitions"]}
    assert set(trained) == {r.info.run_id for r in reps}
    for rep in reps:  # each trained in the corridor: every episode of its series is a corridor walk
        result = trained[rep.info.run_id]
        assert result["status"] in ("solved", "failed") and result["reason"] != "error", result
        curve = curve_of(client, rep.info.run_id)
        assert 0 < result["train_episodes"] <= 200
        assert curve["episode"].tolist() == list(range(result["train_episodes"]))
        # out at step L: 1 - 0.02 (L - 1), L >= 5 (it starts 5 to 7 steps from the exit); still
        # inside at the 20-step limit: -0.02 x 20
        length, ret = curve["length"].to_numpy(), curve["return"].to_numpy()
        timed_out = (length == 20) & np.isclose(ret, -0.4)
        assert (length >= 5).all() and (np.isclose(ret, 1.0 - 0.02 * (length - 1)) | timed_out).all(), curve


def test_preset_fills_train_and_names_the_experiment(tmp_path):
    preset = yaml.safe_load((REPO / "tune_configs" / "envs" / "Acrobot-v1.yaml").read_text())
    proc = run_cli(["train", "--env", "Acrobot-v1", "--algo", "actor-critic", "--repetitions", "1", "--budget", "100",
                    "--validation-episodes", "5", "--output", "out.json", "--no-progress", "--no-log-models"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = json.loads((tmp_path / "out.json").read_text())["config"]
    given = {"budget", "repetitions", "validation_episodes"}
    for key, value in {**preset["fixed"], **preset["actor-critic"]["selected"]}.items():
        if key in given:
            continue
        assert cfg[key] == (list(value) if isinstance(value, tuple) else value), key
    assert _client(tmp_path).get_experiment_by_name("pgservice-train-Acrobot-v1") is not None


def test_tune_env_takes_the_preset_space(tmp_path):
    proc = run_cli(["tune", "--env", "Acrobot-v1", "--algo", "actor-critic", "--num-samples", "1", "--repetitions", "1",
                    "--budget", "100", "--validation-episodes", "5", "--no-progress", "--no-log-models"], tmp_path,
                   timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    client = _client(tmp_path)
    exp = client.get_experiment_by_name("pgservice-tune-Acrobot-v1-actor-critic")
    assert exp is not None
    sweep = client.search_runs([exp.experiment_id], "tags.`pgservice.kind` = 'sweep'")[0]
    assert sweep.data.params["space_file"].endswith("tune_configs/envs/Acrobot-v1.yaml")
    assert set(json.loads(sweep.data.params["space"])) >= {"lr_actor", "lr_critic", "depth"}
    trial = client.search_runs([exp.experiment_id], "tags.`pgservice.kind` = 'trial'")[0]
    assert float(trial.data.params["validation_threshold"]) == -100.0


BAD_ENVS = [
    (["train", "--env", "CarRacing-v3"], "images"),
    (["train", "--env", "FrozenLake-v1"], "flat Box"),
    (["train", "--env", "tests.toy_envs:CorridorDict-v0"], "Dict observations"),
    (["train", "--env", "tests.toy_envs:CorridorUnbounded-v0"], "unbounded"),
    (["train", "--env", "tests.toy_envs:FakeLander-v0"], "pgservice[box2d]"),
    (["train", "--env", "tests.toy_envs:CorridorNoThreshold-v0"], "set criterion and validation_threshold"),
    (["train", "--env", "tests.toy_envs:Corridor-v0", "--env-backend", "envpool"], "EnvPool has no"),
    (["train", "--env", "no_such_module:Env-v0"], "cannot import 'no_such_module'"),
    (["train", "--env", "CartPole-v1", "--action-std", "learned"], "for Box actions"),
    (["train", "--env", "Pendulum-v1", "--action-scale", "1,2"], "action_scale"),
    (["tune", "--algo", "reinforce", "--env", "tests.toy_envs:CorridorDict-v0"], "Dict observations"),
    (["tune", "--algo", "reinforce", "--env", "CarRacing-v3"], "images"),
]


@pytest.mark.parametrize(("args", "needle"), BAD_ENVS, ids=lambda x: " ".join(x) if isinstance(x, list) else x)
def test_bad_env_is_one_line_exit_2(tmp_path, args, needle):
    proc = run_cli([*args, "--no-progress"], tmp_path, env=WITH_TESTS)
    check_one_line_exit_2(proc, needle)


def test_envpool_not_installed_is_one_line_exit_2(tmp_path):
    """A Python where `import envpool` fails (a module of that name that raises ImportError
    shadows the real one): env_backend envpool names the extra to install."""
    shadow = tmp_path / "shadow"
    shadow.mkdir()
    (shadow / "envpool.py").write_text("raise ImportError('envpool is not installed here')\n")
    proc = run_cli(["train", "--env", "Acrobot-v1", "--env-backend", "envpool", "--no-progress"], tmp_path,
                   env={"PYTHONPATH": str(shadow)})
    check_one_line_exit_2(proc, "pgservice[envpool]")
    # auto falls back to Gymnasium's SyncVectorEnv without it: the backend auto resolves to
    # in that Python (what the trainer builds its pool with), and train trains on it
    probe = ("from pgservice.engine.envs import describe_env; "
             "i = describe_env('Acrobot-v1', 'auto'); print(i.backend, i.native_vector_env)")

    def resolved(pythonpath: str) -> str:
        got = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": pythonpath}, timeout=300)
        assert got.returncode == 0, got.stderr[-2000:]
        return got.stdout.strip().splitlines()[-1]

    assert resolved(os.pathsep.join([str(shadow), str(REPO)])) == "gymnasium False"  # gym.make_vec: SyncVectorEnv
    if importlib.util.find_spec("envpool") is not None:  # installed (the envpool extra): auto takes it otherwise
        assert resolved(str(REPO)) == "envpool False"
    proc = run_cli(["train", "--env", "Acrobot-v1", "--repetitions", "1", "--budget", "100", "--validation-episodes",
                    "5", "--no-progress", "--no-log-models", "--output", "out.json"], tmp_path,
                   env={"PYTHONPATH": str(shadow)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["repetitions"][0]["train_episodes"] >= 100, out["repetitions"][0]


def test_box_actor_is_logged_as_unclipped_mean_actions(tmp_path):
    """A continuous env's logged actor maps raw observations [N, 3] to mean actions [N, 1]
    (no softmax, not clipped), with a dynamic batch, loaded outside pgservice."""
    import mlflow
    import numpy as np
    import torch

    proc = run_cli(["train", "--env", "Pendulum-v1", "--algo", "actor-critic", "--repetitions", "1", "--budget", "100",
                    "--validation-episodes", "5", "--output", "out.json", "--no-progress"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_id = json.loads((tmp_path / "out.json").read_text())["repetitions"][0]["mlflow_run_id"]
    client = _client(tmp_path)
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    actor = mlflow.pytorch.load_model(client.get_run(run_id).data.tags["model_uri.actor"])
    for n in (1, 7, 64):
        obs = torch.as_tensor(np.random.default_rng(n).uniform(-8, 8, (n, 3)), dtype=torch.float32)
        out = actor(obs)
        assert out.shape == (n, 1)
    # far outside the training data the MLP is linear in its input: a raw mean, never clipped to [-2, 2]
    far = torch.as_tensor(np.random.default_rng(0).choice([-1e3, 1e3], (16, 3)), dtype=torch.float32)
    assert actor(far).abs().max() > 2.0
