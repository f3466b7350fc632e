"""The one place pgservice relies on Ray and Tune beyond their public API.

Each use here is one without a public equivalent, kept for a reason the README's
Architecture section states, and checked before it is relied on: `RAY_TESTED` is the range
of Ray versions it was read and tested against (checked at import), and each use reports
whether it applies (`Use`), which its caller logs; tests/unit/test_ray_internals.py fails
as soon as one stops applying to the installed Ray. A use that does not apply is not made:
pgservice then runs as with Ray's own behaviour, and says so once.

- `restore_guard`: Tune's TuneController, asked to resume a sweep it cannot restore, logs
  "Failed to restore the run state." and starts the experiment over (every set trained
  again, the old trials' runs beside the new ones). Its only public switch,
  FailureConfig(fail_fast=True), also ends the whole sweep at a trial's first error. A
  logging filter on Tune's record of it raises instead, inside Tune's handler.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import logging
from collections.abc import Iterator
from contextlib import contextmanager

from pgservice.errors import one_line
from pgservice.internals import Use, minor_version

log = logging.getLogger("pgservice.ray_internals")

RAY_TESTED = ((2, 61), (2, 62))  # [from, to): the Ray versions these uses were read and tested against


RAY_VERSION = importlib.metadata.version("ray")  # read without importing Ray (commands check input first)
RAY_VERSION_TESTED = RAY_TESTED[0] <= minor_version("ray") < RAY_TESTED[1]


def _report(use: Use) -> Use:
    return use.report(log, f"Ray {RAY_VERSION}", "Ray's own behaviour instead")


def _check(name: str, condition) -> Use:
    if not RAY_VERSION_TESTED:
        low, high = (".".join(map(str, v)) for v in RAY_TESTED)
        return Use(name, False, f"tested on Ray {low} up to {high}")
    try:
        return Use(name, True) if condition() else Use(name, False, "Ray's code is not as read")
    except Exception as err:  # noqa: BLE001 - an import or a read that fails: not applied
        return Use(name, False, one_line(err, 120))


# -- Tune's failed restore -----------------------------------------------------------------
RESTORE_FAILED = "Failed to restore the run state."  # TuneController's words, logged where it gives up
TUNE_CONTROLLER = "ray.tune.execution.tune_controller"  # its module, and its logger's name


class RestoreFailed(Exception):
    """Tune could not restore a sweep it was asked to resume (the cause is chained)."""


def restore_guard_use() -> Use:
    def logged_there() -> bool:
        source = inspect.getsource(importlib.import_module(TUNE_CONTROLLER))
        return f'logger.exception("{RESTORE_FAILED}")' in source and "logging.getLogger(__name__)" in source

    return _check("the failed-restore guard", logged_there)


class _RaiseOnFailedRestore(logging.Filter):
    """Tune's record of a failed restore raises, inside Tune's own handler, so Tune stops
    instead of starting the experiment over."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage() == RESTORE_FAILED:
            cause = record.exc_info[1] if record.exc_info else None
            raise RestoreFailed(one_line(cause, 200) if cause else "no reason given") from cause
        return True


@contextmanager
def restore_guard() -> Iterator[Use]:
    """Around Tuner.fit(): a restore Tune fails (only a resume restores) raises RestoreFailed."""
    use = _report(restore_guard_use())
    if not use.applied:
        yield use
        return
    logger = logging.getLogger(TUNE_CONTROLLER)
    guard = _RaiseOnFailedRestore()
    logger.addFilter(guard)
    try:
        yield use
    finally:
        logger.removeFilter(guard)
