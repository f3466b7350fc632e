"""Bad input, in this process: the case tables of test_bad_input.py through `main()`, in the fast tier.

Each case calls `pgservice.cli.main` with sys.argv set, in a fresh working directory that is
also PGSERVICE_HOME (the environment `tests.conftest.cli_env` gives a subprocess), and must
end as it does there: exit status 2, one line on stderr containing the needle, no traceback.
The directory must stay empty: bad input creates no store (mlruns/) and no Tune state
(tune_results/) -- this file's form of "nothing already written changed", for a fresh home.
stdout and stderr are captured at the file descriptors (capfd), so a line a library writes
there directly counts, as it would for a subprocess. What differs from one: the warnings
pytest's filters hide, and each case pays its imports once per session instead of per run.

Nothing past the input checks may start here: the work each command does once its input is
accepted (training, a sweep or study, a report, `mlflow server`, Ray) is replaced by a
stand-in that stops the case, so a case that is wrongly accepted fails in a second, and Ray
and MLflow are never started in the test process. The environment, the working directory,
sys.argv and the MLflow logger's level are restored after each case (main() sets defaults).

Left to test_bad_input.py (slow), which runs against a populated home -- a store with a
finished `train` run and a sweep interrupted mid-training:
- the damaged-sweep resumes (DAMAGED): they need the interrupted sweep's checkpoints and
  Tune state, copied and then damaged;
- `tune --name interrupted` and the two `tune --resume interrupted` cases of OTHER: the
  refusal is about that existing sweep;
- the `report` cases of OTHER: `--run-id` and `--tracking-uri` need the experiment
  "populated" in a store, and on a fresh home `--experiment no-such-experiment` is refused
  earlier, for the missing store, without naming the experiment;
- the snapshot of everything already written (every MLflow row, every file's size and mtime)
  before and after each case.
"""

from __future__ import annotations

import importlib
import logging
import os
import subprocess
import sys
from types import SimpleNamespace

import pytest

from pgservice.cli import main
from tests.cli.test_bad_input import OTHER, SPACES, TRAIN, TRAIN_YAML, TUNE, check_one_line_exit_2
from tests.conftest import CLI_DEFAULT_VARS

# (table, args) of the cases left to the slow file (see the docstring), checked to exist there.
SLOW_ONLY = {
    ("TUNE", ("--name", "interrupted")),
    ("OTHER", ("report", "--experiment", "no-such-experiment")),
    ("OTHER", ("report", "--experiment", "populated", "--run-id", "0123456789abcdef")),
    ("OTHER", ("report", "--experiment", "populated", "--tracking-uri", "http://127.0.0.1:9")),
    ("OTHER", ("tune", "--algo", "actor-critic", "--resume", "interrupted", "--no-progress")),
    ("OTHER", ("tune", "--resume", "interrupted", "--scheduler", "asha", "--no-progress")),
}

# Bad input that leaves an empty mlruns/ in a fresh home (a subprocess does the same): `tune`
# resolves the tracking URI -- creating mlruns/ for the embedded store -- before it checks
# --address and --storage. Allowed here as an empty directory only, so that fixing it needs
# no change to this file; no file may be written.
EMPTY_MLRUNS = {
    ("--address", "127.0.0.1:9"),
    ("--address", "ray://127.0.0.1:10001"),
    ("--address", "not a host:port"),
    ("--storage", "/proc/pgservice-storage"),
}

# Where each command's work starts once its input is accepted: (module, attribute).
WORK = (
    ("pgservice.orchestration.run_set", "run_set"),
    ("pgservice.orchestration.sweep", "open_study"),
    ("pgservice.orchestration.sweep", "run_sweep"),
    ("pgservice.orchestration.ray_cluster", "init_ray"),
    ("pgservice.pipeline", "write_plan"),
    ("pgservice.pipeline", "run_plan"),
    ("pgservice.pipeline", "run_fidelity"),
    ("pgservice.reporting.report", "build_report"),
)


class Accepted(BaseException):
    """Raised by the stand-ins for the work: the input got past the checks (main() catches
    Exception subclasses, not this)."""


def _in_process(table: str, cases: list[tuple]) -> list[tuple]:
    return [c for c in cases if (table, tuple(c[0])) not in SLOW_ONLY]


TRAIN_HERE, TUNE_HERE, OTHER_HERE = _in_process("TRAIN", TRAIN), _in_process("TUNE", TUNE), _in_process("OTHER", OTHER)


def test_the_lists_of_exceptions_name_cases_of_the_tables():
    """A case renamed or dropped in test_bad_input.py must not leave a stale exception here."""
    tables = {"TRAIN": TRAIN, "TUNE": TUNE, "OTHER": OTHER}
    assert all(args in {tuple(c[0]) for c in tables[name]} for name, args in SLOW_ONLY)
    assert EMPTY_MLRUNS <= {tuple(c[0]) for c in TUNE_HERE}


@pytest.fixture
def cli(tmp_path, monkeypatch, capfd):
    """run(args) -> (returncode, stdout, stderr) of main() in a fresh home; the home stays empty."""
    saved_env = dict(os.environ)
    mlflow_logger = logging.getLogger("mlflow")
    saved_level = mlflow_logger.level
    home = tmp_path / "home"
    home.mkdir()
    for var in CLI_DEFAULT_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("PGSERVICE_HOME", str(home))
    monkeypatch.chdir(home)

    def stand_in(*args, **kwargs):
        raise Accepted

    for module, attr in WORK:
        work = getattr(importlib.import_module(module), attr)
        # Every pgservice module that holds it, wherever a command imports it from.
        for name, loaded in list(sys.modules.items()):
            if name.split(".")[0] == "pgservice" and getattr(loaded, attr, None) is work:
                monkeypatch.setattr(loaded, attr, stand_in)
    ui = importlib.import_module("pgservice.tracking.ui")
    # `mlflow server` is the one process `pgservice ui` starts (after its checks of the port and store).
    monkeypatch.setattr(ui, "subprocess", SimpleNamespace(**{**vars(subprocess), "Popen": stand_in}))

    def run(args: list[str]) -> SimpleNamespace:
        monkeypatch.setattr(sys, "argv", ["pgservice", *args])
        capfd.readouterr()
        code = 0
        try:
            main()
        except SystemExit as exit_:
            code = exit_.code
        except Accepted:
            pytest.fail(f"accepted: {args} got past the input checks")
        out, err = capfd.readouterr()
        return SimpleNamespace(returncode=code, stdout=out, stderr=err)

    yield SimpleNamespace(run=run, home=home, inputs=tmp_path)
    os.environ.clear()
    os.environ.update(saved_env)
    mlflow_logger.setLevel(saved_level)


def _check(cli, args: list[str], needle: str, allowed: tuple[str, ...] = ()) -> None:
    proc = cli.run(args)
    check_one_line_exit_2(proc, needle)
    left = sorted(str(p.relative_to(cli.home)) for p in cli.home.rglob("*"))
    assert left in ([], sorted(allowed)), f"bad input wrote to a fresh home: {left}"
    assert all((cli.home / name).is_dir() for name in left), left


@pytest.mark.parametrize("args,needle", TRAIN_HERE, ids=[" ".join(c[0]) for c in TRAIN_HERE])
def test_train_flags(cli, args, needle):
    _check(cli, ["train", *args, "--no-progress"], needle)


@pytest.mark.parametrize("text,needle", TRAIN_YAML, ids=[c[1] for c in TRAIN_YAML])
def test_train_config_files(cli, text, needle):
    f = cli.inputs / "bad.yaml"
    f.write_text(text)
    _check(cli, ["train", "--config", str(f), "--no-progress"], needle)


@pytest.mark.parametrize("args,needle", TUNE_HERE, ids=[" ".join(c[0]) for c in TUNE_HERE])
def test_tune_flags(cli, args, needle):
    algo = [] if "--algo" in args else ["--algo", "reinforce"]
    allowed = ("mlruns",) if tuple(args) in EMPTY_MLRUNS else ()
    _check(cli, ["tune", *algo, *args, "--no-progress"], needle, allowed)


@pytest.mark.parametrize("text,needle", SPACES, ids=[c[1] for c in SPACES])
def test_tune_spaces(cli, text, needle):
    f = cli.inputs / "space.yaml"
    f.write_text(text)
    _check(cli, ["tune", "--algo", "reinforce", "--space", str(f), "--no-progress"], needle)


def test_tune_space_whose_grid_points_combine_into_a_bad_config(cli):
    """Each value is fine alone; bootstrap false with baseline false is not an actor-critic."""
    f = cli.inputs / "space.yaml"
    f.write_text("algo: actor-critic\nspace: {bootstrap: {grid: [true, false]}, baseline: {grid: [true, false]}}\n")
    _check(cli, ["tune", "--algo", "actor-critic", "--space", str(f), "--no-progress"],
           "space point {'bootstrap': False, 'baseline': False}: actor-critic needs bootstrap or baseline")


@pytest.mark.parametrize("args,needle", OTHER_HERE, ids=[" ".join(c[0]) for c in OTHER_HERE])
def test_ablation_tune_and_ui(cli, args, needle):
    _check(cli, [*args, *(["--no-progress"] if args[0] == "reproduce-ablation" else [])], needle)


@pytest.mark.parametrize("study", ["lr", "readings", "fidelity"])
def test_fidelity_study_of_a_plan_without_a_full_actor_critic(cli, study):
    """The rates are chosen by ac-full's cells: a plan without one is refused before any work."""
    f = cli.inputs / "plan.yaml"
    f.write_text("variants: {reinforce: {algo: reinforce}}\n")
    _check(cli, ["reproduce-ablation", "--study", study, "--config", str(f), "--no-progress"],
           f"--study {study} needs an ac-full variant")
