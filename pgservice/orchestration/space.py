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
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pgservice.engine.config import ALGOS, TrainConfig, build_config
from pgservice.engine.config_files import SPACE_FILE_KEYS
from pgservice.engine.presets import PRESET_KEYS
from pgservice.engine.resources import check_resources, memory_estimate
from pgservice.errors import ConfigError
from pgservice.safe_yaml import load_yaml, section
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
    source: str = "space"  # the file it was read from: messages name it, a study records it

    def describe(self) -> dict[str, Any]:
        return {d.name: {d.distribution: list(d.values)} for d in self.dimensions}

    def first_point(self) -> dict[str, Any]:
        """Each dimension at its first value (a grid's first, a range's low end): the point a
        new sweep's checks build a config of."""
        return {d.name: d.values[0] for d in self.dimensions}


def load_space(path: Path, algo: str | None = None) -> SearchSpace:
    """Read and validate a tune_configs file; every problem is one ConfigError line."""
    data = load_yaml(path)
    src = str(path)
    if PRESET_KEYS.issuperset(data) and "env" in data:
        data = preset_section(data, algo, src)
    else:
        load_yaml(path, SPACE_FILE_KEYS)  # only a space file's own top-level fields
    file_algo = data.get("algo")
    if algo is not None and file_algo is not None and file_algo != algo:
        raise ConfigError(f"{src}: algo is {file_algo!r} but --algo is {algo!r}")
    algo = algo or file_algo
    if algo not in ALGOS:
        raise ConfigError(f"{src}: algo must be {' or '.join(ALGOS)} (got {algo!r})")
    fixed = section(data, "fixed", src)
    selected = section(data, "selected", src)
    raw = data.get("space")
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
            if distribution != "randint" and not _is_float_field(name):
                raise ConfigError(f"{where}: {distribution} samples fractions, and {name} is not a float field "
                                  "(use randint or grid)")
            if distribution == "randint" and not all(isinstance(v, int) and abs(v) < 2**63 for v in values):
                raise ConfigError(f"{where}: randint needs integer bounds within 64 bits (got {values})")
            probe = [values[0], values[1] - (1 if distribution == "randint" else 0)]
        else:
            probe = values
        for v in probe:  # every value must make a valid config
            build_config({"algo": algo, **fixed, **selected, name: v}, source=where)
        dims.append(Dimension(name, distribution, tuple(values)))
    build_config({"algo": algo, **fixed}, source=f"{src}: fixed")
    _probe_grid_points(src, algo, {**fixed, **selected}, [d for d in dims if d.distribution == "grid"])
    return SearchSpace(algo=algo, fixed=dict(fixed), dimensions=dims, selected=dict(selected), source=src)


def preset_section(data: dict[str, Any], algo: str | None, src: str) -> dict[str, Any]:
    """An env preset (engine/presets.py) as the space file of one algorithm: its env and
    fixed fields, then the algorithm's own fixed, selected and space."""
    if algo is None:
        raise ConfigError(f"{src}: an env preset holds a section per algorithm: pass --algo")
    if algo not in ALGOS:
        raise ConfigError(f"{src}: algo must be {' or '.join(ALGOS)} (got {algo!r})")
    part = section(data, algo, src)
    if not part.get("space"):
        raise ConfigError(f"{src}: no '{algo}' search space in this preset: pass --space FILE")
    fixed = {"env": data["env"], **section(data, "fixed", src), **section(part, "fixed", src)}
    return {"algo": algo, "fixed": fixed, "selected": section(part, "selected", src), "space": part["space"],
            **({"search": part["search"]} if "search" in part else {})}


def _is_float_field(name: str) -> bool:
    annotation = TrainConfig.model_fields[name].annotation
    return annotation is float or float in typing.get_args(annotation)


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


def largest_config(space: SearchSpace, overrides: dict[str, Any], source: str = "trial") -> TrainConfig:
    """The space's point that needs the most memory (memory_estimate grows with every size
    field): each dimension at the probe value of the largest estimate, taken together. The
    point is validated field by field only (a combination need not be a valid config)."""
    base = {"algo": space.algo, **space.fixed, **space.selected}
    cfg = build_config({**base, **overrides}, source=source)
    worst: dict[str, Any] = {}
    for d in space.dimensions:
        if d.distribution == "grid":
            probes = list(d.values)
        else:
            probes = [d.values[0], d.values[1] - (d.distribution == "randint")]
        configs = [build_config({**base, d.name: plain(v), **overrides}, source=f"{source}: {d.name}") for v in probes]
        pick = max(configs, key=lambda c: sum(memory_estimate(c, 4, 2, 500).values()))
        worst[d.name] = getattr(pick, d.name)
    return cfg.model_copy(update={k: v for k, v in worst.items() if k not in overrides})


def check_space_resources(space: SearchSpace, overrides: dict[str, Any], at_once: int | None = 1,
                          confirm: int = 0) -> None:
    """Before a sweep starts: every env the space names exists with the right spaces, and its
    largest trial (`at_once` side by side) and, with --confirm N, the winner retrained on N
    fresh seeds fit this machine (check_resources; at_once None: trials run elsewhere, on a
    cluster, and only the envs and seeds are checked); the confirm seeds must be valid."""
    from pgservice.engine.envs import check_env

    cfg = largest_config(space, overrides)
    envs = next((list(d.values) for d in space.dimensions if d.name == "env"), [cfg.env])
    confirm_cfg = None
    if confirm:
        fresh = overrides.get("seed", 0) + overrides.get("repetitions", 1)  # the seeds after the search's
        again = {**overrides, "repetitions": confirm, "seed": fresh}
        confirm_cfg = largest_config(space, again, source="--confirm")
    for env_id in envs:
        info = check_env(cfg.model_copy(update={"env": env_id}))
        if at_once is None:
            continue
        check_resources(cfg.model_copy(update={"env": env_id}), info, source="trial", at_once=at_once)
        if confirm_cfg is not None:
            check_resources(confirm_cfg.model_copy(update={"env": env_id}), info, source="--confirm")
