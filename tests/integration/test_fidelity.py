"""`reproduce-ablation --study fidelity` (issue 14) end to end on a tiny protocol: the lr study,
the rates by the rule, their confirmation on fresh seeds, the readings, the sweep at the
rates, one report; every figure it states recomputed here from its stages and MLflow.

Recomputed independently of pgservice's own code: each cell's numbers from its repetition
runs, the rates by RATE_RULE as its words say (rule_choice), every p-value with scipy's
Mann-Whitney U, and Holm's correction in a few lines of its own (holm_adjusted)."""

import json
import math

import numpy as np
import pytest
import yaml
from mlflow import MlflowClient
from scipy.stats import mannwhitneyu

from pgservice.studies import READINGS
from tests.conftest import run_cli
from tests.integration.test_ablation_report import reproduce

pytestmark = pytest.mark.slow

FAMILY = ("a", "b", "c")  # issue 14's three readings: Holm's family (greedy is shown outside it)
FAST = {"env": "CartPole-v1", "budget": 300, "criterion": 40.0, "criterion_window": 20, "validation_episodes": 20,
        "validation_threshold": 40.0}


def cells_from_mlflow(client, experiment: str) -> dict[str, dict]:
    """Per cell (an ablation trial's variant tag): its repetitions, how many validated, the
    episodes to the criterion of those that reached it and the final validation return of
    those that validated, read from the repetition runs."""
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    out = {}
    for trial in (r for r in runs if r.data.tags.get("pgservice.kind") == "trial"):
        reps = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == trial.info.run_id]
        solved = [r for r in reps if r.data.tags["status"] == "solved"]
        out[trial.data.tags["variant"]] = {
            "repetitions": len(reps), "validated": len(solved),
            "criterion": [r.data.metrics["criterion_episodes"] for r in reps if "criterion_episodes" in r.data.metrics],
            "validation": [r.data.metrics["validation_last"] for r in solved]}
    return out


def rule_choice(cells: list[dict]) -> dict:
    """studies.RATE_RULE as its words say: among the cells that validate every repetition, the
    fewest mean episodes to the criterion; where none does, the most validated, then the
    fewest episodes; ties go to the smaller rates."""
    full = [c for c in cells if c["repetitions"] > 0 and c["validated"] == c["repetitions"]]
    pool = full or [c for c in cells if c["validated"] == max(x["validated"] for x in cells)]
    episodes = [math.inf if c["episodes_mean"] is None else c["episodes_mean"] for c in pool]
    tied = [c for c, e in zip(pool, episodes) if e == min(episodes)]
    return min(tied, key=lambda c: (c["lr_actor"], c["lr_critic"]))


def holm_adjusted(pvalues: dict[str, float]) -> dict[str, float]:
    """Holm's step-down: the k-th smallest of m p-values times (m - k + 1), never below the
    one before it, capped at 1."""
    out, floor = {}, 0.0
    for k, key in enumerate(sorted(pvalues, key=pvalues.get)):
        floor = max(floor, (len(pvalues) - k) * pvalues[key])
        out[key] = min(1.0, floor)
    return out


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
    mine = cells_from_mlflow(MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}"), "pgservice-fidelity-lr")
    assert set(mine) == set(cells)
    full = []
    for name, c in mine.items():
        assert (cells[name]["repetitions"], cells[name]["validated"]) == (c["repetitions"], c["validated"]), name
        mean = float(np.mean(c["criterion"])) if c["criterion"] else None
        assert cells[name]["criterion_episodes"]["mean"] == (None if mean is None else pytest.approx(mean)), name
        if name.startswith("ac-full."):
            full.append({"lr_actor": float(name.split("lra")[1].split(".lrc")[0]),
                         "lr_critic": float(name.split("lrc")[1]),
                         "validated": c["validated"], "repetitions": c["repetitions"], "episodes_mean": mean})
    assert len(full) == 8
    best = rule_choice(full)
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
    client = MlflowClient(f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")
    cells = cells_from_mlflow(client, "pgservice-fidelity-readings")
    claims = data["readings"]["claims"]
    assert claims, "the readings state no claim"
    recomputed = 0
    for claim in claims:
        assert claim["holm_family"] == list(FAMILY)
        metric, alternative = (("criterion", "less") if "converges" in claim["claim"] else ("validation", "greater"))
        family = {}
        for reading, entry in claim["per_reading"].items():
            a, b = cells[f"{reading}.{claim['a']}"][metric], cells[f"{reading}.{claim['b']}"][metric]
            if len(a) < 2 or len(b) < 2:  # too few values: not tested, no p-value
                assert entry is None or "p_value" not in entry, (claim["claim"], reading, entry)
                continue
            assert entry["p_value"] == pytest.approx(mannwhitneyu(a, b, alternative=alternative).pvalue, abs=1e-12)
            assert entry["difference"] == pytest.approx(np.mean(a) - np.mean(b))
            recomputed += 1
            if reading in FAMILY:
                family[reading] = entry["p_value"]
        adjusted = holm_adjusted(family)
        for reading, entry in claim["per_reading"].items():
            if reading in adjusted:
                assert entry["holm_p"] == pytest.approx(adjusted[reading], abs=1e-12), (claim["claim"], reading)
            else:
                assert entry is None or "holm_p" not in entry, (claim["claim"], reading)
        assert claim["tested"] == bool(family)
        assert claim["supported_under"] == [r for r in claim["per_reading"] if r in adjusted and adjusted[r] < 0.05]
        assert claim["claim"] in stdout
    assert recomputed, "no claim was tested under any reading: nothing to recompute"
    # the readings (so the chosen rates' confirmation, reading b) ran on the seeds after the study's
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
