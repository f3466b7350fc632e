"""`reproduce-ablation` and `report`: reports built from small real runs, every number
recomputed here from the MLflow runs."""

import json

import matplotlib.image as mpimg
import numpy as np
import pytest
import yaml
from mlflow import MlflowClient

from tests.conftest import run_cli
from tests.integration.test_tune import FAST_SPACE

pytestmark = pytest.mark.slow

FAST = {"budget": 200, "criterion": 20.0, "criterion_window": 20, "validation_episodes": 40,
        "validation_threshold": 25.0}
SETS = {"sigma": 0.0449, "gamma": 0.995, "update_every": 10, "depth": 100}
VARIANTS = {  # the four of SPEC.md with the report's selected sets
    "reinforce": {"algo": "reinforce", "sigma": 0.0671, "gamma": 0.9975, "update_every": 10},
    "ac-baseline": {"algo": "actor-critic", "bootstrap": False, "baseline": True, **SETS},
    "ac-bootstrap": {"algo": "actor-critic", "bootstrap": True, "baseline": False, **SETS},
    "ac-full": {"algo": "actor-critic", "bootstrap": True, "baseline": True, **SETS},
}


def reproduce(cwd, fixed: dict, *args: str):
    """`reproduce-ablation` on SPEC.md's four variants with `fixed`, 3 repetitions each, in cwd;
    the process, checked to have succeeded."""
    (cwd / "plan.yaml").write_text(yaml.safe_dump({"repetitions": 3, "fixed": fixed, "variants": VARIANTS}))
    proc = run_cli(["reproduce-ablation", "--config", "plan.yaml", "--no-progress", "--no-log-models", *args], cwd,
                   timeout=1200)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


@pytest.fixture(scope="module")
def ablation(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("ablation")
    reproduce(cwd, FAST, "--experiment", "abl", "--output-dir", "rep")
    return cwd, json.loads((cwd / "rep" / "ablation.json").read_text())


def test_every_ablation_number_recomputed_from_mlflow(ablation):
    cwd, data = ablation
    client = MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")
    exp = client.get_experiment_by_name("abl")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    trials = {r.data.tags["variant"]: r for r in runs if r.data.tags.get("pgservice.kind") == "trial"}
    assert set(trials) == set(data["variants"]) == {"reinforce", "ac-baseline", "ac-bootstrap", "ac-full"}
    for name, trial in trials.items():
        reps = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == trial.info.run_id]
        assert len(reps) == 3
        solved = [r for r in reps if r.data.tags["status"] == "solved"]
        got = data["variants"][name]
        assert got["repetitions"] == 3 and got["validated"] == len(solved)
        vals = [r.data.metrics["validation_last"] for r in solved]
        assert sorted(got["validation_returns"]) == sorted(vals)
        assert got["mean_validation_return"] == (pytest.approx(np.mean(vals)) if vals else None)
        crit = [r.data.metrics["criterion_episodes"] for r in reps if "criterion_episodes" in r.data.metrics]
        ce = got["criterion_episodes"]
        assert sorted(ce["values"]) == sorted(crit)
        if crit:
            assert (ce["mean"], ce["median"], ce["max"]) == (pytest.approx(np.mean(crit)),
                                                             pytest.approx(np.median(crit)), max(crit))
        attempts = [r.data.metrics["validation_attempts"] for r in reps]
        assert got["validation_attempts_mean"] == pytest.approx(np.mean(attempts))
        assert got["wall_seconds"] == pytest.approx(trial.data.metrics["wall_seconds"])
        assert got["paper"]["repetitions"] == 20
        if got["mean_validation_return"] is not None and got["paper"]["mean_validation_return"] is not None:
            diff = got["comparison"]["mean_validation_return"]["difference"]
            assert diff == pytest.approx(got["mean_validation_return"] - got["paper"]["mean_validation_return"])
    assert data["variants"]["ac-full"]["paper"]["mean_validation_return"] == 489.75


def test_claims_stated_in_words(ablation):
    """Each claim in words with its numbers; every tested claim's difference inside its
    bootstrap CI and its p-value recomputed (scipy's Mann-Whitney U over the variants' values,
    which the test above recomputes from MLflow), its verdict the p's; at least one is tested."""
    from scipy.stats import mannwhitneyu

    _, data = ablation
    claims = {c["claim"]: c for c in data["claims"]}
    assert "Bootstrapping converges faster than baseline subtraction" in claims
    assert any(c.startswith("The full actor-critic validates higher") for c in claims)
    tested = 0
    for name, c in claims.items():
        assert c["words"].startswith(f"{name}: "), c["words"]
        a, b = (data["variants"][c[k]]["criterion_episodes"]["values"] if "converges" in name
                else data["variants"][c[k]]["validation_returns"] for k in ("a", "b"))
        if len(a) < 2 or len(b) < 2:
            assert c["verdict"] == "not tested" and "not enough repetitions" in c["words"], c
            continue
        tested += 1
        p = mannwhitneyu(a, b, alternative="less" if "converges" in name else "greater").pvalue
        assert c["p_value"] == pytest.approx(p, abs=1e-12), c
        assert c["difference"] == pytest.approx(np.mean(a) - np.mean(b)), c
        assert c["ci95"][0] <= c["difference"] <= c["ci95"][1], c
        assert c["verdict"] == ("supported" if p < 0.05 else "not supported"), c
        assert f"p = {c['p_value']:.3g}" in c["words"] and f"difference {c['difference']:+.1f}" in c["words"], c
    assert tested, "no claim had the values to be tested: the CI and p checks never ran"


def test_report_files_and_figures_are_real_images(ablation):
    cwd, data = ablation
    out = cwd / "rep"
    md = (out / "report.md").read_text()
    for name in ("curves_all.png", "validation.png", "histograms.png", "curve_ac-full.png", "curve_reinforce.png"):
        assert f"]({name})" in md
        img = mpimg.imread(out / name)
        assert img.shape[0] > 200 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05, f"{name} looks blank"
    assert "| reinforce |" in md and "paper 18/20" in md
    client = MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")
    logged = {a.path for a in client.list_artifacts(data["run_id"], "report")}
    assert {"report/report.md", "report/ablation.json", "report/curves_all.png"} <= logged


def test_report_of_a_sweep(tmp_path):
    space = tmp_path / "space.yaml"
    space.write_text(yaml.safe_dump(FAST_SPACE))
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(space), "--num-samples", "2", "--repetitions", "2",
                    "--name", "s", "--experiment", "sw", "--no-progress", "--no-log-models", "--output", "t.json"],
                   tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = run_cli(["report", "--experiment", "sw", "--output-dir", "r"], tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sweep = json.loads((tmp_path / "r" / "sweep.json").read_text())
    table = json.loads((tmp_path / "t.json").read_text())
    assert [s["trial_id"] for s in sweep["sets"]] == [t["trial_id"] for t in table["trials"]]
    for s, t in zip(sweep["sets"], table["trials"]):
        assert s["validated"] == t["solved"]
        assert s["objective"] == pytest.approx(t["objective"])
    assert "Tables 2-3" in (tmp_path / "r" / "report.md").read_text()
    assert mpimg.imread(tmp_path / "r" / "curves_all.png")[..., :3].std() > 0.05


def test_report_on_unknown_experiment_is_one_line_exit_2(tmp_path):
    from tests.cli.test_bad_input import check_one_line_exit_2

    proc = run_cli(["train", "--repetitions", "1", "--budget", "100", "--no-progress", "--no-log-models"], tmp_path)
    assert proc.returncode == 0
    proc = run_cli(["report", "--experiment", "nope"], tmp_path, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "INFO" not in ln]
    assert proc.returncode == 2 and len(lines) == 1 and "nope" in lines[0] and "Traceback" not in proc.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    check_one_line_exit_2(run_cli(["report", "--experiment", "nope"], empty, timeout=120), "no MLflow store", empty)
