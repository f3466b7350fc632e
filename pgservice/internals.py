"""What the fenced modules of libraries' internals share (orchestration/ray_internals.py,
tracking/torch_internals.py): a package's installed version, and one use's result."""

from __future__ import annotations

import importlib.metadata
import logging
from typing import NamedTuple


def minor_version(package: str) -> tuple[int, int]:
    """The installed package's (major, minor), read without importing it; (0, 0) if unreadable."""
    parts = importlib.metadata.version(package).split("+")[0].split(".")
    try:
        return int(parts[0]), int(parts[1])
    except (IndexError, ValueError):
        return (0, 0)


class Use(NamedTuple):
    """Whether one use of a library's internals applies to the installed version, and why not."""

    name: str
    applied: bool
    why: str = ""

    def report(self, log: logging.Logger, where: str, instead: str) -> Use:
        """Log it: debug when applied, a warning naming what happens instead when not."""
        if self.applied:
            log.debug("internals: %s applied (%s)", self.name, where)
        else:
            log.warning("pgservice: %s not applied on %s (%s); %s", self.name, where, self.why, instead)
        return self
