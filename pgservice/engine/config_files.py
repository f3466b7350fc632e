"""Which TrainConfig fields a YAML file gives training (`--config`): a flat mapping of fields,
a tune_configs search-space file or an env preset, each read by its own rule.

Beside engine/config.py, which holds the fields and their checks: this module knows the
files' layouts (engine/presets.py's, orchestration/space.py's), not what the fields mean.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pgservice.engine.presets import PRESET_KEYS
from pgservice.safe_yaml import load_yaml, section

# The top-level fields of a tune_configs search-space file (orchestration/space.py reads `space`).
SPACE_FILE_KEYS = frozenset({"algo", "fixed", "selected", "space", "search"})


def train_values_from_file(path: Path, algo: str | None = None) -> dict[str, Any]:
    """TrainConfig fields from a YAML file: a flat mapping of fields, a tune_configs file, or
    an env preset (tune_configs/envs/<env>.yaml).

    In a tune_configs file (it has `fixed`, `selected` or `space`), training uses `algo`,
    then `fixed`, then `selected` (the report's chosen set); `space` is for sweeps. In a
    preset, its `env` and `fixed`, then the section of `algo` (the --algo flag, else
    reinforce): its `fixed` and `selected`.
    """
    data = load_yaml(path)
    if "env" in data and PRESET_KEYS.issuperset(data) and PRESET_KEYS.intersection(data) - {"env", "fixed"}:
        algo = algo or "reinforce"
        part = section(data, algo, path)
        return {"algo": algo, "env": data["env"], **section(data, "fixed", path), **section(part, "fixed", path),
                **section(part, "selected", path)}
    if not SPACE_FILE_KEYS.intersection(data) - {"algo"}:
        return data
    load_yaml(path, SPACE_FILE_KEYS)  # a tune_configs file: only its own top-level fields
    values: dict[str, Any] = {}
    if "algo" in data:
        values["algo"] = data["algo"]
    for name in ("fixed", "selected"):
        values.update(section(data, name, path))
    return values
