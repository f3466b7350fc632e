"""`pgservice tune`: real sweeps on a local Ray, checked through MlflowClient."""

import json
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
import yaml

from tests.conftest import episodes_of, run_cli

pytestmark = pytest.mark.slow

# A scaled-down protocol so trials validate within 200 episodes and last a few seconds.
FAST_SPACE = {
    "algo": "reinforce",
    "fixed": {"budget": 200, "criterion": 20.0, "criterion_window": 20, "validation_episodes": 40,
              "validation_threshold": 25.0},
    "space": {"sigma": {"grid": [0.03, 0.15]}, "update_every": {"grid": [10, 20]}},
}


def write_space(path, **changes):
    data = json.loads(json.dumps(FAST_SPACE))
    data.update(changes)
    path.write_text(yaml.safe_dump(data))
    return path


def client_for(cwd):
    from mlflow import MlflowClient

    return MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")


def runs_by_kind(client, experiment):
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    out = {}
    for r in runs:
        out.setdefault(r.data.tags.get("pgservice.kind"), []).append(r)
    return out


@pytest.fixture(scope="module")
def random_sweep(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("sweep")
    space = write_space(cwd / "space.yaml")
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "3", "--repetitions", "2",
                    "--seed", "5", "--name", "s1", "--experiment", "sweeps", "--no-progress", "--output", "out.json",
                    "--checkpoint-seconds", "2"], cwd, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return cwd, json.loads((cwd / "out.json").read_text())


def test_output_table_sorted_by_objective(random_sweep):
    _, out = random_sweep
    trials = out["trials"]
    assert len(trials) == 3 and all(t["status"] == "TERMINATED" for t in trials)
    objectives = [t["objective"] for t in trials]
    assert objectives == sorted(objectives, reverse=True)
    for t in trials:
        assert t["params"]["sigma"] in (0.03, 0.15) and t["params"]["update_every"] in (10, 20)
        assert [r["seed"] for r in t["repetitions"]] == [5, 6]  # common seeds across sets
        solved = [r for r in t["repetitions"] if r["status"] == "solved"]
        assert t["solved"] == len(solved)
        expected = len(solved) * 1e6 + (sum(r["validations"][-1] for r in solved) / len(solved) if solved
                                        else -1e5 + t["progress"])  # a set with none validated: its progress
        assert t["objective"] == pytest.approx(expected)
    assert out["best"]["trial_id"] == trials[0]["trial_id"]


def test_mlflow_hierarchy_sweep_trial_repetition(random_sweep):
    cwd, out = random_sweep
    client = client_for(cwd)
    kinds = runs_by_kind(client, "sweeps")
    (sweep,) = kinds["sweep"]
    assert sweep.info.run_id == out["mlflow_sweep_run_id"] and sweep.info.status == "FINISHED"
    assert sweep.data.params["search"] == "random" and sweep.data.params["seed"] == "5"
    assert json.loads(sweep.data.params["space"]) == {"sigma": {"grid": [0.03, 0.15]},
                                                      "update_every": {"grid": [10, 20]}}
    assert len(sweep.data.tags["git_sha"]) >= 7 and "tune" in sweep.data.tags["pgservice.command"]
    trials = kinds["trial"]
    assert len(trials) == 3
    by_id = {t.info.run_id: t for t in trials}
    for entry in out["trials"]:
        run = by_id[entry["mlflow_run_id"]]
        assert run.info.status == "FINISHED"
        assert run.data.tags["mlflow.parentRunId"] == sweep.info.run_id
        assert run.data.tags["trial_id"] == entry["trial_id"]
        assert float(run.data.params["sigma"]) == entry["params"]["sigma"]
        assert run.data.metrics["objective"] == pytest.approx(entry["objective"])
        assert run.data.metrics["solved_count"] == entry["solved"]
        for rep in entry["repetitions"]:
            r = client.get_run(rep["mlflow_run_id"])
            assert r.data.tags["mlflow.parentRunId"] == run.info.run_id
            assert r.info.status == "FINISHED" and r.data.tags["status"] == rep["status"]
            assert episodes_of(client, r.info.run_id) == list(range(rep["train_episodes"]))
            if rep["validations"]:
                names = {a.path for a in client.list_artifacts(r.info.run_id, "validation")}
                assert "validation/attempt_1_hist.png" in names
    assert len(kinds["repetition"]) == 6


def test_sweep_csv_artifact_and_registered_model(random_sweep, tmp_path):
    cwd, out = random_sweep
    client = client_for(cwd)
    path = client.download_artifacts(out["mlflow_sweep_run_id"], "sweep_results.csv", str(tmp_path))
    frame = pd.read_csv(path)
    assert list(frame["trial_id"]) == [t["trial_id"] for t in out["trials"]]
    assert list(frame["objective"]) == pytest.approx([t["objective"] for t in out["trials"]])
    name = "pgservice-CartPole-v1-reinforce"
    assert out["registered_model"]["name"] == name
    versions = client.search_model_versions(f"name = '{name}'")
    assert len(versions) == 1
    best_reps = {r["mlflow_run_id"] for r in out["trials"][0]["repetitions"]}
    assert versions[0].tags["repetition_run_id"] in best_reps
    # The version says where it came from, and is the alias `best`.
    best = out["trials"][0]
    assert versions[0].tags["trial_id"] == best["trial_id"]
    assert versions[0].tags["trial_run_id"] == best["mlflow_run_id"]
    assert versions[0].tags["sweep_run_id"] == out["mlflow_sweep_run_id"]
    assert json.loads(versions[0].tags["set"]) == best["params"]
    assert best["trial_id"] in versions[0].description
    assert client.get_model_version_by_alias(name, "best").version == versions[0].version
    assert out["registered_model"]["aliases"] == ["best"]  # no --confirm: never `confirmed`


def test_optuna_sweep(tmp_path):
    space = write_space(tmp_path / "space.yaml")
    proc = run_cli(["tune", "--algo", "reinforce", "--search", "optuna", "--space", str(space), "--num-samples", "3",
                    "--repetitions", "1", "--name", "o1", "--no-progress", "--output", "out.json",
                    "--no-log-models", "--confirm", "1"], tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["search"] == "optuna" and len(out["trials"]) == 3
    assert all(t["status"] == "TERMINATED" for t in out["trials"])
    assert out["confirm"]["seeds"] == [1]  # fresh: after the search's seed 0
    client = client_for(tmp_path)
    kinds = runs_by_kind(client, "pgservice-tune-reinforce")
    assert kinds["sweep"][0].data.params["search"] == "optuna"
    assert "confirm_solved" in client.get_run(out["mlflow_sweep_run_id"]).data.metrics
    assert len(kinds["confirm"]) == 1 and kinds["confirm"][0].info.status == "FINISHED"


def test_interrupted_sweep_resumes_to_exactly_the_planned_trials(tmp_path):
    space = write_space(tmp_path / "space.yaml", fixed={**FAST_SPACE["fixed"], "budget": 1500})
    args = ["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "4", "--repetitions", "2",
            "--name", "r1", "--no-progress", "--checkpoint-seconds", "1", "--max-concurrent", "2", "--no-log-models"]
    from tests.conftest import cli_env

    env = cli_env(tmp_path)
    driver = subprocess.Popen([sys.executable, "-m", "pgservice", *args], cwd=tmp_path, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    client = client_for(tmp_path)
    deadline = time.time() + 300
    while time.time() < deadline:  # kill once trials have checkpointed real progress
        time.sleep(2)
        try:
            kinds = runs_by_kind(client, "pgservice-tune-reinforce")
        except Exception:  # noqa: BLE001 - the store may not exist yet
            continue
        reps = kinds.get("repetition", [])
        if reps and any("pgservice.curve" in r.data.tags for r in reps):
            break
    else:  # no checkpointed progress: fail, not a kill before any that then passes
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()
        pytest.fail("no repetition committed its series within 300 s: nothing to resume from")
    assert driver.poll() is None, driver.stderr.read().decode()[-3000:]
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    time.sleep(3)
    proc = run_cli(["tune", "--algo", "reinforce", "--resume", "r1", "--no-progress", "--output", "out.json",
                    "--checkpoint-seconds", "2"], tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert len(out["trials"]) == 4 and all(t["status"] == "TERMINATED" for t in out["trials"])
    # a setting given again on --resume is kept for the next resume
    saved = json.loads(next(tmp_path.rglob("r1/pgservice_sweep.json")).read_text())
    assert saved["checkpoint_seconds"] == 2
    kinds = runs_by_kind(client, "pgservice-tune-reinforce")
    assert len(kinds["sweep"]) == 1
    assert len(kinds["trial"]) == 4, [r.data.tags.get("trial_id") for r in kinds["trial"]]
    assert len({r.data.tags["trial_id"] for r in kinds["trial"]}) == 4
    assert len(kinds["repetition"]) == 8
    everything = [r for group in kinds.values() for r in group]
    assert all(r.info.status == "FINISHED" for r in everything), [(r.info.run_name, r.info.status) for r in everything]
    for t in out["trials"]:  # resumed trials continued in the same runs: one entry per episode
        for rep in t["repetitions"]:
            assert episodes_of(client, rep["mlflow_run_id"]) == list(range(rep["train_episodes"]))


def test_failed_trial_shows_failed_and_a_retried_trial_matches_an_uninterrupted_run(tmp_path):
    """A trial that raises ends ERROR with its runs FAILED; with retries it resumes from its
    checkpoint in the same runs and ends with the numbers of an uninterrupted run."""
    space = write_space(tmp_path / "space.yaml", space={"sigma": {"grid": [0.03]}})
    base = ["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "1", "--repetitions", "2",
            "--no-progress", "--checkpoint-seconds", "0", "--no-log-models", "--output"]
    clean = run_cli([*base, "clean.json", "--name", "clean", "--experiment", "clean"], tmp_path, timeout=900)
    assert clean.returncode == 0, clean.stderr[-3000:]
    failing = run_cli([*base, "fail.json", "--name", "fail", "--experiment", "fail", "--max-failures", "0"], tmp_path,
                      timeout=900, env={"PGSERVICE_FAULT": "raise:5"})
    assert failing.returncode == 0, failing.stderr[-3000:]
    retried = run_cli([*base, "retry.json", "--name", "retry", "--experiment", "retry", "--max-failures", "1"],
                      tmp_path, timeout=900, env={"PGSERVICE_FAULT": "kill:5"})
    assert retried.returncode == 0, retried.stderr[-3000:]
    client = client_for(tmp_path)
    fail = json.loads((tmp_path / "fail.json").read_text())
    assert fail["trials"][0]["status"] == "ERROR"
    # the line that names the error, in --output and in the sweep table (not Tune's "ray::..." header)
    assert fail["trials"][0]["error"] == "RuntimeError: injected fault after 5 updates"
    header = next(ln for ln in failing.stdout.splitlines() if ln.startswith("┃") and "mean val" in ln)
    assert header.rstrip(" ┃").endswith("error"), header  # the table's last column
    assert "RuntimeError: injected" in failing.stdout  # the cell's first line (rich wraps it)
    kinds = runs_by_kind(client, "fail")
    assert [r.info.status for r in kinds["trial"]] == ["FAILED"]
    assert sorted(r.info.status for r in kinds["repetition"]) == ["FAILED", "FAILED"]
    assert kinds["sweep"][0].info.status == "FINISHED"

    def numbers(name):
        out = json.loads((tmp_path / name).read_text())
        return [{k: r[k] for k in ("seed", "status", "reason", "validations", "train_episodes")}
                for r in out["trials"][0]["repetitions"]]

    assert numbers("retry.json") == numbers("clean.json")
    kinds = runs_by_kind(client, "retry")
    assert len(kinds["trial"]) == 1 and len(kinds["repetition"]) == 2
    assert all(r.info.status == "FINISHED" for g in kinds.values() for r in g)
    assert kinds["trial"][0].data.tags.get("pgservice.restored") == "1"
    retry = json.loads((tmp_path / "retry.json").read_text())
    for rep in retry["trials"][0]["repetitions"]:
        assert episodes_of(client, rep["mlflow_run_id"]) == list(range(rep["train_episodes"]))


def test_trials_keep_tune_s_json_and_csv_results_and_no_tensorboard_files(random_sweep):
    # Tune's own analysis reads result.json and progress.csv; its TensorBoard logger is not
    # added (it would import torch into the driver before the first trial).
    cwd, out = random_sweep
    trial_dirs = sorted((cwd / "tune_results" / "s1").glob("run_trial_*"))
    assert len(trial_dirs) == len(out["trials"]) == 3
    for d in trial_dirs:
        lines = (d / "result.json").read_text().splitlines()
        assert lines and json.loads(lines[-1])["complete"] is True
        assert len(pd.read_csv(d / "progress.csv")) == len(lines)
        assert not list(d.glob("events.out.tfevents*"))


LOCAL_RAY_SCRIPT = """
import json, os, tempfile, time
import ray
from ray import tune
from pgservice.orchestration.ray_cluster import init_ray, shutdown_ray

init_ray(None)

def trial(config):
    time.sleep(3)  # the two trials at once, each in an actor of its own
    tune.report({"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id()})

grid = tune.Tuner(tune.with_resources(trial, {"cpu": 1}), param_space={"i": tune.grid_search([0, 1])},
                  tune_config=tune.TuneConfig(reuse_actors=True),
                  run_config=tune.RunConfig(storage_path=tempfile.mkdtemp(), verbose=0)).fit()
results = [r.metrics for r in grid]
nodes = ray.nodes()
shutdown_ray()
print(json.dumps({"trial_pids": sorted({r["pid"] for r in results}), "cpus": os.cpu_count(),
                  "nodes": [(n["NodeManagerAddress"], n["Resources"].get("CPU")) for n in nodes],
                  "initialized": ray.is_initialized()}))
"""


def test_a_local_ray_is_one_node_of_the_machine_s_cpus_and_shutdown_leaves_no_ray_process(tmp_path):
    """init_ray(None): a Ray of the command's own, one node with every CPU, trials in actors
    of their own; shutdown_ray() stops it: no process of that Ray's session is left."""
    import shutil
    import tempfile

    ray_tmp = tempfile.mkdtemp(prefix="pgs-ray-", dir="/tmp")  # short: Ray's socket paths are under it
    proc = subprocess.run([sys.executable, "-c", LOCAL_RAY_SCRIPT], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_TMPDIR": ray_tmp})
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert [cpus for _, cpus in result["nodes"]] == [float(result["cpus"])]
    assert len(result["trial_pids"]) == min(2, result["cpus"])
    assert result["initialized"] is False
    # every process of the session (its GCS, raylet, workers, agents) gone: none has the
    # session's directory, under RAY_TMPDIR, in its command line
    time.sleep(2)
    left = subprocess.run(["pgrep", "-f", ray_tmp], capture_output=True, text=True).stdout.split()
    assert left == [], subprocess.run(["ps", "-o", "pid,args", "-p", ",".join(left)], capture_output=True,
                                      text=True).stdout
    shutil.rmtree(ray_tmp, ignore_errors=True)
