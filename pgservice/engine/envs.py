"""Gymnasium vector environments for rollouts, and the checks that an env id can be used."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from pgservice.engine.config import ConfigError


@dataclass(frozen=True)
class EnvInfo:
    env_id: str
    obs_dim: int
    n_actions: int
    max_episode_steps: int | None
    native_vector_env: bool = False  # gym.make_vec uses the env's own vector class (CartPole), not SyncVectorEnv


def describe_env(env_id: str) -> EnvInfo:
    """Check that env_id exists with a Box observation and a Discrete action space."""
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as err:
        raise ConfigError(f"env: unknown Gymnasium id {env_id!r} ({type(err).__name__})") from None
    try:
        env = gym.make(env_id)
    except Exception as err:  # noqa: BLE001 - any failure to build the env is bad input
        raise ConfigError(f"env: cannot make {env_id!r}: {err}".splitlines()[0]) from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
    finally:
        env.close()
    if not isinstance(act_space, gym.spaces.Discrete):
        kind = type(act_space).__name__
        raise ConfigError(f"env: {env_id!r} has a {kind} action space; pgservice needs Discrete")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ConfigError(f"env: {env_id!r} needs a flat Box observation space")
    return EnvInfo(env_id, int(obs_space.shape[0]), int(act_space.n), spec.max_episode_steps,
                   spec.vector_entry_point is not None)


class VectorEnvPool:
    """Vector envs of the sizes a trainer asks for, built once each and reused.

    `gym.make_vec` takes the env's own vectorised entry point where it has one (CartPole's
    numpy CartPoleVectorEnv) and a SyncVectorEnv otherwise. Autoreset is NEXT_STEP: the obs
    returned at a done step is the final observation; later steps are masked by the rollout.
    """

    def __init__(self, env_id: str) -> None:
        self.env_id = env_id
        self._envs: dict[int, gym.vector.VectorEnv] = {}

    def get(self, num_envs: int) -> gym.vector.VectorEnv:
        env = self._envs.get(num_envs)
        if env is None:
            env = gym.make_vec(self.env_id, num_envs=num_envs)
            self._envs[num_envs] = env
        return env

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def seed_for(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))
