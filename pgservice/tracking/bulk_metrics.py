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
  (step, timestamp, value), as MLflow's `_update_latest_metrics_if_necessary` decides (here
  one upsert, which a concurrent first write of the same key cannot make fail);
- a run that does not exist, or is deleted, fails the write with MLflow's error codes.

Several runs' points (a merged write, tracking/ops.py's LogMetricsMany) go in one
transaction: a write refused for one run (deleted, a bad name) writes none of them, and the
writer reports it as it reports any write that failed for good.

Used for sqlite and PostgreSQL stores; any other store (a tracking server over HTTP, MySQL,
MSSQL), or PGSERVICE_BULK_METRICS=0, goes through MLflow's `log_batch`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from numbers import Integral, Number, Real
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


def _whole(value: object) -> bool:
    """An integer (Python's or numpy's), or a float with no fractional part."""
    if isinstance(value, bool) or not isinstance(value, Number):
        return False
    return isinstance(value, Integral) or (isinstance(value, Real) and math.isfinite(value)
                                            and float(value).is_integer())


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
        from sqlalchemy import tuple_

        self.insert_new = insert(self.metrics).on_conflict_do_nothing()
        # MLflow's _update_latest_metrics_if_necessary as one statement, safe against a
        # concurrent first write of the same key (no read, then insert).
        upsert = insert(self.latest)
        new, held = upsert.excluded, self.latest.c
        self.upsert_latest = upsert.on_conflict_do_update(
            index_elements=[held.key, held.run_uuid],
            set_={"value": new.value, "timestamp": new.timestamp, "step": new.step, "is_nan": new.is_nan},
            where=tuple_(new.step, new.timestamp, new.value) > tuple_(held.step, held.timestamp, held.value))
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
            # One upsert: a key's row is replaced only by a greater (step, timestamp, value).
            latest = [row for top in best.values() for row in top.values()]
            if latest:
                session.execute(self.upsert_latest, latest)

    def _rows(self, run_id: str, points: Sequence[MetricPoint], rows: list[dict], best: dict[str, dict]) -> None:
        """Add the metrics table's rows of one run to rows, checked as MLflow checks them,
        and per key the row that is the latest by (step, timestamp, value) to best, the first
        of equals."""
        from mlflow.exceptions import MlflowException
        from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE
        from mlflow.utils.validation import MAX_ENTITY_KEY_LENGTH, _validate_length_limit, _validate_metric_name

        for key, value, timestamp, step in points:
            if key not in self.checked_keys:
                _validate_metric_name(key)
                _validate_length_limit("Metric name", MAX_ENTITY_KEY_LENGTH, key)
                self.checked_keys.add(key)
            # MLflow's _validate_metric: a number (not a bool), a nonnegative timestamp, a step
            if isinstance(value, bool) or not isinstance(value, Number):
                raise MlflowException(f"metric {key!r}: value {value!r} is not a number", INVALID_PARAMETER_VALUE)
            # (stricter than MLflow on one point: a timestamp or step must be a whole number)
            if not _whole(timestamp) or timestamp < 0:
                raise MlflowException(f"metric {key!r}: timestamp {timestamp!r} is not a nonnegative integer",
                                      INVALID_PARAMETER_VALUE)
            if not _whole(step):
                raise MlflowException(f"metric {key!r}: step {step!r} is not an integer", INVALID_PARAMETER_VALUE)
            timestamp, step = int(timestamp), int(step)
            is_nan, stored = _sanitize(float(value))
            row = {"key": key, "value": stored, "timestamp": timestamp, "step": step, "is_nan": is_nan,
                   "run_uuid": run_id}
            rows.append(row)
            top = best.get(key)
            if top is None or (step, timestamp, stored) > (top["step"], top["timestamp"], top["value"]):
                best[key] = row
