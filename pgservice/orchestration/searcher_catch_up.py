"""A restored sweep's search algorithm told of the trials its snapshot missed ending.

Tune keeps a sweep's state in several files (the trials' statuses in `experiment_state-*`,
the search algorithm's in its own file) and saves them into a staging directory while the
previous upload of that directory may still be copying it (ray/tune/execution/
experiment_state.py: `save_fn()` runs before the wait for the last sync). A driver killed
then leaves a snapshot whose files are of different moments: a trial TERMINATED in the
experiment state can still be live in the searcher's. Restored so, a searcher with a
concurrency limit (random search's `max_concurrent`, Optuna's `ConcurrencyLimiter`) counts
that trial as running forever, gives no new trial, and `tune --resume` waits without end
(seen: the killed-driver test hung 600 s in CI).

`SearcherCatchUp` is a Tune callback holding the sweep's search algorithm (both are in the
Tuner's pickle, so a restored sweep's callback holds the restored searcher). At the first
step of a run, before Tune asks the searcher for a trial, it tells the searcher that every
trial already ended did end, with its last result — what Tune would have told it. Both
searchers ignore a trial they do not hold as live, so an agreeing snapshot is unchanged.
Public API only: `Callback.on_step_begin`, `SearchAlgorithm.on_trial_complete`.
"""

from __future__ import annotations

from typing import Any

from ray.tune import Callback

ENDED = {"TERMINATED": False, "ERROR": True}  # a trial status -> on_trial_complete's `error`


class SearcherCatchUp(Callback):
    def __init__(self, search_alg: Any) -> None:
        self.search_alg = search_alg
        self.done = False

    def on_step_begin(self, iteration, trials, **info) -> None:
        if self.done:
            return
        self.done = True
        from ray.tune.utils import flatten_dict

        for trial in trials:
            if trial.status in ENDED:
                self.search_alg.on_trial_complete(trial.trial_id, result=flatten_dict(trial.last_result or {}),
                                                  error=ENDED[trial.status])

    def __getstate__(self) -> dict:
        # Pickled with the Tuner before the sweep starts, and in each snapshot's callback
        # states: a restored run catches up once again.
        return {**self.__dict__, "done": False}
