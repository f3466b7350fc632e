"""One attempt of a trial (a hyperparameter set, all its repetitions in one Trainer).

`TrialAttempt` (run by orchestration/trainable.py's `run_trial`) builds the set's
TrainConfig from the sampled point, opens (or, restored from a
checkpoint, adopts) its MLflow runs, runs the engine's Trainer step by step, reports its
intermediate result (orchestration/progress.py) to Tune every `report_episodes` episodes
(handing its MLflow writes to the writer process, which writes them while the trainer goes
on), and every `checkpoint_seconds` commits its MLflow writes (waits for what is left),
reports and checkpoints (weights, optimisers, sigma, random state, lifecycles, the MLflow
run ids). A new trial does not wait for its runs to be created: their ids reach its
reports once the writer has made them, and its first checkpoint at the latest. Runs are written from
inside the trial to the configured tracking URI: sweep run (created by the driver) -> trial
run -> one run per repetition, exactly as `pgservice train` logs them.

When Tune stops the trial (its scheduler, the sweep ending, a pause), SystemExit(0) is
raised in the trial at its next step or report (orchestration/trial_process.py): what the
trial logged up to there is written (nothing logged is lost; a restored attempt skips what
MLflow holds) and its open runs end KILLED. The driver marks a pruned trial's runs
afterwards (orchestration/sweep.py).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from pgservice.engine.config import describe_values
from pgservice.engine.events import FanOutReporter
from pgservice.orchestration.checkpoints import checkpoint_directory
from pgservice.orchestration.fault_injection import FaultInjector
from pgservice.orchestration.progress import AT_MARK, GRACE_UNITS, PROGRESS, episodes_trained, progress, standing_rows
from pgservice.orchestration.results import objective_of
from pgservice.orchestration.schedulers import may_stop_between
from pgservice.orchestration.spec import SweepSpec
from pgservice.orchestration.trial_process import STOP_SECONDS, raise_if_stopped, shared_writer
from pgservice.strict_json import plain
from pgservice.tracking.reporter import SET, MlflowReporter, now_ms
from pgservice.tracking.schema import Kind, Metric, Tag

if TYPE_CHECKING:  # the trainer (and torch) is imported where a trial opens, not by the driver
    from pgservice.engine.trainer import Trainer

class EpisodeCounter:
    """A Reporter that counts the training episodes, for Tune's intermediate results."""

    def __init__(self, episodes: int = 0) -> None:
        self.episodes = episodes

    def on_update(self, event) -> None:
        self.episodes += sum(len(r) for r in event.returns)

    def on_validation(self, event) -> None:
        pass

    def on_finish(self, event) -> None:
        pass


class TrialAttempt:
    """One attempt of a trial: opens (or adopts) its MLflow runs, trains, reports, checkpoints."""

    def __init__(self, sweep: SweepSpec, point: dict[str, Any], trial_id: str, node_id: str,
                 state: dict[str, Any] | None) -> None:
        self.sweep, self.trial_id, self.node_id, self.state = sweep, trial_id, node_id, state
        self.config = sweep.config_for(point)
        self.point = point
        self.variant = point.get("variant") if sweep.is_ablation else None
        self.writer = shared_writer(sweep.tracking_uri, sweep.tracking_retry_seconds)
        self.outage_base = self.writer.outage_seconds  # before this attempt's first write
        self.episodes = EpisodeCounter(state.get("episodes", 0) if state else 0)
        self.tracker: MlflowReporter | None = None
        self.trainer: Trainer | None = None
        self.runs: dict[str, str] = dict(state["runs"]) if state else {}
        self.restores = 0 if state is None else state.get("restores", 0) + 1
        # Seconds this trial's writes waited for the tracking server, over all its attempts.
        self.outage_prior = float(state.get("outage_seconds", 0.0)) if state else 0.0
        self.logged_outage = 0.0
        self.setup_seconds = 0.0
        self.finished = False  # the final report committed: the runs are ended
        self.runs_asked: int | None = None  # a new trial's ask() for its run ids, until answered
        self.objective_update = -1  # the update the objective was last logged at
        # Where the trial's time outside the trainer goes (Tune's results only; benchmarks/profile_e2e.py).
        self.waits = {"commit_seconds": 0.0, "tune_report_seconds": 0.0, "checkpoint_seconds": 0.0}

    def outage(self) -> float:
        return self.outage_prior + self.writer.outage_seconds - self.outage_base

    def open(self) -> None:
        from pgservice.engine.trainer import Trainer

        sweep, state = self.sweep, self.state
        if state is None:
            # A trial restarting without a checkpoint replaces any runs an earlier attempt left.
            mine = {Tag.SWEEP: sweep.sweep_run_id, Tag.TRIAL_ID: self.trial_id}
            self.tracker = MlflowReporter.start(
                self.writer, sweep.experiment, self.config, parent=sweep.sweep_run_id,
                run_name=self.variant or f"{describe_values({k: plain(v) for k, v in self.point.items()})} "
                                         f"[{self.trial_id.split('_')[-1]}]",
                tags={**mine, Tag.NODE_ID: self.node_id, **({Tag.VARIANT: self.variant} if self.variant else {})},
                log_models=sweep.log_models, deferred=True, run_kind=Kind.TRIAL, rep_tags=mine, replace=mine,
            )
            # The runs are created while the trainer starts (a fresh writer is still starting
            # up); their ids are read at a report once the writer has got there (_known_runs).
            self.tracker.send()
            self.runs_asked = self.writer.ask()
            self.trainer = Trainer(self.config, FanOutReporter([self.tracker, self.episodes]))
            self.tracker.warm_up(self.trainer.architectures())
        else:
            trainer = self.trainer = Trainer(self.config, None)
            trainer.load_state_dict(state["trainer"])
            tracker = self.tracker = MlflowReporter.adopt(self.writer, self.config, self.runs, set(trainer.results),
                                                          log_models=sweep.log_models, deferred=True)
            tracker.load_state_dict(state.get("reporter"))
            tracker.resume(update=trainer.updates,
                           episodes={i: life.episodes for i, life in enumerate(trainer.lifecycles)})
            trainer.reporter = FanOutReporter([tracker, self.episodes])
            tracker.set_tags(SET, {Tag.RESTORED: str(self.restores)})
            tracker.warm_up(trainer.architectures())
        self.tracker.set_tags(SET, {Tag.NODE_ID: self.node_id})

    def train(self) -> None:
        """Step the trainer; report at each episode mark, checkpoint every checkpoint_seconds
        (and, for HyperBand, which pauses trials at multiples of the grace period, there)."""
        faults = FaultInjector(self.sweep.fault, first_attempt=self.state is None)
        every, grace = self.sweep.report_episodes, self._pause_period()
        reported = episodes_trained(self.trainer)  # at the last mark report
        mark = (reported // every + 1) * every
        pause_mark = (reported // grace + 1) * grace if grace else None
        last = time.monotonic()
        while self.trainer.step():
            raise_if_stopped(self.trial_id)
            faults.after_step(self.trainer, self.writer)
            trained = episodes_trained(self.trainer)
            at_mark = trained >= mark
            due = time.monotonic() - last >= self.sweep.checkpoint_seconds
            if pause_mark is not None and trained >= pause_mark:
                due, pause_mark = True, (trained // grace + 1) * grace
            if at_mark or due:
                durable = at_mark and may_stop_between(self.sweep, reported, trained)
                self.report(final=False, at_mark=at_mark, checkpoint=due, faults=faults, durable=durable)
            if at_mark:
                mark, reported = (trained // every + 1) * every, trained
            if due:
                last = time.monotonic()
        self.report(final=True)

    def _standing(self, runs: dict[str, str]) -> str:
        return json.dumps([r | {"mlflow_run_id": runs.get(f"rep{r['index']}")} for r in standing_rows(self.trainer)])

    def _known_runs(self, wait: bool = False) -> dict[str, str]:
        """The run ids, once the writer has answered open()'s ask (a restored trial has them)."""
        if self.runs_asked is not None:
            answer = self.writer.answered(self.runs_asked, wait=wait)
            if answer is not None:
                self.runs.update(answer)
                self.runs_asked = None
        return self.runs

    def _pause_period(self) -> int | None:
        return self.sweep.grace_episodes if self.sweep.scheduler == "hyperband" else None

    def _log_outage(self, stamp: int) -> None:
        outage = self.outage()
        if outage > self.logged_outage:
            self.logged_outage = outage
            self.tracker.log_metrics(SET, [(Metric.TRACKING_OUTAGE_SECONDS, outage, stamp, self.trainer.updates)])

    def report(self, final: bool, at_mark: bool = True, checkpoint: bool = True, faults=None,
               durable: bool = False) -> None:
        """Report the intermediate (or final) result to Tune; with a checkpoint, first commit
        MLflow's writes, then report with a checkpoint of the same moment. durable (a report
        the scheduler may stop the trial at): committed first, without a checkpoint."""
        from ray import tune

        trainer, tracker = self.trainer, self.tracker
        # A scheduler may stop the trial at this report: the driver then needs the run ids
        # from it (to mark the runs pruned), so with one they are waited for.
        runs = self._known_runs(wait=self.sweep.scheduler != "none")
        rows = [r.as_dict() for r in trainer.ordered_results()]
        value = progress(trainer)
        score, solved, mean_val = objective_of(rows, value)
        trained = episodes_trained(trainer)
        metrics = {
            "objective": score,
            "solved": solved,
            "mean_validation_return": mean_val,
            "finished_repetitions": len(rows),
            "episodes": self.episodes.episodes,
            "mlflow_run_id": runs.get(SET),  # None until the writer has created the runs
            "pgservice_node_id": self.node_id,
            "complete": final,
            "trainer_seconds": trainer.elapsed,
            "setup_seconds": self.setup_seconds,
            "episodes_trained": trained,
            "budget": self.config.budget,
            PROGRESS: value,
            AT_MARK: at_mark or final,
            "repetitions_json": self._standing(runs),
            **self.waits,
        }
        if self.sweep.grace_episodes:
            metrics[GRACE_UNITS] = trained / self.sweep.grace_episodes
        if final:
            # The objective itself is logged below, at step = updates, as at every checkpoint.
            tracker.finish_set(rows, extra_metrics={Metric.WALL_SECONDS: trainer.elapsed},
                               tags={Tag.TRIAL_ID: self.trial_id})
        stamp = now_ms()
        if at_mark or final:
            tracker.log_metrics(SET, [(Metric.PROGRESS, value, stamp, trained)])
        if not (checkpoint or final):
            if durable:
                # The scheduler may stop the trial here; a driver killed right after its
                # decision does not give the trial back: MLflow holds the trial up to this mark first.
                self._commit(metrics, score, stamp)
            else:
                # Written while the trainer goes on: a checkpoint's (and the trial's final) commit
                # then waits only for what came since, and a stopped trial has little left to write.
                tracker.send()
            with self._timed("tune_report_seconds"):
                tune.report(metrics)
            raise_if_stopped(self.trial_id)  # stopped while it reported (Tune's session then ended)
            return
        self._log_outage(stamp)
        self._commit(metrics, score, stamp)  # MLflow now holds what this checkpoint holds
        if faults is not None:
            faults.after_commit(trainer, tracker.committed_chunks)
        runs = self.runs
        self.finished = final
        if final and self.outage() > self.logged_outage:
            self._log_outage(stamp)  # the final commit itself waited
            tracker.commit()
        metrics["tracking_outage_seconds"] = self.outage()
        state = {"trainer": trainer.state_dict(), "runs": runs, "episodes": self.episodes.episodes,
                 "restores": self.restores, "outage_seconds": self.outage(), "reporter": tracker.state_dict()}
        metrics.update(self.waits)
        with self._timed("checkpoint_seconds"), checkpoint_directory(state) as d:
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(str(d)))
        raise_if_stopped(self.trial_id)

    def _commit(self, metrics: dict[str, Any], score: float, stamp: int) -> None:
        """Log the objective as it stands, wait until MLflow holds everything logged, and put
        the (now known) run ids into the result for Tune."""
        self.tracker.log_metrics(SET, [(Metric.OBJECTIVE, score, stamp, self.trainer.updates)])
        self.objective_update = self.trainer.updates
        with self._timed("commit_seconds"):
            self.runs.update(self.tracker.commit())
        self.runs_asked = None
        metrics["mlflow_run_id"], metrics["repetitions_json"] = self.runs[SET], self._standing(self.runs)

    @contextmanager
    def _timed(self, key: str) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            self.waits[key] += time.perf_counter() - started

    def stop(self) -> None:
        """Tune stopped the trial: write what it logged (with the objective as it stands), end
        its open runs KILLED. A finished trial's runs are ended already."""
        if self.finished:
            return
        try:
            if self.tracker is not None and self.trainer is not None:
                if self.trainer.updates != self.objective_update:
                    rows = [r.as_dict() for r in self.trainer.ordered_results()]
                    score = objective_of(rows, progress(self.trainer))[0]
                    self.tracker.log_metrics(SET, [(Metric.OBJECTIVE, score, now_ms(), self.trainer.updates)])
                self.tracker.close_curves()
                self.tracker.commit(timeout=STOP_SECONDS / 2)
        except Exception:  # noqa: BLE001 - ending the runs matters more
            pass
        finally:
            self.end_runs("KILLED")

    def end_runs(self, status: str) -> None:
        """End the attempt's open runs with status (tried once if the writer has failed)."""
        try:
            if self.tracker is not None:
                self.tracker.abandon(status)
            else:
                MlflowReporter.end_runs(self.writer, self.runs, status)
        except Exception:  # noqa: BLE001 - the trial's own error is the one to surface
            pass
