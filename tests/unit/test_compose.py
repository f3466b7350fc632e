"""The docker compose stack, checked statically against what the README promises, and its small
helpers run for real (the MLflow entrypoint's password check, the pip index proxy). The stack
itself runs in tests/integration/test_compose_live.py."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import requests
import tomllib
import yaml

REPO = Path(__file__).resolve().parents[2]
COMPOSE_TEXT = (REPO / "docker" / "compose.yaml").read_text()
COMPOSE = yaml.safe_load(COMPOSE_TEXT)
SERVICES = COMPOSE["services"]
README = (REPO / "README.md").read_text()
DOCKERFILE = (REPO / "docker" / "Dockerfile").read_text()
NODES = ("ray-head", "ray-worker", "pgservice")


def cli_commands() -> set[str]:
    from pgservice.cli import app

    return {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands}


def test_services_and_volumes():
    assert set(SERVICES) == {"postgres", "mlflow", "ray-head", "ray-worker", "pgservice"}
    assert set(COMPOSE["volumes"]) == {"pgdata", "mlartifacts", "tune"}
    assert "name" not in COMPOSE  # Debian's docker-compose 1.29 refuses a top-level name
    assert "COMPOSE_PROJECT_NAME=" in (REPO / "docker" / ".env.example").read_text()


def test_postgres_is_private_with_a_named_volume_and_health_check():
    pg = SERVICES["postgres"]
    assert pg["image"] == "${POSTGRES_IMAGE:-postgres:16}"  # the registry's, or a local stand-in
    assert "ports" not in pg
    assert "pgdata:/var/lib/postgresql/data" in pg["volumes"]
    assert "pg_isready" in " ".join(pg["healthcheck"]["test"])
    assert pg["environment"]["POSTGRES_PASSWORD"].startswith("${POSTGRES_PASSWORD:?")


def test_mlflow_server_on_postgres_with_proxied_artifacts_login_and_allowed_hosts():
    ml = SERVICES["mlflow"]
    cmd = ml["command"]
    assert cmd[:2] == ["mlflow", "server"]
    args = dict(zip(cmd[2::1], cmd[3::1]))
    assert args["--app-name"] == "basic-auth"
    assert args["--backend-store-uri"].startswith("postgresql+psycopg2://mlflow:${POSTGRES_PASSWORD")
    assert args["--backend-store-uri"].endswith("@postgres:5432/mlflow")
    assert args["--artifacts-destination"] == "/mlartifacts" and "--serve-artifacts" in cmd
    assert "127.0.0.1:${MLFLOW_PORT:-5000}" in args["--allowed-hosts"].split(",")
    assert "mlflow:5000" in args["--allowed-hosts"].split(",")
    assert ml["ports"] == ["127.0.0.1:${MLFLOW_PORT:-5000}:5000"]
    assert "mlartifacts:/mlartifacts" in ml["volumes"]
    assert ml["depends_on"]["postgres"]["condition"] == "service_healthy"
    # the user store: the same PostgreSQL, through the entrypoint's auth config
    assert ml["entrypoint"] == ["mlflow-entrypoint"]
    env = ml["environment"]
    assert env["MLFLOW_AUTH_DATABASE_URI"] == args["--backend-store-uri"]
    assert env["MLFLOW_ADMIN_PASSWORD"].startswith("${MLFLOW_ADMIN_PASSWORD:?")
    assert "/health" in " ".join(ml["healthcheck"]["test"])  # the one path open without a login
    assert "http://127.0.0.1:5000" in README


def test_ray_nodes_share_tune_storage_and_use_token_auth_and_mlflow_credentials():
    head, worker = SERVICES["ray-head"], SERVICES["ray-worker"]
    assert "--head" in head["command"] and "--dashboard-host=0.0.0.0" in head["command"]
    assert all(p.startswith("127.0.0.1:") for p in head["ports"])
    assert "ports" not in worker
    assert "--address=ray-head:6379" in worker["command"]
    for svc in (SERVICES[n] for n in NODES):
        assert "tune:/tune" in svc["volumes"]
        env = svc["environment"]
        assert env["RAY_AUTH_MODE"] == "token"
        assert env["RAY_AUTH_TOKEN"].startswith("${RAY_AUTH_TOKEN:?")
        assert env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
        assert env["MLFLOW_TRACKING_USERNAME"] == "${MLFLOW_ADMIN_USERNAME:-admin}"
        assert env["MLFLOW_TRACKING_PASSWORD"].startswith("${MLFLOW_ADMIN_PASSWORD:?")
    assert worker["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert "--scale ray-worker=" in README


def test_every_port_binding_is_loopback_only():
    for name, svc in SERVICES.items():
        for port in svc.get("ports", []):
            assert re.match(r"^127\.0\.0\.1:(\d+|\$\{[A-Z_]+:-\d+\}):\d+$", port), (name, port)


def test_the_cli_service_joins_ray_and_runs_pgservice_commands_that_exist():
    svc = SERVICES["pgservice"]
    assert svc["entrypoint"] == ["pgservice-entrypoint"] and svc["user"] == "root"
    env = svc["environment"]
    assert env["RAY_ADDRESS"] == "ray-head:6379" and env["PGSERVICE_STORAGE"] == "/tune"
    assert f"${{PGSERVICE_REPORTS:-../reports}}:{env['PGSERVICE_HOST_REPORTS']}" in svc["volumes"]
    entry = (REPO / "docker" / "pgservice-entrypoint.sh").read_text()
    assert 'ray start --address="$RAY_ADDRESS" --num-cpus=0' in entry and "ray stop" in entry
    assert "setpriv --reuid=pgservice" in entry  # the command itself runs as uid 1000
    commands = cli_commands()
    assert {"train", "tune", "reproduce-ablation", "report"} <= commands
    used = re.findall(r"run --rm pgservice ([a-z-]+)", README + COMPOSE_TEXT)
    assert {"tune", "reproduce-ablation", "report"} <= set(used) <= commands, used


def test_no_secret_is_committed():
    example = (REPO / "docker" / ".env.example").read_text()
    values = dict(line.split("=", 1) for line in example.splitlines() if line and not line.startswith("#"))
    for secret in ("POSTGRES_PASSWORD", "MLFLOW_ADMIN_PASSWORD", "RAY_AUTH_TOKEN", "MLFLOW_FLASK_SERVER_SECRET_KEY"):
        assert values[secret] == "", secret
    # every password in the compose file is a ${VARIABLE} from docker/.env, none a value
    code = [line.split("#", 1)[0] for line in COMPOSE_TEXT.splitlines()]
    for line in code:
        outside = re.sub(r"\$\{[^}]*\}", "", line)
        if "password" in outside.lower():
            assert re.fullmatch(r"\s*[A-Z_]+:\s*", outside), line
    assert "password1234" not in COMPOSE_TEXT
    assert "docker/.env" in (REPO / ".gitignore").read_text()


def test_dockerfile_builds_one_image_on_a_base_argument_with_cpu_torch_and_the_project():
    assert DOCKERFILE.startswith("#")
    assert "ARG PYTHON_IMAGE=python:3.11-slim\nFROM ${PYTHON_IMAGE}" in DOCKERFILE
    assert "torch==${TORCH_VERSION}" in DOCKERFILE and "ARG TORCH_VERSION=2.13.0" in DOCKERFILE
    assert "COPY pgservice ./pgservice" in DOCKERFILE
    # Ray with its dashboard; MLflow's login; the dependencies cached apart from the code
    assert 'python requirements.py "$PGSERVICE_EXTRAS"' in DOCKERFILE and '"mlflow[auth]"' in DOCKERFILE
    first = DOCKERFILE.index("COPY pyproject.toml docker/requirements.py ./")
    assert first < DOCKERFILE.index("COPY pgservice ./pgservice")
    assert 'pip-install --no-deps ".[cluster${PGSERVICE_EXTRAS:+,$PGSERVICE_EXTRAS}]"' in DOCKERFILE
    # every node gets the envs' physics by default (EnvPool on request)
    assert "ARG PGSERVICE_EXTRAS=box2d,mujoco" in DOCKERFILE
    for arg in ("PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_FIND_LINKS", "PIP_CERT_URL"):
        assert f"ARG {arg}=" in DOCKERFILE  # the host's pip configuration (scripts/compose-build.sh)
    assert "USER pgservice" in DOCKERFILE
    for svc in ("mlflow", "ray-head", "ray-worker", "pgservice"):
        assert SERVICES[svc]["image"] == "pgservice:latest"
    build = SERVICES["mlflow"]["build"]
    assert build["dockerfile"] == "docker/Dockerfile" and build["network"] == "host"
    assert build["args"]["PYTHON_IMAGE"] == "${PYTHON_IMAGE:-python:3.11-slim}"
    assert set(build["args"]) >= {"PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_FIND_LINKS", "PIP_CERT_URL"}
    assert build["args"]["PGSERVICE_EXTRAS"] == "${PGSERVICE_EXTRAS:-box2d,mujoco}"
    for script in ("make-local-images.sh", "compose-build.sh", "ensure-docker.sh", "pip-index-proxy.py"):
        assert os.access(REPO / "scripts" / script, os.X_OK), script


@pytest.mark.parametrize("extras, present, absent", [
    ("box2d,mujoco", ["box2d>=2.3.10", "pygame>=2.1.3", "mujoco>=3.0", "ray[default,tune]>=2.40"], ["envpool>=1.2"]),
    ("envs", ["box2d>=2.3.10", "mujoco>=3.0", "envpool>=1.2"], []),
    ("", ["ray[default,tune]>=2.40"], ["box2d>=2.3.10", "mujoco>=3.0", "envpool>=1.2"]),
])
def test_the_image_requirements_hold_the_project_s_dependencies_and_the_extras_asked_for(extras, present, absent):
    proc = subprocess.run([sys.executable, str(REPO / "docker" / "requirements.py"), extras], cwd=REPO,
                          capture_output=True, text=True, check=True)
    reqs = proc.stdout.split()
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert set(project["dependencies"]) <= set(reqs) and len(reqs) == len(set(reqs))
    assert set(present) <= set(reqs) and not set(absent) & set(reqs)
    assert not any(r.startswith("pgservice") for r in reqs)


def test_the_image_requirements_refuse_an_unknown_extra():
    proc = subprocess.run([sys.executable, str(REPO / "docker" / "requirements.py"), "box2d,nope"], cwd=REPO,
                          capture_output=True, text=True)
    assert proc.returncode == 1 and "no extra 'nope'" in proc.stderr


def test_the_image_points_the_cli_at_the_tune_configs_it_copies():
    # pip installs the package into site-packages, away from tune_configs: the image names them
    workdir = re.findall(r"^WORKDIR (\S+)", DOCKERFILE.split("COPY tune_configs")[0], re.M)[-1]
    assert "COPY tune_configs ./tune_configs" in DOCKERFILE
    assert f"PGSERVICE_CONFIGS={workdir}/tune_configs" in DOCKERFILE


def test_cli_finds_tune_configs_through_pgservice_configs(tmp_path, monkeypatch):
    from pgservice.paths import config_file

    configs = tmp_path / "configs"
    configs.mkdir()
    (configs / "reinforce.yaml").write_text((REPO / "tune_configs" / "reinforce.yaml").read_text())
    elsewhere = tmp_path / "home"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.setenv("PGSERVICE_CONFIGS", str(configs))
    assert config_file("reinforce.yaml", "--space") == configs / "reinforce.yaml"
    (elsewhere / "tune_configs").mkdir()
    (elsewhere / "tune_configs" / "reinforce.yaml").write_text("space: {}\n")
    assert config_file("reinforce.yaml", "--space") == elsewhere / "tune_configs" / "reinforce.yaml"  # ./ first


def run_mlflow_entrypoint(tmp_path, password: str | None) -> subprocess.CompletedProcess:
    env = {"PATH": os.environ["PATH"], "MLFLOW_AUTH_CONFIG_PATH": str(tmp_path / "auth" / "basic_auth.ini"),
           "MLFLOW_AUTH_DATABASE_URI": "postgresql+psycopg2://mlflow:pw@postgres:5432/mlflow",
           "MLFLOW_FLASK_SERVER_SECRET_KEY": "k"}
    if password is not None:
        env["MLFLOW_ADMIN_PASSWORD"] = password
    show = 'cat "$MLFLOW_AUTH_CONFIG_PATH"; echo "admin=$MLFLOW_AUTH_ADMIN_PASSWORD"'
    return subprocess.run(["bash", str(REPO / "docker" / "mlflow-entrypoint.sh"), "sh", "-c", show], env=env,
                          capture_output=True, text=True, timeout=30)


@pytest.mark.parametrize("password", [None, "", "password1234", "short-pw"])
def test_the_mlflow_entrypoint_refuses_a_missing_default_or_short_admin_password(tmp_path, password):
    proc = run_mlflow_entrypoint(tmp_path, password)
    assert proc.returncode == 2 and "refusing to start" in proc.stderr, proc.stderr
    assert not (tmp_path / "auth" / "basic_auth.ini").exists()


def test_the_mlflow_entrypoint_writes_the_user_store_config(tmp_path):
    proc = run_mlflow_entrypoint(tmp_path, "a-long-enough-password")
    assert proc.returncode == 0, proc.stderr
    assert "database_uri = postgresql+psycopg2://mlflow:pw@postgres:5432/mlflow" in proc.stdout
    assert "admin_username = admin" in proc.stdout and "admin=a-long-enough-password" in proc.stdout
    # the login cache on, as MLflow itself reads the file (fails if MLflow renames the key)
    read = subprocess.run([sys.executable, "-c", "from mlflow.server.auth.config import read_auth_config as r; "
                           "print(r().auth_cache_ttl_seconds)"], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "MLFLOW_AUTH_CONFIG_PATH": str(tmp_path / "auth" / "basic_auth.ini")})
    assert read.stdout.strip() == "60", read.stderr[-2000:]
    assert oct((tmp_path / "auth" / "basic_auth.ini").stat().st_mode & 0o777) == "0o600"


def test_pip_index_proxy_serves_local_indexes_find_links_and_the_ca(tmp_path):
    """What an image build gets for the host's file:// index, --find-links directory and CA."""
    simple = tmp_path / "pypi" / "simple" / "demo"
    simple.mkdir(parents=True)
    (tmp_path / "pypi" / "files").mkdir()
    (tmp_path / "pypi" / "files" / "demo-1.0-py3-none-any.whl").write_bytes(b"wheel")
    (simple / "index.html").write_text('<a href="../../files/demo-1.0-py3-none-any.whl">demo</a>')
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    (wheels / "torch-0-py3-none-any.whl").write_bytes(b"torch")
    ca = tmp_path / "ca.pem"
    ca.write_text("CA")
    env = {**os.environ, "PIP_INDEX_URL": "https://example.invalid/simple",
           "PIP_EXTRA_INDEX_URL": f"file://{tmp_path / 'pypi' / 'simple'} https://other.invalid/simple",
           "PIP_FIND_LINKS": str(wheels), "PIP_CERT": str(ca)}
    proc = subprocess.Popen([sys.executable, str(REPO / "scripts" / "pip-index-proxy.py"), "--seconds", "60"],
                            env=env, stdout=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(4)]
        got = dict(line.split("=", 1) for line in lines)
        assert got["PIP_INDEX_URL"] == "https://example.invalid/simple"
        local, remote = got["PIP_EXTRA_INDEX_URL"].strip("'").split()
        assert remote == "https://other.invalid/simple" and local.startswith("http://127.0.0.1:")
        index = requests.get(local + "demo/", timeout=10).text
        assert "../../files/demo-1.0-py3-none-any.whl" in index
        assert requests.get(local + "../files/demo-1.0-py3-none-any.whl", timeout=10).content == b"wheel"
        assert "torch-0-py3-none-any.whl" in requests.get(got["PIP_FIND_LINKS"], timeout=10).text
        assert requests.get(got["PIP_CERT_URL"], timeout=10).text == "CA"
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_compose_accepts_the_file_with_an_env_file(tmp_path):
    """`config` with the installed client (v2 or Debian's v1.29): the file parses, and without
    the secrets it refuses. Which client there is is looked up when the test runs, not when
    it is collected: in the full suite test_compose_live (tests/integration/, before unit/)
    has installed one by then on a machine that had none (scripts/ensure-docker.sh)."""
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        compose = ["docker", "compose"]
    elif shutil.which("docker-compose"):
        compose = ["docker-compose"]
    else:
        pytest.skip("no compose client installed")
    env_file = tmp_path / "test.env"
    env_file.write_text("POSTGRES_PASSWORD=p\nMLFLOW_ADMIN_PASSWORD=m\nRAY_AUTH_TOKEN=t\nCOMPOSE_PROJECT_NAME=x\n")
    base = [*compose, "-f", str(REPO / "docker" / "compose.yaml"), "--env-file", str(env_file), "config"]
    ok = subprocess.run(base, capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert "127.0.0.1" in ok.stdout and "postgres:16" in ok.stdout
    env_file.write_text("POSTGRES_PASSWORD=p\nRAY_AUTH_TOKEN=t\n")
    refused = subprocess.run(base, capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0 and "MLFLOW_ADMIN_PASSWORD" in refused.stderr, refused.stderr
