"""Shared test helpers: run the real CLI in a subprocess, in a scratch directory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


# Variables the CLI reads as defaults; `mlflow.set_tracking_uri` in a test sets the first
# in this process, so they are passed to a command only when a test says so.
CLI_DEFAULT_VARS = ("MLFLOW_TRACKING_URI", "RAY_ADDRESS", "PGSERVICE_STORAGE")


def cli_env(home: Path) -> dict:
    """The environment of a CLI subprocess: this one's, without the CLI default variables,
    with PGSERVICE_HOME (the embedded store and Tune state) at home."""
    return {**{k: v for k, v in os.environ.items() if k not in CLI_DEFAULT_VARS}, "PGSERVICE_HOME": str(home)}


def run_cli(args: list[str], cwd: Path, timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = {**cli_env(cwd), "PYTHONUNBUFFERED": "1", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "pgservice", *args],
        cwd=cwd,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Each test's call report on its item (`item.rep_call`), for fixtures that keep evidence of a failure."""
    outcome = yield
    report = outcome.get_result()
    if report.when == "call":
        item.rep_call = report


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    return tmp_path


def curve_of(client, run_id: str):
    """A repetition run's per-episode series (tracking/curves.py) as a DataFrame, read as
    `pgservice report` reads it: only the files its manifest names, each checked."""
    from pgservice.tracking.curves import read_curve

    return read_curve(client, run_id, client.get_run(run_id).data.tags)


def episodes_of(client, run_id: str) -> list[int]:
    """The episode indices a repetition's series holds, in order (each must appear once)."""
    return curve_of(client, run_id)["episode"].tolist()
