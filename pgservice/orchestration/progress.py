"""A trial's intermediate result: how far it has trained and how well, comparable across trials.

Reported to Tune every `--report-episodes` episodes (at the first update boundary at or after
each multiple), judged by the sweep's scheduler (orchestration/schedulers.py), shown in the
live table and logged on the trial's MLflow run (metric `progress`, step = episodes trained).

- `episodes_trained`, the time axis: the training episodes of the repetition that has trained
  most, i.e. how far every still-training repetition has got into its budget. Trials are
  judged when they reach the same mark, so at equal training cost per repetition.
- `progress`, the judged quantity (maximised): the mean over the set's repetitions of
  - the training criterion for a repetition that has validated (it trains no more, and the
    protocol counts it as done: it must not drag its set down), and
  - for any other repetition, the mean training return of its last `criterion_window`
    episodes (fewer before it has trained that many), at most the criterion; a repetition
    that failed keeps the value it stopped with.
  So a set scores the criterion when every repetition has validated or trains at the
  criterion, and a set whose policies stay random scores the return of a random policy.
"""

from __future__ import annotations

import math
from typing import Any

from pgservice.engine.lifecycle import State

# The keys of an intermediate result that the schedulers read (orchestration/mark_scheduler.py).
PROGRESS = "progress"  # the judged quantity, in every report
TIME_ATTR = "episodes_trained"  # the time axis of asha and median
GRACE_UNITS = "grace_units"  # hyperband's: episodes trained / grace episodes
AT_MARK = "at_mark"  # a report at an episode mark (or the final one): the scheduler judges it

# A set none of whose repetitions has a finite last-100 mean (numerical failures only).
NO_PROGRESS = -1e5


def episodes_trained(trainer) -> int:
    """The training episodes of the repetition that has trained most."""
    return max((life.episodes for life in trainer.lifecycles), default=0)


def repetition_progress(life, criterion: float) -> float:
    if life.state is State.SOLVED:
        return float(criterion)
    return min(life.recent_mean, float(criterion))


def progress(trainer) -> float:
    """The mean over repetitions described above."""
    criterion = trainer.config.criterion
    values = [v for v in (repetition_progress(life, criterion) for life in trainer.lifecycles) if math.isfinite(v)]
    return float(sum(values) / len(values)) if values else NO_PROGRESS


def standing_rows(trainer) -> list[dict[str, Any]]:
    """Every repetition as it stands: a finished one's result, an unfinished one's lifecycle
    (status `training`, `retraining` or `validating`). With "index"."""
    rows = []
    for i, life in enumerate(trainer.lifecycles):
        if i in trainer.results:
            rows.append(trainer.results[i].as_dict() | {"index": i})
            continue
        rows.append({"index": i, "seed": trainer.seeds[i], "status": life.state.value, "reason": None,
                     "train_episodes": life.episodes, "validations": list(life.validations),
                     "criterion_episodes": life.criterion_episodes, "wall_seconds": trainer.elapsed})
    return rows
