"""`--confirm N`: the winning set retrained on N fresh seeds, logged beside its search score."""

from __future__ import annotations

from typing import Any

from pgservice.engine.events import FanOutReporter
from pgservice.orchestration.progress import progress
from pgservice.orchestration.results import objective_of
from pgservice.orchestration.space import point_to_config
from pgservice.orchestration.spec import SweepSpec
from pgservice.tracking.reporter import SET, MlflowReporter
from pgservice.tracking.schema import Kind, Metric, Tag
from pgservice.tracking.sweep_runs import SweepRuns
from pgservice.tracking.writer import TrackingWriter


def confirm_winner(spec: SweepSpec, best: dict[str, Any], n: int, console) -> dict[str, Any]:
    """Retrain the winning set on n fresh seeds (after the search's) and log it beside its score."""
    from pgservice.engine.trainer import Trainer  # torch: only when a winner is retrained

    overrides = {**spec.trial_overrides(), "repetitions": n, "seed": spec.seed + spec.repetitions}
    config = point_to_config(spec.space, best["params"], overrides)
    writer = TrackingWriter(spec.tracking_uri, retry_seconds=spec.tracking_retry_seconds)
    mine = {Tag.SWEEP: spec.sweep_run_id}
    tracker = MlflowReporter.start(writer, spec.experiment, config, parent=spec.sweep_run_id,
                                   run_name=f"confirm {config.label()}", tags=mine, run_kind=Kind.CONFIRM,
                                   rep_tags=mine, log_models=spec.log_models)
    trainer = Trainer(config, FanOutReporter([tracker]))
    rows = [r.as_dict() for r in trainer.run()]
    score, solved, mean_val = objective_of(rows, progress(trainer))
    tracker.finish_set(rows, extra_metrics={Metric.OBJECTIVE: score})
    runs = writer.close()
    SweepRuns(spec.tracking_uri, spec.experiment, spec.sweep_run_id).log_metrics({
        Metric.CONFIRM_SOLVED: solved, Metric.CONFIRM_REPETITIONS: n,
        Metric.CONFIRM_MEAN_VALIDATION_RETURN: mean_val, Metric.CONFIRM_OBJECTIVE: score,
        Metric.SEARCH_BEST_OBJECTIVE: best["objective"],
    })
    console.print(f"confirm: the winning set solved {solved}/{n} fresh seeds (mean validation {mean_val:.2f}); "
                  f"in the search it solved {best['solved']}/{spec.repetitions}")
    return {"seeds": config.seeds(), "solved": solved, "mean_validation_return": mean_val, "objective": score,
            "mlflow_run_id": runs.get(SET), "repetitions": rows}
