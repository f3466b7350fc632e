"""Where runs go: the embedded default store, checks that a tracking URI answers, experiments."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from urllib.parse import urlparse

from pgservice.errors import ConfigError

DEFAULT_HOME_ENV = "PGSERVICE_HOME"


def embedded_root() -> Path:
    """`mlruns/` under PGSERVICE_HOME or the current directory, as an absolute path."""
    base = Path(os.environ.get(DEFAULT_HOME_ENV) or Path.cwd())
    return (base / "mlruns").resolve()


def default_tracking_uri() -> str:
    """The embedded store: a sqlite database with local artifacts, both under mlruns/."""
    root = embedded_root()
    root.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{root / 'mlflow.db'}"


def artifact_location_for(tracking_uri: str, experiment: str) -> str | None:
    """Artifact root for a new experiment: under mlruns/artifacts for a sqlite store.

    A server (http/https) proxies or chooses its own artifact store, so None there.
    """
    parsed = urlparse(tracking_uri)
    if parsed.scheme.startswith("sqlite"):
        db_path = Path(parsed.path)
        root = db_path.parent / "artifacts" / experiment
        return root.resolve().as_uri()
    return None


def resolve_tracking_uri(uri: str | None) -> str:
    if not uri:
        return default_tracking_uri()
    parsed = urlparse(uri)
    if parsed.scheme in ("http", "https", "databricks"):
        return uri.rstrip("/")
    if parsed.scheme.startswith("sqlite") or parsed.scheme.startswith("postgresql") or parsed.scheme in (
        "mysql",
        "mssql",
    ):
        if parsed.scheme.startswith("sqlite"):
            path = Path(parsed.path)
            if not path.parent.exists():
                raise ConfigError(f"tracking-uri: directory {path.parent} does not exist")
        return uri
    if parsed.scheme in ("", "file"):
        raise ConfigError(
            f"tracking-uri: {uri!r} is a plain file store, which MLflow >= 3.13 refuses; "
            "use sqlite:///ABS/PATH/mlflow.db or an http:// server"
        )
    raise ConfigError(f"tracking-uri: unsupported scheme {parsed.scheme!r} in {uri!r}")


def check_reachable(tracking_uri: str, timeout: float = 5.0) -> None:
    """Fail fast, before any work, when a tracking server does not answer."""
    parsed = urlparse(tracking_uri)
    if parsed.scheme not in ("http", "https"):
        return
    import requests

    try:
        response = requests.get(f"{tracking_uri}/health", timeout=timeout)
    except requests.RequestException as err:
        reason = type(err).__name__
        raise ConfigError(f"tracking-uri: MLflow server {tracking_uri} is unreachable ({reason})") from None
    if response.status_code >= 400:
        raise ConfigError(
            f"tracking-uri: MLflow server {tracking_uri} answered HTTP {response.status_code} on /health"
        )


def ensure_experiment(tracking_uri: str, name: str) -> str:
    """The experiment's id, created (with artifacts under mlruns/ for sqlite) if missing, and
    tagged as a model-training experiment (the MLflow UI then opens it as one)."""
    from mlflow import MlflowClient

    from pgservice.tracking.schema import ExperimentTag

    client = MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(name)
    if exp is None:
        try:
            return client.create_experiment(name, artifact_location=artifact_location_for(tracking_uri, name),
                                            tags={ExperimentTag.KIND: ExperimentTag.TRAINING})
        except Exception:  # noqa: BLE001 - another process may have created it meanwhile
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise
    if exp.lifecycle_stage == "deleted":
        client.restore_experiment(exp.experiment_id)
    if ExperimentTag.KIND not in exp.tags:  # made by an older pgservice, or by hand
        client.set_experiment_tag(exp.experiment_id, ExperimentTag.KIND, ExperimentTag.TRAINING)
    return exp.experiment_id


def warm_store(tracking_uri: str) -> threading.Thread:
    """Import MLflow and open the store (an embedded one creates its tables the first time)
    in a background thread, reading only: a command overlaps it with Ray's start-up. Errors
    are left for the command's own first call to report."""

    def read() -> None:
        try:
            from mlflow import MlflowClient

            MlflowClient(tracking_uri).search_experiments(max_results=1)
        except Exception:  # noqa: BLE001 - reported by the real call, in its own words
            pass

    thread = threading.Thread(target=read, name="pgservice-store-warm-up", daemon=True)
    thread.start()
    return thread
