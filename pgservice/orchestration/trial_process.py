"""What a Ray worker process holds for the trials it runs: one tracking writer per URI, and
each running trial's stop.

Tune stops a trial (its scheduler, the sweep ending, a pause) through its trainable's public
`cleanup()` (orchestration/trainable.py), called in the worker's main thread while the
trial trains in a thread of its own. `request_stop` marks the trial stopping; the trial's
thread sees it at its next step or report (`raise_if_stopped`), writes what it logged, ends
its runs and marks itself done (`running`); cleanup waits for that, up to STOP_SECONDS, so
that a worker Tune ends right after does not take the trial's last writes with it.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from pgservice.tracking.writer import TrackingWriter

# How long a stopped trial may take to write what it holds and end its runs.
STOP_SECONDS = 120.0

_WRITERS: dict[str, TrackingWriter] = {}
_LOCK = threading.Lock()
_RUNNING: dict[str, threading.Event] = {}  # trial id -> set once its thread has left run_trial
_STOPPING: set[str] = set()  # trials Tune has asked to stop


def shared_writer(tracking_uri: str, retry_seconds: float) -> TrackingWriter:
    """One tracking writer per worker process and URI, reused by the trials it runs.

    A writer that failed (a write it could not make) is replaced: the retried trial starts
    from its checkpoint with a fresh one.
    """
    writer = _WRITERS.get(tracking_uri)
    if writer is not None and not writer.usable:
        writer.kill()
        writer = None
    if writer is None:
        writer = _WRITERS[tracking_uri] = TrackingWriter(tracking_uri, retry_seconds=retry_seconds)
    return writer


@contextmanager
def running(trial_id: str) -> Iterator[None]:
    """Around a trial's run in its thread: marks it running, and done on the way out."""
    done = threading.Event()
    with _LOCK:
        _RUNNING[trial_id] = done
        _STOPPING.discard(trial_id)  # a trial Tune resumes in this process runs again
    try:
        yield
    finally:
        done.set()
        with _LOCK:
            if _RUNNING.get(trial_id) is done:
                del _RUNNING[trial_id]
            _STOPPING.discard(trial_id)


def request_stop(trial_id: str) -> threading.Event | None:
    """Tune stops the trial: it stops at its next step or report. Returns the event its
    thread sets when it is done, or None when it is not running in this process."""
    with _LOCK:
        done = _RUNNING.get(trial_id)
        if done is not None:
            _STOPPING.add(trial_id)
        return done


def raise_if_stopped(trial_id: str) -> None:
    """In the trial's thread: SystemExit(0), as Tune's own stop raises in `tune.report`."""
    if trial_id in _STOPPING:
        raise SystemExit(0)
