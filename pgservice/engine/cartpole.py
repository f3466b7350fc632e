"""Gymnasium's CartPoleVectorEnv with a cheaper step that returns the same bits.

At the batch sizes the trainer plays (5-200 envs) a vector step costs its numpy calls'
overhead, not arithmetic: Gymnasium's step makes ~40 calls, a quarter of its time the
assertion that the actions are in the action space. `FastCartPoleStep.step` does the same
float64 operations on the same values in the same order, so it returns the same
observations, rewards, terminations and truncations and draws the same resets from the
env's own random stream (tests/unit/test_cartpole.py checks it against Gymnasium's step
over many seeds and actions), with fewer calls:

- the forces by one comparison (+-10.0, as sign(a - 0.5) * 10.0 gives for any integer a);
- the Euler update as one multiply-add on the stacked derivatives, in place;
- |x| > 2.4 for x < -2.4 | x > 2.4 (the same for every float, NaN included);
- the resets only when an env finished at the previous step (a draw of size 0 draws
  nothing from the generator);
- no assertion on the actions: the engine's distributions draw them from the space (an
  action array of another dtype or shape takes Gymnasium's step, checks and errors).

It is used only where it is exact: an env id registered with Gymnasium's CartPoleVectorEnv,
its own reward and integrator (`make_vector_env`, which builds it through make_vec).
"""

from __future__ import annotations

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv


class FastCartPoleStep(CartPoleVectorEnv):
    """CartPoleVectorEnv whose step is cheaper and bit-identical (see the module)."""

    def step(self, action):
        state = self.state
        if (state is None or getattr(action, "dtype", None) is None or action.dtype.kind not in "iu"
                or action.shape != (self.num_envs,)):
            return super().step(action)  # Gymnasium's own checks and errors
        x_dot, theta, theta_dot = state[1], state[2], state[3]
        force = np.where(action > 0, self.force_mag, -self.force_mag)  # sign(a - 0.5) * force_mag for any integer
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + self.polemass_length * np.square(theta_dot) * sintheta) / self.total_mass
        deriv = np.empty_like(state)
        deriv[0::2] = state[1::2]  # d x = x_dot, d theta = theta_dot
        np.divide(self.gravity * sintheta - costheta * temp,
                  self.length * (4.0 / 3.0 - self.masspole * np.square(costheta) / self.total_mass), out=deriv[3])
        np.subtract(temp, self.polemass_length * deriv[3] * costheta / self.total_mass, out=deriv[1])
        del x_dot, theta_dot
        deriv *= self.tau
        state += deriv  # x + tau x_dot, x_dot + tau xacc, theta + tau theta_dot, theta_dot + tau thetaacc
        terminated = (np.abs(state[0]) > self.x_threshold) | (np.abs(theta) > self.theta_threshold_radians)
        self.steps += 1
        truncated = self.steps >= self.max_episode_steps
        reward = np.ones(self.num_envs, dtype=np.float32)
        prev = self.prev_done
        if np.count_nonzero(prev):
            state[:, prev] = self.np_random.uniform(low=self.low, high=self.high, size=(4, int(prev.sum())))
            self.steps[prev] = 0
            reward[prev] = 0.0
            terminated[prev] = False
            truncated[prev] = False
        self.prev_done = terminated | truncated
        return state.T.astype(np.float32), reward, terminated, truncated, {}



# Gymnasium's own CartPole vector class, as its registrations name it.
GYMNASIUM_VECTOR_CLASS = "gymnasium.envs.classic_control.cartpole:CartPoleVectorEnv"


def make_vector_env(env_id: str, num_envs: int):
    """gymnasium.make_vec(env_id, num_envs), with FastCartPoleStep where that is exact: an id
    registered with Gymnasium's CartPole vector class and without Sutton and Barto's reward
    (FastCartPoleStep is built from a copy of its spec naming it instead, through
    make_vec's own path). Gymnasium's integrator and force are checked on the built env; any
    other env, or a CartPole built otherwise, is make_vec's own."""
    import dataclasses

    import gymnasium as gym

    try:
        spec = gym.spec(env_id)
    except gym.error.Error:  # an id make_vec resolves itself (module:Env-v0), or errors on
        spec = None
    if (spec is not None and spec.vector_entry_point in (GYMNASIUM_VECTOR_CLASS, CartPoleVectorEnv)
            and not spec.kwargs.get("sutton_barto_reward", False)):
        env = gym.make_vec(dataclasses.replace(spec, vector_entry_point=FastCartPoleStep), num_envs=num_envs)
        if type(env) is FastCartPoleStep and env.kinematics_integrator == "euler" and env.force_mag == 10.0:
            return env
        env.close()
    return gym.make_vec(env_id, num_envs=num_envs)
