"""The MLflow UI of a tracking store: where users open it, links to runs, and `pgservice ui`.

For a store on this machine (the embedded sqlite store, or a database URI) `pgservice ui`
starts `mlflow server` on it, on 127.0.0.1; for an `http(s)://` tracking URI the server's
own UI is the address. `PGSERVICE_UI_URL` overrides the address users are told (the compose
stack sets it to the published 127.0.0.1 port, since its tracking URI names the container).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

from pgservice.errors import ConfigError, one_line
from pgservice.tracking.store import default_tracking_uri, embedded_root

UI_URL_ENV = "PGSERVICE_UI_URL"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 5000


def is_server(tracking_uri: str) -> bool:
    return urlparse(tracking_uri).scheme in ("http", "https")


def ui_address(tracking_uri: str, port: int = DEFAULT_PORT) -> str:
    """Where a user opens the UI of this store (for a local store: once `pgservice ui` runs)."""
    if os.environ.get(UI_URL_ENV):
        return os.environ[UI_URL_ENV].rstrip("/")
    if is_server(tracking_uri):
        return tracking_uri.rstrip("/")
    return f"http://{DEFAULT_HOST}:{port}"


# The UI's model-training mode: MLflow 3.18's UI opens in its GenAI mode unless a link asks.
TRAINING_MODE = "?workflowType=machine_learning"


def run_url(tracking_uri: str, experiment_id: str, run_id: str) -> str:
    return f"{ui_address(tracking_uri)}/#/experiments/{experiment_id}/runs/{run_id}{TRAINING_MODE}"


def experiment_of(tracking_uri: str, run_id: str) -> str:
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri).get_run(run_id).info.experiment_id


def ui_command(tracking_uri: str) -> str:
    """The command that opens the UI of this store."""
    if tracking_uri == default_tracking_uri():
        return "pgservice ui"
    return f"pgservice ui --tracking-uri {tracking_uri}"


def next_steps(tracking_uri: str, run_id: str, what: str = "run", experiment_id: str | None = None) -> list[str]:
    """The lines a long command ends with: the run's URL and how to open the UI."""
    try:
        url = run_url(tracking_uri, experiment_id or experiment_of(tracking_uri, run_id), run_id)
    except Exception as err:  # noqa: BLE001 - a hint, never a reason to fail the command
        return [f"MLflow {what} {run_id} at {tracking_uri} (its URL: unavailable, {one_line(err, 120)})"]
    if is_server(tracking_uri) or os.environ.get(UI_URL_ENV):
        return [f"MLflow UI, this {what}: {url}"]
    return [f"MLflow UI: run `{ui_command(tracking_uri)}`, then open this {what} at {url}"]


def _check_port(host: str, port: int) -> None:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError as err:
            raise ConfigError(f"--port: {host}:{port} is in use ({err.strerror}); pick another --port") from None


def _check_store(tracking_uri: str) -> None:
    """The store must exist and answer before a server is started on it."""
    parsed = urlparse(tracking_uri)
    if parsed.scheme.startswith("sqlite"):
        if not Path(parsed.path).is_file():
            raise ConfigError(f"--tracking-uri: no MLflow store at {parsed.path} (nothing tracked there yet)")
        return
    import sqlalchemy

    try:
        engine = sqlalchemy.create_engine(tracking_uri, connect_args={"connect_timeout": 5}
                                          if parsed.scheme.startswith("postgresql") else {})
        with engine.connect():
            pass
    except Exception as err:  # noqa: BLE001 - any failure to reach the database is bad input
        raise ConfigError(f"--tracking-uri: cannot reach the store {tracking_uri} ({one_line(err, 160)})") from None


def start_ui(tracking_uri: str, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, log: Path | None = None,
             timeout: float = 120) -> subprocess.Popen:
    """`mlflow server` on a local store, listening on host:port; returns once /health answers."""
    import requests

    _check_port(host, port)
    _check_store(tracking_uri)
    artifacts = embedded_root() / "artifacts"
    parsed = urlparse(tracking_uri)
    if parsed.scheme.startswith("sqlite"):
        artifacts = Path(parsed.path).parent / "artifacts"
    cmd = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", tracking_uri,
           "--artifacts-destination", str(artifacts), "--host", host, "--port", str(port), "--workers", "1",
           "--allowed-hosts", f"{host}:{port},localhost:{port},{host},localhost"]
    # The server's job runner serves GenAI evaluations: nothing pgservice logs needs it.
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "GIT_PYTHON_REFRESH": "quiet"}
    out = open(log, "ab") if log is not None else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    deadline = time.monotonic() + timeout
    url = f"http://{host}:{port}"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ConfigError(f"--tracking-uri: mlflow server on {tracking_uri} exited at start "
                              f"(code {proc.returncode})" + (f"; see {log}" if log else ""))
        try:
            if requests.get(f"{url}/health", timeout=2).status_code == 200:
                return proc
        except requests.RequestException:
            pass
        time.sleep(0.3)
    proc.kill()
    raise ConfigError(f"--port: mlflow server did not answer on {url} within {timeout:.0f} s")


def check_server_ui(tracking_uri: str) -> None:
    """An http(s) tracking server must answer before pgservice points a user at it."""
    from pgservice.tracking.store import check_reachable

    check_reachable(tracking_uri)


def serve_ui(tracking_uri: str, host: str, port: int) -> None:
    """Start the UI, print its URL, and keep it until Ctrl-C or SIGTERM (which stop the server too)."""
    import signal

    proc = start_ui(tracking_uri, host, port)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print(f"MLflow UI on {tracking_uri}: http://{host}:{port}  (Ctrl-C stops it)", flush=True)
    try:
        proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
