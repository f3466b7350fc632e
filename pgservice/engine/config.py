"""One typed, validated training config with SPEC.md's defaults, loadable from YAML."""

from __future__ import annotations

import os
import reprlib
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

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
    sigma: float | None = Field(None, ge=0.0, description="exploration noise std on probabilities")
    gamma: float | None = Field(None, ge=0.0, le=1.0, description="discount factor")
    update_every: int | None = Field(None, ge=1, description="f: trajectories per update")
    depth: int | None = Field(None, ge=1, description="n: bootstrap depth (actor-critic)")
    anneal: float = Field(0.996, gt=0.0, le=1.0, description="epsilon: sigma <- eps*sigma per update")
    lr_actor: float = Field(1e-3, gt=0.0, description="Adam learning rate of the actor")
    lr_critic: float = Field(1e-3, gt=0.0, description="Adam learning rate of the critic")
    hidden: tuple[Annotated[int, Field(ge=1)], ...] = Field(
        (64,), min_length=1, max_length=HIDDEN_LAYERS_MAX, description="hidden layer sizes (ReLU)")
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
    seed: int = Field(0, ge=0, le=SEED_MAX, description="seed of the first repetition; others follow")
    threads: int = Field(1, ge=1, description="CPU threads for torch and for numpy's BLAS")

    @model_validator(mode="before")
    @classmethod
    def _fill_selected_set(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        algo = data.get("algo", "reinforce")
        selected = SELECTED_SETS.get(algo, {}) if isinstance(algo, str) else {}  # a bad algo: its own error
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


_SHORT = reprlib.Repr()
_SHORT.maxstring = _SHORT.maxother = 80
_SHORT.maxlist = _SHORT.maxtuple = _SHORT.maxset = _SHORT.maxdict = 6
_SHORT.maxlevel = 2
_SHORT.maxlong = 40


def short_repr(value: Any) -> str:
    """A value for a one-line message: nested or long values cut (an input may be huge)."""
    return _SHORT.repr(value)


def build_config(values: dict[str, Any], source: str = "config") -> TrainConfig:
    """Validate values into a TrainConfig, raising ConfigError with a one-line message."""
    try:
        return TrainConfig(**values)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None
    except TypeError as err:
        raise ConfigError(f"{source}: {err}") from None


MAX_FILE_BYTES = 1 << 20  # a config file is a few hundred bytes; more is not a config
MAX_FILE_VALUES = 100_000  # scalars, lists and mappings after aliases are expanded
MAX_FILE_DEPTH = 32  # nesting of lists and mappings


def load_yaml(path: Path, fields: set[str] | None = None) -> dict[str, Any]:
    """Read a YAML mapping, raising ConfigError on a missing, unreadable, oversized, non-UTF-8
    or malformed file, on one whose aliases expand past MAX_FILE_VALUES values or nest past
    MAX_FILE_DEPTH (a YAML "billion laughs"), on a mapping key that is not a string, or (with
    `fields`) on a top-level field outside that set."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or type(err).__name__})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_FILE_BYTES // 1024} KiB: not a config file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start})") from None
    data = _parse_yaml(text, path)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of fields, got {type(data).__name__}")
    _check_keys(data, path, "")
    unknown = sorted(set(data) - fields) if fields is not None else []
    if unknown:
        raise ConfigError(f"{path}: unknown top-level field {unknown[0]!r}")
    return data


def _parse_yaml(text: str, path: Path) -> Any:
    """yaml.safe_load, with the node graph checked before anything is built from it."""
    loader = None
    try:
        loader = yaml.SafeLoader(text)  # the reader checks the characters here already
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, path)
        return loader.construct_document(node)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: malformed YAML{where}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested deeper than {MAX_FILE_DEPTH} levels") from None
    finally:
        if loader is not None:
            loader.dispose()


def _check_nodes(root: yaml.Node, path: Path) -> None:
    """Count the values the document expands to (an alias counts its whole target again) and
    its depth, without building it; a recursive alias is refused."""
    sizes: dict[int, tuple[int, int]] = {}  # id(node) -> (values, depth), each node counted once
    open_nodes: set[int] = set()

    def visit(node: yaml.Node, level: int) -> tuple[int, int]:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in open_nodes:
            raise ConfigError(f"{path}: a recursive alias (a value that contains itself)")
        if level > MAX_FILE_DEPTH:
            raise ConfigError(f"{path}: nested deeper than {MAX_FILE_DEPTH} levels")
        if isinstance(node, yaml.ScalarNode):
            children: list[yaml.Node] = []
        elif isinstance(node, yaml.SequenceNode):
            children = list(node.value)
        else:
            children = [part for pair in node.value for part in pair]
        open_nodes.add(key)
        count, depth = 1, 0
        for child in children:
            c, d = visit(child, level + 1)
            count, depth = count + c, max(depth, d + 1)
            if count > MAX_FILE_VALUES:
                raise ConfigError(f"{path}: its aliases expand to more than {MAX_FILE_VALUES} values")
        open_nodes.discard(key)
        sizes[key] = (count, depth)
        return count, depth

    visit(root, 0)


def _check_keys(data: Any, path: Path, where: str) -> None:
    """Every mapping key in the file is a name (a string): `1: x` or `null: x` is not a field."""
    if isinstance(data, dict):
        for key, value in data.items():
            if not isinstance(key, str):
                inside = f" in {where}" if where else ""
                raise ConfigError(f"{path}: key {short_repr(key)}{inside} is not a name ({type(key).__name__})")
            _check_keys(value, path, f"{where}.{key}" if where else key)
    elif isinstance(data, list):
        for i, value in enumerate(data):
            _check_keys(value, path, f"{where}[{i}]")


def section(data: dict[str, Any], name: str, path: Path | str) -> dict[str, Any]:
    """A mapping section of a file (`fixed`, `selected`, ...): absent or empty is {}."""
    part = data.get(name)
    if part is None:
        return {}
    if not isinstance(part, dict):
        raise ConfigError(f"{path}: '{name}' must be a mapping (got {type(part).__name__})")
    return part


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
    for name in ("fixed", "selected"):
        values.update(section(data, name, path))
    return values


# -- what a config needs of the machine ---------------------------------------------------
# The sizes of what the trainer holds at once, from engine/rollout.py and engine/trainer.py;
# every episode is taken to run to the env's time limit (the worst case, reached once the
# policy balances). The interpreter, torch and the tracking writer process are not counted.
ROLLOUT_CAP = 512  # play()'s first buffer length in steps, doubled while episodes run on
SYNC_ENV_BYTES = 8192  # one env inside a SyncVectorEnv (measured: 4.5-5.3 KiB, Acrobot, MountainCar)
NATIVE_ENV_BYTES = 256  # one env of a native vector env (measured: 222 B, CartPole)
UPDATE_CHUNK_ROWS = 8192  # trainer.UPDATE_CHUNK_ROWS


def _steps(max_episode_steps: int | None) -> tuple[int, int]:
    """(T, C): the longest episode, and the rollout buffer length play() grows to for it."""
    t = max_episode_steps or ROLLOUT_CAP  # no time limit: at least the first buffer
    cap = ROLLOUT_CAP
    while cap < t:
        cap *= 2
    return t, cap


def memory_estimate(config: TrainConfig, obs_dim: int, n_actions: int, max_episode_steps: int | None,
                    native_vector_env: bool = False) -> dict[str, int]:
    """Bytes the trainer of `config` holds at its peak, by part: 'networks' (weights, gradients
    and Adam's two moments, each repetition's copy, and a checkpoint's clone), 'rollout'
    (R*f envs for one update: the [R, f, T, obs_dim] float32 record with actions, rewards and
    done flags, then the update's packed copies, float64 targets and index arrays),
    'validation' (validation_episodes envs played at once, no record kept), 'envs' (the
    vector envs of both sizes, kept for reuse). Rollout and validation never overlap."""
    r = config.repetitions
    f = min(config.update_every or 1, config.budget)
    d = obs_dim
    t, cap = _steps(max_episode_steps)
    widths = [d, *config.hidden]
    nets = [n_actions] + ([1] if config.uses_critic else [])
    params = sum(sum((a + 1) * b for a, b in zip(widths, [*widths[1:], out])) for out in nets)
    networks = 5 * 4 * r * params  # float32: weights, gradient, exp_avg, exp_avg_sq, a clone
    n = r * f
    hidden = sum(config.hidden)
    record = n * (cap + 1) * (4 * (d + 1) + 8 + 4 + 2)  # obs with a ones column, actions, rewards, done flags
    # _update: a contiguous copy of obs, its packed gather and the padded packed copy (12 d),
    # index arrays (nonzero, positions: ~7 int64), float64 returns and targets (~8 arrays),
    # packed actions, weights, targets and the valid mask (~28), the critic's V over every state.
    per_step = 12 * d + 7 * 8 + 8 * 8 + 28 + (8 + 8 * max(config.hidden) if config.uses_critic else 0)
    chunk = UPDATE_CHUNK_ROWS * hidden * 4 * 4 * len(nets)  # activations kept for backward, per chunk
    rollout = record + n * t * per_step + chunk + n * hidden * 4 * 2
    v = config.validation_episodes
    validation = v * cap * (4 + 2) + v * t * (1 + 8 + 4) + v * (4 * (d + 1) + 8) + v * hidden * 4 * 2
    per_env = NATIVE_ENV_BYTES if native_vector_env else SYNC_ENV_BYTES
    return {"networks": networks, "rollout": rollout, "validation": validation, "envs": (n + v) * per_env}


def machine_memory() -> int | None:
    """This machine's memory in bytes: physical RAM, or a cgroup's limit when lower."""
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        total = None
    for limit_file in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(limit_file).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and (total is None or int(text) < total):
            total = int(text)
    return total


def machine_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def gib(n: float) -> str:
    if n >= 1 << 40:
        return f"{n / (1 << 40):.3g} TiB"
    return f"{n / (1 << 30):.1f} GiB"


SIZE_FIELDS = ("repetitions", "update_every", "validation_episodes", "hidden")  # what memory_estimate grows with


def check_resources(config: TrainConfig, env: Any, source: str = "config", at_once: int = 1) -> None:
    """Refuse, before any work, a config whose trainer cannot fit this machine: its estimated
    peak memory (memory_estimate; `at_once` trainers side by side, e.g. a local Ray's
    concurrent trials) beyond the machine's memory, or more threads than it has CPUs.
    `env` is an engine.envs.EnvInfo. Time is never a reason: a long run is the user's choice.
    The message names the size field whose default would shrink the estimate most."""
    cpus = machine_cpus()
    if config.threads > cpus:
        raise ConfigError(f"{source}: threads: {config.threads} is more than this machine's {cpus} CPUs")
    have = machine_memory()

    def total(cfg: TrainConfig) -> int:
        parts = memory_estimate(cfg, env.obs_dim, env.n_actions, env.max_episode_steps,
                                getattr(env, "native_vector_env", False))
        return (parts["networks"] + max(parts["rollout"], parts["validation"]) + parts["envs"]) * at_once

    need = total(config)
    if have is None or need <= have:
        return
    defaults = {name: TrainConfig.model_fields[name].default for name in SIZE_FIELDS}
    defaults["update_every"] = SELECTED_SETS[config.algo]["update_every"]
    field = min(SIZE_FIELDS, key=lambda name: total(config.model_copy(update={name: defaults[name]})))
    what = {"repetitions": f"{config.repetitions} repetitions x {config.update_every} episodes per update",
            "update_every": f"{config.update_every} episodes per update x {config.repetitions} repetitions",
            "validation_episodes": f"{config.validation_episodes} episodes played at once",
            "hidden": f"layers {short_repr(config.hidden)} x {config.repetitions} repetitions"}[field]
    steps = env.max_episode_steps or f"at least {ROLLOUT_CAP}"
    times = f", {at_once} trials at once" if at_once > 1 else ""
    raise ConfigError(f"{source}: {field}: {what} need an estimated {gib(need)} of memory ({steps} steps per "
                      f"episode{times}), more than this machine's {gib(have)}")
