"""The MLflow UI in a real browser: what a user checks after a sweep and an ablation.

A small real sweep and a small real ablation write the embedded store; `pgservice ui` serves
it; headless Chromium (Debian's, driven by Playwright) opens the pages. The browser binary
comes from PGSERVICE_CHROMIUM (default /usr/bin/chromium); Playwright's own browser download
is not used. On a failure each page's screenshot is kept under test-artifacts/ui/.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.conftest import REPO, cli_env, run_cli
from tests.servers import free_port

pytestmark = pytest.mark.slow

CHROMIUM = os.environ.get("PGSERVICE_CHROMIUM", "/usr/bin/chromium")
SHOTS = REPO / "test-artifacts" / "ui"
ML = "?workflowType=machine_learning"  # the UI's model-training mode (its GenAI mode is the default)
# A protocol CartPole passes in a few dozen episodes, so validations, histograms and models exist.
# (A threshold of 10 every policy passes: the --confirm seeds all validate, so the version is `confirmed`.)
FAST = {"budget": 200, "criterion": 15, "criterion_window": 10, "validation_episodes": 30, "validation_threshold": 10}


def _chromium() -> str:
    if not Path(CHROMIUM).exists() and os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(["apt-get", "install", "-y", "-q", "chromium"], check=False, capture_output=True, timeout=900,
                       env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
    assert Path(CHROMIUM).exists(), f"no browser at {CHROMIUM} (apt-get install chromium, or set PGSERVICE_CHROMIUM)"
    return CHROMIUM


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A sweep (2 sets x 1 repetition, --confirm 1) and an ablation (2 variants) in one store."""
    reuse = os.environ.get("PGSERVICE_UI_TEST_STORE")  # a store an earlier run made (to iterate on the checks)
    home = Path(reuse) if reuse else tmp_path_factory.mktemp("ui")
    (home / "space.yaml").write_text(yaml.safe_dump({
        "algo": "reinforce", "fixed": FAST, "space": {"sigma": {"grid": [0.03, 0.15]}}}))
    (home / "plan.yaml").write_text(yaml.safe_dump({"repetitions": 1, "fixed": FAST, "variants": {
        "reinforce": {"algo": "reinforce"}, "ac-full": {"algo": "actor-critic"}}}))
    if reuse:
        outputs = (home / "outputs.txt").read_text()
    else:
        sweep = run_cli(["tune", "--algo", "reinforce", "--space", "space.yaml", "--num-samples", "2", "--repetitions",
                         "1", "--name", "s", "--confirm", "1", "--no-progress"], home, timeout=600)
        assert sweep.returncode == 0, sweep.stderr[-3000:]
        ablation = run_cli(["reproduce-ablation", "--config", "plan.yaml", "--name", "a", "--no-progress"], home,
                           timeout=600)
        assert ablation.returncode == 0, ablation.stderr[-3000:]
        outputs = sweep.stdout + sweep.stderr + ablation.stdout + ablation.stderr
        (home / "outputs.txt").write_text(outputs)
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{home / 'mlruns' / 'mlflow.db'}")
    runs = {}
    for name in ("pgservice-tune-reinforce", "pgservice-ablation"):
        exp = client.get_experiment_by_name(name)
        runs[name] = (exp.experiment_id, client.search_runs([exp.experiment_id], max_results=100))
    return home, runs, outputs


@pytest.fixture(scope="module")
def ui(store):
    home, _, _ = store
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "pgservice", "ui", "--port", str(port)], cwd=home,
                            env=cli_env(home), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert f"http://127.0.0.1:{port}" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
    yield f"http://127.0.0.1:{port}"
    proc.terminate()
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=_chromium(), args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture
def page(browser, request):
    page = browser.new_page(viewport={"width": 1500, "height": 1000})
    page.set_default_timeout(30_000)
    yield page
    if getattr(request.node, "rep_call", None) is None or request.node.rep_call.failed:
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / f"{request.node.name}.png"), full_page=True)
    page.close()


def _by_kind(runs, kind):
    return [r for r in runs if r.data.tags.get("pgservice.kind") == kind]


def _expand(page, run_id: str) -> None:
    """Open a run's nested runs in the experiment's run table (the + beside its name)."""
    page.locator(f"[row-id='{run_id}'] [col-id='attributes.`Run Name`'] button").first.click()


# Per image the UI shows from a fetched artifact (a blob: URL) and has decoded: its width in
# pixels and the SHA-256 of its bytes.
_BLOB_IMAGES = """async () => {
    const out = [];
    for (const i of [...document.images]) {
        if (!i.src.startsWith('blob:') || !i.complete || i.naturalWidth === 0) continue;
        const digest = await crypto.subtle.digest('SHA-256', await (await fetch(i.src)).arrayBuffer());
        out.push([i.naturalWidth, [...new Uint8Array(digest)].map(b => b.toString(16).padStart(2, '0')).join('')]);
    }
    return out;
}"""


def _wait_for_image(page, client, run_id: str, path: str, tmp_path: Path, timeout: float = 30) -> None:
    """The artifact image `path` of the run is what the UI shows: an image it decoded (real
    pixels, the PNG's own width) whose bytes are the artifact's."""
    png = Path(client.download_artifacts(run_id, path, str(tmp_path))).read_bytes()
    want = [int.from_bytes(png[16:20], "big"), hashlib.sha256(png).hexdigest()]  # IHDR: the width
    deadline = time.monotonic() + timeout
    shown = page.evaluate(_BLOB_IMAGES)
    while want not in shown and time.monotonic() < deadline:
        time.sleep(0.25)
        shown = page.evaluate(_BLOB_IMAGES)
    assert want in shown, (path, want, shown)


# The chart card titled `name` holds one plotly plot with a drawn line. A card not drawn yet
# is scrolled into view (the UI draws charts as they come into view) and looked at again.
_CHART_DRAWN = """(name) => {
    const titles = [...document.querySelectorAll('*')].filter(
        e => e.childElementCount === 0 && e.textContent.trim() === name);
    for (const t of titles) {
        let n = t;
        for (let i = 0; i < 12 && n; i++) {
            n = n.parentElement;
            if (n && n.querySelectorAll('.js-plotly-plot').length === 1) {
                if (n.querySelector('.js-plotly-plot path.js-line') !== null) return true;
                t.scrollIntoView({block: 'center'});
                break;
            }
            if (n && n.querySelectorAll('.js-plotly-plot').length > 1) break;
        }
    }
    return false;
}"""


def _wait_for_chart(page, metric: str) -> None:
    """Wait (the page's timeout) until the chart card titled `metric` has drawn its line."""
    page.wait_for_function(_CHART_DRAWN, arg=metric, polling=250)


def test_the_registered_version_is_best_and_confirmed(store):
    from mlflow import MlflowClient

    home, runs, _ = store
    client = MlflowClient(f"sqlite:///{home / 'mlruns' / 'mlflow.db'}")
    name = "pgservice-CartPole-v1-reinforce"
    best = client.get_model_version_by_alias(name, "best")
    assert client.get_model_version_by_alias(name, "confirmed").version == best.version
    sweep = _by_kind(runs["pgservice-tune-reinforce"][1], "sweep")[0]
    assert best.tags["sweep_run_id"] == sweep.info.run_id and best.description


def test_the_console_says_where_to_look(store):
    _, _, out = store
    assert "pgservice ui" in out and "/#/experiments/" in out and "workflowType=machine_learning" in out
    assert "report written to" in out
    assert "Generated new authentication token" not in out and "Creating initial MLflow database" not in out


def test_sweep_trials_and_repetitions_nest_in_the_run_table(page, ui, store):
    _, runs, _ = store
    exp_id, sweep_runs = runs["pgservice-tune-reinforce"]
    sweep = _by_kind(sweep_runs, "sweep")[0]
    trials = _by_kind(sweep_runs, "trial")
    page.goto(f"{ui}/#/experiments/{exp_id}{ML}")
    page.get_by_text(sweep.info.run_name, exact=True).wait_for()
    assert page.get_by_text("Model training").first.is_visible()
    for trial in trials:  # nested: not shown until the sweep run is opened
        assert page.locator(f"[row-id='{trial.info.run_id}']").count() == 0  # (a row is split over 3 divs)
    _expand(page, sweep.info.run_id)
    for trial in trials:
        page.locator(f"[row-id='{trial.info.run_id}']").first.wait_for()
        assert page.get_by_text(trial.info.run_name, exact=True).first.is_visible()
    trial = trials[0]
    reps = [r for r in _by_kind(sweep_runs, "repetition") if r.data.tags["mlflow.parentRunId"] == trial.info.run_id]
    _expand(page, trial.info.run_id)
    for rep in reps:
        page.locator(f"[row-id='{rep.info.run_id}']").first.wait_for()
        assert "seed" in rep.info.run_name and trial.info.run_name in rep.info.run_name


def test_a_repetition_shows_its_training_curve_and_validation_histogram(page, ui, store, tmp_path):
    from mlflow import MlflowClient

    home, runs, _ = store
    exp_id, sweep_runs = runs["pgservice-tune-reinforce"]
    rep = next(r for r in _by_kind(sweep_runs, "repetition") if r.data.metrics.get("validation_attempts"))
    page.goto(f"{ui}/#/experiments/{exp_id}/runs/{rep.info.run_id}/model-metrics{ML}")
    page.get_by_text("train_return_mean", exact=True).first.wait_for()
    _wait_for_chart(page, "train_return_mean")
    page.goto(f"{ui}/#/experiments/{exp_id}/runs/{rep.info.run_id}/artifacts{ML}")
    page.get_by_text("validation", exact=True).first.click()
    page.get_by_text("attempt_1_hist.png", exact=True).first.click()
    _wait_for_image(page, MlflowClient(f"sqlite:///{home / 'mlruns' / 'mlflow.db'}"), rep.info.run_id,
                    "validation/attempt_1_hist.png", tmp_path)
    # the per-episode series, among the run's artifacts (tracking/curves.py)
    page.get_by_text("curve", exact=True).first.click()
    page.get_by_text("episodes.parquet", exact=True).first.wait_for()


# Lines a plotly chart has drawn with points: one per curve shown.
_DRAWN_LINES = """() => [...document.querySelectorAll('.js-plotly-plot path.js-line')]
    .filter(p => (p.getAttribute('d') || '').split(/[LM]/).length > 3).length"""


def test_two_repetitions_learning_curves_compare_in_one_chart(page, ui, store):
    """MLflow's compare-runs metric chart of two repetitions draws both learning curves
    (train_return_mean), each under its run's name. (The sweep's and the ablation's
    repetitions validate after one or two updates: a point each. These two train their
    budget: 30 updates, a point every 5th.)"""
    import json
    from urllib.parse import quote

    from mlflow import MlflowClient

    home, _, _ = store
    proc = run_cli(["train", "--algo", "reinforce", "--repetitions", "2", "--budget", "300", "--criterion", "499",
                    "--no-log-models", "--no-progress", "--experiment", "compare", "--output", "compare.json"], home,
                   timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    client = MlflowClient(f"sqlite:///{home / 'mlruns' / 'mlflow.db'}")
    exp_id = client.get_experiment_by_name("compare").experiment_id
    reps = [client.get_run(r["mlflow_run_id"]) for r in json.loads((home / "compare.json").read_text())["repetitions"]]
    ids = [r.info.run_id for r in reps]
    for r in reps:
        assert len(client.get_metric_history(r.info.run_id, "train_return_mean")) >= 6
    query = {"runs": json.dumps(ids), "metric": json.dumps("train_return_mean"), "experiments": json.dumps([exp_id]),
             "plot_metric_keys": json.dumps(["train_return_mean"]), "x_axis": "step", "y_axis_scale": "linear",
             "line_smoothness": "1", "show_point": "false", "deselected_curves": "[]",
             "last_linear_y_axis_range": "[]", "plot_layout": "{}"}
    page.goto(f"{ui}/#/metric/train_return_mean?" + "&".join(f"{k}={quote(v)}" for k, v in query.items()))
    page.wait_for_function(f"() => ({_DRAWN_LINES})() >= 2", polling=250)
    for rep in reps:  # each curve named by its run (the chart's legend and the table under it)
        page.get_by_text(rep.info.run_name, exact=True).first.wait_for()


def test_the_experiments_models_and_the_registered_version(page, ui, store):
    from mlflow import MlflowClient

    home, runs, _ = store
    exp_id, sweep_runs = runs["pgservice-tune-reinforce"]
    sweep = _by_kind(sweep_runs, "sweep")[0]
    page.goto(f"{ui}/#/experiments/{exp_id}/models{ML}")
    page.get_by_text("actor", exact=True).first.wait_for()
    names = {r.info.run_id: r.info.run_name for r in sweep_runs}
    models = MlflowClient(f"sqlite:///{home / 'mlruns' / 'mlflow.db'}").search_logged_models(experiment_ids=[exp_id])
    assert models and all(m.source_run_id in names for m in models), models
    for m in models:  # each model names its source run
        page.get_by_text(names[m.source_run_id], exact=True).first.wait_for()
    name = "pgservice-CartPole-v1-reinforce"
    page.goto(f"{ui}/#/models/{name}{ML}")
    page.get_by_text("Version 1", exact=True).first.wait_for()
    for alias in ("best", "confirmed"):
        assert (page.get_by_text(alias, exact=True).first.is_visible()
                or page.get_by_text(f"@ {alias}").first.is_visible())
    assert page.get_by_text(sweep.info.run_id).first.is_visible()  # the version's sweep_run_id tag


def test_the_ablation_run_holds_the_report(page, ui, store, tmp_path):
    from mlflow import MlflowClient

    home, runs, _ = store
    exp_id, ablation_runs = runs["pgservice-ablation"]
    ablation = _by_kind(ablation_runs, "ablation")[0]
    page.goto(f"{ui}/#/experiments/{exp_id}/runs/{ablation.info.run_id}/artifacts{ML}")
    page.get_by_text("report", exact=True).first.click()
    for name in ("report.md", "curves_all.png", "validation.png", "histograms.png"):
        page.get_by_text(name, exact=True).first.wait_for()
    page.get_by_text("report.md", exact=True).first.click()
    page.get_by_text("pgservice report: ablation").first.wait_for()  # the markdown, rendered
    page.get_by_text("curves_all.png", exact=True).first.click()
    _wait_for_image(page, MlflowClient(f"sqlite:///{home / 'mlruns' / 'mlflow.db'}"), ablation.info.run_id,
                    "report/curves_all.png", tmp_path)
