"""PGSERVICE_FAULT: typed, checked when the sweep starts, unknown faults refused (exit 2, one line)."""

from __future__ import annotations

import pytest

from pgservice.errors import ConfigError
from pgservice.orchestration.fault_injection import Fault, FaultInjector
from tests.conftest import run_cli


@pytest.mark.parametrize("text,fault", [("raise:5", Fault("raise", 5)), ("kill:3", Fault("kill", 3)),
                                        ("nan", Fault("nan", 1)), ("nan:0", Fault("nan", 0))])
def test_faults_parse(text, fault):
    assert Fault.parse(text) == fault
    assert Fault.parse(str(fault)) == fault


@pytest.mark.parametrize("text,needle", [("explode:1", "unknown fault 'explode'"), ("raise:x", "'x' is not a number"),
                                         ("kill:-1", ">= 0"), (":3", "unknown fault ''")])
def test_bad_faults_are_refused(text, needle):
    with pytest.raises(ConfigError, match="PGSERVICE_FAULT") as err:
        Fault.parse(text)
    assert needle in str(err.value)


def test_a_restored_attempt_runs_clean():
    assert FaultInjector("raise:1", first_attempt=False).fault is None
    assert FaultInjector(None, first_attempt=True).fault is None


def test_tune_refuses_an_unknown_fault_before_any_work(tmp_path):
    proc = run_cli(["tune", "--algo", "reinforce", "--num-samples", "1", "--no-progress"], tmp_path, timeout=120,
                   env={"PGSERVICE_FAULT": "explode:1"})
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown fault 'explode'" in lines[0], proc.stderr
    # before any work: no store (tmp_path is PGSERVICE_HOME: no mlruns/mlflow.db), no sweep,
    # no Tune state: no file written at all (empty directories aside, as for any refusal:
    # tune makes mlruns/ and tune_results/ before its checks)
    assert not (tmp_path / "mlruns" / "mlflow.db").exists()
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if not p.is_dir())
    assert not written, written
