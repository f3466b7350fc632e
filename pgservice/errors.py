"""The error every layer raises for bad input, and the helpers that keep its message on one line.

The ground floor: it imports nothing of pgservice, so the engine, tracking, orchestration and
the cli all raise and print the same ConfigError without importing one another.
"""

from __future__ import annotations

import reprlib
from typing import Any


class ConfigError(ValueError):
    """A config that cannot be used; the message is one line naming the problem."""


def one_line(err: BaseException, limit: int = 300) -> str:
    """An exception's text on one line (whitespace collapsed, cut at limit), or its type."""
    return " ".join(str(err).split())[:limit] or type(err).__name__


_SHORT = reprlib.Repr()
_SHORT.maxstring = _SHORT.maxother = 80
_SHORT.maxlist = _SHORT.maxtuple = _SHORT.maxset = _SHORT.maxdict = 6
_SHORT.maxlevel = 2
_SHORT.maxlong = 40


def short_repr(value: Any) -> str:
    """A value for a one-line message: nested or long values cut (an input may be huge)."""
    return _SHORT.repr(value)
