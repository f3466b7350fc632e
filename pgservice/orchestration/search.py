"""Search spaces to Ray Tune: samplers per dimension, and the search algorithms (random, Optuna)."""

from __future__ import annotations

from typing import Any

from pgservice.errors import ConfigError
from pgservice.orchestration.space import SearchSpace

SEARCHES = ("random", "optuna")


def check_search(search: str) -> None:
    if search not in SEARCHES:
        raise ConfigError(f"--search: {search!r} is not one of {', '.join(SEARCHES)}")


def ray_samplers(space: SearchSpace) -> dict[str, Any]:
    """Tune's sampler for each dimension: grid -> choice, uniform, loguniform, randint."""
    from ray import tune

    makers = {"grid": lambda values: tune.choice(list(values)), "uniform": lambda v: tune.uniform(*v),
              "loguniform": lambda v: tune.loguniform(*v), "randint": lambda v: tune.randint(*v)}
    return {d.name: makers[d.distribution](d.values) for d in space.dimensions}


def variant_grid(variants: list[str]) -> dict[str, Any]:
    """An ablation: one trial per variant name."""
    from ray import tune

    return {"variant": tune.grid_search(list(variants))}


def search_algorithm(search: str, seed: int, max_concurrent: int, metric: str | None = None):
    """metric: the searcher's own (mode max), when Tune's config leaves it to the scheduler's."""
    from ray.tune.search import BasicVariantGenerator, ConcurrencyLimiter

    check_search(search)
    if search == "random":
        return BasicVariantGenerator(random_state=seed, max_concurrent=max_concurrent)
    import optuna
    from ray.tune.search.optuna import OptunaSearch

    sampler = optuna.samplers.TPESampler(seed=seed)
    own = {"metric": metric, "mode": "max"} if metric else {}
    return ConcurrencyLimiter(OptunaSearch(sampler=sampler, **own), max_concurrent=max_concurrent)
