"""What commands print besides their tables: where to look next, and quiet libraries."""

from __future__ import annotations

import os


def quiet(verbose: bool) -> None:
    """Library start-up chatter (MLflow's database set-up, Ray's token line) off unless --verbose.
    Set before MLflow is imported; Ray workers and the tracking writer inherit it."""
    if verbose:
        os.environ["PGSERVICE_VERBOSE"] = "1"
        return
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    # MLflow prints a run's URL when it ends, reading the run back first (a request a run);
    # pgservice prints its own links.
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")


def next_steps(console, tracking_uri: str, run_id: str | None, what: str = "run",
               experiment_id: str | None = None) -> None:
    """The run's URL in the MLflow UI and how to open the UI (experiment_id, where known,
    spares a process without MLflow loaded its import to look it up)."""
    from pgservice.tracking.ui import next_steps as lines

    if run_id:
        for line in lines(tracking_uri, run_id, what, experiment_id):
            console.print(line, soft_wrap=True)


def print_report(console, result) -> None:
    console.print(f"report written to {result['dir']}/report.md ({result['json']}, {len(result['files'])} figures)")
    for claim in result["data"].get("claims", []):
        console.print(f"- {claim['words']}")
    for line in claim_verdicts(result["data"].get("readings", {}).get("claims", [])):
        console.print(line, soft_wrap=True)


def claim_verdicts(claims: list[dict]) -> list[str]:
    """A readings study's claims, one line each: under which readings each is supported (Holm)."""
    return [f"- {c['claim']} ({c['a']} vs {c['b']}): "
            + (f"supported under ({'), ('.join(c['supported_under'])})" if c["supported_under"]
               else "not supported under any reading" if c.get("tested", True)
               else "not tested (fewer than 2 values)") for c in claims]
