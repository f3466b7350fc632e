"""One typed, validated training config with SPEC.md's defaults: TrainConfig and build_config.

What a config file holds, and which of its fields training uses, is engine/config_files.py's;
the YAML itself is read by pgservice/safe_yaml.py, and ConfigError is pgservice/errors.py's.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pgservice.engine.presets import preset_values
from pgservice.errors import ConfigError, short_repr

Algo = Literal["reinforce", "actor-critic"]
ALGOS: tuple[str, ...] = get_args(Algo)
# The ablation's variants (SPEC.md's table) in its order: what TrainConfig.variant names.
VARIANTS = ("reinforce", "ac-baseline", "ac-bootstrap", "ac-full")

# The sets the report selected (SPEC.md, "Hyperparameter search"). The report prints
# sigma = 0.6571 for REINFORCE, outside its own range; 0.0671 is the grid value we read.
SELECTED_SETS: dict[str, dict[str, float | int]] = {
    "reinforce": {"sigma": 0.0671, "gamma": 0.9975, "update_every": 10},
    "actor-critic": {"sigma": 0.0449, "gamma": 0.995, "update_every": 10, "depth": 100},
}


REPORT_ENV = "CartPole-v1"  # the report's env: its defaults, names and report columns are the report's

# The report's letters for two fields, used wherever a set is named for people.
FIELD_LETTERS = {"update_every": "f", "depth": "n"}


def describe_values(values: dict[str, Any]) -> str:
    """A hyperparameter set in words, e.g. "sigma=0.0671 gamma=0.9975 f=10"."""
    return " ".join(f"{FIELD_LETTERS.get(k, k)}={v}" for k, v in values.items())


SEED_MAX = 2**32 - 1  # every repetition's seed fits 32 bits (numpy, torch and Optuna take it)
INT_MAX = 2**53  # every integer field: exact as a float64 (MLflow's metrics), safe in numpy's int64 arithmetic
THRESHOLD_MIN = 1e-6  # |validation_threshold|: k scales by 1/|t| (SPEC.md), which must stay finite
HIDDEN_LAYERS_MAX = 100  # the whole config is logged as MLflow params (6000 characters each)


class TrainConfig(BaseModel):
    """Everything one hyperparameter set needs. Defaults are SPEC.md's."""

    # NaN and inf are refused in every float field: no protocol number means anything then.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    algo: Algo = Field("reinforce", description="the algorithm")
    bootstrap: bool = Field(True, description="actor-critic: n-step bootstrapped targets")
    baseline: bool = Field(True, description="actor-critic: subtract V(s_t) from the target")
    sigma: float | None = Field(None, ge=0.0, description="exploration noise: std on probabilities (Discrete), "
                                "in units of action_scale (Box)")
    gamma: float | None = Field(None, ge=0.0, le=1.0, description="discount factor")
    update_every: int | None = Field(None, ge=1, description="f: trajectories per update")
    depth: int | None = Field(None, ge=1, description="n: bootstrap depth (actor-critic)")
    anneal: float = Field(0.996, gt=0.0, le=1.0, description="epsilon: sigma <- eps*sigma per update")
    lr_actor: float = Field(1e-3, ge=0.0,
                            description="Adam learning rate of the actor (0: a control that never learns)")
    lr_critic: float = Field(1e-3, ge=0.0, description="Adam learning rate of the critic")
    hidden: tuple[Annotated[int, Field(ge=1)], ...] = Field(
        (64,), min_length=1, max_length=HIDDEN_LAYERS_MAX, description="hidden layer sizes (ReLU)")
    truncation: Literal["bootstrap", "cut"] = Field(
        "bootstrap", description="n-step target at a time-limit truncation: bootstrap V(s_T) or cut"
    )
    budget: int = Field(10_000, ge=100, description="training trajectories per repetition")
    criterion: float | None = Field(None, description="last-window mean return that starts validation "
                                     "[the env's preset, else validation_threshold]")
    criterion_window: int = Field(100, ge=1, description="episodes in the training criterion's mean")
    validation_episodes: int = Field(1000, ge=1, description="episodes per validation")
    validation_threshold: float | None = Field(None, description="validation mean return that passes "
                                                "[the env's preset, else Gymnasium's reward_threshold]")
    validation_policy: Literal["sample", "greedy", "explore"] = Field(
        "sample", description="validation's actions: sampled from the clean policy, its most probable action, or "
        "explore: with the exploration noise at the sigma training ended with (the authors' code)")
    log_prob: Literal["clean", "noisy"] = Field(
        "clean", description="Discrete actions: the loss's log pi(a|s) from the clean softmax (SPEC.md) or from the "
        "noisy, clipped and renormalised weights the action was sampled from (the authors' code)")
    max_attempts: int = Field(4, ge=1, description="validation attempts per repetition")
    retrain_min: int = Field(10, ge=0, description="k at a validation score of 475")
    retrain_max: int = Field(100, ge=0, description="k at a validation score of 0")
    env: str = Field("CartPole-v1", description="Gymnasium id (or module:id): flat Box observations, "
                     "Discrete or Box actions")
    env_backend: Literal["auto", "gymnasium", "envpool"] = Field(
        "auto", description="vector envs: the env's own vectorised class, else EnvPool, else SyncVectorEnv")
    action_std: Literal["annealed", "learned"] = Field(
        "annealed", description="Box actions: std = sigma x scale annealed, or a learned state-independent log-std")
    action_scale: tuple[Annotated[float, Field(gt=0.0)], ...] | None = Field(
        None, min_length=1, description="Box actions: sigma's unit per dimension [half the Box range]")
    repetitions: int = Field(5, ge=1, description="independent repetitions trained together")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="seed of the first repetition; others follow")
    threads: int = Field(1, ge=1, description="CPU threads for torch and for numpy's BLAS")

    @model_validator(mode="before")
    @classmethod
    def _fill_env_defaults(cls, data: Any) -> Any:
        """Every field the caller left out (or None): from the env's preset (engine/presets.py),
        then the report's selected set of the algorithm; the protocol's thresholds from the
        preset, else Gymnasium's reward_threshold for the env (criterion = threshold)."""
        if not isinstance(data, dict):
            return data
        algo = data.get("algo", "reinforce")
        env = data.get("env", "CartPole-v1")
        if not isinstance(algo, str) or not isinstance(env, str):
            return data  # a bad algo or env: its own error
        filled = dict(data)
        for defaults in (preset_values(env, algo), SELECTED_SETS.get(algo, {})):
            for key, value in defaults.items():
                if filled.get(key) is None:
                    filled[key] = value
        if filled.get("validation_threshold") is None:
            # Imported only here: envs loads Gymnasium, which a config with its thresholds (and
            # every command's start, which imports this module) need not pay for.
            from pgservice.engine.envs import reward_threshold

            threshold = reward_threshold(env)
            if threshold is None:
                raise ValueError(f"validation_threshold: {env} has no preset (tune_configs/envs/) and no Gymnasium "
                                 "reward_threshold: set criterion and validation_threshold")
            filled["validation_threshold"] = threshold
        if filled.get("criterion") is None:
            filled["criterion"] = filled["validation_threshold"]
        return filled

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.retrain_min > self.retrain_max:
            raise ValueError("retrain_min must not exceed retrain_max")
        if self.algo == "actor-critic" and not (self.bootstrap or self.baseline):
            raise ValueError("actor-critic needs bootstrap or baseline (or both); with neither it is REINFORCE: "
                             "use algo reinforce")
        if self.seed + self.repetitions - 1 > SEED_MAX:
            raise ValueError(f"seed: the last repetition's seed, seed + repetitions - 1 = "
                             f"{self.seed + self.repetitions - 1}, must be at most {SEED_MAX}")
        for name, info in type(self).model_fields.items():
            value = getattr(self, name)
            if (info.annotation is int or int in get_args(info.annotation)) and value is not None and value > INT_MAX:
                raise ValueError(f"{name}: must be at most 2**53 = {INT_MAX} (got {short_repr(value)})")
        if self.validation_threshold == 0:
            raise ValueError("validation_threshold must not be 0: the retraining length k scales by it (SPEC.md)")
        if abs(self.validation_threshold) < THRESHOLD_MIN:
            raise ValueError(f"validation_threshold: |t| must be at least {THRESHOLD_MIN}: the retraining length k "
                             "scales by 1/|t| (SPEC.md)")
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
    suffix = "" if first["type"] == "extra_forbidden" or isinstance(got, dict) else f" (got {short_repr(got)})"
    return f"{source}: {loc}: {msg}{suffix}"


def build_config(values: dict[str, Any], source: str = "config") -> TrainConfig:
    """Validate values into a TrainConfig, raising ConfigError with a one-line message."""
    try:
        return TrainConfig(**values)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None
    except TypeError as err:
        raise ConfigError(f"{source}: {err}") from None
