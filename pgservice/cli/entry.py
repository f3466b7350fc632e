"""The `pgservice` command's entry point: exit codes (main), and Ray left at its end (run).

main() runs the command line (cli/app.py) and turns what ends it into an exit status: 2 for
bad input (a ConfigError, a usage error), with one line on stderr; 1 when MLflow could not
take the writes; 130 for an interrupt. run() is the console script: main(), then Ray is
left before Python's ordinary exit.
"""

from __future__ import annotations

import os
import sys

import typer

from pgservice.cli.app import app
from pgservice.errors import ConfigError

# What typer raises for a usage error or a command's own failure: its own click's exceptions
# are TyperExceptions (typer vendors click); a typer that uses the click package raises click's.
try:
    from click import ClickException
except ImportError:  # pragma: no cover - MLflow depends on click
    ClickException = typer.TyperException
USAGE_ERRORS = (typer.TyperException, ClickException)


def main() -> None:
    """Entry point: one-line errors with exit status 2 for bad input, no tracebacks."""
    import logging

    from pgservice.tracking.writer import TrackingError

    logging.getLogger("mlflow").setLevel(logging.WARNING)
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    command = sys.argv[1] if len(sys.argv) > 1 else ""
    prefix = f"pgservice {command}".strip()
    try:
        app(standalone_mode=False)
    except ConfigError as err:  # one line, whatever the message quotes (a name with a CR in it)
        print(f"{prefix}: error: {' '.join(str(err).split())}", file=sys.stderr)
        sys.exit(2)
    except TrackingError as err:  # MLflow could not take the writes (see README: reliability)
        print(f"{prefix}: error: {err}", file=sys.stderr)
        sys.exit(1)
    except USAGE_ERRORS as err:
        context = getattr(err, "ctx", None)
        if not command and context is not None:  # `pgservice` alone: its help, as --help prints it
            print(context.get_help())
            sys.exit(0)
        code = getattr(err, "exit_code", 1)  # 2 for a usage error, 1 for a command's own
        message = err.format_message() if hasattr(err, "format_message") else str(err)
        print(f"{prefix}: error: {' '.join(message.split())}", file=sys.stderr)
        sys.exit(code)
    except typer.Exit as err:
        sys.exit(err.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        print(f"{prefix}: interrupted", file=sys.stderr)
        sys.exit(130)


def run() -> None:
    """The `pgservice` command: main(), then Ray left (ray_cluster.shutdown_ray: a joined
    cluster is only disconnected from, a local Ray of the command's own stopped) before the
    interpreter's ordinary exit. main() itself stays callable in-process (tests call it).

    Last, the objects alive are frozen (gc.freeze): the exit's own garbage collections, over
    everything a sweep's driver imported (Ray, Tune, MLflow, pandas, torch), skip them (~0.5 s
    of `train`'s exit here). The exit is otherwise Python's: threads joined, atexit handlers
    run, modules torn down; every file pgservice writes is closed before main() returns."""
    import gc

    try:
        main()
    finally:
        if "ray" in sys.modules:  # a command that used Ray
            from pgservice.orchestration.ray_cluster import shutdown_ray

            shutdown_ray()
        gc.freeze()
