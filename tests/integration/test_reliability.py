"""Faults a sweep must survive, with real processes: the MLflow server SIGKILLed mid-sweep
(back within the retry window, and back only after it), a NaN in one repetition, the driver
SIGKILLed and resumed with the searcher's state. (A trial worker SIGKILLed mid-training is
in test_tune: test_failed_trial_shows_failed_and_a_retried_trial_matches_an_uninterrupted_run.)
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.conftest import cli_env, curve_of, run_cli
from tests.integration.test_tune import FAST_SPACE, client_for, runs_by_kind, write_space
from tests.servers import MlflowServer

pytestmark = pytest.mark.slow

# Trials that run to their budget (the criterion is out of reach) and validate cheaply.
BUDGET_SPACE = {
    "algo": "reinforce",
    "fixed": {"budget": 5000, "criterion": 499.0, "criterion_window": 100, "validation_episodes": 40},
    "space": {"sigma": {"grid": [0.03, 0.15]}, "update_every": {"grid": [10, 20]}},
}


def _sweep(tmp_path: Path, server: MlflowServer, name: str, extra: list[str]) -> subprocess.Popen:
    space = tmp_path / f"{name}.yaml"
    space.write_text(yaml.safe_dump(BUDGET_SPACE))
    args = ["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "2", "--repetitions", "2",
            "--name", name, "--experiment", name, "--tracking-uri", server.uri, "--no-progress",
            "--checkpoint-seconds", "1", "--no-log-models", "--output", f"{name}.json", *extra]
    env = cli_env(tmp_path)
    return subprocess.Popen([sys.executable, "-m", "pgservice", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for_training(backend_uri: str, home: Path, experiment: str, driver: subprocess.Popen,
                       timeout: float = 300) -> None:
    """Until a trial has checkpointed and its repetition runs hold a curve chunk (read
    from the backend store): a failure from here on restores from a checkpoint."""
    from mlflow import MlflowClient

    client = MlflowClient(backend_uri)
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert driver.poll() is None, driver.communicate()[1][-3000:]
        exp = client.get_experiment_by_name(experiment)
        checkpoints = list((home / "tune_results" / experiment).glob("*/checkpoint_*/trial.pt"))
        if exp is not None and checkpoints:
            runs = client.search_runs([exp.experiment_id], "tags.`pgservice.kind` = 'repetition'")
            if any("pgservice.curve" in r.data.tags for r in runs):
                return
        time.sleep(0.2)
    raise AssertionError("no checkpoint with training metrics appeared")


def _check_complete(client, out: dict) -> list:
    """Every run FINISHED; every repetition's series holds each episode exactly once."""
    assert len(out["trials"]) == 2 and all(t["status"] == "TERMINATED" for t in out["trials"]), out["trials"]
    exp = client.get_experiment_by_name(out["sweep"])
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    assert sorted(r.data.tags["pgservice.kind"] for r in runs) == ["repetition"] * 4 + ["sweep"] + ["trial"] * 2
    assert all(r.info.status == "FINISHED" for r in runs), [(r.info.run_name, r.info.status) for r in runs]
    histories = []
    for t in out["trials"]:
        for rep in t["repetitions"]:
            curve = curve_of(client, rep["mlflow_run_id"])
            assert curve["episode"].tolist() == list(range(rep["train_episodes"])), "lost or duplicated episodes"
            histories.append(curve)
    return runs, histories


def _sweep_through_outage(tmp_path: Path, name: str, extra: list[str], down_seconds: float) -> list:
    """A sweep on a real MLflow server that is SIGKILLed once its trials train and
    checkpoint, and restarted on the same port after down_seconds; checks the end state
    (_check_complete) and returns the sweep's trial runs."""
    from mlflow import MlflowClient

    backend = f"sqlite:///{tmp_path / 'server.db'}"
    server = MlflowServer(backend, tmp_path / "artifacts", tmp_path / "server.log").start()
    try:
        driver = _sweep(tmp_path, server, name, extra)
        _wait_for_training(backend, tmp_path, name, driver)
        server.kill()
        time.sleep(down_seconds)
        assert driver.poll() is None, "the sweep must wait for the server, not end"
        server.start()
        stdout, stderr = driver.communicate(timeout=600)
        assert driver.returncode == 0, stderr[-4000:]
        out = json.loads((tmp_path / f"{name}.json").read_text())
        runs, _ = _check_complete(MlflowClient(server.uri), out)
        return [r for r in runs if r.data.tags["pgservice.kind"] == "trial"]
    finally:
        server.stop()


def test_mlflow_server_killed_mid_sweep_and_back_within_the_window(tmp_path):
    """Writes wait in order while the server is down and go through when it is back:
    nothing lost, nothing twice, no trial failed."""
    trials = _sweep_through_outage(tmp_path, "outage", ["--tracking-retry-seconds", "120"], down_seconds=12)
    # The trials' writes waited out the outage (measured by the writer, logged per trial).
    waited = [r.data.metrics.get("tracking_outage_seconds", 0.0) for r in trials]
    assert max(waited) >= 10, waited
    assert not any("pgservice.restored" in r.data.tags for r in trials), "no trial should have failed"


def test_mlflow_server_down_longer_than_the_window_fails_the_trial_which_is_retried(tmp_path):
    """Past --tracking-retry-seconds the trial fails with a reason naming the server, Tune
    retries it from its checkpoint once the server is back, and it ends in the same runs
    with every episode exactly once."""
    trials = _sweep_through_outage(
        tmp_path, "long", ["--tracking-retry-seconds", "2", "--max-failures", "20", "--max-concurrent", "1"],
        down_seconds=15)
    assert any(int(r.data.tags.get("pgservice.restored", 0)) >= 1 for r in trials), "no trial was retried"
    errors = [p.read_text() for p in (tmp_path / "tune_results" / "long").rglob("error.txt")]
    assert any("did not take writes for 2 s" in e for e in errors), errors


def test_nan_in_one_repetition_fails_only_that_one(tmp_path):
    space = write_space(tmp_path / "space.yaml", space={"sigma": {"grid": [0.03]}, "update_every": {"grid": [10]}},
                        fixed={"budget": 300, "criterion": 499.0, "criterion_window": 100, "validation_episodes": 40})
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "1", "--repetitions", "2",
                    "--name", "nan", "--no-progress", "--no-log-models", "--output", "out.json"], tmp_path,
                   timeout=600, env={"PGSERVICE_FAULT": "nan:2"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    (trial,) = json.loads((tmp_path / "out.json").read_text())["trials"]
    first, second = trial["repetitions"]
    assert (first["status"], first["reason"]) == ("failed", "nan")
    assert first["train_episodes"] == 30  # failed at the update after the NaN was written
    assert (second["reason"], second["train_episodes"]) == ("budget", 300)
    client = client_for(tmp_path)
    nan_run = client.get_run(first["mlflow_run_id"])
    assert nan_run.data.tags["reason"] == "nan" and nan_run.data.tags["status"] == "failed"
    assert nan_run.info.status == "FINISHED" and trial["status"] == "TERMINATED"
    assert client.get_run(second["mlflow_run_id"]).data.metrics["train_episodes"] == 300


def test_killed_driver_resumes_with_the_searchers_state(tmp_path):
    """Optuna (TPE, seeded): a sweep whose driver is SIGKILLed after two of four trials and
    resumed samples exactly the sets of an uninterrupted sweep with the same seed."""
    space = write_space(tmp_path / "space.yaml", space={"sigma": {"uniform": [0.01, 0.2]},
                                                        "gamma": {"uniform": [0.95, 0.999]}},
                        fixed={**FAST_SPACE["fixed"], "budget": 300})
    base = ["tune", "--algo", "reinforce", "--search", "optuna", "--space", str(space), "--num-samples", "4",
            "--repetitions", "1", "--seed", "3", "--max-concurrent", "1", "--no-progress", "--no-log-models",
            "--checkpoint-seconds", "1"]
    ref = run_cli([*base, "--name", "ref", "--experiment", "ref", "--output", "ref.json"], tmp_path, timeout=900)
    assert ref.returncode == 0, ref.stderr[-3000:]
    env = cli_env(tmp_path)
    driver = subprocess.Popen([sys.executable, "-m", "pgservice", *base, "--name", "cut", "--experiment", "cut"],
                              cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              start_new_session=True)
    client = client_for(tmp_path)
    deadline = time.time() + 600
    while time.time() < deadline:  # kill after two trials finished
        time.sleep(1)
        assert driver.poll() is None, driver.stderr.read().decode()[-3000:]
        try:
            trials = runs_by_kind(client, "cut").get("trial", [])
        except Exception:  # noqa: BLE001 - the experiment may not exist yet
            continue
        if sum(r.info.status == "FINISHED" for r in trials) >= 2:
            break
    else:  # the progress never came: fail, not a kill at some other point that then passes
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()
        pytest.fail("two trials did not finish within 600 s: the driver was not killed where this test means")
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    time.sleep(3)
    resumed = run_cli(["tune", "--algo", "reinforce", "--resume", "cut", "--no-progress", "--output", "cut.json"],
                      tmp_path, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]

    def sets(name):
        trials = json.loads((tmp_path / name).read_text())["trials"]
        return sorted((t["params"]["sigma"], t["params"]["gamma"]) for t in trials)

    assert len(sets("cut.json")) == 4
    assert sets("cut.json") == sets("ref.json")
    kinds = runs_by_kind(client, "cut")
    assert len(kinds["trial"]) == 4 and len(kinds["repetition"]) == 4
    assert all(r.info.status in ("FINISHED", "FAILED", "KILLED") for g in kinds.values() for r in g)
