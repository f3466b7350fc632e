"""After --resume: runs of trials the resumed sweep does not know (real MLflow sqlite store)."""

from __future__ import annotations

from pathlib import Path

import pytest
from mlflow import MlflowClient

from pgservice.orchestration.results import error_line
from pgservice.orchestration.resume import drop_superseded
from pgservice.tracking.schema import Tag
from pgservice.tracking.study_runs import load_study
from pgservice.tracking.sweep_runs import SweepRuns

ORPHAN_TAG = Tag.ORPHANED

ROOT = Path(__file__).resolve().parents[2]


def _trial(client, exp_id, sweep_id, trial_id, params):
    tags = {"pgservice.sweep": sweep_id, "pgservice.kind": "trial", "trial_id": trial_id,
            "mlflow.parentRunId": sweep_id}
    trial = client.create_run(exp_id, run_name=f"trial-{trial_id}", tags=tags).info.run_id
    for k, v in params.items():
        client.log_param(trial, k, v)
    rep = client.create_run(exp_id, run_name=f"{trial_id}-rep-0", tags={
        "pgservice.sweep": sweep_id, "pgservice.kind": "repetition", "trial_id": trial_id, "repetition": "0",
        "mlflow.parentRunId": trial}).info.run_id
    client.log_metric(rep, "train_return", 20.0, step=0)
    return trial, rep


def test_unknown_trials_superseded_if_trained_again_else_kept_tagged_and_left_out_of_the_report(tmp_path):
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    client = MlflowClient(uri)
    exp_id = client.create_experiment("e", artifact_location=str(tmp_path / "art"))
    sweep = client.create_run(exp_id, run_name="sweep", tags={"pgservice.kind": "sweep"}).info.run_id
    a_set = {"sigma": "0.1", "gamma": "0.99", "update_every": "10"}
    b_set = {"sigma": "0.2", "gamma": "0.999", "update_every": "5"}
    c_set = {"sigma": "0.3", "gamma": "0.9", "update_every": "15"}
    known = _trial(client, exp_id, sweep, "A", a_set)
    redone_old = _trial(client, exp_id, sweep, "B", b_set)  # unknown; its set was trained again as B2
    redone_new = _trial(client, exp_id, sweep, "B2", b_set)
    orphan = _trial(client, exp_id, sweep, "C", c_set)  # unknown; its set was not suggested again
    entries = [{"trial_id": "A", "params": {k: float(v) for k, v in a_set.items()}, "status": "TERMINATED"},
               {"trial_id": "B2", "params": {k: float(v) for k, v in b_set.items()}, "status": "TERMINATED"}]

    drop_superseded(SweepRuns(uri, "e", sweep), ["sigma", "gamma", "update_every"], {"A", "B2"}, entries)

    for run_id in redone_old:
        run = client.get_run(run_id)
        assert run.info.lifecycle_stage == "deleted" and "pgservice.superseded" in run.data.tags
    for run_id in orphan:
        run = client.get_run(run_id)
        assert run.info.lifecycle_stage == "active" and ORPHAN_TAG in run.data.tags
    for run_id in (*known, *redone_new):
        run = client.get_run(run_id)
        assert run.info.lifecycle_stage == "active" and ORPHAN_TAG not in run.data.tags
    study = load_study(uri, "e", sweep)
    assert sorted(g.name for g in study.groups) == ["A", "B2"]
    assert all(len(g.reps) == 1 for g in study.groups)


@pytest.mark.parametrize("text,line", [
    # Ray 2.61's RayTaskError: a coloured task header, indented frames, then the exception
    ("\x1b[36mray::ImplicitFunc.train()\x1b[39m (pid=1, ip=127.0.0.1)\n  File \"a.py\", line 1, in f\n"
     "    raise mlflow.exceptions.MlflowException(msg)\nrequests.exceptions.ReadTimeout: read timed out\n",
     "requests.exceptions.ReadTimeout: read timed out"),
    ("ray::ImplicitFunc.train() (pid=1)\n  File \"a.py\", line 2\n    x()\nRuntimeError: x\nKeyError: a later line\n",
     "RuntimeError: x"),
    ("Traceback (most recent call last):\n  File \"a\", line 1\nKeyError: 'k'\n\nThe above exception was the direct "
     "cause of the following exception:\n\nray::ImplicitFunc.train() (pid=2)\n  File \"b\", line 3\n"
     "RuntimeError: injected fault after 5 updates\n", "RuntimeError: injected fault after 5 updates"),
    ("The actor died unexpectedly before finishing this task.\n\tclass_name: ImplicitFunc",
     "The actor died unexpectedly before finishing this task."),
    ("", "(no message)"),
])
def test_error_line_names_the_exception_not_the_task_header(text, line):
    assert error_line(text) == line
