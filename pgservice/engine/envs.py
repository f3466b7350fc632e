"""Vector environments for rollouts, and the checks that an env id can be used.

Any Gymnasium env with a flat Box observation and a Discrete or Box action space, named by
its id or, for a user's own env, `module:EnvName-v0` (the module is imported first: that
is code execution by design, and every Ray node needs the package installed).

Backends (config `env_backend`): `gymnasium` takes gymnasium.make_vec, which uses the env's
own vectorised class where it has one (CartPole's numpy CartPoleVectorEnv) and a
SyncVectorEnv otherwise; `envpool` takes EnvPool's C++ vector envs (the optional extra
`pgservice[envpool]`); `auto` takes the env's own vectorised class where it has one, else
EnvPool where it is installed and knows the id, else SyncVectorEnv.
"""

from __future__ import annotations

import importlib
import warnings
from dataclasses import dataclass
from functools import lru_cache

import gymnasium as gym
import numpy as np

from pgservice.engine.cartpole import make_vector_env
from pgservice.errors import ConfigError, short_repr

BACKENDS = ("auto", "gymnasium", "envpool")
# Extras that provide an env's physics, by a word of its entry point.
EXTRAS = {"box2d": ("Box2D", "box2d"), "mujoco": ("MuJoCo", "mujoco")}


@dataclass(frozen=True)
class EnvInfo:
    env_id: str
    obs_dim: int
    n_actions: int  # Discrete: the number of actions; Box: the action dimension
    max_episode_steps: int | None
    native_vector_env: bool = False  # gym.make_vec uses the env's own vector class (CartPole), not SyncVectorEnv
    action_kind: str = "discrete"  # or "box"
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    action_start: int = 0  # Discrete(n, start)
    reward_threshold: float | None = None
    backend: str = "gymnasium"  # the resolved backend: gymnasium or envpool
    physics: str | None = None  # mujoco or box2d: the engine behind the env (its memory per env)

    @property
    def continuous(self) -> bool:
        return self.action_kind == "box"


def action_scale(env: EnvInfo, config) -> np.ndarray | None:
    """A Box action's scale per dimension (None for Discrete actions), after checking that the
    config's action settings fit the env's action space (config: TrainConfig).

    The scale is half the Box's range per dimension, or config.action_scale (one value for
    every dimension, or one per dimension); an unbounded Box needs action_scale. Kept free of
    torch, so a command checks its env before it loads the engine's models."""
    if not env.continuous:
        if config.action_scale is not None or config.action_std != "annealed":
            raise ConfigError(f"config: action_scale and action_std are for Box actions; {env.env_id} has Discrete "
                              "actions")
        return None
    if config.log_prob != "clean":
        raise ConfigError(f"config: log_prob: noisy is for Discrete actions; {env.env_id} has Box actions, whose "
                          "log-probability is already the sampled action's")
    low, high = np.asarray(env.action_low, np.float64), np.asarray(env.action_high, np.float64)
    if config.action_scale is not None:
        scale = np.asarray(config.action_scale, np.float64)
        if scale.size not in (1, low.size):
            raise ConfigError(f"config: action_scale: {env.env_id} has {low.size} action dimensions; give one value or "
                              f"{low.size} (got {scale.size})")
        return np.broadcast_to(scale, low.shape).copy()
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ConfigError(f"config: action_scale: {env.env_id}'s Box action space is unbounded, so sigma has no unit: "
                          "set action_scale (the preset's, or one value per dimension)")
    return (high - low) / 2.0


def check_env(config) -> EnvInfo:
    """The env of a config (TrainConfig), checked before any work: it exists with usable
    spaces, its backend is available, and a Box action's scale is known (action_scale)."""
    info = describe_env(config.env, config.env_backend)
    action_scale(info, config)
    return info


def _import_module(env_id: str) -> str:
    """Import the module of a 'module:EnvName-v0' id (it registers the env); the registered id."""
    if ":" not in env_id:
        return env_id
    module, name = env_id.split(":", 1)
    try:
        importlib.import_module(module)
    except Exception as err:  # noqa: BLE001 - a user's module can fail in any way
        raise ConfigError(f"env: cannot import {short_repr(module)} for {short_repr(env_id)} ({type(err).__name__}: "
                          f"{' '.join(str(err).split())[:160]})") from None
    return name


def env_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    name = _import_module(env_id)
    try:
        return gym.spec(name)
    except gym.error.Error as err:
        raise ConfigError(f"env: unknown Gymnasium id {short_repr(env_id)} ({type(err).__name__})") from None


def reward_threshold(env_id: str) -> float | None:
    """Gymnasium's reward_threshold for the env, or None."""
    value = env_spec(env_id).reward_threshold
    return None if value is None else float(value)


def _missing_extra(env_id: str, spec, err: Exception) -> ConfigError:
    entry = str(spec.entry_point).lower()
    for word, (what, extra) in EXTRAS.items():
        if word in entry:
            return ConfigError(f"env: {env_id} needs {what}, which is not installed: pip install 'pgservice[{extra}]'")
    return ConfigError(f"env: {env_id} needs a package that is not installed: {' '.join(str(err).split())[:200]}")


def _space_name(space: gym.Space) -> str:
    return f"{type(space).__name__}{tuple(space.shape) if getattr(space, 'shape', None) else ''}"


@lru_cache(maxsize=64)
def describe_env(env_id: str, backend: str = "auto") -> EnvInfo:
    """Check that env_id can be trained on and say how: its spaces, time limit and backend."""
    spec = env_spec(env_id)
    try:
        env = gym.make(env_id)
    except gym.error.DependencyNotInstalled as err:
        raise _missing_extra(env_id, spec, err) from None
    except ImportError as err:
        raise _missing_extra(env_id, spec, err) from None
    except Exception as err:  # noqa: BLE001 - any failure to build the env is bad input
        raise ConfigError(f"env: cannot make {env_id!r}: {err}".splitlines()[0]) from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
    finally:
        env.close()
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        what = "images" if isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) >= 2 else "not a flat Box"
        raise ConfigError(f"env: {env_id} has {_space_name(obs_space)} observations ({what}); pgservice needs a flat "
                          "Box vector: register a wrapped env (e.g. FlattenObservation) and pass its id")
    low = high = ()
    start = 0
    if isinstance(act_space, gym.spaces.Discrete):
        kind, n = "discrete", int(act_space.n)
        start = int(act_space.start)
    elif isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1:
        kind, n = "box", int(act_space.shape[0])
        low, high = tuple(float(x) for x in act_space.low), tuple(float(x) for x in act_space.high)
    else:
        raise ConfigError(f"env: {env_id} has a {_space_name(act_space)} action space; pgservice needs Discrete or a "
                          "flat Box")
    native = spec.vector_entry_point is not None
    resolved = resolve_backend(env_id, backend, native)
    entry = str(spec.entry_point).lower()
    physics = next((word for word in EXTRAS if word in entry), None)
    return EnvInfo(env_id, int(obs_space.shape[0]), n, spec.max_episode_steps, native and resolved == "gymnasium",
                   kind, low, high, start, None if spec.reward_threshold is None else float(spec.reward_threshold),
                   resolved, physics)


def _envpool():
    try:
        import envpool
    except ImportError:
        return None
    return envpool


@lru_cache(maxsize=1)
def envpool_ids() -> frozenset[str]:
    envpool = _envpool()
    return frozenset() if envpool is None else frozenset(envpool.list_all_envs())


def resolve_backend(env_id: str, backend: str, native: bool) -> str:
    if backend not in BACKENDS:
        raise ConfigError(f"env_backend: {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend == "gymnasium":
        return backend
    if backend == "envpool":
        if _envpool() is None:
            raise ConfigError(f"env_backend: envpool is not installed (for {env_id}): "
                              "pip install 'pgservice[envpool]', or use env_backend auto or gymnasium")
        if ":" in env_id or env_id not in envpool_ids():
            raise ConfigError(f"env_backend: EnvPool has no {env_id}; use env_backend auto or gymnasium")
        return backend
    if native or ":" in env_id or env_id not in envpool_ids():
        return "gymnasium"
    return "envpool"


class EnvPoolVector:
    """EnvPool's vector env behind the interface the rollout uses (reset(seed), step).

    EnvPool fixes its seeds when an env is made, and making one can cost more than a rollout
    (measured, 200 envs: Acrobot 2-4 ms, LunarLander 20-70 ms, InvertedPendulum 150-240 ms),
    so the env is made once, with the first reset's seed, and later resets continue its own
    random stream: a run is reproducible from its seed, but a run resumed from a checkpoint
    continues with a fresh stream (statistically the same episodes, not bit-identical ones;
    the Gymnasium backend reseeds every rollout and resumes bit for bit). Autoreset is
    NEXT_STEP, as in Gymnasium.
    """

    def __init__(self, env_id: str, num_envs: int, threads: int = 1) -> None:
        self.env_id, self.num_envs, self.threads = env_id, int(num_envs), int(threads)
        self._env = None
        probe = self._make(0, num_envs=1)
        self.single_action_space = probe.action_space
        self.single_observation_space = probe.observation_space
        probe.close()
        self._discrete = isinstance(self.single_action_space, gym.spaces.Discrete)

    def _make(self, seed: int, num_envs: int | None = None):
        import envpool

        with warnings.catch_warnings():  # EnvPool's float64 Box bounds: Gymnasium warns it casts them
            warnings.simplefilter("ignore")
            return envpool.make(self.env_id, env_type="gymnasium", num_envs=num_envs or self.num_envs, seed=int(seed),
                                num_threads=self.threads)

    def reset(self, seed: int | None = None, options=None):
        if self._env is None:
            self._env = self._make(seed or 0)
        obs, info = self._env.reset()
        return obs, info

    partial = True  # step_some: only the envs whose episode is still running

    def step(self, actions: np.ndarray):
        if self._discrete:
            actions = actions.astype(np.int32, copy=False)
        return self._env.step(actions)

    def step_some(self, actions: np.ndarray, ids: np.ndarray):
        """Step only the envs `ids` (actions for them, in that order); returns obs, rewards,
        terminations, truncations and the env ids they belong to."""
        if self._discrete:
            actions = actions.astype(np.int32, copy=False)
        obs, reward, term, trunc, info = self._env.step(actions, ids.astype(np.int32, copy=False))
        return obs, reward, term, trunc, info["env_id"]

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


class VectorEnvPool:
    """Vector envs of the sizes a trainer asks for, built once each and reused.

    Autoreset is NEXT_STEP: the obs returned at a done step is the final observation; later
    steps are masked by the rollout.
    """

    def __init__(self, env_id: str, backend: str = "gymnasium", threads: int = 1) -> None:
        self.env_id, self.backend, self.threads = env_id, backend, threads
        self._envs: dict[int, gym.vector.VectorEnv | EnvPoolVector] = {}

    def get(self, num_envs: int):
        env = self._envs.get(num_envs)
        if env is None:
            if self.backend == "envpool":
                env = EnvPoolVector(self.env_id, num_envs, self.threads)
            else:
                env = make_vector_env(self.env_id, num_envs)
            self._envs[num_envs] = env
        return env

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def seed_for(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))
