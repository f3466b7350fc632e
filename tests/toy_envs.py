"""Small Gymnasium envs of the tests' own, registered on import: `--env tests.toy_envs:<id>`.

Corridor-v0 is learnable in a few hundred episodes (walk right to the exit); the others exist
to be refused with a clear message (a Dict observation, an unbounded Box action, an env whose
physics package is not installed, an env without a reward threshold).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class Corridor(gym.Env):
    """Positions 0..7; actions left, stay, right; +1 at the exit, -0.02 a step, 20 steps at most."""

    LENGTH = 7

    def __init__(self, continuous: bool = False, unbounded: bool = False, dict_obs: bool = False) -> None:
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict({"pos": box}) if dict_obs else box
        if continuous:
            bound = np.inf if unbounded else 1.0
            self.action_space = gym.spaces.Box(-bound, bound, (1,), np.float32)
        else:
            self.action_space = gym.spaces.Discrete(3)
        self.continuous, self.dict_obs = continuous, dict_obs
        self.pos = 0

    def _obs(self):
        o = np.array([self.pos / self.LENGTH, 1.0], dtype=np.float32)
        return {"pos": o} if self.dict_obs else o

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = int(self.np_random.integers(0, 3))
        return self._obs(), {}

    def step(self, action):
        if self.continuous:
            move = int(np.sign(np.clip(float(np.asarray(action).reshape(-1)[0]), -1, 1)))
        else:
            move = int(action) - 1
        self.pos = int(np.clip(self.pos + move, 0, self.LENGTH))
        done = self.pos == self.LENGTH
        return self._obs(), (1.0 if done else -0.02), done, False, {}


gym.register("Corridor-v0", entry_point=Corridor, max_episode_steps=20, reward_threshold=0.5)
gym.register("CorridorNoThreshold-v0", entry_point=Corridor, max_episode_steps=20)
gym.register("CorridorDict-v0", entry_point=Corridor, max_episode_steps=20, reward_threshold=0.5,
             kwargs={"dict_obs": True})
gym.register("CorridorUnbounded-v0", entry_point=Corridor, max_episode_steps=20, reward_threshold=0.5,
             kwargs={"continuous": True, "unbounded": True})
gym.register("CorridorContinuous-v0", entry_point=Corridor, max_episode_steps=20, reward_threshold=0.5,
             kwargs={"continuous": True})
# An env whose physics live in a package that is not installed (as LunarLander without Box2D).
gym.register("FakeLander-v0", entry_point="pgservice_missing_box2d.lander:Lander", reward_threshold=200)
