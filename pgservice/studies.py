"""Issue 14's study designs, as data: which reading of the report reproduces its ablation.

Designs over an ablation plan (tune_configs/ablation.yaml's four variants; anything with
`variants`, `fixed`, `repetitions` and `config(name)`), each run as one ablation study (one
Tune trial per cell, pipeline.py) whose plan is written out beside Tune's state:

- the **learning-rate study** (`--study lr`): every actor-critic variant x LR_CRITIC x
  LR_ACTOR, and REINFORCE x LR_ACTOR (26 cells with the defaults), cells named
  `<variant>.lra<lr_actor>[.lrc<lr_critic>]`;
- the **readings** (`--study readings`): the four variants under each of READINGS, fixed
  before any claim was looked at, cells named `<reading>.<variant>`;
- `--study fidelity` runs the lr study, picks the rates by RATE_RULE, confirms them on
  fresh seeds, runs the readings with (b) at those rates, and re-runs the default
  actor-critic sweep at them (pipeline.py drives the stages).

Cell names carry the design: `pgservice report` reads it back from them (design_of).
"""

from __future__ import annotations

import math
import re
from typing import Any

from pgservice.engine.config import REPORT_ENV, VARIANTS
from pgservice.errors import ConfigError

LR_ACTOR = (1e-3, 3e-3)
LR_CRITIC = (1e-3, 3e-3, 1e-2, 3e-2)
SPEC_RATES = {"lr_actor": 1e-3, "lr_critic": 1e-3}  # SPEC.md's defaults (the authors' code comments)

# The readings, fixed up front (issue 14). Each is what is set on top of the plan's variants:
# `all` for every variant, `critic` for the actor-critic ones, `reinforce` for REINFORCE;
# the string "study" stands for the rates RATE_RULE picked.
READINGS: dict[str, dict[str, Any]] = {
    "a": {"words": "SPEC.md's defaults (Adam 1e-3 for both networks)", "all": dict(SPEC_RATES)},
    "b": {"words": "(a) with the learning-rate study's rates", "all": dict(SPEC_RATES), "rates": "study"},
    "c": {"words": "the authors' reading: log-probability of the noisy (clipped, renormalised) distribution, "
                   "no bootstrap at the time limit, REINFORCE sigma 0.6571 as printed, validation with the "
                   "exploration noise at the sigma training ended with",
          "all": {**SPEC_RATES, "log_prob": "noisy", "truncation": "cut", "validation_policy": "explore"},
          "reinforce": {"sigma": 0.6571}},
    "greedy": {"words": "(b) validated with greedy actions (the most probable action)",
               "all": {**SPEC_RATES, "validation_policy": "greedy"}, "rates": "study"},
}
# The three of the issue: the family of Holm's correction. "greedy" answers the mean-validation
# question; its p-values are shown uncorrected, outside the family.
FIXED_READINGS = ("a", "b", "c")

RATE_RULE = ("the actor-critic rates (lr_actor, lr_critic) are those of the ac-full cell with the smallest mean "
             "episodes to the criterion among the ac-full cells that validate every repetition; REINFORCE's "
             "lr_actor by the same rule over its cells; where no cell validates every repetition, the most "
             "validated, then the fewest episodes; ties go to the smaller rates")


def _rate(x: float) -> str:
    return f"{x:g}"


def lr_cell_name(variant: str, lr_actor: float, lr_critic: float | None) -> str:
    return f"{variant}.lra{_rate(lr_actor)}" + ("" if lr_critic is None else f".lrc{_rate(lr_critic)}")


def _is_reinforce(values: dict[str, Any]) -> bool:
    return values.get("algo", "reinforce") == "reinforce"


def lr_study_plan(base: Any, lr_actor=LR_ACTOR, lr_critic=LR_CRITIC) -> dict[str, Any]:
    """The lr study's plan data: each of base's variants at every rate it has."""
    variants: dict[str, dict[str, Any]] = {}
    for name, values in base.variants.items():
        for a in lr_actor:
            if _is_reinforce({**base.fixed, **values}):
                variants[lr_cell_name(name, a, None)] = {**values, "lr_actor": a}
                continue
            for c in lr_critic:
                variants[lr_cell_name(name, a, c)] = {**values, "lr_actor": a, "lr_critic": c}
    return {"repetitions": base.repetitions, "fixed": dict(base.fixed), "variants": variants}


def readings_plan(base: Any, rates: dict[str, dict[str, float]],
                  readings: tuple[str, ...] = tuple(READINGS)) -> dict[str, Any]:
    """The readings' plan data: base's variants under each reading; `rates` {"actor-critic":
    {lr_actor, lr_critic}, "reinforce": {lr_actor}} fills the readings that take the study's."""
    variants: dict[str, dict[str, Any]] = {}
    for reading in readings:
        spec = READINGS[reading]
        for name, values in base.variants.items():
            reinforce = _is_reinforce({**base.fixed, **values})
            cell = {**values, **spec.get("all", {})}
            if spec.get("rates") == "study":
                cell.update(rates["reinforce" if reinforce else "actor-critic"])
            cell.update(spec.get("reinforce" if reinforce else "critic", {}))
            variants[f"{reading}.{name}"] = cell
    return {"repetitions": base.repetitions, "fixed": dict(base.fixed), "variants": variants}


def choose(cells: list[dict[str, Any]]) -> dict[str, Any] | None:
    """RATE_RULE over cells [{lr_actor, lr_critic, validated, repetitions, episodes_mean}]."""
    def key(c: dict[str, Any]):
        full = c["repetitions"] > 0 and c["validated"] == c["repetitions"]  # a cell with no repetition is not
        episodes = c["episodes_mean"] if c["episodes_mean"] is not None else math.inf
        return (not full, -c["validated"], episodes, c["lr_actor"], c.get("lr_critic") or 0.0)

    return min(cells, key=key) if cells else None


def choose_rates(numbers: dict[str, dict[str, Any]], params: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The rates RATE_RULE picks from an lr study's numbers (report/group_numbers per cell) and
    each cell's config params {variant, lr_actor, lr_critic}."""
    def cells(variant: str) -> list[dict[str, Any]]:
        return [{"cell": name, "lr_actor": params[name]["lr_actor"],
                 "lr_critic": params[name]["lr_critic"] if variant != "reinforce" else None,
                 "validated": num["validated"], "repetitions": num["repetitions"],
                 "episodes_mean": num["criterion_episodes"]["mean"]}
                for name, num in numbers.items() if params[name]["variant"] == variant]

    full, reinforce = cells("ac-full"), cells("reinforce")
    ac, rf = choose(full), choose(reinforce)
    if ac is None:
        raise ConfigError("--study: the learning-rate study has no ac-full cell to choose rates from")
    edges = {f"ac-full {k}": _edge(ac[k], [c[k] for c in full]) for k in ("lr_actor", "lr_critic")}
    if rf is not None:
        edges["reinforce lr_actor"] = _edge(rf["lr_actor"], [c["lr_actor"] for c in reinforce])
    return {"actor-critic": {"lr_actor": ac["lr_actor"], "lr_critic": ac["lr_critic"]},
            "reinforce": {"lr_actor": rf["lr_actor"] if rf else SPEC_RATES["lr_actor"]},
            "cells": {"ac-full": ac, "reinforce": rf}, "rule": RATE_RULE,
            "on_grid_edge": {k: v for k, v in edges.items() if v}}


def _edge(value: float, grid: list[float]) -> str | None:
    """'upper' or 'lower' where value is the grid's largest or smallest of several values."""
    if len(set(grid)) < 2:
        return None
    return "upper" if value == max(grid) else "lower" if value == min(grid) else None


def cell_params(plan: Any) -> dict[str, dict[str, Any]]:
    """Each cell's variant and rates, from its config."""
    out = {}
    for name in plan.variants:
        cfg = plan.config(name)
        out[name] = {"variant": cfg.variant, "lr_actor": cfg.lr_actor, "lr_critic": cfg.lr_critic}
    return out


def check_base(base: Any, study: str) -> None:
    """The fidelity designs test the report's claims on its CartPole-v1 ablation: the plan's
    variants carry SPEC.md's names (their configs agree), ac-full among them (its cells choose
    the rates), on CartPole-v1 (the claims and the sweep are the report's)."""
    for name in base.variants:
        cfg = base.config(name)
        if name not in VARIANTS or cfg.variant != name:
            raise ConfigError(f"{base.source}: --study {study}: variants.{name} must be named by what it is, one of "
                              f"{', '.join(VARIANTS)} (its config is {cfg.variant})")
        if cfg.env != REPORT_ENV:
            raise ConfigError(f"{base.source}: --study {study}: variants.{name} trains on {cfg.env}; the report's "
                              f"claims, readings and sweep are on {REPORT_ENV}")
    if "ac-full" not in base.variants:
        raise ConfigError(f"{base.source}: --study {study} needs an ac-full variant (bootstrap and baseline) to "
                          "choose the actor-critic rates by")


STUDIES = ("ablation", "lr", "readings", "fidelity")


def base_rates(plan: Any) -> dict[str, dict[str, float]]:
    """The rates reading (b) takes when no lr study ran: the plan's own ac-full and REINFORCE
    rates (tune_configs/ablation.yaml carries the ones the study chose)."""
    out: dict[str, dict[str, float]] = {"reinforce": {"lr_actor": SPEC_RATES["lr_actor"]}}
    for name in plan.variants:
        cfg = plan.config(name)
        if cfg.variant == "ac-full":
            out["actor-critic"] = {"lr_actor": cfg.lr_actor, "lr_critic": cfg.lr_critic}
        elif cfg.variant == "reinforce":
            out["reinforce"] = {"lr_actor": cfg.lr_actor}
    return out


LR_CELL = re.compile(r"(?P<variant>.+?)\.lra(?P<lra>[0-9.e+-]+?)(?:\.lrc(?P<lrc>[0-9.e+-]+))?")


def reading_of(name: str) -> tuple[str, str] | None:
    """(reading, variant) of a readings cell name, else None."""
    reading, _, variant = name.partition(".")
    return (reading, variant) if reading in READINGS and variant in VARIANTS else None


def lr_of(name: str) -> tuple[str, float, float | None] | None:
    """(variant, lr_actor, lr_critic or None) of an lr cell name, else None."""
    m = LR_CELL.fullmatch(name)
    if m is None or m["variant"] not in VARIANTS:
        return None
    try:
        return m["variant"], float(m["lra"]), float(m["lrc"]) if m["lrc"] else None
    except ValueError:
        return None


def design_of(names: list[str]) -> str | None:
    """'lr', 'readings' or None (a plain ablation) from a study's cell names."""
    if names and all(reading_of(n) for n in names):
        return "readings"
    if names and all(lr_of(n) for n in names):
        return "lr"
    return None
