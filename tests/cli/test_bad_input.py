"""Bad input, table-driven: one line naming the problem, exit status 2, no traceback, and
nothing already written changed.

Every case runs against the same populated home: an embedded MLflow store holding a
finished `pgservice train` run and an interrupted sweep (its driver SIGKILLed after the
trials checkpointed, so its runs are still RUNNING and its Tune state is resumable).
After each case the store (every row of every table of mlflow.db), its artifacts and the
Tune state (every file's path, size and mtime) must be exactly as before. Cases that need
a damaged file (corrupt checkpoint, corrupt sweep state) run in a copy of the home.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.conftest import cli_env, run_cli

pytestmark = pytest.mark.slow

# A protocol no repetition finishes quickly: the interrupted sweep's trials are mid-training.
SLOW_SPACE = {
    "algo": "reinforce",
    "fixed": {"budget": 5000, "criterion": 499.0, "criterion_window": 100, "validation_episodes": 40},
    "space": {"sigma": {"grid": [0.03, 0.15]}},
}

TRAIN = [
    (["--algo", "ppo"], "algo"),
    (["--sigma", "-1"], "sigma"),
    (["--sigma", "abc"], "sigma"),
    (["--gamma", "1.5"], "gamma"),
    (["--gamma", "-0.1"], "gamma"),
    (["--update-every", "0"], "update_every"),
    (["--update-every", "2.5"], "update-every"),
    (["--depth", "0", "--algo", "actor-critic"], "depth"),
    (["--algo", "actor-critic", "--no-bootstrap", "--no-baseline"], "bootstrap or baseline"),
    (["--budget", "50"], "budget"),
    (["--repetitions", "0"], "repetitions"),
    (["--validation-episodes", "0"], "validation_episodes"),
    (["--env", "NoSuchEnv-v9"], "NoSuchEnv-v9"),
    (["--env", "CarRacing-v3"], "images"),
    (["--env", "Blackjack-v1", "--criterion", "0.5", "--validation-threshold", "0.5"], "Tuple observations"),
    (["--bogus-flag"], "bogus"),
    (["--output", "/nonexistent-dir/out.json"], "output"),
    (["--output", "/proc/pgservice-out.json"], "not writable"),
    (["--output", "."], "is a directory"),
    (["--tracking-uri", "http://127.0.0.1:9/"], "unreachable"),
    (["--tracking-uri", "./mlruns"], "tracking-uri"),
    (["--tracking-uri", "bogus://x"], "unsupported scheme"),
    (["--tracking-uri", "sqlite:////nonexistent-dir/m.db"], "does not exist"),
    (["--config", "missing.yaml"], "missing.yaml"),
]

TRAIN_YAML = [
    ("algo: [unclosed\n", "malformed YAML"),
    ("sigmaa: 0.1\n", "sigmaa"),
    ("sigma: fast\n", "sigma"),
    ("budget: lots\n", "budget"),
    ("- a list\n", "mapping"),
    ("algo: actor-critic\nupdate_every: 0\n", "update_every"),
    ("algo: actor-critic\ndepth: 0\n", "depth"),
    ("validation_threshold: 0\n", "validation_threshold"),
    ("gamma: 1.01\n", "gamma"),
    ("budget: 99\n", "budget"),
    ("env: CarRacing-v3\n", "images"),
    ("fixed: {budget: 10}\n", "budget"),
    ("space: {}\nwhatever: 1\n", "whatever"),
]

TUNE = [
    (["--algo", "ppo"], "algo"),
    (["--search", "grid"], "search"),
    (["--num-samples", "-1"], "num-samples"),
    (["--num-samples", "0"], "num-samples"),
    (["--num-samples", "many"], "num-samples"),
    (["--repetitions", "0"], "repetitions"),
    (["--max-concurrent", "0"], "max-concurrent"),
    (["--max-failures", "-1"], "max-failures"),
    (["--tracking-retry-seconds", "-5"], "tracking-retry-seconds"),
    (["--tracking-uri", "http://127.0.0.1:9"], "unreachable"),
    (["--address", "127.0.0.1:9"], "unreachable"),
    (["--address", "ray://127.0.0.1:10001"], "deprecated"),
    (["--address", "not a host:port"], "address"),
    (["--resume", "no-such-sweep"], "no-such-sweep"),
    (["--name", "interrupted"], "exists"),
    (["--budget", "10"], "budget"),
    (["--space", "missing.yaml"], "missing.yaml"),
    (["--confirm", "-2"], "confirm"),
    (["--output", "/proc/pgservice-out.json"], "not writable"),
    (["--storage", "/proc/pgservice-storage"], "storage"),
    (["--scheduler", "sha"], "--scheduler: 'sha' is not one of none, asha, median, hyperband"),
    (["--scheduler", "asha", "--reduction-factor", "1"], "--reduction-factor: must be above 1"),
    (["--scheduler", "hyperband", "--reduction-factor", "nan"], "--reduction-factor"),
    (["--scheduler", "asha", "--grace-episodes", "10000"], "--grace-episodes: must be at least 1 and below the budget"),
    (["--scheduler", "median", "--grace-episodes", "0"], "--grace-episodes"),
    (["--scheduler", "median", "--min-samples", "0"], "--min-samples"),
    (["--scheduler", "median", "--reduction-factor", "2"], "--reduction-factor: --scheduler median takes no such"),
    (["--grace-episodes", "500"], "--grace-episodes: only with --scheduler"),
    (["--report-episodes", "0"], "--report-episodes"),
    (["--scheduler", "asha", "--grace-episodes", "50", "--report-episodes", "100"],
     "--report-episodes: must be at most"),
]

SPACES = [
    ("algo: reinforce\nspace: {}\n", "empty"),
    ("algo: reinforce\n", "empty"),
    ("algo: reinforce\nspace: {sigma: {grid: []}}\n", "non-empty"),
    ("algo: reinforce\nspace: {sigma: {normal: [0, 1]}}\n", "distribution"),
    ("algo: reinforce\nspace: {sigmaa: {grid: [0.1]}}\n", "sigmaa"),
    ("algo: reinforce\nspace: {sigma: {grid: [-0.1, 0.1]}}\n", "sigma"),
    ("algo: reinforce\nspace: {gamma: {uniform: [1.0, 0.9]}}\n", "low must be below high"),
    ("algo: reinforce\nspace: {sigma: {loguniform: [0, 0.1]}}\n", "loguniform"),
    ("algo: actor-critic\nspace: {sigma: {grid: [0.1]}}\n", "algo"),
    ("algo: reinforce\nspace: [unclosed\n", "malformed"),
    ("algo: reinforce\nfixed: {bogus: 1}\nspace: {sigma: {grid: [0.1]}}\n", "bogus"),
    ("algo: reinforce\nfixed: {env: NoSuch-v0}\nspace: {sigma: {grid: [0.1]}}\n", "NoSuch-v0"),
    ("algo: reinforce\nfixed: {env: CarRacing-v3}\nspace: {sigma: {grid: [0.1]}}\n", "images"),
    ("algo: reinforce\nspace: {update_every: {grid: [0, 10]}}\n", "update_every"),
]

OTHER = [
    (["reproduce-ablation", "--repetitions", "0"], "repetitions"),
    (["reproduce-ablation", "--config", "missing.yaml"], "missing.yaml"),
    (["reproduce-ablation", "--budget", "10"], "budget"),
    (["reproduce-ablation", "--study", "everything"], "--study"),
    (["reproduce-ablation", "--study", "fidelity", "--sweep-samples", "0"], "--sweep-samples"),
    (["reproduce-ablation", "--study", "lr", "--repetitions", "1"], "at least 2"),
    (["reproduce-ablation", "--study", "fidelity", "--seed", "4294967270"], "seed"),
    (["report", "--experiment", "no-such-experiment"], "no-such-experiment"),
    (["report", "--experiment", "populated", "--run-id", "0123456789abcdef"], "0123456789abcdef"),
    (["report", "--experiment", "populated", "--tracking-uri", "http://127.0.0.1:9"], "unreachable"),
    (["tune", "--num-samples", "2", "--no-progress"], "needs --algo"),
    (["tune", "--algo", "actor-critic", "--resume", "interrupted", "--no-progress"], "is a reinforce sweep"),
    (["tune", "--resume", "interrupted", "--scheduler", "asha", "--no-progress"], "runs with --scheduler none"),
    (["ui", "--tracking-uri", "http://127.0.0.1:9"], "unreachable"),
    (["ui", "--tracking-uri", "postgresql+psycopg2://nobody@127.0.0.1:9/none"], "cannot reach the store"),
    (["ui", "--port", "0"], "--port"),
]


def check_one_line_exit_2(proc, needle, cwd=None):
    """One non-empty stderr line containing needle, exit 2, no traceback; with cwd, an
    empty directory: the bad input must not have created a store there."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert needle.lower() in lines[0].lower(), lines[0]
    if cwd is not None:
        assert not (cwd / "mlruns" / "mlflow.db").exists(), "bad input must not touch the store"


def snapshot(home: Path, skip: tuple[str, ...] = ()) -> str:
    """A digest of everything written: all rows of all MLflow tables, and every file's path,
    size and mtime under mlruns/ and tune_results/."""
    digest = hashlib.sha256()
    con = sqlite3.connect(f"file:{home / 'mlruns' / 'mlflow.db'}?mode=ro", uri=True)
    try:
        tables = sorted(r[0] for r in con.execute("select name from sqlite_master where type = 'table'"))
        for table in tables:
            digest.update(table.encode())
            for row in sorted(repr(r) for r in con.execute(f'select * from "{table}"')):
                digest.update(row.encode())
    finally:
        con.close()
    for top in ("mlruns", "tune_results"):
        for path in sorted((home / top).rglob("*")):
            # (.validate_storage_marker: Ray's empty probe file, touched as Tune's driver starts)
            if (path.is_file() and not path.name.startswith("mlflow.db")
                    and path.name not in (".validate_storage_marker", *skip)):
                st = path.stat()
                digest.update(f"{path.relative_to(home)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return digest.hexdigest()


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    home = tmp_path_factory.mktemp("populated")
    proc = run_cli(["train", "--repetitions", "1", "--budget", "100", "--no-progress", "--no-log-models",
                    "--experiment", "populated"], home)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (home / "slow.yaml").write_text(yaml.safe_dump(SLOW_SPACE))
    driver = subprocess.Popen(
        [sys.executable, "-m", "pgservice", "tune", "--algo", "reinforce", "--space", "slow.yaml", "--num-samples",
         "2", "--repetitions", "1", "--name", "interrupted", "--no-progress", "--checkpoint-seconds", "1",
         "--no-log-models"], cwd=home, env=cli_env(home), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        start_new_session=True)
    deadline = time.time() + 240
    while time.time() < deadline and len(list((home / "tune_results" / "interrupted").glob("*/checkpoint_*"))) < 4:
        assert driver.poll() is None, driver.stderr.read().decode()[-3000:]
        time.sleep(1)
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    time.sleep(2)
    assert list((home / "tune_results" / "interrupted").glob("*/checkpoint_*/trial.pt"))
    return home


@pytest.fixture(scope="module")
def before(home):
    return snapshot(home)


def _run_case(home, before, args, needle):
    proc = run_cli(args, home, timeout=180)
    check_one_line_exit_2(proc, needle)
    assert snapshot(home) == before, "bad input changed what was already written"


@pytest.mark.parametrize("args,needle", TRAIN, ids=[" ".join(c[0]) for c in TRAIN])
def test_train_flags(home, before, args, needle):
    _run_case(home, before, ["train", *args, "--no-progress"], needle)


@pytest.mark.parametrize("text,needle", TRAIN_YAML, ids=[c[1] for c in TRAIN_YAML])
def test_train_config_files(home, before, text, needle, tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    _run_case(home, before, ["train", "--config", str(f), "--no-progress"], needle)


@pytest.mark.parametrize("args,needle", TUNE, ids=[" ".join(c[0]) for c in TUNE])
def test_tune_flags(home, before, args, needle):
    algo = [] if "--algo" in args else ["--algo", "reinforce"]
    _run_case(home, before, ["tune", *algo, *args, "--no-progress"], needle)


@pytest.mark.parametrize("text,needle", SPACES, ids=[c[1] for c in SPACES])
def test_tune_spaces(home, before, text, needle, tmp_path):
    f = tmp_path / "space.yaml"
    f.write_text(text)
    _run_case(home, before, ["tune", "--algo", "reinforce", "--space", str(f), "--no-progress"], needle)


def test_tune_space_whose_grid_points_combine_into_a_bad_config(home, before, tmp_path):
    """Each value is fine alone; bootstrap false with baseline false is not an actor-critic."""
    f = tmp_path / "space.yaml"
    f.write_text("algo: actor-critic\nspace: {bootstrap: {grid: [true, false]}, baseline: {grid: [true, false]}}\n")
    _run_case(home, before, ["tune", "--algo", "actor-critic", "--space", str(f), "--no-progress"],
              "space point {'bootstrap': False, 'baseline': False}: actor-critic needs bootstrap or baseline")


@pytest.mark.parametrize("args,needle", OTHER, ids=[" ".join(c[0]) for c in OTHER])
def test_ablation_and_report(home, before, args, needle):
    _run_case(home, before, [*args, *(["--no-progress"] if args[0] == "reproduce-ablation" else [])], needle)


def test_fidelity_study_of_a_plan_without_a_full_actor_critic(home, before, tmp_path):
    """The rates are chosen by ac-full's cells: a plan without one is refused before any work."""
    f = tmp_path / "plan.yaml"
    f.write_text("variants: {reinforce: {algo: reinforce}}\n")
    for study in ("lr", "readings", "fidelity"):
        _run_case(home, before, ["reproduce-ablation", "--study", study, "--config", str(f), "--no-progress"],
                  f"--study {study} needs an ac-full variant")


def _corrupt_checkpoints(h: Path) -> None:
    for f in (h / "tune_results" / "interrupted").glob("*/checkpoint_*/trial.pt"):
        f.write_bytes(b"not a checkpoint" + os.urandom(64))


def _corrupt_sweep_file(h: Path) -> None:
    (h / "tune_results" / "interrupted" / "pgservice_sweep.json").write_text('{"name": "interrupted", ')


def _corrupt_experiment_state(h: Path) -> None:
    for f in (h / "tune_results" / "interrupted").glob("experiment_state-*.json"):
        f.write_text("{ truncated")
    (h / "tune_results" / "interrupted" / "tuner.pkl").write_bytes(b"\x80\x05garbage")


def _cut_short(pattern: str):
    """A state file Tune's copy left cut short (its driver killed in the middle of the copy)."""
    def damage(h: Path) -> None:
        (f,) = (h / "tune_results" / "interrupted").glob(pattern)
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    damage.__name__ = f"_cut_short_{pattern.split('-*')[0].replace('-', '_')}"
    return damage


def _emptied_runner_data(h: Path) -> None:
    """Files that pass the checks but that Tune's restore fails on (its controller's state
    emptied): Tune would start the sweep over under its old name; the resume stops instead."""
    (f,) = (h / "tune_results" / "interrupted").glob("experiment_state-*.json")
    f.write_text(json.dumps({**json.loads(f.read_text()), "runner_data": {}}))


# (damage, needle, files not compared). A refusal by Tune's own restore comes after the sweep
# file is saved (the settings given again, before Tune runs), so that file is not compared.
DAMAGED = [
    (_corrupt_checkpoints, "checkpoint", ()),
    (_cut_short("basic-variant-state-*.json"), "basic-variant-state-", ()),
    (_corrupt_sweep_file, "corrupt", ()),
    (_corrupt_experiment_state, "cannot be restored", ()),
    (_emptied_runner_data, "Tune could not restore the sweep", ("pgservice_sweep.json",)),
]


@pytest.mark.parametrize("damage,needle,skip", DAMAGED, ids=[d[0].__name__.lstrip("_") for d in DAMAGED])
def test_resume_of_damaged_sweep(home, before, damage, needle, skip, tmp_path):
    h = tmp_path / "home"
    shutil.copytree(home, h, symlinks=True)
    damage(h)
    state = snapshot(h, skip)
    proc = run_cli(["tune", "--algo", "reinforce", "--resume", "interrupted", "--no-progress"], h, timeout=300)
    check_one_line_exit_2(proc, needle)
    assert snapshot(h, skip) == state, "a refused resume changed what was already written"
    # The copy's sweep file still names the original store: that must be untouched too.
    assert snapshot(home) == before

