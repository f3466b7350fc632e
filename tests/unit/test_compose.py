"""The docker compose stack, checked statically against what the README promises."""

import re
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]
README = (REPO / "README.md").read_text()


def cli_commands() -> set[str]:
    from pgservice.cli import app

    return {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands}


def test_services_and_volumes():
    assert set(SERVICES) == {"postgres", "mlflow", "ray-head", "ray-worker", "pgservice"}
    assert set(COMPOSE["volumes"]) == {"pgdata", "mlartifacts", "tune"}


def test_postgres_is_private_with_a_named_volume_and_health_check():
    pg = SERVICES["postgres"]
    assert "ports" not in pg
    assert "pgdata:/var/lib/postgresql/data" in pg["volumes"]
    assert "pg_isready" in " ".join(pg["healthcheck"]["test"])
    assert pg["environment"]["POSTGRES_PASSWORD"].startswith("${POSTGRES_PASSWORD:?")


def test_mlflow_server_on_postgres_with_proxied_artifacts_and_allowed_hosts():
    ml = SERVICES["mlflow"]
    cmd = ml["command"]
    assert cmd[:2] == ["mlflow", "server"]
    args = dict(zip(cmd[2::1], cmd[3::1]))
    assert args["--backend-store-uri"].startswith("postgresql+psycopg2://mlflow:${POSTGRES_PASSWORD")
    assert args["--backend-store-uri"].endswith("@postgres:5432/mlflow")
    assert args["--artifacts-destination"] == "/mlartifacts" and "--serve-artifacts" in cmd
    assert "127.0.0.1:5000" in args["--allowed-hosts"].split(",")
    assert ml["ports"] == ["127.0.0.1:5000:5000"]
    assert "mlartifacts:/mlartifacts" in ml["volumes"]
    assert ml["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert "http://127.0.0.1:5000" in README


def test_ray_nodes_share_tune_storage_and_use_token_auth():
    head, worker = SERVICES["ray-head"], SERVICES["ray-worker"]
    assert "--head" in head["command"] and "--dashboard-host=0.0.0.0" in head["command"]
    assert all(p.startswith("127.0.0.1:") for p in head["ports"])
    assert "ports" not in worker
    assert "--address=ray-head:6379" in worker["command"]
    for svc in (head, worker, SERVICES["pgservice"]):
        assert "tune:/tune" in svc["volumes"]
        assert svc["environment"]["RAY_AUTH_MODE"] == "token"
        assert svc["environment"]["RAY_AUTH_TOKEN"].startswith("${RAY_AUTH_TOKEN:?")
    assert worker["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert "--scale ray-worker=" in README


def test_every_port_binding_is_loopback_only():
    for name, svc in SERVICES.items():
        for port in svc.get("ports", []):
            assert re.match(r"^127\.0\.0\.1:\d+:\d+$", port), (name, port)


def test_the_cli_service_runs_pgservice_commands_that_exist():
    svc = SERVICES["pgservice"]
    assert svc["entrypoint"] == ["pgservice"]
    env = svc["environment"]
    assert env["RAY_ADDRESS"] == "ray-head:6379" and env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    commands = cli_commands()
    assert {"train", "tune", "reproduce-ablation", "report"} <= commands
    used = re.findall(r"run --rm pgservice ([a-z-]+)", README + (REPO / "docker" / "compose.yaml").read_text())
    assert used and set(used) <= commands, used


def test_no_secret_is_committed():
    example = (REPO / "docker" / ".env.example").read_text()
    values = dict(line.split("=", 1) for line in example.splitlines() if line and not line.startswith("#"))
    assert values["POSTGRES_PASSWORD"] == "" and values["RAY_AUTH_TOKEN"] == ""
    text = (REPO / "docker" / "compose.yaml").read_text()
    assert "password" not in text.lower().replace("postgres_password", "")
    assert "docker/.env" in (REPO / ".gitignore").read_text()


def test_dockerfile_builds_one_image_with_cpu_torch_and_the_project():
    text = (REPO / "docker" / "Dockerfile").read_text()
    assert text.startswith("#") and "FROM python:3.11" in text
    assert "torch==${TORCH_VERSION}" in text and "ARG TORCH_VERSION=2.13.0" in text
    assert "COPY pgservice ./pgservice" in text and 'pip install ".[cluster]"' in text  # Ray with its dashboard
    assert "USER pgservice" in text
    for svc in ("mlflow", "ray-head", "ray-worker", "pgservice"):
        assert SERVICES[svc]["image"] == "pgservice:latest"
    assert SERVICES["mlflow"]["build"]["dockerfile"] == "docker/Dockerfile"


def test_the_image_points_the_cli_at_the_tune_configs_it_copies():
    text = (REPO / "docker" / "Dockerfile").read_text()
    # pip installs the package into site-packages, away from tune_configs: the image names them
    workdir = re.findall(r"^WORKDIR (\S+)", text.split("COPY tune_configs")[0], re.M)[-1]
    assert "COPY tune_configs ./tune_configs" in text
    assert f"PGSERVICE_CONFIGS={workdir}/tune_configs" in text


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
