"""`pgservice ui`: the MLflow UI on the tracking store."""

from __future__ import annotations

from typing import Optional

import typer

from pgservice.cli import options
from pgservice.errors import ConfigError


def ui(
    tracking_uri: Optional[str] = options.tracking_uri(),
    host: str = typer.Option("127.0.0.1", help="address to listen on"),
    port: int = typer.Option(5000, help="port to listen on"),
) -> None:
    """Open the MLflow UI on the tracking store (the embedded one by default): starts `mlflow server`
    on 127.0.0.1 and prints its URL; for an http(s) tracking URI, prints that server's UI address."""
    from pgservice.tracking.store import resolve_tracking_uri
    from pgservice.tracking.ui import check_server_ui, is_server, serve_ui, ui_address

    if not 0 < port < 65536:
        raise ConfigError(f"--port: {port} is not a port number")
    uri = resolve_tracking_uri(tracking_uri)
    if is_server(uri):
        check_server_ui(uri)
        print(f"MLflow UI of {uri}: {ui_address(uri)} (a server: nothing to start)")
        return
    serve_ui(uri, host, port)
