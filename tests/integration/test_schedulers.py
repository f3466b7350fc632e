"""`pgservice tune --scheduler`: Ray Tune's schedulers stop a set that cannot learn, on a real
local Ray and a real MLflow store; the stopped trial's runs, rows and report; a driver killed
after a stop and resumed keeps the stop and the scheduler's decisions.

The space: one set that learns within ~200 episodes (sigma 0.03) and one whose exploration
noise is so large that its policy stays random (sigma 20). With seed 1 random search samples
them good, bad, bad, bad, and one trial runs at a time, so ASHA's decisions are the same on
every run: at the first rung (60 episodes) the first two bad trials are below the cutoff; the
third ties with the median there and is stopped at the next rung (120).
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from tests.conftest import cli_env, episodes_of, run_cli

pytestmark = pytest.mark.slow

SPACE = {
    "algo": "reinforce",
    "fixed": {"budget": 600, "criterion": 60.0, "criterion_window": 20, "validation_episodes": 40,
              "validation_threshold": 50.0, "lr_actor": 0.01, "update_every": 10},
    "space": {"sigma": {"grid": [0.03, 20.0]}},
}
ARGS = ["--algo", "reinforce", "--space", "space.yaml", "--num-samples", "4", "--repetitions", "2", "--seed", "1",
        "--max-concurrent", "1", "--scheduler", "asha", "--grace-episodes", "60", "--reduction-factor", "2",
        "--report-episodes", "20", "--checkpoint-seconds", "2", "--no-progress"]
EXPECTED = [(0.03, "TERMINATED", None), (20.0, "PRUNED", 60), (20.0, "PRUNED", 60), (20.0, "PRUNED", 120)]


def client_for(cwd):
    from mlflow import MlflowClient

    return MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")


def decisions(out):
    return sorted((t["params"]["sigma"], t["status"], t["pruned_at_episode"]) for t in out["trials"])


def check_runs(client, out):
    """Completed trials FINISHED; stopped ones KILLED with the episode; every episode's metric once."""
    for t in out["trials"]:
        run = client.get_run(t["mlflow_run_id"])
        progress = sorted(m.step for m in client.get_metric_history(t["mlflow_run_id"], "progress"))
        assert progress == sorted(set(progress)) and progress[-1] == t["episodes_trained"], progress
        objective = [m.step for m in client.get_metric_history(t["mlflow_run_id"], "objective")]
        assert len(objective) == len(set(objective)), objective
        if t["status"] == "TERMINATED":
            assert run.info.status == "FINISHED" and "pgservice.pruned" not in run.data.tags
        else:
            assert run.info.status == "KILLED" and run.data.tags["pgservice.pruned"] == str(t["pruned_at_episode"])
        for rep in t["repetitions"]:
            r = client.get_run(rep["mlflow_run_id"])
            steps = episodes_of(client, r.info.run_id)
            assert steps == list(range(rep["train_episodes"])), (t["status"], rep["train_episodes"], steps[-3:])
            if rep["status"] == "pruned":
                assert r.info.status == "KILLED" and r.data.tags["status"] == "pruned"
                assert r.data.tags["pgservice.pruned"] == str(rep["train_episodes"])
                assert rep["train_episodes"] == t["pruned_at_episode"]
            else:
                assert r.info.status == "FINISHED" and r.data.tags["status"] == rep["status"]


@pytest.fixture(scope="module")
def asha_sweep(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("asha")
    (cwd / "space.yaml").write_text(yaml.safe_dump(SPACE))
    proc = run_cli(["tune", *ARGS, "--name", "a1", "--output", "out.json"], cwd, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return cwd, proc, json.loads((cwd / "out.json").read_text())


def test_a_set_that_cannot_learn_is_stopped_early(asha_sweep):
    cwd, proc, out = asha_sweep
    assert decisions(out) == sorted(EXPECTED)
    assert [t["status"] for t in out["trials"]] == ["TERMINATED", "PRUNED", "PRUNED", "PRUNED"]  # completed first
    for t in out["trials"]:
        if t["status"] == "PRUNED":
            assert [r["status"] for r in t["repetitions"]] == ["pruned", "pruned"]
            assert t["solved"] == 0 and t["progress"] < 30  # a random policy's last-20 mean
    assert out["best"]["params"] == {"sigma": 0.03}
    table = proc.stdout[proc.stdout.index("sets by objective"):]
    assert table.count("PRUNED") == 3 and table.count("TERMINATED") == 1
    check_runs(client_for(cwd), out)
    sweep = client_for(cwd).get_run(out["mlflow_sweep_run_id"])
    assert sweep.data.metrics["trials_pruned"] == 3 and sweep.data.metrics["trials_completed"] == 1
    assert sweep.data.params["scheduler"] == "asha" and sweep.data.params["grace_episodes"] == "60"
    # Tune was given pgservice's storage (files replaced whole), and keeps it for --resume
    from ray import cloudpickle

    with open(cwd / "tune_results" / "a1" / "tuner.pkl", "rb") as f:
        fs = cloudpickle.load(f)["_run_config"].storage_filesystem
    assert fs.type_name == "py::pgservice-whole-file-local"


def test_the_registry_and_the_report_consider_completed_trials_only(asha_sweep):
    cwd, _, out = asha_sweep
    client = client_for(cwd)
    (version,) = client.search_model_versions("name = 'pgservice-CartPole-v1-reinforce'")
    assert version.tags["trial_id"] == out["trials"][0]["trial_id"]
    proc = run_cli(["report", "--experiment", "pgservice-tune-reinforce", "--output-dir", "rep"], cwd, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((cwd / "rep" / "sweep.json").read_text())
    assert [s["params"].split(",")[0] for s in data["sets"]] == ["sigma=0.03"]
    assert sorted(s["pruned_at_episode"] for s in data["sets_stopped"]) == [60, 60, 120]
    assert all(s["pruned"] == 2 and s["failures"] == {} for s in data["sets_stopped"])
    assert "### Stopped early by the scheduler" in (cwd / "rep" / "report.md").read_text()


def _terminated_in_snapshot(state_dir) -> int:
    """How many trials Tune's newest experiment snapshot holds as TERMINATED."""
    files = sorted(state_dir.glob("experiment_state-*.json"))
    if not files:
        return 0
    try:
        data = json.loads(files[-1].read_text())
    except ValueError:  # being written
        return 0
    return sum(json.loads(state)["status"] == "TERMINATED" for state, _ in data["trial_data"])


def test_resume_after_a_driver_kill_keeps_stopped_trials_stopped_and_the_same_decisions(asha_sweep, tmp_path):
    _, _, uninterrupted = asha_sweep
    (tmp_path / "space.yaml").write_text(yaml.safe_dump(SPACE))
    # Tune snapshots the experiment at every step here (TUNE_GLOBAL_CHECKPOINT_S=0, Tune's own
    # setting), so the kill lands right after the first stop: the next bad trial is then the
    # first to reach the rung in a scheduler that lost its state, and would not be stopped.
    driver = subprocess.Popen([sys.executable, "-m", "pgservice", "tune", *ARGS, "--name", "r1"], cwd=tmp_path,
                              env={**cli_env(tmp_path), "TUNE_GLOBAL_CHECKPOINT_S": "0"}, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, start_new_session=True)
    state_dir = tmp_path / "tune_results" / "r1"
    deadline = time.time() + 300
    while _terminated_in_snapshot(state_dir) < 2:  # the good trial and the first stopped one
        assert driver.poll() is None, driver.stderr.read().decode()[-3000:]
        assert time.time() < deadline
        time.sleep(0.2)
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    time.sleep(2)
    client = client_for(tmp_path)
    stopped = [r for r in client.search_runs([client.get_experiment_by_name("pgservice-tune-reinforce").experiment_id])
               if r.data.tags.get("pgservice.kind") == "trial" and r.data.params.get("sigma") == "20.0"]
    first = min(stopped, key=lambda r: r.info.start_time)
    proc = run_cli(["tune", "--resume", "r1", "--no-progress", "--output", "out.json"], tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert decisions(out) == decisions(uninterrupted)  # the restored scheduler decided as before
    again = next(t for t in out["trials"] if t["mlflow_run_id"] == first.info.run_id)
    assert again["status"] == "PRUNED" and again["pruned_at_episode"] == 60  # stopped before the kill: not retrained
    check_runs(client, out)
    trials = [r for r in client.search_runs([first.info.experiment_id])
              if r.data.tags.get("pgservice.kind") == "trial"]
    assert sorted(r.info.run_id for r in trials) == sorted(t["mlflow_run_id"] for t in out["trials"])


def test_optuna_with_the_median_stopping_rule(tmp_path):
    (tmp_path / "space.yaml").write_text(yaml.safe_dump(SPACE))
    proc = run_cli(["tune", "--algo", "reinforce", "--space", "space.yaml", "--search", "optuna", "--num-samples", "3",
                    "--repetitions", "1", "--max-concurrent", "1", "--scheduler", "median", "--grace-episodes", "60",
                    "--min-samples", "1", "--report-episodes", "20", "--no-progress", "--no-log-models",
                    "--output", "out.json"], tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert len(out["trials"]) == 3 and {t["status"] for t in out["trials"]} <= {"TERMINATED", "PRUNED"}
    assert all(t["params"]["sigma"] == 20.0 for t in out["trials"] if t["status"] == "PRUNED")
    assert out["best"]["params"] == {"sigma": 0.03}
    check_runs(client_for(tmp_path), out)
