"""Applying tracking ops through outages: transient failures retried in order, within one window.

A write that fails for a transient reason (tracking/errors.py: connection refused or reset,
timeout, HTTP 429/5xx, a locked sqlite database) is retried with backoff, in order, for up to
`retry_seconds` (default 300, PGSERVICE_TRACKING_RETRY_SECONDS); the ops behind it wait, so
an MLflow server that restarts within the window loses nothing. The window is one per
outage: it starts at the first failure and ends at the next success, whichever op that is,
so a server that flaps cannot stretch a commit without bound. A write that fails for good
(a permanent error, or the window passed) is recorded in `errors`; after it nothing more is
written (later writes would leave gaps) except `EndRun`, tried once, quietly.
"""

from __future__ import annotations

import logging
import os
import sys
import time
import traceback

from pgservice.errors import one_line
from pgservice.tracking.errors import transient
from pgservice.tracking.ops import EndRun, NameRun, Op
from pgservice.tracking.run_store import RunStore

RETRY_SECONDS = 300.0


def default_retry_seconds() -> float:
    value = os.environ.get("PGSERVICE_TRACKING_RETRY_SECONDS")
    return float(value) if value else RETRY_SECONDS


class RetryingApplier:
    """Applies ops to a RunStore, retrying transient failures within one outage window."""

    def __init__(self, store: RunStore, retry_seconds: float = RETRY_SECONDS, parent_pid: int | None = None) -> None:
        self.store = store
        self.retry_seconds = retry_seconds
        self.parent_pid = parent_pid
        self.errors: list[str] = []
        self.outage_seconds = 0.0  # time writes spent failing before they went through
        self.outage_since: float | None = None
        self.log = logging.getLogger("pgservice.tracking")

    def apply(self, op: Op) -> None:
        """Make one write, retrying transient failures for up to retry_seconds."""
        if self.errors:
            if type(op) is NameRun:  # no request: naming a run so that EndRun can reach it
                op.apply(self.store)
            if isinstance(op, EndRun):  # still try to mark runs ended, once, quietly
                try:
                    op.apply(self.store)
                except Exception:  # noqa: BLE001
                    pass
            return
        delay = 0.25
        self.store.retrying = False
        while True:
            if self.parent_pid is not None and os.getppid() != self.parent_pid:
                # The trainer died: a retried attempt may already write these runs from a
                # checkpoint; writing more from here could duplicate what it replays.
                os._exit(0)
            try:
                op.apply(self.store)
            except Exception as err:  # noqa: BLE001 - classified below, reported through errors
                self.log.debug(traceback.format_exc())
                if not self._wait_or_give_up(op, err, delay):
                    return
                delay = min(delay * 2, 5.0)
                self.store.retrying = True
                continue
            if self.outage_since is not None:
                waited = time.monotonic() - self.outage_since
                self.outage_since = None
                self.outage_seconds += waited
                print(f"pgservice tracking: {self.store.uri} took writes again after {waited:.1f} s", file=sys.stderr,
                      flush=True)
            return

    def _wait_or_give_up(self, op: Op, err: Exception, delay: float) -> bool:
        """After a failed attempt: sleep and return True to try again, or record the error."""
        now = time.monotonic()
        if not transient(err):
            self.errors.append(f"tracking: {op.label} failed: {type(err).__name__}: {one_line(err)}")
            return False
        if self.outage_since is None:
            self.outage_since = now
            print(f"pgservice tracking: {self.store.uri} failed ({one_line(err)[:120]}); retrying for up to "
                  f"{self.retry_seconds:.0f} s, later writes wait in order", file=sys.stderr, flush=True)
        if now - self.outage_since >= self.retry_seconds:
            self.errors.append(
                f"tracking: {op.label} failed: the tracking server at {self.store.uri} did not take writes for "
                f"{self.retry_seconds:.0f} s ({type(err).__name__}: {one_line(err)})")
            return False
        time.sleep(min(delay, max(0.0, self.outage_since + self.retry_seconds - now)))
        return True
