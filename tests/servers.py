"""Real servers for integration tests and benchmarks: an MLflow tracking server on loopback
(optionally MLflow's basic-auth app, optionally pinned to CPUs), a fresh PostgreSQL database,
a Ray cluster; and the CPU seconds a process tree and the machine's PostgreSQL have used
(read from /proc, for benchmarks/tracking_load.py)."""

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
    """`mlflow server` with a given backend store and an artifact root it proxies (or, with
    serve_artifacts False, one its clients write themselves: shared storage)."""

    def __init__(self, backend_uri: str, artifacts: Path, log: Path, *, workers: int = 2,
                 app_name: str | None = None, env: dict[str, str] | None = None, cpus: str | None = None,
                 serve_artifacts: bool = True) -> None:
        """app_name: `--app-name` (e.g. "basic-auth", with env carrying MLFLOW_AUTH_CONFIG_PATH
        and the admin's password; see basic_auth_env); cpus: a `taskset -c` list the server
        and its workers are pinned to; env: extra variables of the server's environment;
        serve_artifacts False: `--no-serve-artifacts`, new experiments' artifacts under
        `artifacts` as a file URI, which clients write to and read from directly (as they
        would an NFS mount or a bucket every node reaches), not through the server."""
        self.port = free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.backend_uri, self.artifacts, self.log = backend_uri, artifacts, log
        self.workers, self.app_name, self.env, self.cpus = workers, app_name, dict(env or {}), cpus
        self.serve_artifacts = serve_artifacts
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int:
        """The server's pid (its uvicorn supervisor and workers are its descendants)."""
        assert self.proc is not None, "not started"
        return self.proc.pid

    def start(self, timeout: float = 120) -> MlflowServer:
        mlflow_bin = Path(sys.executable).with_name("mlflow")
        artifacts = (["--artifacts-destination", str(self.artifacts), "--serve-artifacts"] if self.serve_artifacts
                     else ["--default-artifact-root", Path(self.artifacts).resolve().as_uri(), "--no-serve-artifacts"])
        cmd = [str(mlflow_bin), "server", "--backend-store-uri", self.backend_uri, *artifacts,
               "--host", "127.0.0.1", "--port", str(self.port),
               "--allowed-hosts", f"127.0.0.1:{self.port},localhost:{self.port}", "--workers", str(self.workers)]
        if self.app_name:
            cmd += ["--app-name", self.app_name]
        if self.cpus is not None:
            cmd = ["taskset", "-c", self.cpus, *cmd]  # taskset execs the server: same pid
        self.proc = subprocess.Popen(cmd, stdout=open(self.log, "ab"), stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     # The job runner (a dozen huey processes) serves GenAI evaluations,
                                     # which nothing here uses; on 2 cores it slows every test beside it.
                                     env={**os.environ, "GIT_PYTHON_REFRESH": "quiet",
                                          "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **self.env})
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

    def create_user(self, username: str, password: str, admin: tuple[str, str]) -> None:
        """A (non-admin) user of the basic-auth app, created by the admin."""
        r = requests.post(f"{self.uri}/api/2.0/mlflow/users/create", json={"username": username, "password": password},
                          auth=admin, timeout=30)
        if r.status_code != 200:
            raise RuntimeError(f"creating user {username}: HTTP {r.status_code} {r.text[:300]}")


def basic_auth_env(directory: Path, database_uri: str, admin_password: str, *, cache_ttl_seconds: int = 60,
                   default_permission: str = "READ", admin_username: str = "admin") -> dict[str, str]:
    """The environment of an `mlflow server --app-name basic-auth`: its auth ini written under
    directory as docker/mlflow-entrypoint.sh writes it, plus MLflow 3.18's credential cache
    (`auth_cache_ttl_seconds`, mlflow/server/auth/config.py; 0 = off, MLflow's default)."""
    import secrets

    directory.mkdir(parents=True, exist_ok=True)
    ini = directory / "basic_auth.ini"
    ini.write_text("[mlflow]\n"
                   f"default_permission = {default_permission}\n"
                   f"database_uri = {database_uri}\n"
                   f"admin_username = {admin_username}\n"
                   "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n"
                   f"auth_cache_ttl_seconds = {int(cache_ttl_seconds)}\n")
    return {"MLFLOW_AUTH_CONFIG_PATH": str(ini), "MLFLOW_AUTH_ADMIN_PASSWORD": admin_password,
            "MLFLOW_FLASK_SERVER_SECRET_KEY": secrets.token_urlsafe(32)}


# -- CPU seconds from /proc -----------------------------------------------------------------

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _stat(pid: int) -> tuple[int, float, float] | None:
    """(ppid, own utime+stime, cutime+cstime of its reaped children) in seconds; None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) ": field 3 (state) onwards
    ppid = int(fields[1])
    utime, stime, cutime, cstime = (int(x) for x in fields[11:15])  # fields 14..17
    return ppid, (utime + stime) / _TICK, (cutime + cstime) / _TICK


def _children_map() -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            st = _stat(int(name))
            if st is not None:
                out.setdefault(st[0], []).append(int(name))
    return out


def tree_cpu_seconds(pid: int) -> float:
    """CPU seconds of a process tree: the process and its live descendants (utime+stime),
    plus the children each of them reaped (cutime+cstime). 0.0 if the process is gone."""
    children = _children_map()
    total, todo, seen = 0.0, [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        st = _stat(p)
        if st is None:
            continue
        total += st[1] + st[2]
        todo.extend(children.get(p, []))
    return total


class PostgresCpu:
    """CPU seconds of this machine's PostgreSQL: the postmaster (its own, and its reaped
    backends' cutime+cstime) plus its live backends and helpers. The postmaster is the parent
    of the backend serving a `SELECT pg_backend_pid()`. All databases count: run nothing else
    against this PostgreSQL while measuring. `database(name)`: the CPU of the live backends
    connected to one database (pooled connections live as long as the server)."""

    def __init__(self) -> None:
        import psycopg2

        admin = PostgresDatabase().admin
        self._conn = psycopg2.connect(**admin)
        self._conn.autocommit = True
        with self._conn.cursor() as cur:
            cur.execute("SELECT pg_backend_pid()")
            backend = cur.fetchone()[0]
        st = _stat(backend)
        if st is None:
            raise RuntimeError("cannot read the PostgreSQL backend's /proc entry (another host or container?)")
        self.postmaster = st[0]

    def seconds(self) -> float:
        return tree_cpu_seconds(self.postmaster)

    def database(self, name: str) -> float:
        with self._conn.cursor() as cur:
            cur.execute("SELECT pid FROM pg_stat_activity WHERE datname = %s", (name,))
            pids = [row[0] for row in cur.fetchall()]
        return sum(st[1] + st[2] for st in map(_stat, pids) if st is not None)

    def close(self) -> None:
        self._conn.close()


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

    def query(self, sql: str, params: tuple = ()) -> list[tuple]:
        """Rows of a query in this database."""
        import psycopg2

        conn = psycopg2.connect(**{**self.admin, "dbname": self.name})
        try:
            with conn.cursor() as cur:
                cur.execute(sql, params)
                return cur.fetchall()
        finally:
            conn.close()

    def size_bytes(self) -> int:
        return int(self.query("SELECT pg_database_size(current_database())")[0][0])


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
            "import json, sys, ray; ray.init(address=sys.argv[1], log_to_driver=False);"
            "print(json.dumps([{'id': n['NodeID'], 'alive': n['Alive'], 'cpu': n['Resources'].get('CPU', 0)}"
            " for n in ray.nodes()]))"
        )
        out = subprocess.run([sys.executable, "-c", script, self.address], env=self.env, capture_output=True,
                             text=True, timeout=120)
        return _json.loads(out.stdout.strip().splitlines()[-1])

    def stop(self) -> None:
        subprocess.run([self.ray, "stop", "--force"], env=self.env, capture_output=True, timeout=120)
