"""One typed, validated training config with SPEC.md's defaults, loadable from YAML."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

Algo = Literal["reinforce", "actor-critic"]
ALGOS: tuple[str, ...] = get_args(Algo)

# The sets the report selected (SPEC.md, "Hyperparameter search"). The report prints
# sigma = 0.6571 for REINFORCE, outside its own range; 0.0671 is the grid value we read.
SELECTED_SETS: dict[str, dict[str, float | int]] = {
    "reinforce": {"sigma": 0.0671, "gamma": 0.9975, "update_every": 10},
    "actor-critic": {"sigma": 0.0449, "gamma": 0.995, "update_every": 10, "depth": 100},
}


# The report's letters for two fields, used wherever a set is named for people.
FIELD_LETTERS = {"update_every": "f", "depth": "n"}


def describe_values(values: dict[str, Any]) -> str:
    """A hyperparameter set in words, e.g. "sigma=0.0671 gamma=0.9975 f=10"."""
    return " ".join(f"{FIELD_LETTERS.get(k, k)}={v}" for k, v in values.items())


class ConfigError(ValueError):
    """A config that cannot be used; the message is one line naming the problem."""


def one_line(err: BaseException, limit: int = 300) -> str:
    """An exception's text on one line (whitespace collapsed, cut at limit), or its type."""
    return " ".join(str(err).split())[:limit] or type(err).__name__


class TrainConfig(BaseModel):
    """Everything one hyperparameter set needs. Defaults are SPEC.md's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    algo: Algo = Field("reinforce", description="the algorithm")
    bootstrap: bool = Field(True, description="actor-critic: n-step bootstrapped targets")
    baseline: bool = Field(True, description="actor-critic: subtract V(s_t) from the target")
    sigma: float | None = Field(None, ge=0.0, description="exploration noise std on probabilities")
    gamma: float | None = Field(None, ge=0.0, le=1.0, description="discount factor")
    update_every: int | None = Field(None, ge=1, description="f: trajectories per update")
    depth: int | None = Field(None, ge=1, description="n: bootstrap depth (actor-critic)")
    anneal: float = Field(0.996, gt=0.0, le=1.0, description="epsilon: sigma <- eps*sigma per update")
    lr_actor: float = Field(1e-3, gt=0.0, description="Adam learning rate of the actor")
    lr_critic: float = Field(1e-3, gt=0.0, description="Adam learning rate of the critic")
    hidden: tuple[int, ...] = Field((64,), description="hidden layer sizes (ReLU)")
    truncation: Literal["bootstrap", "cut"] = Field(
        "bootstrap", description="n-step target at a time-limit truncation: bootstrap V(s_T) or cut"
    )
    budget: int = Field(10_000, ge=100, description="training trajectories per repetition")
    criterion: float = Field(485.0, description="last-window mean return that starts validation")
    criterion_window: int = Field(100, ge=1, description="episodes in the training criterion's mean")
    validation_episodes: int = Field(1000, ge=1, description="episodes per validation")
    validation_threshold: float = Field(475.0, description="validation mean return that passes")
    validation_policy: Literal["sample", "greedy"] = Field("sample", description="clean-policy actions")
    max_attempts: int = Field(4, ge=1, description="validation attempts per repetition")
    retrain_min: int = Field(10, ge=0, description="k at a validation score of 475")
    retrain_max: int = Field(100, ge=0, description="k at a validation score of 0")
    env: str = Field("CartPole-v1", description="Gymnasium id: Box observations, Discrete actions")
    repetitions: int = Field(5, ge=1, description="independent repetitions trained together")
    seed: int = Field(0, ge=0, description="seed of the first repetition; others follow")
    threads: int = Field(1, ge=1, description="CPU threads for torch and for numpy's BLAS")

    @model_validator(mode="before")
    @classmethod
    def _fill_selected_set(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        algo = data.get("algo", "reinforce")
        selected = SELECTED_SETS.get(algo, {})
        filled = dict(data)
        for key, value in selected.items():
            if filled.get(key) is None:
                filled[key] = value
        return filled

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.retrain_min > self.retrain_max:
            raise ValueError("retrain_min must not exceed retrain_max")
        if self.algo == "actor-critic" and not (self.bootstrap or self.baseline):
            raise ValueError("actor-critic needs bootstrap or baseline (or both); with neither it is REINFORCE: "
                             "use algo reinforce")
        if self.validation_threshold == 0:
            raise ValueError("validation_threshold must not be 0: the retraining length k scales by it (SPEC.md)")
        return self

    @property
    def variant(self) -> str:
        """The ablation variant's name (SPEC.md's table)."""
        if self.algo == "reinforce":
            return "reinforce"
        if self.bootstrap and self.baseline:
            return "ac-full"
        if self.bootstrap:
            return "ac-bootstrap"
        return "ac-baseline"  # _check: an actor-critic has bootstrap or baseline

    @property
    def uses_critic(self) -> bool:
        return self.algo == "actor-critic"

    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.repetitions)]

    def label(self) -> str:
        """The set in words: its variant and the report's hyperparameters."""
        values = {"sigma": self.sigma, "gamma": self.gamma, "update_every": self.update_every}
        if self.uses_critic:
            values["depth"] = self.depth
        return f"{self.variant} {describe_values(values)}"


def format_validation_error(err: ValidationError, source: str = "config") -> str:
    """One line naming the first bad field, e.g. "config: sigma: must be >= 0 (got -1)"."""
    first = err.errors()[0]
    msg = first["msg"]
    if not first["loc"] and first["type"] == "value_error":  # a check across fields: its message names them
        return f"{source}: {msg.removeprefix('Value error, ')}"
    loc = ".".join(str(p) for p in first["loc"]) or "(root)"
    if first["type"] == "extra_forbidden":
        msg = "unknown field"
    got = first.get("input")
    suffix = "" if first["type"] == "extra_forbidden" or isinstance(got, dict) else f" (got {got!r})"
    return f"{source}: {loc}: {msg}{suffix}"


def build_config(values: dict[str, Any], source: str = "config") -> TrainConfig:
    """Validate values into a TrainConfig, raising ConfigError with a one-line message."""
    try:
        return TrainConfig(**values)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None
    except TypeError as err:
        raise ConfigError(f"{source}: {err}") from None


def load_yaml(path: Path, fields: set[str] | None = None) -> dict[str, Any]:
    """Read a YAML mapping, raising ConfigError on a missing or malformed file, or (with
    `fields`) on a top-level field outside that set."""
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: malformed YAML{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of fields, got {type(data).__name__}")
    unknown = sorted(set(data) - fields) if fields is not None else []
    if unknown:
        raise ConfigError(f"{path}: unknown top-level field {unknown[0]!r}")
    return data


# The top-level fields of a tune_configs search-space file (orchestration/space.py reads `space`).
SPACE_FILE_KEYS = frozenset({"algo", "fixed", "selected", "space", "search"})


def train_values_from_file(path: Path) -> dict[str, Any]:
    """TrainConfig fields from a YAML file: a flat mapping of fields, or a tune_configs file.

    In a tune_configs file (it has `fixed`, `selected` or `space`), training uses `algo`,
    then `fixed`, then `selected` (the report's chosen set); `space` is for sweeps.
    """
    data = load_yaml(path)
    if not SPACE_FILE_KEYS.intersection(data) - {"algo"}:
        return data
    load_yaml(path, SPACE_FILE_KEYS)  # a tune_configs file: only its own top-level fields
    values: dict[str, Any] = {}
    if "algo" in data:
        values["algo"] = data["algo"]
    for section in ("fixed", "selected"):
        part = data.get(section) or {}
        if not isinstance(part, dict):
            raise ConfigError(f"{path}: '{section}' must be a mapping")
        values.update(part)
    return values
