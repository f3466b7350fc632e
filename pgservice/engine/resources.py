"""What a config needs of the machine: its trainer's peak memory, and the checks before work starts."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pgservice.engine.config import SELECTED_SETS, TrainConfig
from pgservice.errors import ConfigError, short_repr

# -- what a config needs of the machine ---------------------------------------------------
# The sizes of what the trainer holds at once, from engine/rollout.py and engine/trainer.py;
# every episode is taken to run to the env's time limit (the worst case, reached once the
# policy balances). The interpreter, torch and the tracking writer process are not counted.
ROLLOUT_CAP = 512  # play()'s first buffer length in steps, doubled while episodes run on
SYNC_ENV_BYTES = 8192  # one env inside a SyncVectorEnv (measured: 4.5-5.3 KiB, Acrobot, MountainCar)
NATIVE_ENV_BYTES = 256  # one env of a native vector env (measured: 222 B, CartPole; EnvPool Acrobot 204 B)
# One env with a physics engine, by backend (measured, RSS growth per env: SyncVectorEnv of 200,
# EnvPool of 1000): MuJoCo InvertedPendulum 700 KB / 210 KB, Box2D LunarLander 105 KB / 95 KB.
PHYSICS_ENV_BYTES = {("mujoco", "gymnasium"): 720_000, ("mujoco", "envpool"): 220_000,
                     ("box2d", "gymnasium"): 110_000, ("box2d", "envpool"): 100_000}
UPDATE_CHUNK_ROWS = 8192  # trainer.UPDATE_CHUNK_ROWS


def _steps(max_episode_steps: int | None) -> tuple[int, int]:
    """(T, C): the longest episode, and the rollout buffer length play() grows to for it."""
    t = max_episode_steps or ROLLOUT_CAP  # no time limit: at least the first buffer
    cap = ROLLOUT_CAP
    while cap < t:
        cap *= 2
    return t, cap


def memory_estimate(config: TrainConfig, obs_dim: int, n_actions: int, max_episode_steps: int | None,
                    native_vector_env: bool = False, env_bytes: int | None = None) -> dict[str, int]:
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
    per_env = env_bytes or (NATIVE_ENV_BYTES if native_vector_env else SYNC_ENV_BYTES)
    return {"networks": networks, "rollout": rollout, "validation": validation, "envs": (n + v) * per_env}


def env_bytes_of(env: Any) -> int | None:
    """Bytes one env of this EnvInfo holds where its physics engine sets it, else None."""
    physics = getattr(env, "physics", None)
    if physics:
        return PHYSICS_ENV_BYTES.get((physics, env.backend))
    return NATIVE_ENV_BYTES if getattr(env, "backend", "") == "envpool" else None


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
                                getattr(env, "native_vector_env", False), env_bytes_of(env))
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
