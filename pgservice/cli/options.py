"""Options several commands share, each defined once: the MLflow store, Ray, Tune's state,
the report directory and --verbose (the store's and Tune's as SweepSpec's fields define them
for `tune`)."""

from __future__ import annotations

from typing import Any

import typer

from pgservice.config_flags import spec_parameters
from pgservice.orchestration.spec import SweepSpec


def _spec_option(name: str) -> Any:
    """SweepSpec's flag for field name (config_flags.spec_parameters), for commands besides `tune`."""
    return next(p.default for p in spec_parameters(SweepSpec) if p.name == name)


def tracking_uri() -> Any:
    return _spec_option("tracking_uri")


def storage() -> Any:
    return _spec_option("storage")


def address() -> Any:
    return typer.Option(None, envvar="RAY_ADDRESS", help="existing Ray cluster (host:port or auto) [a local Ray]")


def output_dir() -> Any:
    return typer.Option(None, "--output-dir", help="report directory [reports/<experiment>/]")


def verbose() -> Any:
    return typer.Option(False, "--verbose", help="show MLflow's and Ray's own start-up messages")
