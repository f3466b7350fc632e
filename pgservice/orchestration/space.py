"""Search spaces as data: the `space:` section of a tune_configs YAML file.

Each entry names a TrainConfig field and one distribution:

    sigma: {grid: [0.03, 0.0449, 0.0671]}     # a categorical over these values
    gamma: {uniform: [0.99, 1.0]}             # continuous, uniform
    sigma: {loguniform: [0.03, 0.15]}         # continuous, log-uniform
    depth: {randint: [50, 151]}               # integers in [low, high)

This module knows nothing of Ray; search.py turns a SearchSpace into Ray Tune's samplers,
and `point_to_config` is the one function that turns a sampled point into a TrainConfig,
used both when searching and when replaying a trial (--confirm).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pgservice.engine.config import ALGOS, SPACE_FILE_KEYS, ConfigError, TrainConfig, build_config, load_yaml
from pgservice.strict_json import plain

DISTRIBUTIONS = ("grid", "uniform", "loguniform", "randint")


@dataclass(frozen=True)
class Dimension:
    name: str
    distribution: str  # one of DISTRIBUTIONS
    values: tuple  # grid: the values; others: (low, high)


@dataclass
class SearchSpace:
    algo: str
    fixed: dict[str, Any]
    dimensions: list[Dimension]
    selected: dict[str, Any] = field(default_factory=dict)
    source: str = "space"

    def describe(self) -> dict[str, Any]:
        return {d.name: {d.distribution: list(d.values)} for d in self.dimensions}


def load_space(path: Path, algo: str | None = None) -> SearchSpace:
    """Read and validate a tune_configs file; every problem is one ConfigError line."""
    data = load_yaml(path, SPACE_FILE_KEYS)
    src = str(path)
    file_algo = data.get("algo")
    if algo is not None and file_algo is not None and file_algo != algo:
        raise ConfigError(f"{src}: algo is {file_algo!r} but --algo is {algo!r}")
    algo = algo or file_algo
    if algo not in ALGOS:
        raise ConfigError(f"{src}: algo must be {' or '.join(ALGOS)} (got {algo!r})")
    fixed = data.get("fixed") or {}
    selected = data.get("selected") or {}
    raw = data.get("space")
    for name, part in (("fixed", fixed), ("selected", selected)):
        if not isinstance(part, dict):
            raise ConfigError(f"{src}: '{name}' must be a mapping")
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(f"{src}: 'space' is empty: name at least one field to search")
    fields = set(TrainConfig.model_fields)
    dims = []
    for name, spec in raw.items():
        where = f"{src}: space.{name}"
        if name not in fields:
            raise ConfigError(f"{where}: unknown field")
        if name in ("algo", "seed", "repetitions"):
            raise ConfigError(f"{where}: cannot be searched")
        if not isinstance(spec, dict) or len(spec) != 1:
            raise ConfigError(f"{where}: expected one of {{{', '.join(k + ': ...' for k in DISTRIBUTIONS)}}}")
        distribution, values = next(iter(spec.items()))
        if distribution not in DISTRIBUTIONS:
            raise ConfigError(f"{where}: unknown distribution {distribution!r} (use {', '.join(DISTRIBUTIONS)})")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: {distribution} needs a non-empty list")
        if distribution != "grid":
            if len(values) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                raise ConfigError(f"{where}: {distribution} needs [low, high]")
            if not values[0] < values[1]:
                raise ConfigError(f"{where}: low must be below high (got {values})")
            if distribution == "loguniform" and values[0] <= 0:
                raise ConfigError(f"{where}: loguniform needs low > 0")
            probe = [values[0], values[1] - (1 if distribution == "randint" else 0)]
        else:
            probe = values
        for v in probe:  # every value must make a valid config
            build_config({"algo": algo, **fixed, **selected, name: v}, source=where)
        dims.append(Dimension(name, distribution, tuple(values)))
    build_config({"algo": algo, **fixed}, source=f"{src}: fixed")
    _probe_grid_points(src, algo, {**fixed, **selected}, [d for d in dims if d.distribution == "grid"])
    return SearchSpace(algo=algo, fixed=dict(fixed), dimensions=dims, selected=dict(selected), source=src)


GRID_POINTS_PROBED = 4096  # grids up to this many points are checked point by point


def _probe_grid_points(src: str, algo: str, base: dict[str, Any], grids: list[Dimension]) -> None:
    """Checks across fields (actor-critic needs bootstrap or baseline, retrain_min <=
    retrain_max) can fail for a combination of values each of which is fine alone: try every
    point of the grids (the report's are 75 and 225 points), or, past GRID_POINTS_PROBED,
    every combination of the boolean grids."""
    if math.prod(len(d.values) for d in grids) > GRID_POINTS_PROBED:
        grids = [d for d in grids if all(isinstance(v, bool) for v in d.values)]
    for combo in itertools.product(*(d.values for d in grids)):
        point = dict(zip((d.name for d in grids), combo))
        build_config({"algo": algo, **base, **point}, source=f"{src}: space point {point}")


def point_to_config(space: SearchSpace, point: dict[str, Any], overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The TrainConfig of one sampled point: algo, then fixed, then the point, then overrides."""
    values = {"algo": space.algo, **space.fixed, **{k: plain(v) for k, v in point.items()}, **(overrides or {})}
    return build_config(values, source="trial")

