"""The per-episode series as Parquet artifacts (tracking/curves.py), end to end: real sweeps
into the embedded store, faults at the curve's two new crash points, the report reading
the series from the artifacts against the same runs read from their metric history, and a
damaged store refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import curve_of, run_cli
from tests.integration.test_tune import client_for, runs_by_kind, write_space

pytestmark = pytest.mark.slow

BASE = ["tune", "--algo", "reinforce", "--num-samples", "1", "--repetitions", "2", "--no-progress",
        "--checkpoint-seconds", "0", "--no-log-models"]


def _series(client, out: dict) -> list:
    """Per repetition: its curve (every column) and its train_return_mean points."""
    found = []
    for rep in out["trials"][0]["repetitions"]:
        rid = rep["mlflow_run_id"]
        means = sorted((m.step, m.value) for m in client.get_metric_history(rid, "train_return_mean"))
        found.append((curve_of(client, rid), means, rep["train_episodes"]))
    return found


def test_a_trial_killed_at_either_curve_crash_point_ends_with_the_uninterrupted_series(tmp_path):
    """SIGKILLed after a chunk is uploaded but before the checkpoint, or in the middle of a
    chunk's upload: the retried trial's series equals an uninterrupted run's, every column,
    no gap, no duplicate, and so do its thinned means."""
    space = write_space(tmp_path / "space.yaml", space={"sigma": {"grid": [0.03]}},
                        fixed={"budget": 400, "criterion": 499.0, "criterion_window": 20, "validation_episodes": 20})
    clean = run_cli([*BASE, "--space", str(space), "--name", "clean", "--experiment", "clean", "--output",
                     "clean.json"], tmp_path, timeout=900)
    assert clean.returncode == 0, clean.stderr[-3000:]
    client = client_for(tmp_path)
    want = _series(client, json.loads((tmp_path / "clean.json").read_text()))
    for fault in ("kill-uploaded:6", "kill-upload:6"):
        name = fault.split(":")[0]
        proc = run_cli([*BASE, "--space", str(space), "--name", name, "--experiment", name, "--output",
                        f"{name}.json", "--max-failures", "1"], tmp_path, timeout=900, env={"PGSERVICE_FAULT": fault})
        assert proc.returncode == 0, proc.stderr[-3000:]
        out = json.loads((tmp_path / f"{name}.json").read_text())
        kinds = runs_by_kind(client, name)
        assert kinds["trial"][0].data.tags.get("pgservice.restored") == "1", f"{fault} did not fire"
        assert all(r.info.status == "FINISHED" for g in kinds.values() for r in g)
        got = _series(client, out)
        for (curve, means, n), (ref, ref_means, ref_n) in zip(got, want, strict=True):
            assert n == ref_n == 400
            assert curve["episode"].tolist() == list(range(n))
            assert curve.equals(ref), fault
            assert means == ref_means, fault
            assert len(means) <= 500
        for rep in kinds["repetition"]:  # each ended as one merged file
            manifest = json.loads(rep.data.tags["pgservice.curve"])
            assert manifest["files"] == [[0, 400, "curve/episodes.parquet"]]
        # (kill-upload: the retried attempt, restored at the checkpoint before the cut chunk,
        # writes the same episode range again under the same name: the half file is replaced.)


@pytest.fixture(scope="module")
def sweep_with_both(tmp_path_factory):
    """A small sweep written with the per-episode metric too (PGSERVICE_EPISODE_METRICS=1),
    so the same runs hold the series twice: as Parquet files and as `train_return` points."""
    cwd = tmp_path_factory.mktemp("both")
    space = write_space(cwd / "space.yaml")
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "2", "--repetitions",
                    "2", "--name", "both", "--experiment", "both", "--no-progress", "--no-log-models",
                    "--checkpoint-seconds", "0.2", "--output", "out.json"], cwd, timeout=900,
                   env={"PGSERVICE_EPISODE_METRICS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return cwd


def _report(cwd: Path, out: str) -> dict:
    proc = run_cli(["report", "--experiment", "both", "--output-dir", out], cwd, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((cwd / out / "sweep.json").read_text())
    return {k: v for k, v in data.items() if "seconds" not in k}


def test_report_reads_the_same_arrays_from_the_files_as_from_the_metric_history(sweep_with_both):
    """The arrays behind every figure and every table number, from the Parquet series and
    from the `train_return` history of the same runs (read as runs of an older pgservice,
    without the format tag), are identical."""
    from pgservice.reporting.figures import _band
    from pgservice.tracking.study_runs import load_study

    cwd = sweep_with_both
    uri = f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}"
    client = client_for(cwd)
    reps = runs_by_kind(client, "both")["repetition"]
    assert len(reps) == 4
    files = load_study(uri, "both")
    files_report = _report(cwd, "r_files")
    for rep in reps:  # the runs as an older pgservice left them: no curve format tag
        client.delete_tag(rep.info.run_id, "pgservice.curve_format")
    history = load_study(uri, "both")
    history_report = _report(cwd, "r_history")
    for rep in reps:
        client.set_tag(rep.info.run_id, "pgservice.curve_format", "1")
    assert [g.name for g in files.groups] == [g.name for g in history.groups]
    n = 0
    for a, b in zip(files.groups, history.groups, strict=True):
        assert len(a.curves) == len(b.curves) == 2
        for x, y in zip(a.curves, b.curves, strict=True):
            assert x.dtype == y.dtype == np.float64 and x.size > 0
            assert np.array_equal(x, y)
            n += x.size
        for u, v in zip(_band(a.curves), _band(b.curves), strict=True):
            assert np.array_equal(u, v, equal_nan=True)
        for u, v in zip(a.final_validation, b.final_validation, strict=True):
            assert np.array_equal(u, v)
    assert n == sum(int(r.data.metrics["train_episodes"]) for r in reps)
    assert files_report == history_report


def test_a_missing_or_truncated_curve_file_is_one_line_exit_2(sweep_with_both):
    cwd = sweep_with_both
    client = client_for(cwd)
    rep = runs_by_kind(client, "both")["repetition"][0]
    path = Path(rep.info.artifact_uri.removeprefix("file://")) / "curve" / "episodes.parquet"
    data = path.read_bytes()
    try:
        for damage in ("truncated", "missing"):
            if damage == "truncated":
                path.write_bytes(data[: len(data) // 2])
            else:
                path.unlink()
            proc = run_cli(["report", "--experiment", "both", "--output-dir", f"bad_{damage}"], cwd, timeout=600)
            assert proc.returncode == 2, (damage, proc.stderr[-2000:])
            lines = proc.stderr.strip().splitlines()
            assert len(lines) == 1 and rep.info.run_id in lines[0] and "Traceback" not in proc.stderr, lines
    finally:
        path.write_bytes(data)
    assert _report(cwd, "r_again")  # whole again: the report builds
