"""Stopping hopeless trials early with Ray Tune's own schedulers (`pgservice tune --scheduler`).

`none` (the default: every trial trains its whole protocol, as before), `asha`
(`ASHAScheduler`), `median` (`MedianStoppingRule`) or `hyperband` (`HyperBandScheduler`),
with random and Optuna search alike. Each judges the trials' intermediate result `progress`
(maximised) against `episodes_trained` (orchestration/progress.py): reported every
`--report-episodes` (100) episodes, so trials are compared at equal training cost.

- ASHA: rungs at grace * rf^k episodes (`--grace-episodes`, default 30% of the budget;
  `--reduction-factor`, default 3) up to the budget; at each rung a trial below the
  (1 - 1/rf) quantile of the trials recorded there so far stops. Its decisions depend on
  the order in which trials reach a rung.
- median: from `--grace-episodes` on, a trial whose best progress is below the median of
  the other trials' mean progress (over the same span) stops, once `--min-samples` others
  have got that far (3). Trials that finished earlier (all repetitions validated) no longer
  count beyond the episode they finished at.
- hyperband: Tune's synchronous HyperBand, time in units of `--grace-episodes`; it pauses
  trials at its milestones (a paused trial continues from its checkpoint, which the trial
  takes at every multiple of the grace period) and its first bracket stops nothing.

This module checks the options; orchestration/mark_scheduler.py builds the scheduler (with
Ray), which sees only the results taken at the episode marks, each once, and keeps its state
in Tune's experiment snapshots.
"""

from __future__ import annotations

import math
from typing import Any

from pgservice.errors import ConfigError

SCHEDULERS = ("none", "asha", "median", "hyperband")
DEFAULTS = {"reduction_factor": 3.0, "min_samples": 3}
REPORT_EPISODES = 100  # the default cadence of intermediate results (at most the grace period)
GRACE_FRACTION = 0.3  # the default grace period: this share of the budget (3000 of 10 000 episodes)
TAKES = {"asha": ("grace_episodes", "reduction_factor"), "median": ("grace_episodes", "min_samples"),
         "hyperband": ("grace_episodes", "reduction_factor")}
FLAGS = {"grace_episodes": "--grace-episodes", "reduction_factor": "--reduction-factor",
         "min_samples": "--min-samples", "report_episodes": "--report-episodes"}


def check_scheduler(name: str) -> None:
    if name not in SCHEDULERS:
        raise ConfigError(f"--scheduler: {name!r} is not one of {', '.join(SCHEDULERS)}")


def scheduler_fields(name: str, budget: int, report_episodes: int | None = None,
                     **given: float | int | None) -> dict[str, Any]:
    """The checked scheduler options (SweepSpec fields); bad input raises ConfigError.

    budget: the largest budget a trial of the sweep can have (the schedulers' max_t)."""
    check_scheduler(name)
    given = {k: v for k, v in given.items() if v is not None}
    if report_episodes is not None and not report_episodes >= 1:
        raise ConfigError(f"--report-episodes: must be at least 1 (got {report_episodes})")
    for key in given:
        if name == "none":
            raise ConfigError(f"{FLAGS[key]}: only with --scheduler {', '.join(SCHEDULERS[1:])}")
        if key not in TAKES[name]:
            takers = [s for s, keys in TAKES.items() if key in keys]
            raise ConfigError(f"{FLAGS[key]}: --scheduler {name} takes no such option ({', '.join(takers)} do)")
    fields: dict[str, Any] = {"scheduler": name, "report_episodes": REPORT_EPISODES, "max_budget": int(budget)}
    if name == "none":
        return fields | ({"report_episodes": int(report_episodes)} if report_episodes is not None else {})
    values = {k: given.get(k, DEFAULTS.get(k)) for k in TAKES[name]}
    grace = values["grace_episodes"] = given.get("grace_episodes", max(1, round(budget * GRACE_FRACTION)))
    if not 1 <= grace < budget:
        raise ConfigError(f"--grace-episodes: must be at least 1 and below the budget ({budget}) (got {grace})")
    report = min(REPORT_EPISODES, grace) if report_episodes is None else int(report_episodes)
    if report > grace:
        raise ConfigError(f"--report-episodes: must be at most --grace-episodes ({grace}), or trials are judged "
                          f"later than the grace period (got {report})")
    fields["report_episodes"] = report
    rf = values.get("reduction_factor")
    if rf is not None and not (math.isfinite(rf) and 1 < rf <= 100):
        raise ConfigError(f"--reduction-factor: must be above 1 and at most 100 (got {rf})")
    if not values.get("min_samples", 1) >= 1:
        raise ConfigError(f"--min-samples: must be at least 1 (got {values['min_samples']})")
    return fields | values


def largest_budget(space, config, overrides: dict[str, Any]) -> int:
    """The largest budget a trial can have: --budget, the top of a searched budget, or the config's."""
    searched = [d for d in space.dimensions if d.name == "budget"]
    if searched and "budget" not in overrides:
        return int(max(searched[0].values))
    return int(config.budget)


def check_resumed(spec, name: str | None, **given: float | int | None) -> None:
    """On --resume the scheduler and its options are the sweep's own: others are bad input."""
    for key, value in {"scheduler": name, **given}.items():
        held = getattr(spec, key)
        if value is not None and value != held:
            raise ConfigError(f"{FLAGS.get(key, '--scheduler')}: the sweep {spec.name!r} runs with "
                              f"{FLAGS.get(key, '--scheduler')} {held}; leave it out to resume the sweep")


def may_stop_between(spec, before: int, now: int) -> bool:
    """Can the sweep's scheduler stop a trial at a mark report of `now` episodes, the previous
    mark having been at `before`? Such a report is committed before Tune sees it
    (orchestration/trial.py): the driver may be killed right after its decision, and the
    trial it stopped is not trained again on --resume, so what the trial trained up to the
    decision must already be in MLflow.

    ASHA judges a trial once a rung, at its first result at or past the rung's milestone
    (grace * rf^k, as Tune's ASHA lays them out); the median rule at every result from the
    grace period on; HyperBand at its milestones, multiples of the grace period, where the
    trial checkpoints (and commits) anyway.
    """
    name = getattr(spec, "scheduler", "none")
    if name == "asha":
        grace, rf = spec.grace_episodes, spec.reduction_factor
        rungs = int(math.log(spec.max_budget / grace) / math.log(rf) + 1)
        return any(before < grace * rf**k <= now for k in range(rungs))
    if name == "median":
        return now >= spec.grace_episodes
    return False
