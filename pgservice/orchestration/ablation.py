"""The ablation of report §3: the four variants with the selected sets, as Tune trials.

`tune_configs/ablation.yaml` names the variants and their fixed sets; each variant is one
trial of a grid over the names, so the ablation is tracked and resumable like any sweep.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pgservice.engine.config import ConfigError, TrainConfig, build_config, load_yaml

PLAN_FILE_KEYS = frozenset({"repetitions", "fixed", "variants"})


@dataclass
class AblationPlan:
    repetitions: int
    fixed: dict[str, Any]
    variants: dict[str, dict[str, Any]]
    source: str

    def config(self, variant: str, overrides: dict[str, Any] | None = None) -> TrainConfig:
        if variant not in self.variants:
            raise ConfigError(f"{self.source}: no variant {variant!r}")
        return build_config({**self.fixed, **self.variants[variant], **(overrides or {})}, source=f"{self.source}: {variant}")


def load_ablation(path: Path) -> AblationPlan:
    data = load_yaml(path, PLAN_FILE_KEYS)
    src = str(path)
    variants = data.get("variants")
    if not isinstance(variants, dict) or not variants:
        raise ConfigError(f"{src}: 'variants' is empty: name at least one variant")
    fixed = data.get("fixed") or {}
    if not isinstance(fixed, dict):
        raise ConfigError(f"{src}: 'fixed' must be a mapping")
    reps = data.get("repetitions", 20)
    if not isinstance(reps, int) or reps < 1:
        raise ConfigError(f"{src}: repetitions must be a positive integer (got {reps!r})")
    plan = AblationPlan(reps, dict(fixed), {}, src)
    for name, values in variants.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{src}: variants.{name} must be a mapping of config fields")
        plan.variants[str(name)] = dict(values)
        plan.config(str(name))  # validates
    return plan
