"""What pgservice relies on of Ray beyond its public API (orchestration/ray_internals.py)
still applies to the installed Ray: this fails the day one of them stops applying."""

from __future__ import annotations

import logging

import pytest

from pgservice.orchestration import ray_internals
from pgservice.orchestration.ray_internals import RESTORE_FAILED, TUNE_CONTROLLER, RestoreFailed


def test_every_use_applies_to_the_installed_ray():
    assert ray_internals.RAY_VERSION_TESTED, f"Ray {ray_internals.RAY_VERSION} is outside {ray_internals.RAY_TESTED}"
    for use in (ray_internals.restore_guard_use(),):
        assert use.applied, use


def test_the_restore_guard_raises_on_tunes_record_only():
    logger = logging.getLogger(TUNE_CONTROLLER)
    with ray_internals.restore_guard() as use:
        assert use.applied
        logger.info("Restarting experiment.")  # anything else passes
        try:
            raise ValueError("experiment_state is cut short")
        except ValueError:
            with pytest.raises(RestoreFailed, match="experiment_state is cut short"):
                logger.exception(RESTORE_FAILED)
    logger.error(RESTORE_FAILED)  # outside the guard: Tune's own behaviour


def test_a_ray_outside_the_tested_range_gets_no_internals(monkeypatch, caplog):
    monkeypatch.setattr(ray_internals, "RAY_VERSION_TESTED", False)
    with caplog.at_level(logging.WARNING, logger="pgservice.ray_internals"):
        with ray_internals.restore_guard() as use:
            assert not use.applied and "tested on Ray 2.61 up to 2.62" in use.why
            logging.getLogger(TUNE_CONTROLLER).error(RESTORE_FAILED)  # not raised: not applied
    assert "the failed-restore guard not applied" in caplog.text
