"""`pgservice report`: a sweep's or ablation's report, built from what MLflow holds."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pgservice.cli import options
from pgservice.console import next_steps, print_report, quiet
from pgservice.errors import ConfigError
from pgservice.paths import experiment_name, report_dir


def report(
    experiment: str = typer.Option(..., help="MLflow experiment holding a sweep or an ablation"),
    run_id: Optional[str] = typer.Option(None, "--run-id", help="the sweep/ablation run [the newest]"),
    tracking_uri: Optional[str] = options.tracking_uri(),
    output_dir: Optional[Path] = options.output_dir(),
    verbose: bool = options.verbose(),
) -> None:
    """Build the report (tables, figures, claims tested) of a sweep or ablation from MLflow."""
    quiet(verbose)
    from pgservice.orchestration.views import output_console
    from pgservice.reporting.report import build_report
    from pgservice.tracking.store import check_reachable, embedded_root, resolve_tracking_uri

    experiment_name(experiment)
    uri = resolve_tracking_uri(tracking_uri)
    if tracking_uri is None and not (embedded_root() / "mlflow.db").exists():
        raise ConfigError(f"--experiment: no MLflow store at {embedded_root()} (pass --tracking-uri)")
    check_reachable(uri)
    result = build_report(uri, experiment, report_dir(output_dir, experiment), run_id=run_id)
    console = output_console()
    print_report(console, result)
    next_steps(console, uri, result["data"]["run_id"], "study")
