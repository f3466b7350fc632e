"""Plain Python values for outputs: numpy scalars to numbers, and strict JSON (NaN and inf become
null, where json.dumps would write NaN)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def plain(value: Any) -> Any:
    """A numpy scalar (from a sampler, a metric) as the Python number it holds; others unchanged."""
    return value.item() if isinstance(value, np.generic) else value


def json_safe(obj: Any) -> Any:
    obj = plain(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
