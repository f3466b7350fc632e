"""The `pgservice` command's entry point: exit codes (main) and the interpreter's teardown (run).

main() runs the command line (cli/app.py) and turns what ends it into an exit status: 2 for
bad input (a ConfigError, a usage error), with one line on stderr; 1 when MLflow could not
take the writes; 130 for an interrupt. run() is the console script: main(), then the process
leaves without Python's own teardown of its modules.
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
    """The `pgservice` command: main(), then leave without tearing the interpreter down.

    A sweep's driver holds ~4 000 modules (Ray, Tune, MLflow, pandas, SQLAlchemy); Python's
    own teardown of them took ~2 s after the work was done. Everything that matters at exit
    still runs first: non-daemon threads are joined, Ray is shut down (ray_cluster.shutdown_ray,
    without Ray's own idle waits) and every atexit handler runs (multiprocessing's joins of its
    children and queues, logging's flush); only the module teardown and final garbage
    collection are skipped. Bugs (any exception but SystemExit) leave the ordinary way, with
    their traceback. main() itself stays callable in-process (tests call it)."""
    import atexit
    import threading

    try:
        main()
        code = 0
    except SystemExit as err:
        if err.code is None or isinstance(err.code, int):
            code = err.code or 0
        else:  # sys.exit("message"): Python prints it and exits 1
            print(err.code, file=sys.stderr)
            code = 1
    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)
    if run_exitfuncs is None:  # not CPython: the ordinary exit
        sys.exit(code)
    # As Python's own exit does, threading's exit callbacks first: concurrent.futures' stops
    # the idle workers of every thread pool still alive (MLflow's artifact repositories keep
    # one each), which a join would otherwise wait on for ever; queued work is done first.
    for callback in reversed(getattr(threading, "_threading_atexits", [])):
        callback()
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join()
    if "ray" in sys.modules:  # a command that used Ray: leave it without Ray's exit-time waits
        from pgservice.orchestration.ray_cluster import shutdown_ray

        shutdown_ray()
    run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`) or stream: nothing more to say there
            pass
    os._exit(code)

