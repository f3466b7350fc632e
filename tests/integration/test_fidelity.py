"""`reproduce-ablation --study fidelity` (issue 14) end to end on a tiny protocol: the lr study,
the rates by the rule, their confirmation on fresh seeds, the readings, the sweep at the
rates, one report; every figure it states recomputed here from its stages and MLflow."""

import json

import pytest
import yaml
from mlflow import MlflowClient

from pgservice.reporting.fidelity import holm
from pgservice.studies import READINGS, choose
from tests.conftest import run_cli
from tests.integration.test_ablation_report import reproduce

pytestmark = pytest.mark.slow

FAST = {"env": "CartPole-v1", "budget": 300, "criterion": 40.0, "criterion_window": 20, "validation_episodes": 20,
        "validation_threshold": 40.0}


@pytest.fixture(scope="module")
def fidelity(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("fidelity")
    proc = reproduce(cwd, FAST, "--study", "fidelity", "--name", "fid", "--output-dir", "rep", "--sweep-samples", "2",
                     "--sweep-repetitions", "1", "--budget", "300", "--seed", "5")
    return cwd, json.loads((cwd / "rep" / "fidelity.json").read_text()), proc.stdout


def test_the_rates_are_the_rules_choice_over_the_lr_study(fidelity):
    cwd, data, _ = fidelity
    cells = json.loads((cwd / "rep" / "lr" / "ablation.json").read_text())["variants"]
    assert len(cells) == 26
    full = [{"lr_actor": float(n.split("lra")[1].split(".lrc")[0]), "lr_critic": float(n.split("lrc")[1]),
             "validated": c["validated"], "repetitions": c["repetitions"], "episodes_mean": c["criterion_episodes"]["mean"]}
            for n, c in cells.items() if n.startswith("ac-full.")]
    assert len(full) == 8
    best = choose(full)
    assert data["rates"]["actor-critic"] == {"lr_actor": best["lr_actor"], "lr_critic": best["lr_critic"]}
    assert (cwd / "rep" / "lr_study.png").stat().st_size > 10_000
    assert "## Learning-rate study" in (cwd / "rep" / "lr" / "report.md").read_text()


def test_readings_run_at_the_chosen_rates_with_holm_across_readings(fidelity):
    cwd, data, stdout = fidelity
    plan = yaml.safe_load((cwd / "tune_results" / "fid" / "readings_plan.yaml").read_text())
    assert len(plan["variants"]) == 4 * len(READINGS)
    rates = data["rates"]["actor-critic"]
    assert {k: plan["variants"]["b.ac-full"][k] for k in rates} == rates
    assert plan["variants"]["a.ac-full"]["lr_critic"] == 0.001 and plan["variants"]["c.reinforce"]["sigma"] == 0.6571
    for claim in data["readings"]["claims"]:
        assert claim["holm_family"] == ["a", "b", "c"]  # greedy is shown, outside the family
        tested = {r: c for r, c in claim["per_reading"].items() if c and "p_value" in c and r != "greedy"}
        adjusted = holm([c["p_value"] for c in tested.values()])
        assert [c["holm_p"] for c in tested.values()] == pytest.approx(adjusted)
        assert claim["supported_under"] == [r for r, c in tested.items() if c["holm_p"] < 0.05]
        assert claim["claim"] in stdout
    # the readings (so the chosen rates' confirmation, reading b) ran on the seeds after the study's
    client = MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")
    for experiment, seeds in (("pgservice-fidelity-lr", [5, 6, 7]), ("pgservice-fidelity-readings", [8, 9, 10])):
        exp = client.get_experiment_by_name(experiment)
        reps = [r for r in client.search_runs([exp.experiment_id], max_results=1000)
                if r.data.tags.get("pgservice.kind") == "repetition"]
        assert sorted({int(r.data.params["repetition_seed"]) for r in reps}) == seeds
    assert len(reps) == 4 * len(READINGS) * 3
    assert data["seeds"] == {"lr": 5, "readings": 8, "repetitions": 3}


def test_one_report_names_every_stage_and_its_wall_time(fidelity):
    cwd, data, _ = fidelity
    text = (cwd / "rep" / "fidelity.md").read_text()
    for section in ("## Learning-rate study", "## The chosen rates on fresh seeds", "## Readings",
                    "### The report's orderings along the learning rates",
                    "### The report's claims under each reading", "### Mean validation return against the report's",
                    "## The default actor-critic sweep at the chosen rates", "## Wall time"):
        assert section in text
    assert set(data["wall_seconds"]) == {"lr", "readings", "sweep", "all"}
    assert data["sweep"]["sets"] == 2
    assert set(data["confirm"]) == {"b.reinforce", "b.ac-baseline", "b.ac-bootstrap", "b.ac-full"}
    client = MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")
    for run_id in data["runs"].values():  # the combined report is on every stage's parent run
        assert {"fidelity/fidelity.md", "fidelity/fidelity.json"} <= {
            a.path for a in client.list_artifacts(run_id, "fidelity")}
    # `pgservice report` rebuilds the readings' sections from MLflow alone
    proc = run_cli(["report", "--experiment", "pgservice-fidelity-readings", "--output-dir", "again"], cwd)
    assert proc.returncode == 0, proc.stderr[-2000:]
    again = json.loads((cwd / "again" / "ablation.json").read_text())
    assert [c["supported_under"] for c in again["readings"]["claims"]] == [
        c["supported_under"] for c in data["readings"]["claims"]]
