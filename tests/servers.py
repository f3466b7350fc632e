"""Real servers for integration tests: an MLflow tracking server on loopback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import requests


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MlflowServer:
    """`mlflow server` with a given backend store and a proxied artifact root."""

    def __init__(self, backend_uri: str, artifacts: Path, log: Path) -> None:
        self.port = free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.backend_uri, self.artifacts, self.log = backend_uri, artifacts, log
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 120) -> MlflowServer:
        mlflow_bin = Path(sys.executable).with_name("mlflow")
        cmd = [str(mlflow_bin), "server", "--backend-store-uri", self.backend_uri,
               "--artifacts-destination", str(self.artifacts), "--serve-artifacts",
               "--host", "127.0.0.1", "--port", str(self.port),
               "--allowed-hosts", f"127.0.0.1:{self.port},localhost:{self.port}", "--workers", "2"]
        self.proc = subprocess.Popen(cmd, stdout=open(self.log, "ab"), stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     # The job runner (a dozen huey processes) serves GenAI evaluations,
                                     # which nothing here uses; on 2 cores it slows every test beside it.
                                     env={**os.environ, "GIT_PYTHON_REFRESH": "quiet",
                                          "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mlflow server exited: {self.log.read_text()[-2000:]}")
            try:
                if requests.get(f"{self.uri}/health", timeout=2).status_code == 200:
                    return self
            except requests.RequestException:
                pass
            time.sleep(0.5)
        self.kill()  # a server that did not come up must not outlive the test that started it
        raise RuntimeError(f"mlflow server did not come up: {self.log.read_text()[-2000:]}")

    def kill(self) -> None:
        """SIGKILL the server and its workers (a crash); start() brings it back on the same port."""
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, 15)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, 9)
                self.proc.wait()


class PostgresDatabase:
    """A fresh database on the PostgreSQL of this machine (127.0.0.1:5432, trust auth)."""

    def __init__(self, prefix: str = "pgservice_test") -> None:
        import uuid

        self.name = f"{prefix}_{uuid.uuid4().hex[:10]}"
        self.admin = dict(host=os.environ.get("PGHOST", "127.0.0.1"), port=int(os.environ.get("PGPORT", 5432)),
                          user=os.environ.get("PGUSER", "postgres"), dbname="postgres")
        self.uri = f"postgresql+psycopg2://{self.admin['user']}@{self.admin['host']}:{self.admin['port']}/{self.name}"

    def _execute(self, sql: str) -> None:
        import psycopg2

        conn = psycopg2.connect(**self.admin)
        conn.autocommit = True
        try:
            with conn.cursor() as cur:
                cur.execute(sql)
        finally:
            conn.close()

    def create(self) -> PostgresDatabase:
        self._execute(f'CREATE DATABASE "{self.name}"')
        return self

    def drop(self) -> None:
        self._execute(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)')


class RayCluster:
    """A Ray head and worker nodes started with `ray start` on 127.0.0.1, token auth on."""

    def __init__(self, log_dir: Path) -> None:
        import secrets

        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(24)}
        self.log_dir = log_dir
        self.ray = str(Path(sys.executable).with_name("ray"))

    def _run(self, args: list[str], name: str) -> None:
        with open(self.log_dir / f"{name}.log", "ab") as log:
            subprocess.run([self.ray, *args], env=self.env, stdout=log, stderr=subprocess.STDOUT, check=True,
                           timeout=180)

    def start_head(self, cpus: int, dashboard: bool = False) -> None:
        """With dashboard, the head also serves the Ray UI and the jobs API at self.dashboard."""
        extra = ["--include-dashboard=false"]
        if dashboard:
            port = free_port()
            self.dashboard = f"http://127.0.0.1:{port}"
            extra = ["--include-dashboard=true", "--dashboard-host=127.0.0.1", f"--dashboard-port={port}"]
        self._run(["start", "--head", "--node-ip-address=127.0.0.1", f"--port={self.port}", f"--num-cpus={cpus}",
                   *extra, "--disable-usage-stats"], "head")

    def add_worker(self, cpus: int) -> None:
        self._run(["start", f"--address={self.address}", "--node-ip-address=127.0.0.1", f"--num-cpus={cpus}",
                   "--disable-usage-stats"], "worker")

    def nodes(self) -> list[dict]:
        import json as _json

        script = (
            "import json, sys, ray; ray.init(address=sys.argv[1], _node_ip_address='127.0.0.1', log_to_driver=False);"
            "print(json.dumps([{'id': n['NodeID'], 'alive': n['Alive'], 'cpu': n['Resources'].get('CPU', 0)}"
            " for n in ray.nodes()]))"
        )
        out = subprocess.run([sys.executable, "-c", script, self.address], env=self.env, capture_output=True,
                             text=True, timeout=120)
        return _json.loads(out.stdout.strip().splitlines()[-1])

    def stop(self) -> None:
        subprocess.run([self.ray, "stop", "--force"], env=self.env, capture_output=True, timeout=120)
