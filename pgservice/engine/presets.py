"""Per-env presets as data: tune_configs/envs/<env id>.yaml (RL Zoo style).

A preset holds what an env needs beyond SPEC.md's defaults, for every algorithm:

    env: Acrobot-v1
    fixed: {criterion: -100, validation_threshold: -100, hidden: [64]}   # every algorithm
    reinforce:
      selected: {sigma: 0.1, gamma: 0.99, update_every: 10}             # what `train` uses
      space: {sigma: {grid: [...]}, ...}                                # what `tune` searches
    actor-critic:
      fixed: {...}                                                      # this algorithm only
      selected: {...}
      space: {...}

TrainConfig fills every field a user did not give from the preset of its env (fixed, then
the algorithm's fixed and selected). Presets are read from $PGSERVICE_CONFIGS/envs (the
image sets it), then from tune_configs/envs beside the package (a source checkout) — never
from the working directory, so a Ray worker in another directory reads the same file as the
driver. A user's own values go in `--config` / `--space` files or flags.
"""

from __future__ import annotations

import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

from pgservice.errors import ConfigError
from pgservice.safe_yaml import load_yaml, section

CONFIGS_ENV = "PGSERVICE_CONFIGS"
PRESET_KEYS = frozenset({"env", "fixed", "reinforce", "actor-critic"})
ALGO_SECTION_KEYS = frozenset({"fixed", "selected", "space", "search"})


def configs_dirs() -> list[Path]:
    """Where tune_configs live besides ./tune_configs: $PGSERVICE_CONFIGS, then beside the package."""
    places = []
    if os.environ.get(CONFIGS_ENV):
        places.append(Path(os.environ[CONFIGS_ENV]))
    places.append(Path(__file__).resolve().parents[2] / "tune_configs")
    return places


def registered_id(env_id: str) -> str:
    """The Gymnasium id without its module: 'my_pkg.envs:MyEnv-v0' -> 'MyEnv-v0'."""
    return env_id.split(":", 1)[1] if ":" in env_id else env_id


PRESET_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-/]{0,199}")  # a Gymnasium id: [namespace/]name[-vN]


def preset_file(env_id: str) -> Path | None:
    """The preset of an env id, or None (also for anything that is not an id's shape)."""
    name = registered_id(env_id)
    if not PRESET_NAME.fullmatch(name) or ".." in name:
        return None
    for place in configs_dirs():
        path = place / "envs" / (name.replace("/", "-") + ".yaml")
        try:
            if path.is_file():
                return path
        except (OSError, ValueError):
            return None
    return None


@lru_cache(maxsize=64)
def _load(path: str, mtime: float) -> dict[str, Any]:
    data = load_yaml(Path(path), set(PRESET_KEYS))
    out: dict[str, Any] = {"env": data.get("env"), "fixed": dict(section(data, "fixed", path))}
    for algo in ("reinforce", "actor-critic"):
        part = section(data, algo, path)
        unknown = sorted(set(part) - ALGO_SECTION_KEYS)
        if unknown:
            raise ConfigError(f"{path}: {algo}: unknown field {unknown[0]!r}")
        out[algo] = {k: dict(section(part, k, path)) if k != "search" else part[k] for k in part}
    return out


def load_preset(env_id: str) -> dict[str, Any] | None:
    """The preset of env_id, or None where it has none."""
    path = preset_file(env_id)
    if path is None:
        return None
    return _load(str(path), path.stat().st_mtime)


def preset_values(env_id: str, algo: str) -> dict[str, Any]:
    """The config fields a preset sets for an algorithm: fixed, then the algorithm's fixed
    and selected set ({} without a preset)."""
    preset = load_preset(env_id)
    if preset is None:
        return {}
    part = preset.get(algo, {})
    return {**preset["fixed"], **part.get("fixed", {}), **part.get("selected", {})}
