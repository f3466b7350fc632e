"""A sweep's Tune scheduler: what it is shown, and where its state is kept.

`make_scheduler` builds the scheduler that a sweep's options name (orchestration/schedulers.py
checks them, without loading Ray). `MarkScheduler` wraps Tune's scheduler and passes
everything through, except that it shows the scheduler each trial's results at the episode
marks only, each once: a trial's time-based checkpoint reports fall between marks (they would
be judged at an odd episode count), and a trial restored from a checkpoint reports again the
marks it had passed (the median stopping rule would count them twice). `SchedulerState` puts
the scheduler's state into each of Tune's experiment snapshots, beside the trials' own, and
brings it back when `--resume` restores the experiment, so the resumed sweep goes on with the
decisions made.
"""

from __future__ import annotations

import io
import math
import pickle

from ray import cloudpickle
from ray.tune import Callback
from ray.tune.experiment import Trial
from ray.tune.schedulers import ASHAScheduler, HyperBandScheduler, MedianStoppingRule, TrialScheduler

from pgservice.orchestration.progress import AT_MARK, GRACE_UNITS, PROGRESS, TIME_ATTR

_ACTIVE: list[MarkScheduler] = []  # the MarkScheduler Tune runs in this driver (set when Tune configures it)


class _Gone:
    """A trial the scheduler's saved state names that the restored experiment does not hold."""

    def __init__(self, trial_id: str) -> None:
        self.trial_id, self.status = trial_id, "TERMINATED"


class MarkScheduler(TrialScheduler):
    """Tune's scheduler, shown each trial's mark results once; everything else passed through."""

    @property
    def supports_buffered_results(self) -> bool:
        """Never: Tune would hand several results at once (TUNE_RESULT_BUFFER_LENGTH), and the
        marks are judged one by one (Tune then forces the buffer to one result)."""
        return False

    def __init__(self, inner, time_attr: str) -> None:
        super().__init__()
        self.inner, self.time_attr = inner, time_attr
        self.seen: dict[str, float] = {}  # trial id -> time of the last result shown to inner
        self.errored: set[str] = set()  # trials inner was told had errored (a --resume may retry them)

    @property
    def metric(self):
        return self.inner.metric

    def set_search_properties(self, metric, mode, **spec) -> bool:
        _ACTIVE[:] = [self]
        return self.inner.set_search_properties(metric, mode, **spec)

    def on_trial_add(self, tune_controller, trial) -> None:
        self.inner.on_trial_add(tune_controller, trial)

    def on_trial_error(self, tune_controller, trial) -> None:
        self.errored.add(trial.trial_id)
        self.inner.on_trial_error(tune_controller, trial)

    def on_trial_result(self, tune_controller, trial, result: dict) -> str:
        when = result.get(self.time_attr)
        if not result.get(AT_MARK) or when is None or when <= self.seen.get(trial.trial_id, -math.inf):
            return self.CONTINUE
        self.seen[trial.trial_id] = when
        return self.inner.on_trial_result(tune_controller, trial, self._judged(result))

    def on_trial_complete(self, tune_controller, trial, result: dict) -> None:
        self.inner.on_trial_complete(tune_controller, trial, self._judged(result or {}))

    def _judged(self, result: dict) -> dict:
        """What the scheduler reads of a result: its time and metric (the median rule keeps
        every result it is shown, and its state goes into each experiment snapshot)."""
        return {k: result[k] for k in (self.time_attr, self.inner.metric) if k in result}

    def on_trial_remove(self, tune_controller, trial) -> None:
        self.inner.on_trial_remove(tune_controller, trial)

    def choose_trial_to_run(self, tune_controller):
        return self.inner.choose_trial_to_run(tune_controller)

    def debug_string(self) -> str:
        return self.inner.debug_string()

    # -- state, for Tune's experiment snapshots --------------------------------------------
    def dump(self) -> bytes:
        """Everything the scheduler knows; the trials it holds are saved by id."""
        class ById(cloudpickle.CloudPickler):
            def persistent_id(self, obj):
                return ("trial", obj.trial_id) if isinstance(obj, Trial) else None

        buf = io.BytesIO()
        ById(buf).dump(dict(self.__dict__))
        return buf.getvalue()

    def load(self, data: bytes, trials) -> None:
        """Back to a dumped state, with the restored experiment's trials in place of the saved ones."""
        by_id = {t.trial_id: t for t in trials}

        class ById(pickle.Unpickler):
            def persistent_load(self, pid):
                return by_id.get(pid[1]) or _Gone(pid[1])

        self.__dict__.update(ById(io.BytesIO(data)).load())
        for t in trials:  # an errored trial --resume retries is new to the scheduler again
            if t.trial_id in self.errored and t.status == "PENDING":
                self.errored.discard(t.trial_id)
                self.inner.on_trial_add(None, t)


def make_scheduler(spec):
    """The Tune scheduler of a sweep (SweepSpec), a MarkScheduler, or None for --scheduler none."""
    name = getattr(spec, "scheduler", "none")
    if name == "none":
        return None
    common = {"metric": PROGRESS, "mode": "max"}
    if name == "asha":
        inner = ASHAScheduler(time_attr=TIME_ATTR, max_t=spec.max_budget, grace_period=spec.grace_episodes,
                              reduction_factor=spec.reduction_factor, brackets=1, **common)
        return MarkScheduler(inner, TIME_ATTR)
    if name == "median":
        inner = MedianStoppingRule(time_attr=TIME_ATTR, grace_period=spec.grace_episodes,
                                   min_samples_required=spec.min_samples, hard_stop=True, **common)
        return MarkScheduler(inner, TIME_ATTR)
    max_t = math.ceil(spec.max_budget / spec.grace_episodes)  # trials end by themselves before HyperBand's max_t
    inner = HyperBandScheduler(time_attr=GRACE_UNITS, max_t=max_t, reduction_factor=spec.reduction_factor, **common)
    return MarkScheduler(inner, GRACE_UNITS)


class SchedulerState(Callback):
    """Puts the scheduler's state into each of Tune's experiment snapshots (with the trials'
    own states, so the two agree) and brings it back when the experiment is restored."""

    def __init__(self) -> None:
        self.pending: bytes | None = None
        self.saved_by: str | None = None  # the Ray version that saved the pending state

    def get_state(self) -> dict | None:
        import ray

        return {"scheduler": _ACTIVE[0].dump(), "ray": ray.__version__} if _ACTIVE else None

    def set_state(self, state: dict) -> None:
        self.pending, self.saved_by = state.get("scheduler"), state.get("ray")

    def on_step_begin(self, iteration, trials, **info) -> None:
        # After Tune re-added the restored trials, before any of them runs or reports.
        if self.pending is not None and _ACTIVE:
            try:
                _ACTIVE[0].load(self.pending, trials)
            except Exception as err:  # the pickle holds Tune's own scheduler, as the Ray that saved it had it
                import ray

                saved = getattr(self, "saved_by", None) or "(version not recorded)"
                raise RuntimeError(f"--resume: the sweep's scheduler state, saved by Ray {saved}, does not load "
                                   f"into Ray {ray.__version__} ({type(err).__name__}: {err})") from None
            self.pending = None
