"""The Tune trainable: `run_trial` in Tune's function trainable, whose stop waits for the trial.

Tune stops a trial by calling its trainable's `cleanup()` (public: `Trainable.stop` calls
it; `FunctionTrainable.cleanup` makes the next `tune.report` raise SystemExit(0) in the
trial's thread and waits 0 s for it). A worker process Tune does not reuse is ended right
after, and its tracking writer with it: what the trial had not committed yet would be lost.
So the class here also asks the trial to stop at its next step (trial_process) and, after
Tune's own cleanup, waits up to STOP_SECONDS until the trial has written what it logged and
ended its runs KILLED. Tune names the trials after the trainable: "run_trial", as before.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from pgservice.orchestration.checkpoints import CHECKPOINT_FILE, load_trial_state
from pgservice.orchestration.spec import SweepSpec
from pgservice.orchestration.trial import TrialAttempt
from pgservice.orchestration.trial_process import STOP_SECONDS, request_stop, running

NAME = "run_trial"  # Tune's trainable name: the trials' directories, the experiment state


def make_trainable(sweep: SweepSpec):
    """The trainable Tune runs for a sweep: one CPU a trial, the spec put in the object store."""
    from ray import tune
    from ray.tune.trainable import wrap_function

    class PatientTrial(wrap_function(tune.with_parameters(run_trial, sweep=sweep), name=NAME)):
        def cleanup(self) -> None:
            done = request_stop(self.trial_id)
            try:
                super().cleanup()
            finally:
                if done is not None:
                    done.wait(STOP_SECONDS)

    return tune.with_resources(PatientTrial, {"cpu": 1})


def run_trial(point: dict[str, Any], sweep: SweepSpec) -> None:
    """One hyperparameter set, all repetitions in one Trainer."""
    entered = time.perf_counter()
    import ray
    from ray import tune

    checkpoint = tune.get_checkpoint()
    state = None
    if checkpoint is not None:  # on the sweep's local (or shared) storage path: read in place
        state = load_trial_state(Path(checkpoint.path) / CHECKPOINT_FILE)
    trial_id = tune.get_context().get_trial_id()
    with running(trial_id):
        trial = TrialAttempt(sweep, point, trial_id, ray.get_runtime_context().get_node_id(), state)
        try:
            trial.open()
            trial.setup_seconds = time.perf_counter() - entered
            trial.train()
        except BaseException as err:
            # Mark the trial's runs FAILED (KILLED when Tune stops the trial); a retry from the
            # checkpoint, or a paused trial resumed, adopts them again.
            stopped = isinstance(err, (StopIteration, KeyboardInterrupt)) or (
                isinstance(err, SystemExit) and err.code in (0, None))
            if stopped:
                trial.stop()
            else:
                trial.end_runs("FAILED")
            raise
        finally:
            if trial.trainer is not None:
                trial.trainer.pool.close()
