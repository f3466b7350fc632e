"""The ablation of report §3: the four variants with the selected sets, as Tune trials.

`tune_configs/ablation.yaml` names the variants and their fixed sets; each variant is one
trial of a grid over the names, so the ablation is tracked and resumable like any sweep.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pgservice.engine.config import TrainConfig, build_config
from pgservice.engine.resources import check_resources
from pgservice.errors import ConfigError, short_repr
from pgservice.safe_yaml import load_yaml, section

PLAN_FILE_KEYS = frozenset({"repetitions", "fixed", "variants"})
VARIANT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


@dataclass
class AblationPlan:
    repetitions: int
    fixed: dict[str, Any]
    variants: dict[str, dict[str, Any]]
    source: str  # the file it was read from: messages name it, a study records it

    def config(self, variant: str, overrides: dict[str, Any] | None = None) -> TrainConfig:
        if variant not in self.variants:
            raise ConfigError(f"{self.source}: no variant {variant!r}")
        return build_config({**self.fixed, **self.variants[variant], **(overrides or {})},
                            source=f"{self.source}: {variant}")


def load_ablation(path: Path) -> AblationPlan:
    data = load_yaml(path, PLAN_FILE_KEYS)
    src = str(path)
    variants = data.get("variants")
    if not isinstance(variants, dict) or not variants:
        raise ConfigError(f"{src}: 'variants' is empty: name at least one variant")
    fixed = section(data, "fixed", src)
    reps = data.get("repetitions", 20)
    if not isinstance(reps, int) or isinstance(reps, bool) or reps < 1:
        raise ConfigError(f"{src}: repetitions must be a positive integer (got {reps!r})")
    plan = AblationPlan(reps, dict(fixed), {}, src)
    for name, values in variants.items():
        if not VARIANT_NAME.fullmatch(name):
            raise ConfigError(f"{src}: variants.{short_repr(name)}: a variant name is letters, digits, '.', '_' "
                              "and '-' (it names trials and runs)")
        if not isinstance(values, dict):
            raise ConfigError(f"{src}: variants.{name} must be a mapping of config fields")
        plan.variants[str(name)] = dict(values)
        plan.config(str(name))  # validates
    return plan


def check_plan_resources(plan: AblationPlan, overrides: dict[str, Any], at_once: int | None = 1) -> None:
    """Before an ablation starts: every variant's env exists with the right spaces and its
    trainer (`at_once` side by side, the most a local Ray runs together) fits this machine
    (check_resources; at_once None: the trials run on a cluster, only the envs are checked)."""
    from pgservice.engine.envs import check_env

    for variant in plan.variants:
        cfg = plan.config(variant, overrides)
        info = check_env(cfg)
        if at_once is None:
            continue
        check_resources(cfg, info, source=f"{plan.source}: {variant}",
                        at_once=min(at_once, len(plan.variants)))
