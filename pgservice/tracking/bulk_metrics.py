"""Metric points into an MLflow SQL store (sqlite, PostgreSQL) in one statement a batch.

MLflow's `SqlAlchemyStore.log_batch` builds one ORM object per metric point and flushes it
through SQLAlchemy's unit of work, and updates the run's latest metrics the same way: about
200 us per point on this project's machines (benchmarks/profile_e2e.py), and every training
episode's return is a point, so a sweep's writer processes spent about half as much CPU as
its trainers. This module writes the very same rows, into MLflow's own tables (their
definitions imported from MLflow), through the store's own engine and session (its sqlite
pragmas, its pool), as one `INSERT ... ON CONFLICT DO NOTHING` and one latest-metrics upsert a
batch: what MLflow's log_batch would leave in the database, row for row
(tests/integration/test_bulk_metrics.py compares the two on the same store):
- a point equal to one the run holds (key, timestamp, step, value, NaN flag) is dropped,
  as MLflow drops it (a retried write re-sends its points with their original timestamps);
- NaN is stored as 0 with its flag, +-inf as +-max float, as MLflow stores them;
- a run's latest value of a key is replaced only by a point with a greater
  (step, timestamp, value), as MLflow's `_update_latest_metrics_if_necessary` decides;
- a run that does not exist, or is deleted, fails the write with MLflow's error codes.

Used for sqlite and PostgreSQL stores; any other store (a tracking server over HTTP, MySQL,
MSSQL), or PGSERVICE_BULK_METRICS=0, goes through MLflow's `log_batch`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from numbers import Number
from typing import Any

from pgservice.tracking.ops import MetricPoint

BULK_ENV = "PGSERVICE_BULK_METRICS"
_MAX_FLOAT = 1.7976931348623157e308
_DIALECTS = ("sqlite", "postgresql")


def _sanitize(value: float) -> tuple[bool, float]:
    """(is NaN, the value stored): MLflow's `sanitize_metric_value`."""
    if math.isnan(value):
        return True, 0.0
    if math.isinf(value):
        return False, _MAX_FLOAT if value > 0 else -_MAX_FLOAT
    return False, value


class BulkMetrics:
    """Writes metric points of one run in one transaction; see the module's docstring."""

    def __init__(self, store: Any) -> None:
        from mlflow.store.tracking.dbmodels.models import SqlLatestMetric, SqlMetric, SqlRun

        self.store = store
        self.metrics = SqlMetric.__table__
        self.latest = SqlLatestMetric.__table__
        self.runs = SqlRun.__table__
        if store.db_type == "sqlite":
            from sqlalchemy.dialects.sqlite import insert
        else:
            from sqlalchemy.dialects.postgresql import insert
        self.insert_new = insert(self.metrics).on_conflict_do_nothing()
        self.insert_latest = insert(self.latest)
        self.checked_keys: set[str] = set()

    @classmethod
    def for_client(cls, client: Any) -> BulkMetrics | None:
        """The bulk writer for this MlflowClient's store, or None where MLflow's own
        log_batch is to be used (not a SQL store of a supported dialect, or turned off)."""
        if os.environ.get(BULK_ENV, "1").strip().lower() in ("0", "false", "no", "off"):
            return None
        try:
            from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

            store = client._tracking_client.store
        except (ImportError, AttributeError):
            return None
        if not isinstance(store, SqlAlchemyStore) or getattr(store, "db_type", None) not in _DIALECTS:
            return None
        return cls(store)

    def log(self, run_id: str, points: Sequence[MetricPoint]) -> None:
        self.log_many([(run_id, points)])

    def log_many(self, parts: Sequence[tuple[str, Sequence[MetricPoint]]]) -> None:
        """Points of one or more runs ((run id, points), in order), in one transaction."""
        rows: list[dict] = []
        best: dict[str, dict[str, dict]] = {}  # run id -> key -> its latest row in this batch
        for run_id, points in parts:
            self._rows(run_id, points, rows, best.setdefault(run_id, {}))
        if not rows:
            return
        from mlflow.entities import LifecycleStage
        from mlflow.exceptions import MlflowException
        from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE, RESOURCE_DOES_NOT_EXIST
        from sqlalchemy import select

        runs, latest = self.runs.c, self.latest.c
        with self.store.ManagedSessionMaker(read_only=False) as session:
            stages = dict(session.execute(
                select(runs.run_uuid, runs.lifecycle_stage).where(runs.run_uuid.in_(sorted(best)))).all())
            for run_id in best:
                if run_id not in stages:
                    raise MlflowException(f"Run with id={run_id} not found", RESOURCE_DOES_NOT_EXIST)
                if stages[run_id] != LifecycleStage.ACTIVE:
                    raise MlflowException(f"The run {run_id} must be in the 'active' state. "
                                          f"Current state is {stages[run_id]}.", INVALID_PARAMETER_VALUE)
            session.execute(self.insert_new, rows)
            for run_id, top in sorted(best.items()):
                if not top:
                    continue
                held = {
                    key: (step, ts, value)
                    for key, step, ts, value in session.execute(
                        select(latest.key, latest.step, latest.timestamp, latest.value)
                        .where(latest.run_uuid == run_id, latest.key.in_(sorted(top)))
                        .order_by(latest.key)
                        .with_for_update())  # PostgreSQL locks the rows, as MLflow does; sqlite ignores it
                }
                new = [row for key, row in top.items() if key not in held]
                if new:
                    session.execute(self.insert_latest, new)
                for key, row in top.items():
                    if key in held and (row["step"], row["timestamp"], row["value"]) > held[key]:
                        session.execute(
                            self.latest.update()
                            .where(latest.run_uuid == run_id, latest.key == key)
                            .values(value=row["value"], timestamp=row["timestamp"], step=row["step"],
                                    is_nan=row["is_nan"]))

    def _rows(self, run_id: str, points: Sequence[MetricPoint], rows: list[dict], best: dict[str, dict]) -> None:
        """Add the metrics table's rows of one run to rows, checked as MLflow checks them,
        and per key the row that is the latest by (step, timestamp, value) to best, the first
        of equals."""
        from mlflow.exceptions import MlflowException
        from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE
        from mlflow.utils.validation import _validate_metric_name

        for key, value, timestamp, step in points:
            if key not in self.checked_keys:
                _validate_metric_name(key)
                self.checked_keys.add(key)
            # MLflow's _validate_metric: a number (not a bool), a nonnegative timestamp, a step
            if isinstance(value, bool) or not isinstance(value, Number):
                raise MlflowException(f"metric {key!r}: value {value!r} is not a number", INVALID_PARAMETER_VALUE)
            if not isinstance(timestamp, Number) or timestamp < 0:
                raise MlflowException(f"metric {key!r}: timestamp {timestamp!r} is not a nonnegative integer",
                                      INVALID_PARAMETER_VALUE)
            if not isinstance(step, Number):
                raise MlflowException(f"metric {key!r}: step {step!r} is not an integer", INVALID_PARAMETER_VALUE)
            timestamp, step = int(timestamp), int(step)
            is_nan, stored = _sanitize(float(value))
            row = {"key": key, "value": stored, "timestamp": timestamp, "step": step, "is_nan": is_nan,
                   "run_uuid": run_id}
            rows.append(row)
            top = best.get(key)
            if top is None or (step, timestamp, stored) > (top["step"], top["timestamp"], top["value"]):
                best[key] = row
