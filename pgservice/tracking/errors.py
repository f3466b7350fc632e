"""Which tracking failures heal by themselves (a server down, restarting or busy) and which never do.

The retry loop (tracking/retry.py) waits out the first kind and records the second; an op's own
clean-up (EndRun's search for a duplicate run, tracking/ops.py) asks the same question. Both
read the answer here, in a module that imports nothing of pgservice: the ops need not import
the retry loop that applies them (which imports the ops).
"""

from __future__ import annotations

# MLflow error codes of a server that is down, restarting or overloaded (a connection error
# arrives as INTERNAL_ERROR from MLflow's HTTP client); anything else is permanent.
TRANSIENT_CODES = frozenset({"INTERNAL_ERROR", "TEMPORARILY_UNAVAILABLE", "REQUEST_LIMIT_EXCEEDED",
                             "DEADLINE_EXCEEDED", "ABORTED", "RESOURCE_EXHAUSTED"})


def transient(err: BaseException) -> bool:
    """Would the same write succeed later (server down or busy), as opposed to never?"""
    from mlflow.exceptions import MlflowException

    if isinstance(err, MlflowException):
        return err.error_code in TRANSIENT_CODES
    import requests
    import sqlalchemy.exc

    # Not every OSError: a local PermissionError or a missing directory will not heal.
    return isinstance(err, (ConnectionError, TimeoutError, requests.ConnectionError, requests.Timeout,
                            sqlalchemy.exc.OperationalError))
