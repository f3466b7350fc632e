"""`pgservice ui`: the MLflow UI started on a local store, pointed at for a server, refused on bad input."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import requests

from tests.cli.test_bad_input import check_one_line_exit_2
from tests.conftest import cli_env, run_cli
from tests.servers import free_port


def test_a_port_in_use_is_bad_input(tmp_path):
    (tmp_path / "mlruns").mkdir()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = run_cli(["ui", "--port", str(port)], tmp_path, timeout=60)
    check_one_line_exit_2(proc, f"127.0.0.1:{port} is in use")


def test_no_store_yet_is_bad_input(tmp_path):
    proc = run_cli(["ui", "--port", str(free_port())], tmp_path, timeout=60)
    check_one_line_exit_2(proc, "no MLflow store at")


def test_ui_serves_the_embedded_store_on_loopback(tmp_path):
    run = run_cli(["train", "--repetitions", "1", "--budget", "100", "--validation-episodes", "10", "--no-progress",
                   "--no-log-models"], tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "pgservice", "ui", "--port", str(port)], cwd=tmp_path,
                            env=cli_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()  # printed once the server answers
        assert f"http://127.0.0.1:{port}" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        assert requests.get(f"http://127.0.0.1:{port}/health", timeout=10).status_code == 200
        runs = requests.post(f"http://127.0.0.1:{port}/api/2.0/mlflow/runs/search",
                             json={"experiment_ids": ["1"]}, timeout=10).json()["runs"]
        assert len(runs) == 2  # the set's run and its repetition, from the store under ./mlruns
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:  # the server went with it
        try:
            requests.get(f"http://127.0.0.1:{port}/health", timeout=1)
        except requests.RequestException:
            break
        time.sleep(0.5)
    else:
        raise AssertionError("the MLflow server outlived pgservice ui")


def test_a_server_uri_is_pointed_at_not_started(tmp_path):
    from tests.servers import MlflowServer

    server = MlflowServer(f"sqlite:///{tmp_path / 'srv.db'}", tmp_path / "art", tmp_path / "srv.log").start()
    try:
        proc = run_cli(["ui", "--tracking-uri", server.uri], tmp_path, timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert server.uri in proc.stdout and "nothing to start" in proc.stdout
    finally:
        server.stop()
