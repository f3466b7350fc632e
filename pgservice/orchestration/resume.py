"""After `--resume`: the runs of trials the resumed sweep does not know.

A trial that started after the driver's last experiment snapshot, and then the driver was
killed, is unknown to the resumed sweep: the restored searcher suggests the same set again
under a new trial id, which trains it again with the same seeds. The old trial's runs are
then duplicates and are deleted (soft, tag `pgservice.superseded`), so the sweep keeps
exactly its planned trials. An unknown trial whose set was not trained again is kept,
tagged `pgservice.orphaned` (ended KILLED by the driver if it was running): its runs are the
only record of that work, but it is not part of the sweep, and `pgservice report` leaves it out.
"""

from __future__ import annotations

from typing import Any

from pgservice.tracking.schema import Kind, Tag
from pgservice.tracking.sweep_runs import SweepRuns


def comparable_param(value: Any) -> float | str:
    """A param as MLflow (a string) or Tune (a number) holds it, comparable either way."""
    try:
        return round(float(value), 12)
    except (TypeError, ValueError):
        return str(value)


def drop_superseded(runs: SweepRuns, names: list[str], trial_ids: set[str], entries: list[dict[str, Any]]) -> None:
    """Supersede or tag the runs of trials not in trial_ids (Tune's trials of the resumed sweep).

    names: the sweep's searched fields; entries: the sweep's results (orchestration/results.py).
    """
    below = runs.runs()
    trained = [tuple(comparable_param(e["params"].get(n)) for n in names) for e in entries
               if e["status"] in ("TERMINATED", "PRUNED")]
    unknown = {r.trial_id: tuple(comparable_param(r.params.get(n)) for n in names) for r in below
               if r.kind == Kind.TRIAL and r.trial_id not in trial_ids | {None}}
    stale = {t for t, point in unknown.items() if point in trained}  # its set was trained again
    orphaned = set(unknown) - stale
    for run in below:
        if run.trial_id in stale:
            runs.supersede(run.run_id)
        elif run.trial_id in orphaned and Tag.ORPHANED not in run.tags:
            runs.mark_orphaned(run.run_id)
