"""A trial's stop between Tune's thread and the trial's own (orchestration/trial_process.py)."""

from __future__ import annotations

import threading
import time

import pytest

from pgservice.orchestration.trial_process import raise_if_stopped, request_stop, running


def test_a_stop_reaches_the_trial_at_its_next_step_and_waits_until_it_is_done():
    steps, wrote = [], []
    started = threading.Event()

    def trial():
        with running("t1"):
            started.set()
            try:
                for step in range(10_000):
                    raise_if_stopped("t1")
                    steps.append(step)
                    time.sleep(0.001)
            except SystemExit as err:
                assert err.code == 0
                time.sleep(0.3)  # what a stopped trial writes before it ends its runs
                wrote.append(True)

    thread = threading.Thread(target=trial)
    thread.start()
    started.wait(5)
    done = request_stop("t1")
    assert done is not None and done.wait(10)
    assert wrote == [True] and len(steps) < 10_000  # done only once the trial had written
    thread.join(5)
    raise_if_stopped("t1")  # the trial has left: nothing is pending for its id


def test_a_trial_not_running_here_is_not_waited_for():
    assert request_stop("not-here") is None
    raise_if_stopped("not-here")


def test_a_trial_run_again_in_the_same_process_starts_unstopped():
    with running("t2"):
        request_stop("t2")
        with pytest.raises(SystemExit):
            raise_if_stopped("t2")
    with running("t2"):
        raise_if_stopped("t2")
